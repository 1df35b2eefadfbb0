"""Small shims for the oldest Python we support (3.10)."""
from __future__ import annotations

import sys

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, released as ``tomli`` (a dependency there)
    import tomli as tomllib

__all__ = ["tomllib"]
