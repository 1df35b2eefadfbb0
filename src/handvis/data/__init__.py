"""Datasets and synthetic data: loaders that yield (crop, target, mask, meta) and the procedural hand renderer."""
