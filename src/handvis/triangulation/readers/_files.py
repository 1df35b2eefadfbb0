"""File helpers shared by the dataset readers: YAML, number lists, intrinsics, checked arrays."""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from handvis._check import check_array
from handvis.errors import AnnotationError

__all__ = ["load_yaml", "numbers", "intrinsics", "field_array"]


def load_yaml(path: Path, error: type = AnnotationError) -> Any:
    import yaml

    try:
        return yaml.safe_load(path.read_text())
    except OSError as exc:
        raise error(f"cannot read ({exc.strerror})", path=path) from None
    except yaml.YAMLError as exc:
        raise error(f"not valid YAML ({exc})", path=path) from None


def numbers(path: Path, count: int | None, error: type, fld: str) -> np.ndarray:
    """All whitespace/comma-separated numbers of a text file, checked for count and finiteness."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise error(f"cannot read ({exc.strerror})", path=path, field=fld) from None
    try:
        vals = np.array([float(x) for x in re.split(r"[\s,]+", text.strip()) if x], dtype=np.float64)
    except ValueError as exc:
        raise error(f"not a list of numbers ({exc})", path=path, field=fld) from None
    if count is not None and vals.size != count:
        raise error(f"expected {count} numbers, found {vals.size}", path=path, field=fld)
    if not np.all(np.isfinite(vals)):
        raise error("contains NaN or inf", path=path, field=fld)
    return vals


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def field_array(obj: dict, key: str, shape: tuple[int, ...], path: Path, fld: str | None = None) -> np.ndarray:
    """``obj[key]`` as float64 with ``shape`` (any array with as many numbers is reshaped), else
    AnnotationError naming ``path`` and ``fld`` (default: ``key``)."""
    fld = fld or key
    if key not in obj:
        raise AnnotationError("missing", path=path, field=fld)
    return check_array(obj[key], shape, field=fld, path=path, error=AnnotationError, reshape=True)
