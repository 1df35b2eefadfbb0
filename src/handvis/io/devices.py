"""Where and in which precision a model runs: ``--device`` and ``--dtype`` checked up front.

A wrong device would otherwise surface as a deep torch error (``Torch not compiled with CUDA
enabled``) after the model has loaded; here it is one line that names the argument.

``dtype="auto"`` (the inference verbs' default) is bf16 only where the device runs it natively,
a CUDA GPU with bf16 support or a CPU with AVX512-BF16 or AMX, and fp32 elsewhere: on a CPU
without them bf16 is emulated, and the embedded ``lite`` model runs several times slower in
it than in fp32 (benchmarks/dtype_auto.py). Asking for bf16 (or fp16) explicitly where it is
emulated still works, with one warning per process.
"""
from __future__ import annotations

import warnings

import torch

from handvis.errors import ConfigError, HandvisWarning

DTYPES = {"fp32": torch.float32, "float32": torch.float32, "bf16": torch.bfloat16, "bfloat16": torch.bfloat16,
          "fp16": torch.float16, "float16": torch.float16}
# What --dtype offers (the inference verbs default to "auto").
DTYPE_CHOICES = ("auto", "fp32", "bf16", "fp16")
_NAMES = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}
_warned: set[tuple[str, str]] = set()


class EmulatedDtypeWarning(HandvisWarning):
    """A dtype was asked for on a device that only emulates it (slow, not wrong)."""


def cpu_capability() -> str:
    """What this CPU offers torch, as one string: torch's dispatch level
    (``torch.backends.cpu.get_cpu_capability()``: "DEFAULT", "AVX2", "AVX512", ...; torch 2.13
    never reports bf16 there) plus "AVX512_BF16", "AMX_TILE" and "AMX_FP16" where
    ``torch.cpu._is_avx512_bf16_supported()`` / ``_is_amx_tile_supported()`` /
    ``_is_amx_fp16_supported()`` say so (private helpers: skipped where absent)."""
    parts = []
    try:
        parts.append(str(torch.backends.cpu.get_cpu_capability()))
    except (AttributeError, RuntimeError):
        parts.append("DEFAULT")
    for flag, probe in (("AVX512_BF16", "_is_avx512_bf16_supported"), ("AMX_TILE", "_is_amx_tile_supported"),
                        ("AMX_FP16", "_is_amx_fp16_supported")):
        fn = getattr(torch.cpu, probe, None)
        try:
            if fn is not None and fn():
                parts.append(flag)
        except (RuntimeError, OSError):
            pass
    return " ".join(parts)


def _flags(capability: str) -> set[str]:
    return set(capability.upper().replace("-", "_").replace(",", " ").split())


def cpu_runs_natively(dtype: torch.dtype, capability: str | None = None) -> bool:
    """Whether a CPU with ``capability`` (default: this one, :func:`cpu_capability`) runs ``dtype``
    natively: fp32 always; bf16 with AVX512-BF16 or AMX; fp16 with AMX-FP16 (or AVX512-FP16)."""
    if dtype == torch.float32:
        return True
    flags = _flags(cpu_capability() if capability is None else capability)
    if dtype == torch.bfloat16:
        return bool(flags & {"AVX512_BF16", "AVX512BF16", "AMX", "AMX_BF16", "AMX_TILE"})
    if dtype == torch.float16:
        return bool(flags & {"AMX_FP16", "AVX512_FP16", "AVX512FP16"})
    return False


def _cuda_bf16(device: torch.device) -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        with torch.cuda.device(device.index if device.index is not None else torch.cuda.current_device()):
            try:
                return bool(torch.cuda.is_bf16_supported(including_emulation=False))
            except TypeError:  # older torch: no including_emulation
                return bool(torch.cuda.is_bf16_supported())
    except (RuntimeError, AssertionError):
        return False


def auto_dtype(device: str | torch.device = "cpu", *, cpu_capability: str | None = None,
               cuda_bf16: bool | None = None) -> torch.dtype:
    """The precision ``dtype="auto"`` picks on ``device``: bf16 where it runs natively (a CUDA GPU
    with bf16, ``cuda_bf16`` overriding the probe; a CPU whose ``cpu_capability`` string reports
    AVX512_BF16 or AMX, default this CPU's), else fp32. (MPS: fp32.)"""
    dev = device if isinstance(device, torch.device) else torch.device(str(device))
    if dev.type == "cuda":
        native = _cuda_bf16(dev) if cuda_bf16 is None else bool(cuda_bf16)
    elif dev.type == "cpu":
        native = cpu_runs_natively(torch.bfloat16, cpu_capability)
    else:
        native = False
    return torch.bfloat16 if native else torch.float32


def dtype_name(dtype: torch.dtype | None) -> str:
    """"fp32", "bf16", "fp16" (None: "fp32", the models' own precision)."""
    return _NAMES.get(dtype, str(dtype)) if dtype is not None else "fp32"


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


def resolve_dtype(dtype: str | torch.dtype | None, device: str | torch.device | None = None, *,
                  warn: bool = True) -> torch.dtype | None:
    """'auto' | 'fp32' | 'bf16' | 'fp16' (or their long names) | torch.dtype | None -> torch.dtype or None
    (None: leave the model as it is, fp32). 'auto' is :func:`auto_dtype` on ``device`` (default: the
    CPU). With ``warn``, bf16 or fp16 asked for on a device that only emulates it gets one
    EmulatedDtypeWarning per process (it works, several times slower than fp32)."""
    if dtype is None:
        return None
    device = torch.device("cpu") if device is None else resolve_device(device)
    if isinstance(dtype, torch.dtype):
        out = dtype
        if out not in _NAMES:
            raise ConfigError(f"unsupported dtype {dtype}; choose auto, fp32, bf16 or fp16", field="dtype")
    elif isinstance(dtype, str) and dtype.strip().lower() == "auto":
        return auto_dtype(device)
    elif isinstance(dtype, str) and dtype.strip().lower() in DTYPES:
        out = DTYPES[dtype.strip().lower()]
    else:
        raise ConfigError(f"unknown dtype {dtype!r}; choose auto, fp32, bf16 or fp16", field="dtype")
    if warn and out != torch.float32:
        _warn_if_emulated(out, device)
    return out


def _warn_if_emulated(dtype: torch.dtype, device: torch.device) -> None:
    if device.type == "cpu":
        capability = cpu_capability()
        if cpu_runs_natively(dtype, capability):
            return
        where = f"this CPU ({capability})"
    elif device.type == "cuda" and dtype == torch.bfloat16 and torch.cuda.is_available() and not _cuda_bf16(device):
        where = f"this GPU ({torch.cuda.get_device_name(device)})"
    else:
        return
    key = (device.type, _NAMES[dtype])
    if key in _warned:
        return
    _warned.add(key)
    name = _NAMES[dtype]
    warnings.warn(f"dtype {name}: {where} has no native {name}, so it is emulated and runs several times slower "
                  f"than fp32; dtype auto (--dtype auto) picks fp32 here", EmulatedDtypeWarning, stacklevel=4)


__all__ = ["DTYPES", "DTYPE_CHOICES", "EmulatedDtypeWarning", "auto_dtype", "cpu_capability", "cpu_runs_natively",
           "dtype_name", "resolve_device", "resolve_dtype"]
