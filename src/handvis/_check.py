"""The one shape/field validator for arrays that come from users (files, arguments).

``check_array(value, ("...", "V", "J", 2), field="points_2d")`` returns a float64 array or
raises a :mod:`handvis.errors` type whose message names the file (``path``) and the field,
so a user can fix the input without reading a traceback.

Shape patterns: an int must match exactly; ``None``, ``-1`` or a name such as ``"V"`` match
any size (the name is only shown in the message); a leading ``...`` (or ``"..."``) matches
any number of leading (batch) dimensions, including none.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handvis.errors import HandvisError, ShapeError

__all__ = ["check_array", "shape_matches", "format_shape"]


def _is_ellipsis(d: Any) -> bool:
    return d is Ellipsis or d == "..."


def _is_wildcard(d: Any) -> bool:
    return d is None or isinstance(d, str) or (isinstance(d, (int, np.integer)) and d == -1)


def shape_matches(shape: Sequence[int], pattern: Sequence[Any]) -> bool:
    """True when ``shape`` fits ``pattern`` (see the module docstring)."""
    pattern = tuple(pattern)
    if pattern and _is_ellipsis(pattern[0]):
        tail = pattern[1:]
        if len(shape) < len(tail):
            return False
        shape = tuple(shape)[len(shape) - len(tail):]
        pattern = tail
    if len(shape) != len(pattern):
        return False
    return all(_is_wildcard(p) or int(p) == int(s) for s, p in zip(shape, pattern))


def format_shape(pattern: Sequence[Any]) -> str:
    """``("...", "V", None, 2)`` -> ``"(..., V, *, 2)"``."""
    parts = ["..." if _is_ellipsis(p) else "*" if p is None or (not isinstance(p, str) and p == -1) else str(p)
             for p in pattern]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def check_array(value: Any, shape: Sequence[Any] | None, *, field: str, path: str | Path | None = None,
                error: type[HandvisError] = ShapeError, where: str | None = None, finite: bool = False,
                reshape: bool = False, copy: bool = False, dtype: Any = np.float64) -> np.ndarray:
    """``value`` as an array of ``dtype`` whose shape fits ``shape`` (None: any shape), else ``error``.

    finite: NaN or inf is refused. reshape: an array with the right number of elements but
    another shape (a (3, 1) translation, a (1, 5) distortion) is reshaped; only for patterns
    without wildcards. where: a prefix for the message, e.g. ``"camera 'cam1'"``. copy: always
    return a new array (for values the caller stores). The error gets ``path`` and ``field``.
    """
    prefix = f"{where}: " if where else ""
    if isinstance(value, (str, bytes, dict)):  # numpy would parse "1.5" or refuse a dict obscurely
        raise error(f"{prefix}{field} must be numbers, got {type(value).__name__}", path=path, field=field)
    try:
        arr = (np.array if copy else np.asarray)(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise error(f"{prefix}{field} is not a numeric array ({exc})", path=path, field=field) from None
    if shape is not None and not shape_matches(arr.shape, shape):
        exact = all(isinstance(p, (int, np.integer)) and p >= 0 for p in shape)
        if reshape and exact and arr.size == int(np.prod(shape)):
            arr = arr.reshape(tuple(int(p) for p in shape))
        else:
            raise error(f"{prefix}{field} must have shape {format_shape(shape)}, got {arr.shape}",
                        path=path, field=field)
    if finite and not np.all(np.isfinite(arr)):
        raise error(f"{prefix}{field} contains NaN or inf", path=path, field=field)
    return arr
