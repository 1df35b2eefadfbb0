"""Image -> visibility: crops to the network and back, the pipeline, video and tracking, overlays, export, the offline demo."""
