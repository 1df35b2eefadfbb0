"""Trained head -> figures: the evaluation of a model on datasets, and its plots (the metrics themselves: handvis.metrics)."""
