"""Where and in which precision a model runs: ``--device`` and ``--dtype`` checked up front.

A wrong device would otherwise surface as a deep torch error (``Torch not compiled with CUDA
enabled``) after the model has loaded; here it is one line that names the argument.
"""
from __future__ import annotations

import torch

from handvis.errors import ConfigError

DTYPES = {"fp32": torch.float32, "float32": torch.float32, "bf16": torch.bfloat16, "bfloat16": torch.bfloat16,
          "fp16": torch.float16, "float16": torch.float16}


def resolve_device(device: str | torch.device | None) -> torch.device:
    """'cpu' | 'cuda' | 'cuda:N' | 'mps' | 'auto' (CUDA when present, else CPU) | torch.device
    -> a torch.device that exists on this machine; ConfigError (field ``device``) otherwise."""
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ConfigError(f"unknown device {str(device)!r}; choose cpu, cuda, cuda:N, mps or auto",
                          field="device") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = "this PyTorch build has no CUDA" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise ConfigError(f"device {str(device)!r}: {why}; use --device cpu", field="device")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device {str(device)!r}: only {torch.cuda.device_count()} CUDA GPU(s) are visible",
                              field="device")
    elif dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ConfigError(f"device {str(device)!r}: Apple's MPS is not available here; use --device cpu",
                          field="device")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"device {str(device)!r} is not supported; choose cpu, cuda, cuda:N, mps or auto",
                          field="device")
    return dev


def resolve_dtype(dtype: str | torch.dtype | None) -> torch.dtype | None:
    """'fp32' | 'bf16' | 'fp16' (or their long names) | torch.dtype | None -> torch.dtype or None."""
    if dtype is None or isinstance(dtype, torch.dtype):
        return dtype
    try:
        return DTYPES[str(dtype).lower()]
    except KeyError:
        raise ConfigError(f"unknown dtype '{dtype}'; choose fp32, bf16 or fp16", field="dtype") from None


__all__ = ["DTYPES", "resolve_device", "resolve_dtype"]
