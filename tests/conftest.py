"""Shared fixtures. Helpers that are plain functions live in tests/helpers.py and tests/colour_task.py."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import tiny_net


@pytest.fixture
def model_dir(tmp_path: Path) -> Path:
    """A saved tiny model folder (model.safetensors + config.json, backbone included)."""
    folder = tmp_path / "model"
    tiny_net().save_pretrained(folder, include_backbone=True)
    return folder
