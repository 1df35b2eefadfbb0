"""Dataset -> trained head: the experiment config, its data and feature caches, the trainer, torchrun."""
