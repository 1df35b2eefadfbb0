"""Experiment configs: dataclasses loaded from YAML, overridable with ``key.sub=value``.

A run writes its resolved config next to its outputs (``config.yaml``) so that
every number can be traced back to the exact settings that produced it.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from handvis.io.atomic import write_text
from handvis.errors import ConfigError
from handvis.models.config import ModelConfig

# HInt subsets. Selection uses the VAL_* subsets; the published code selected on
# TEST_* with VAL_* merged into training -- we do not copy that.
HINT_TRAIN = ["TRAIN_ego4d_img", "TRAIN_epick_img", "TRAIN_newdays_img"]
HINT_VAL = ["VAL_ego4d_img", "VAL_epick_img", "VAL_newdays_img"]
HINT_TEST = ["TEST_ego4d_img", "TEST_epick_img", "TEST_newdays_img"]


@dataclass
class DataConfig:
    kind: str = "hint"                 # hint | coco | jsonl
    root: str = ""
    train_subsets: list[str] = field(default_factory=lambda: list(HINT_TRAIN))
    val_subsets: list[str] = field(default_factory=lambda: list(HINT_VAL))
    test_subsets: list[str] = field(default_factory=lambda: list(HINT_TEST))
    min_bbox_side: float = 20.0
    augment: str = "hint"              # hint | coco | none
    augment_copies: int = 0            # augmented copies per training sample in the feature cache
    num_workers: int = 2
    # Joint-token backbones only: build the *training* features on the dataset's true 3D joints
    # ("true_3d", jittered by landmark_noise: xy and z std as fractions of the wrist-to-middle-knuckle
    # length) instead of the landmark network's own ("predicted"), or each training hand once on
    # each ("both"). Validation and test stay on the predicted landmarks, the path a user's images take.
    landmarks: str = "predicted"       # predicted | true_3d | both
    landmark_noise: list[float] = field(default_factory=lambda: [0.12, 0.25])


# The ``model`` section is the network's own ModelConfig (handvis.models.config); its
# backbone_weights / pretrained say how training initialises the backbone.
ModelSection = ModelConfig  # the old name of this section


@dataclass
class TrainSection:
    epochs: int = 100
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup_epochs: int = 3
    grad_clip: float = 1.0
    amp: bool = True                    # mixed precision on GPU only
    seed: int = 0
    device: str = "auto"                # auto | cpu | cuda | cuda:1 ...
    cache: bool = True                  # train on cached backbone features (frozen backbone only)
    cache_dir: str | None = None        # default: <out>/features
    cache_dtype: str = "float16"        # float16 | bfloat16 | float32
    presence_weight: float = 1.0
    select_metric: str = "mAP"
    log_every: int = 50


@dataclass
class ExperimentConfig:
    name: str = "experiment"
    out: str = "runs/experiment"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainSection = field(default_factory=TrainSection)
    seeds: list[int] = field(default_factory=lambda: [0])
    ensemble: bool = False   # after training, also write <out>/ensemble: the seeds' best heads averaged


def from_dict(cls, data: dict[str, Any], *, source: str = "<config>", prefix: str = ""):
    """Build dataclass ``cls`` from a nested dict, refusing unknown keys."""
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping, got {type(data).__name__}", path=source, field=prefix or None)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown}; known: {sorted(names)}", path=source,
                          field=(prefix + unknown[0]))
    kwargs = {}
    for key, value in data.items():
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = from_dict(hint, value or {}, source=source, prefix=f"{prefix}{key}.")
        else:
            kwargs[key] = _coerce(value, hint, source, prefix + key)
    try:
        return cls(**kwargs)
    except ConfigError as e:  # a section that checks itself (ModelConfig): name the file and the full field
        if e.path is not None or e.field is None:
            raise
        msg = str(e).removeprefix(f"field '{e.field}': ")
        raise ConfigError(msg, path=source, field=prefix + e.field) from None


def _coerce(value: Any, hint: Any, source: str, name: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if value is None:
        if type(None) in args:
            return None
        raise ConfigError("must not be null", path=source, field=name)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", object)):
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], source, name) if len(inner) == 1 else value
    if origin is list:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {value!r}", path=source, field=name)
        return [_coerce(v, args[0], source, name) if args else v for v in value]
    try:
        if hint is bool:
            if isinstance(value, str):
                low = value.lower()
                if low in ("true", "yes", "1", "on"):
                    return True
                if low in ("false", "no", "0", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if hint in (int, float, str):
            if hint is int and isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return hint(value)
    except (TypeError, ValueError):
        raise ConfigError(f"expected {hint.__name__}, got {value!r}", path=source, field=name) from None
    return value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b=value`` strings (values parsed as YAML) to a nested dict, in place."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key.sub=value", field=item)
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError:
            value = raw
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"cannot set {key!r}: {part!r} is not a section", field=key)
        node[parts[-1]] = value
    return data


BUNDLED_CONFIGS = Path(__file__).resolve().parents[1] / "configs"  # src/handvis/configs (package data)


def resolve_config_path(path: str | Path) -> Path:
    """A config file, or a bundled config by name: ``table1/ours`` or ``configs/table1/ours.yaml``.

    The paper's configs ship inside the package, so ``pip install handvis`` users can run
    ``handvis train table1/ours data.root=...`` without the repository.
    """
    p = Path(path)
    if p.is_file():
        return p
    name = p.as_posix()
    name = name[len("configs/"):] if name.startswith("configs/") else name
    bundled = BUNDLED_CONFIGS / (name if name.endswith((".yaml", ".yml")) else name + ".yaml")
    if bundled.is_file():
        return bundled
    known = sorted(str(q.relative_to(BUNDLED_CONFIGS).with_suffix("")) for q in BUNDLED_CONFIGS.rglob("*.yaml"))
    raise ConfigError(f"config file not found (bundled configs: {', '.join(known)})", path=p)


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> ExperimentConfig:
    """Read a YAML experiment config (or the defaults when ``path`` is None) and apply overrides."""
    data: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        path = resolve_config_path(path)
        source = str(path)
        data = _read_yaml_with_base(path)
    apply_overrides(data, overrides or [])
    cfg = from_dict(ExperimentConfig, data, source=source)
    validate(cfg, source=source)
    return cfg


CACHE_DTYPES = ("float16", "bfloat16", "float32")
SELECT_METRICS = ("mAP", "f1", "precision", "recall", "accuracy", "roc_auc", "pr_auc")
DATA_KINDS = ("hint", "coco", "jsonl")
AUGMENT_PRESETS = ("hint", "coco", "none")
LANDMARK_SOURCES = ("predicted", "true_3d", "both")
HEAD_KINDS = ("gau", "no_gau", "kim", "joint", "joint_relative")  # the keys of models.heads.HEADS (tests check; no torch import here)


def validate(cfg: ExperimentConfig, *, source: str = "<config>") -> None:
    """Refuse values that would crash later or train nothing, one field per message (ConfigError)."""
    import math
    import re

    def need(ok: bool, name: str, what: str, value: Any) -> None:
        if not ok:
            raise ConfigError(f"must be {what}, got {value!r}", path=source, field=name)

    def number(name: str, value: Any, low: float, *, strict: bool = False, high: float | None = None) -> None:
        finite = isinstance(value, (int, float)) and math.isfinite(value)
        ok = finite and (value > low if strict else value >= low) and (high is None or value <= high)
        rng = f"{'>' if strict else '>='} {low:g}" + (f" and <= {high:g}" if high is not None else "")
        need(ok, name, f"a finite number {rng}", value)

    t, d, m = cfg.train, cfg.data, cfg.model
    number("train.epochs", t.epochs, 1)
    number("train.batch_size", t.batch_size, 1)
    number("train.lr", t.lr, 0, strict=True)
    number("train.weight_decay", t.weight_decay, 0)
    number("train.warmup_epochs", t.warmup_epochs, 0)
    number("train.grad_clip", t.grad_clip, 0)
    number("train.presence_weight", t.presence_weight, 0)
    number("train.log_every", t.log_every, 1)
    number("train.seed", t.seed, 0)
    need(t.cache_dtype in CACHE_DTYPES, "train.cache_dtype", f"one of {', '.join(CACHE_DTYPES)}", t.cache_dtype)
    need(t.select_metric in SELECT_METRICS, "train.select_metric", f"one of {', '.join(SELECT_METRICS)}",
         t.select_metric)
    need(bool(re.fullmatch(r"auto|cpu|mps|cuda(:\d+)?", t.device)), "train.device", "auto, cpu, cuda or cuda:N",
         t.device)
    need(d.kind in DATA_KINDS, "data.kind", f"one of {', '.join(DATA_KINDS)}", d.kind)
    need(d.augment in AUGMENT_PRESETS, "data.augment", f"one of {', '.join(AUGMENT_PRESETS)}", d.augment)
    number("data.augment_copies", d.augment_copies, 0)
    number("data.num_workers", d.num_workers, 0)
    number("data.min_bbox_side", d.min_bbox_side, 0)
    need(d.landmarks in LANDMARK_SOURCES, "data.landmarks", f"one of {', '.join(LANDMARK_SOURCES)}", d.landmarks)
    need(len(d.landmark_noise) == 2 and all(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0
                                            for v in d.landmark_noise),
         "data.landmark_noise", "two numbers >= 0 (xy and z noise)", d.landmark_noise)
    if d.landmarks != "predicted" and not t.cache:
        raise ConfigError("true landmarks are built into the feature cache: needs train.cache: true", path=source,
                          field="data.landmarks")
    need(m.head in HEAD_KINDS, "model.head", f"one of {', '.join(HEAD_KINDS)}", m.head)
    number("model.hidden_dim", m.hidden_dim, 1)
    number("model.dropout", m.dropout, 0, high=0.99)
    need(bool(cfg.seeds) and all(s >= 0 for s in cfg.seeds), "seeds", "a non-empty list of integers >= 0", cfg.seeds)
    need(m.members == 1, "model.members", "1 for training (an ensemble is assembled from the trained seeds: "
         "set ensemble: true)", m.members)
    need(not cfg.ensemble or len(set(cfg.seeds)) >= 2, "ensemble", "used with at least 2 seeds", cfg.seeds)
    from handvis.models.backbones import canonical_name

    try:
        canonical_name(m.backbone)
    except ValueError as exc:
        raise ConfigError(str(exc), path=source, field="model.backbone") from None


def _read_yaml_with_base(path: Path, depth: int = 0) -> dict[str, Any]:
    """Read YAML; a top-level ``base: other.yaml`` (relative to this file) is loaded first and deep-merged."""
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"not valid YAML: {exc}", path=path) from None
    if not isinstance(data, dict):
        raise ConfigError("a config must be a mapping", path=path)
    base = data.pop("base", None)
    if base is None:
        return data
    if depth > 8:
        raise ConfigError("too deeply nested `base:` chain", path=path, field="base")
    base_path = (path.parent / base).resolve()
    if not base_path.is_file():
        raise ConfigError(f"base config {base_path} not found", path=path, field="base")
    return _deep_merge(_read_yaml_with_base(base_path, depth + 1), data)


def _deep_merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def to_dict(cfg) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def save_config(cfg, path: str | Path) -> None:
    """Write the resolved config as YAML (atomically)."""
    write_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
