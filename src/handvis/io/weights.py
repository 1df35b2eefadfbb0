"""Reading and writing weights: safe unpickling, strict loading, the HVD ``best.pt`` layout and our format.

Downloading and the local cache are in :mod:`handvis.io.weight_cache`; each backbone's own
checkpoint key filter sits with its family in ``handvis.models.backbones``.
Layouts understood here:

* HVD ``best.pt`` / ``best_hamer.pt``: a dict with ``model`` (the head's state
  dict when ``head_only``, else the whole net: ``backbone.backbone.*`` for
  WiLoR, ``backbone.vit.*`` for HaMeR, plus ``head.*``), ``config`` (a plain
  dict; ``config["model"]["backbone"]`` and ``["hidden_dim"]``) and
  ``head_only``.
* Ours: a folder with ``model.safetensors`` and ``config.json``.

Every load is strict. A mismatch raises CheckpointError listing missing,
unexpected and wrongly-shaped keys and, when it can tell, which model the file
looks like. Pickles load with ``weights_only=True``; one that needs more
raises UnsafeCheckpointError until the caller opts in.
"""
from __future__ import annotations

import json
import logging
import os
import pickle
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import torch
import torch.nn as nn

from handvis.io.atomic import _nan_to_none
from handvis.errors import CheckpointError, UnsafeCheckpointError

log = logging.getLogger("handvis.io.weights")

TRUST_ENV = "HANDVIS_TRUST_CHECKPOINT"
FORMAT_NAME = "handvis"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"

StateDict = dict[str, torch.Tensor]


# --------------------------------------------------------------------------- reading files

def trust_from_env() -> bool:
    return os.environ.get(TRUST_ENV, "").strip().lower() in {"1", "true", "yes", "on"}


def read_checkpoint(path: str | Path, *, trust_checkpoint: bool = False) -> Any:
    """``torch.load`` a pickled checkpoint on the CPU, safely unless trusted.

    Raises CheckpointError (file missing, truncated or not a checkpoint) or
    UnsafeCheckpointError (needs full unpickling and the caller did not opt in).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("no such checkpoint file", path=path)
    kind = checkpoint_kind(path)
    if kind == "safetensors" or (path.suffix == ".safetensors" and kind is None):
        return read_safetensors(path)
    if kind is None:  # neither zip, pickle nor safetensors: never a file to "trust"
        raise CheckpointError(not_a_checkpoint(path), path=path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "weights only" not in str(e).lower() and "weights_only" not in str(e).lower():
            raise CheckpointError(f"cannot read the checkpoint ({e}); the file is corrupt or truncated",
                                  path=path) from None
        # torch says "weights only load failed" for garbage too: only a well-formed pickle that asks
        # for more than tensors is "unsafe"; anything else is a broken file, and trusting it would not help.
        broken = pickle_problem(path)
        if broken:
            raise CheckpointError(f"not a readable checkpoint ({broken}); the file is corrupt, truncated or not "
                                  "a PyTorch checkpoint (trusting it would not help)", path=path) from None
        if not (trust_checkpoint or trust_from_env()):
            first = str(e).strip().splitlines()[-1][:300] if str(e).strip() else ""
            raise UnsafeCheckpointError(
                "this pickle needs more than tensors to load (e.g. OmegaConf or Lightning objects), "
                "which means running code from the file. Only if you trust its source, opt in with "
                f"trust_checkpoint=True (Python) or {TRUST_ENV}=1 (environment, for every command). "
                f"[{first}]", path=path) from None
    except Exception as e:  # RuntimeError, EOFError, BadZipFile, ...: garbage raises whatever it happens to hit
        raise CheckpointError(f"cannot read the checkpoint ({type(e).__name__}: {str(e)[:200]}); "
                              "the file is corrupt or truncated", path=path) from None
    log.warning("loading %s with weights_only=False (trusted by the caller)", path)
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # anything the pickle raises: it is not a usable checkpoint
        raise CheckpointError(f"cannot read the checkpoint ({type(e).__name__}: {str(e)[:200]})",
                              path=path) from None


def checkpoint_kind(path: str | Path) -> str | None:
    """"zip" (torch.save's format, TorchScript), "pickle" (torch's legacy format: a protocol 2+
    pickle), "tar" (torch's format before 1.0), "safetensors" or None, from the first bytes (the
    magic numbers); nothing is unpickled."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
    except OSError:
        return None
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return "zip"
    if head[257:262] == b"ustar":
        return "tar"
    if len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
        return "pickle"
    if len(head) >= 10 and head[8:9] == b"{":  # u64 little-endian header length, then the JSON header
        n = int.from_bytes(head[:8], "little")
        try:
            if 2 <= n <= 100_000_000 and n + 8 <= os.path.getsize(path):
                return "safetensors"
        except OSError:
            return None
    return None


def not_a_checkpoint(path: str | Path) -> str:
    """The message for a file that is no checkpoint at all (its first bytes shown)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError as e:
        return f"{path.name} cannot be read ({e.strerror or e})"
    if not head:
        return f"{path.name} is not a PyTorch checkpoint: the file is empty (a failed or interrupted copy?)"
    if head.startswith(b"version https://git-lfs"):
        return (f"{path.name} is not a PyTorch checkpoint but a Git LFS pointer to one: fetch the file itself "
                "(git lfs pull, or download it again)")
    text = head.decode("ascii", "replace") if all(32 <= b < 127 or b in (9, 10, 13) for b in head) else None
    shown = repr(text) if text is not None else head[:16].hex(" ")
    what = "text" if text is not None else "bytes"
    return (f"{path.name} is not a PyTorch checkpoint (it starts with {what} {shown}, not a zip, pickle or "
            "safetensors header); the file is corrupt, truncated or another kind of file")


def pickle_problem(path: str | Path) -> str:
    """Why ``path`` is not a well-formed torch pickle ('' when it is), without running any of it.

    The pickle opcodes are only parsed (pickletools), never executed: torch's zip
    format holds them in ``<name>/data.pkl``; the legacy format is a few pickles in a row.
    """
    import pickletools
    import warnings

    try:
        with warnings.catch_warnings():  # pickletools warns about odd string escapes in garbage
            warnings.simplefilter("ignore")
            return _pickle_problem(path, pickletools)
    except Exception as e:  # pickletools only parses, but garbage can make it raise anything
        return f"{type(e).__name__}: {str(e)[:120]}"


def _pickle_problem(path: str | Path, pickletools) -> str:
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as zf:
            names = [n for n in zf.namelist() if n.endswith("data.pkl")]
            if not names:
                return "a zip file without data.pkl"
            for _ in pickletools.genops(zf.read(names[0])):
                pass
        return ""
    with open(path, "rb") as fh:
        for _ in range(4):  # magic number, protocol, sys info, then the object
            for _ in pickletools.genops(fh):
                pass
    return ""


def read_safetensors(path: str | Path) -> StateDict:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"cannot read the safetensors file ({e}); it is corrupt or truncated",
                              path=path) from None


def as_state_dict(obj: Any, path: Path, field_name: str | None = None) -> StateDict:
    if isinstance(obj, Mapping) and obj and all(isinstance(k, str) for k in obj) \
            and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return dict(obj)
    raise CheckpointError("expected a state dict (names -> tensors)", path=path, field=field_name)


# --------------------------------------------------------------------------- what a file looks like

# C -> "name/name" of the backbones with that feature width; the backbone registry sets it
# (handvis.models.backbones), so the widths are written once, in the specs.
_width_hint: Callable[[int], str] = lambda c: "unknown"


def set_width_hint(fn: Callable[[int], str]) -> None:
    global _width_hint
    _width_hint = fn


def describe_state_dict(sd: Mapping[str, Any]) -> str:
    """A short guess of which model a state dict belongs to (for error messages)."""
    keys = set(sd)

    def has(prefix: str) -> bool:
        return any(k.startswith(prefix) for k in keys)

    if "state_dict" in keys or "model" in keys:
        inner = sd.get("state_dict", sd.get("model"))
        if isinstance(inner, Mapping):
            return describe_state_dict(inner)
    for pre in ("", "backbone.", "backbone.backbone."):
        if f"{pre}pose_emb.weight" in keys:
            extra = " (a full HVD checkpoint for wilor)" if pre == "backbone.backbone." else ""
            return f"a WiLoR ViT (with MANO tokens){extra}"
    if has("mano_head."):
        return "a HaMeR checkpoint (plain ViT + mano_head)"
    if has("backbone.vit.encoder") or has("encoder.layers"):
        return "a torchvision ViT"
    for pre in ("", "backbone.", "backbone.vit."):
        if f"{pre}blocks.0.attn.qkv.weight" in keys:
            return "a plain ViT-H (HaMeR-style, no MANO tokens)"
    if has("backbone.body.") or ("conv1.weight" in keys and has("layer1.")):
        return "a ResNet"
    if has("stem.0.conv") or has("backbone.stem.0.conv"):
        return "a CSPNeXt"
    for pre in ("", "head."):
        w = sd.get(f"{pre}conv_in.weight")
        if isinstance(w, torch.Tensor) and w.ndim == 4:
            c = w.shape[1]
            kind = "visibility head" if f"{pre}gau.gamma" in keys else "visibility head without GAU"
            return f"a {kind} for a C={c} backbone (e.g. {_width_hint(c)})"
        w = sd.get(f"{pre}fc1.weight")
        if isinstance(w, torch.Tensor) and w.ndim == 2 and f"{pre}fc2.weight" in keys:
            c = w.shape[1]
            return f"a Kim et al. head for a C={c} backbone (e.g. {_width_hint(c)})"
    return "an unrecognised model"


def _short(items: list[str], n: int = 5) -> str:
    return ", ".join(items[:n]) + (f", ... ({len(items)} in all)" if len(items) > n else f" ({len(items)})")


def load_strict(module: nn.Module, state: Mapping[str, torch.Tensor], *, path: str | Path | None,
                what: str, assign: bool = False) -> None:
    """``module.load_state_dict(state, strict=True)`` with a readable error.

    Lists the first few missing / unexpected / wrongly-shaped keys with counts,
    and says what the file looks like.
    """
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in own
              if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = [f"does not fit {what}"]
        if missing:
            parts.append("missing keys: " + _short(missing))
        if unexpected:
            parts.append("unexpected keys: " + _short(unexpected))
        if shapes:
            parts.append("shape mismatch (file vs model): " + _short(shapes, 3))
        parts.append(f"the file looks like {describe_state_dict(state)}")
        raise CheckpointError("; ".join(parts), path=path)
    module.load_state_dict(state, strict=True, assign=assign)


def split_prefix(sd: StateDict, prefix: str) -> tuple[StateDict, dict[str, int]]:
    """(keys under ``prefix`` with it removed, {other top-level prefix: key count})."""
    kept = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
    ignored: dict[str, int] = {}
    for k in sd:
        if not k.startswith(prefix):
            top = k.split(".", 1)[0]
            ignored[top] = ignored.get(top, 0) + 1
    return kept, ignored


# --------------------------------------------------------------------------- HVD best.pt

@dataclass
class HVDCheckpoint:
    """The parts of a published ``best.pt`` that matter for inference."""

    path: str
    backbone: str
    hidden_dim: int
    head_only: bool
    head_state: StateDict
    backbone_state: StateDict | None      # full checkpoints only, keys without "backbone."
    config: dict


def read_hvd_checkpoint(path: str | Path, *, trust_checkpoint: bool = False) -> HVDCheckpoint:
    path = Path(path)
    obj = read_checkpoint(path, trust_checkpoint=trust_checkpoint)
    if not isinstance(obj, Mapping) or "model" not in obj:
        looks = describe_state_dict(obj) if isinstance(obj, Mapping) else type(obj).__name__
        raise CheckpointError(f"not a Hand Visibility Detector checkpoint (no 'model' entry); it looks like "
                              f"{looks}", path=path, field="model")
    sd = as_state_dict(obj["model"], path, "model")
    cfg = obj.get("config") or {}
    if not isinstance(cfg, Mapping):
        raise CheckpointError("'config' is not a plain dict", path=path, field="config")
    mcfg = cfg.get("model") or {}
    if not isinstance(mcfg, Mapping):
        raise CheckpointError(f"must be a dict, got {type(mcfg).__name__}", path=path, field="config.model")
    backbone = mcfg.get("backbone", "wilor")
    if not isinstance(backbone, str):
        raise CheckpointError(f"must be a backbone name, got {backbone!r}", path=path, field="config.model.backbone")
    hidden = mcfg.get("hidden_dim", 256)
    if isinstance(hidden, bool) or not isinstance(hidden, int) or hidden < 1:
        raise CheckpointError(f"must be a positive integer, got {hidden!r}", path=path,
                              field="config.model.hidden_dim")
    dropout = mcfg.get("dropout", 0.1)
    if dropout is not None and (isinstance(dropout, bool) or not isinstance(dropout, (int, float))
                                or not 0 <= dropout < 1):
        raise CheckpointError(f"must be a number in [0, 1), got {dropout!r}", path=path,
                              field="config.model.dropout")
    if "head_only" in obj:
        head_only = bool(obj["head_only"])
    else:
        head_only = not any(k.startswith("head.") for k in sd)
    if head_only:
        head_state, bb_state = sd, None
    else:
        head_state, _ = split_prefix(sd, "head.")
        bb_state, rest = split_prefix(sd, "backbone.")
        if set(rest) - {"head"}:
            raise CheckpointError(f"unexpected top-level keys {sorted(set(rest) - {'head'})}", path=path,
                                  field="model")
    return HVDCheckpoint(str(path), backbone, hidden, head_only, head_state, bb_state, dict(cfg))


# --------------------------------------------------------------------------- our format

def save_pretrained(net: nn.Module, folder: str | Path, *, include_backbone: bool = False,
                    provenance: dict | None = None) -> Path:
    """Write ``net`` as ``folder/{model.safetensors, config.json}``, atomically.

    ``net`` is a VisibilityNet. Without ``include_backbone`` only the head is
    stored, and config.json names the backbone weights (name + sha256) the
    head was trained on, so loading resolves the same file.
    """
    from safetensors.torch import save_file

    folder = Path(folder)
    state: StateDict = {f"head.{k}": v for k, v in net.head.state_dict().items()}
    if include_backbone:
        state.update({f"backbone.{k}": v for k, v in net.backbone.state_dict().items()})
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in state.items()}
    cfg = net.config.to_dict()   # the architecture; not how a fresh backbone was initialised
    config = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "model": cfg,
        "include_backbone": include_backbone,
        "backbone_weights": None if include_backbone else getattr(net, "backbone_weights", None),
        "feat_dim": int(net.feat_dim),
        "outputs": ["visible"] + (["presence"] if net.config.presence else []),
        "joint_order": "openpose",
        # what the crop is; the network normalises it itself (the backbone's mean/std, on pixel / 255)
        "crop": {"size": 256, "box_expand": 1.25, "mirror_left": True, "vit_columns": [32, -32],
                 "normalize": _normalisation(net.backbone), "channels": "RGB", "dtype": "uint8"},
        "provenance": provenance or getattr(net, "provenance", None) or {},
    }
    calibration = getattr(net, "calibration", None)
    if calibration is not None:  # models/visibility_calibration.py (io sits below models: no import here)
        config["visibility_calibration"] = calibration.to_dict()
    if folder.exists() and not folder.is_dir():
        raise CheckpointError("exists and is not a folder; a model is saved as a folder", path=folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=folder.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; a model folder is as readable as any other
    try:
        save_file(state, str(tmp / WEIGHTS_FILE), metadata={"format": FORMAT_NAME})
        (tmp / CONFIG_FILE).write_text(json.dumps(_nan_to_none(config), indent=2) + "\n")  # NaN -> null: valid JSON
        if not folder.exists():
            os.replace(tmp, folder)
        else:
            # Weights first, config last: a folder whose config is new also has new weights.
            for name in (WEIGHTS_FILE, CONFIG_FILE):
                os.replace(tmp / name, folder / name)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return folder


def _normalisation(backbone: nn.Module) -> dict:
    mean, std = getattr(backbone, "pixel_mean", None), getattr(backbone, "pixel_std", None)
    if mean is None or std is None:
        return {}
    return {"mean": list(mean), "std": list(std)}


_MODEL_TYPES = {"backbone": (str,), "head": (str,), "hidden_dim": (int,), "dropout": (int, float),
                "presence": (bool,), "freeze_backbone": (bool,), "backbone_kwargs": (dict,)}


def check_model_config(model: Any, path: str | Path) -> dict:
    """The ``model`` section of a config.json, type-checked: CheckpointError naming the field otherwise."""
    if not isinstance(model, dict):
        raise CheckpointError(f"must be an object, got {type(model).__name__}", path=path, field="model")
    for key, value in model.items():
        types = _MODEL_TYPES.get(key)
        if types is None:
            continue  # unknown keys are reported by ModelConfig.from_dict
        wrong = not isinstance(value, types) or (isinstance(value, bool) and bool not in types)
        if wrong or (key == "hidden_dim" and value < 1):
            want = {"hidden_dim": "a positive integer", "dropout": "a number", "backbone_kwargs": "an object"}.get(
                key, " or ".join(t.__name__ for t in types))
            raise CheckpointError(f"must be {want}, got {value!r}", path=path, field=f"model.{key}")
    return model


def is_pretrained_folder(path: str | Path) -> bool:
    p = Path(path)
    return p.is_dir() and (p / CONFIG_FILE).is_file()


def read_pretrained(folder: str | Path) -> tuple[dict, StateDict]:
    """(config, state dict) of a folder written by :func:`save_pretrained`."""
    folder = Path(folder)
    cfg_path, w_path = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    if not cfg_path.is_file():
        raise CheckpointError("no config.json in the model folder", path=folder)
    try:
        config = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"config.json is not valid JSON ({e})", path=cfg_path) from None
    if not isinstance(config, dict) or config.get("format") != FORMAT_NAME or "model" not in config:
        raise CheckpointError("not a handvis model config (needs format='handvis' and 'model')", path=cfg_path,
                              field="format")
    version = config.get("format_version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise CheckpointError(f"must be an integer, got {version!r}", path=cfg_path, field="format_version")
    if version > FORMAT_VERSION:
        raise CheckpointError(f"format_version {config['format_version']} is newer than this handvis "
                              f"understands ({FORMAT_VERSION}); upgrade handvis", path=cfg_path,
                              field="format_version")
    if not w_path.is_file():
        raise CheckpointError("no model.safetensors in the model folder", path=folder)
    return config, read_safetensors(w_path)
