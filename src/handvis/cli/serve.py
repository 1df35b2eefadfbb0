"""`handvis serve`: the web demo (see app.py), offline, on 127.0.0.1 by default."""
from __future__ import annotations

import argparse
import sys

HELP = "web demo: upload an image or a short video, see the overlay and per-joint visibility"
EXAMPLES = """  handvis serve                                 # then open http://127.0.0.1:7860/
  handvis serve --port 8000 --max-frames 300"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="lite", help="'lite' (the embedded offline default), 'synth', a model name or folder")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=7860, help="port (default 7860; 0 picks a free one)")
    p.add_argument("--detector", choices=("auto", "body", "mediapipe", "whole"), default="auto",
                   help="auto: 'body' (MediaPipe Hands around MediaPipe Pose's wrists) when MediaPipe is installed, "
                        "else the whole image as one hand; 'mediapipe': MediaPipe Hands on the whole image")
    p.add_argument("--max-upload-mb", type=float, default=20.0, help="largest upload in MB (default 20)")
    p.add_argument("--max-frames", type=int, default=300,
                   help="videos: most frames processed; the page says when a video has more (default 300)")
    p.add_argument("--max-pixels", type=float, default=None,
                   help="largest image (or video frame) in pixels, checked from the header before decoding "
                        "(default: $HANDVIS_MAX_PIXELS or 64e6)")
    p.add_argument("--max-connections", type=int, default=128,
                   help="most connections open at once; more are answered 503 (default 128)")
    p.add_argument("--max-queue-mb", type=float, default=None,
                   help="most MB of uploads received or waiting for the one prediction slot, reserved from each "
                        "Content-Length before it is read; more are answered 503 with Retry-After (default 256, or "
                        "a quarter of the available memory where that is less)")
    p.add_argument("--max-queue", type=int, default=None,
                   help="also a count: most uploads waiting for the prediction slot (default: no count, "
                        "--max-queue-mb and --max-connections bound them)")
    p.add_argument("--timeout", type=float, default=30.0,
                   help="seconds a connection may stay silent before it is closed (default 30)")
    p.add_argument("--conf", type=float, default=0.5, help="minimum detector score (default 0.5)")
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument("--dtype", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="backbone precision: auto (default) is bf16 where the device runs it natively (a CUDA GPU "
                        "with bf16, a CPU with AVX512-BF16 or AMX), else fp32; bf16 on other CPUs is emulated, "
                        "several times slower")


def run(args: argparse.Namespace) -> int:
    from handvis.web.server import DemoApp, default_detector, make_server  # noqa: PLC0415
    from handvis.errors import ConfigError  # noqa: PLC0415
    from handvis.io.imagesize import max_pixels_from  # noqa: PLC0415
    from handvis.inference.pipeline import HandVisibilityPipeline  # noqa: PLC0415

    max_pixels = max_pixels_from(args.max_pixels)
    for flag, value, low in (("--max-upload-mb", args.max_upload_mb, 1e-6), ("--max-frames", args.max_frames, 1),
                             ("--max-connections", args.max_connections, 1), ("--max-queue", args.max_queue, 0),
                             ("--max-queue-mb", args.max_queue_mb, 1e-6), ("--timeout", args.timeout, 1e-3)):
        if value is not None and not value >= low:  # also refuses NaN
            raise ConfigError(f"must be at least {low:g}, got {value}", field=flag)
    if args.max_queue_mb is not None and args.max_queue_mb < args.max_upload_mb:
        raise ConfigError(f"{args.max_queue_mb:g} MB cannot hold one largest upload of --max-upload-mb "
                          f"{args.max_upload_mb:g} MB; give at least that", field="--max-queue-mb")
    detector, label = default_detector(args.detector)
    pipe = HandVisibilityPipeline(args.model, detector, device=args.device, dtype=args.dtype, conf=args.conf)
    app = DemoApp(pipe, detector_label=label, model_label=str(args.model),
                  max_upload_bytes=int(args.max_upload_mb * (1 << 20)), max_video_frames=args.max_frames,
                  max_pixels=max_pixels, max_queue=args.max_queue, timeout=args.timeout,
                  max_queue_bytes=None if args.max_queue_mb is None else int(args.max_queue_mb * (1 << 20)))
    server = make_server(app, args.host, args.port, max_connections=args.max_connections)
    host, port = server.server_address[:2]
    print(f"handvis serve: http://{host}:{port}/  (model {args.model}; boxes from {label}; Ctrl+C stops)",
          file=sys.stderr)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
