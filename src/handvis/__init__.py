"""handvis: which of a hand's 21 joints are visible in an image."""
from __future__ import annotations

__version__ = "0.1.0"
