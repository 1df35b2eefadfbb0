"""Network components: backbones, heads and the visibility network."""
