"""Loading pickles that may hold only numpy arrays and builtin values (HO3D's meta files).

Unpickling an arbitrary file runs arbitrary code, so :func:`safe_load_pickle` uses an
unpickler whose ``find_class`` allows numpy arrays/dtypes/scalars and plain builtin
containers only; anything else is an AnnotationError naming the file.
"""
from __future__ import annotations

import copyreg
import io
import pickle
from pathlib import Path
from typing import Any

from handvis.errors import AnnotationError

__all__ = ["safe_load_pickle"]


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that can only build numpy arrays/dtypes/scalars and plain builtin containers."""

    _ALLOWED = {
        ("numpy", "ndarray"), ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
        ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"), ("builtins", "slice"),
        ("builtins", "bytearray"), ("__builtin__", "set"), ("copy_reg", "_reconstructor"),
        ("builtins", "object"), ("__builtin__", "object"),
        ("_codecs", "encode"),  # protocol-2 pickles of bytes: encode(str, "latin1") only makes bytes
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self._ALLOWED:
            if module == "copy_reg":  # Python 2 pickles
                return copyreg._reconstructor
            if module == "__builtin__":
                module = "builtins"
            return super().find_class(module, name)
        if module == "numpy" and name.endswith("DType") or module == "numpy.dtypes":
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load '{module}.{name}' (only numpy arrays and builtins)")


def safe_load_pickle(path: str | Path) -> Any:
    """Load a pickle that may contain only numpy arrays and builtin values (AnnotationError otherwise)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise AnnotationError(f"cannot read ({exc.strerror})", path=path) from None
    try:
        return _RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except pickle.UnpicklingError as exc:
        raise AnnotationError(f"unsafe or malformed pickle: {exc}", path=path) from None
    except Exception as exc:  # truncated or corrupt pickles raise many types
        raise AnnotationError(f"malformed pickle ({type(exc).__name__}: {exc})", path=path) from None
