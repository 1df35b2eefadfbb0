"""The validators for values that come from users (files, arguments): arrays, numbers, sides.

``check_array(value, ("...", "V", "J", 2), field="points_2d")`` returns a float64 array or
raises a :mod:`handvis.errors` type whose message names the file (``path``) and the field,
so a user can fix the input without reading a traceback.

Shape patterns: an int must match exactly; ``None``, ``-1`` or a name such as ``"V"`` match
any size (the name is only shown in the message); a leading ``...`` (or ``"..."``) matches
any number of leading (batch) dimensions, including none.

``check_int`` / ``check_number`` / ``check_bool`` / ``check_choice`` check one argument of the
Python API (``min_views="two"``, ``batch_size=-1``, ``threshold=2``, ``depth_reweight="no"``)
and raise :class:`~handvis.errors.ArgumentError` naming it. ``as_side`` / ``as_sides`` are the
one reading of a hand's side everywhere a user gives one (``is_right``, ``sides``, a boxes
file): True/False, 0/1 (numpy too) and "right"/"left"/"r"/"l" in any case mean what they say;
any other string or value is refused (a non-empty string such as "left" is true in Python, and
would silently mirror the crop the wrong way).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from handvis.errors import ArgumentError, HandvisError, ShapeError

__all__ = ["check_array", "shape_matches", "format_shape", "check_int", "check_number", "check_bool",
           "check_choice", "as_side", "as_sides"]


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


# --------------------------------------------------------------------------- scalar arguments

def _got(value: Any) -> str:
    is_bool = isinstance(value, (bool, np.bool_))
    if isinstance(value, np.generic):  # np.float64(0.5) -> 0.5
        value = value.item()
    text = repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    return f"{text} (a bool)" if is_bool else text


def _bounds(minimum, maximum, above=None, below=None) -> str:
    if minimum is not None and maximum is not None and above is None and below is None:
        return f" in [{minimum:g}, {maximum:g}]"
    parts = []
    if above is not None:
        parts.append(f"> {above:g}")
    if minimum is not None:
        parts.append(f">= {minimum:g}")
    if below is not None:
        parts.append(f"< {below:g}")
    if maximum is not None:
        parts.append(f"<= {maximum:g}")
    return (" " + " and ".join(parts)) if parts else ""


def check_int(value: Any, field: str, *, minimum: int | None = None, maximum: int | None = None,
              path: str | Path | None = None, error: type[HandvisError] = ArgumentError) -> int:
    """``value`` as an int, else ``error`` naming ``field``: "min_views must be an integer >= 1, got 'two'".

    Python and numpy integers pass, and so do floats with an integral value (``2.0``); a bool
    (True is 1 in Python, never a count anyone meant), a string, NaN or ``2.5`` do not.
    """
    want = f"{field} must be an integer{_bounds(minimum, maximum)}, got {_got(value)}"
    if isinstance(value, (bool, np.bool_)):
        raise error(want, path=path, field=field)
    if isinstance(value, (int, np.integer)):
        out = int(value)
    elif isinstance(value, (float, np.floating)) and np.isfinite(value) and float(value).is_integer():
        out = int(value)
    else:
        raise error(want, path=path, field=field)
    if (minimum is not None and out < minimum) or (maximum is not None and out > maximum):
        raise error(want, path=path, field=field)
    return out


def check_number(value: Any, field: str, *, minimum: float | None = None, maximum: float | None = None,
                 above: float | None = None, below: float | None = None, allow_inf: bool = False,
                 path: str | Path | None = None, error: type[HandvisError] = ArgumentError) -> float:
    """``value`` as a float in the bounds (``minimum``/``maximum`` inclusive, ``above``/``below``
    exclusive), else ``error`` naming ``field``. NaN is refused; inf only with ``allow_inf``; a
    bool or a string is not a number here."""
    bounds = _bounds(minimum, maximum, above, below)
    bounded = (minimum is not None or above is not None) and (maximum is not None or below is not None)
    want = f"{field} must be a {'number' if allow_inf or bounded else 'finite number'}{bounds}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise error(f"{want}, got {_got(value)}", path=path, field=field)
    out = float(value)
    if np.isnan(out) or (np.isinf(out) and not allow_inf):
        raise error(f"{want}, got {out}", path=path, field=field)
    if ((minimum is not None and out < minimum) or (maximum is not None and out > maximum)
            or (above is not None and out <= above) or (below is not None and out >= below)):
        raise error(f"{want}, got {value!r}", path=path, field=field)
    return out


def check_bool(value: Any, field: str, *, path: str | Path | None = None,
               error: type[HandvisError] = ArgumentError) -> bool:
    """True/False (numpy's too, or 0/1), else ``error``: a string such as "no" is true in Python."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)) and value in (0, 1):
        return bool(value)
    raise error(f"{field} must be True or False, got {_got(value)}", path=path, field=field)


def check_choice(value: Any, choices: Sequence[Any], field: str, *, path: str | Path | None = None,
                 error: type[HandvisError] = ArgumentError) -> Any:
    """``value`` if it is one of ``choices``, else ``error`` listing them."""
    try:
        if value in choices:
            return value
    except TypeError:  # an unhashable or incomparable value is not one of them either
        pass
    raise error(f"{field} must be one of {', '.join(map(repr, choices))}, got {_got(value)}", path=path, field=field)


# --------------------------------------------------------------------------- hand sides

SIDE_WORDS = {"right": True, "r": True, "left": False, "l": False}
_SIDE_HELP = "True, 1, 'right' or 'r' for a right hand; False, 0, 'left' or 'l' for a left one"


def as_side(value: Any, field: str = "is_right", *, path: str | Path | None = None,
            error: type[HandvisError] = ArgumentError) -> bool:
    """True for a right hand, False for a left one (see the module docstring); else ``error``."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, float, np.integer, np.floating)) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in SIDE_WORDS:
        return SIDE_WORDS[value.strip().lower()]
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return as_side(value.item(), field, path=path, error=error)
    raise error(f"{field} must be a side ({_SIDE_HELP}), got {_got(value)}", path=path, field=field)


def as_sides(value: Any, n: int | None = None, *, field: str = "is_right", path: str | Path | None = None,
             error: type[HandvisError] = ArgumentError) -> np.ndarray:
    """Sides (n,) bool from one side for all or one per hand (a list, tuple or array of
    sides as :func:`as_side` reads them); ShapeError when there are neither 1 nor ``n``."""
    if isinstance(value, (str, bytes, bool, np.bool_, int, float, np.integer, np.floating)) or value is None:
        sides = np.array([as_side(value, field, path=path, error=error)])
    else:
        arr = value if isinstance(value, np.ndarray) else None
        if arr is None:
            try:
                arr = np.asarray(value, dtype=object)
            except (TypeError, ValueError):
                raise error(f"{field} must be one side or one per hand ({_SIDE_HELP}), got "
                            f"{type(value).__name__}", path=path, field=field) from None
            if arr.ndim == 0:  # not a sequence (a dict, an object): one value, which as_side refuses
                arr = np.array([as_side(arr.item(), field, path=path, error=error)])
        flat = arr.reshape(-1)
        if flat.dtype == bool:
            sides = flat.astype(bool)
        elif flat.dtype.kind in "iuf" and flat.size and np.all((flat == 0) | (flat == 1)):
            sides = flat.astype(bool)
        else:
            sides = np.array([as_side(v, f"{field}[{i}]", path=path, error=error) for i, v in enumerate(flat)],
                             dtype=bool)
    if n is not None:
        if sides.size not in (1, n):
            raise ShapeError(f"{field} must be one side or one per box ({n}), got {sides.size}", path=path,
                             field=field)
        sides = np.broadcast_to(sides, (n,)).copy()
    return sides
