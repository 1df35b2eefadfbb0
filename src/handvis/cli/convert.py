"""`handvis convert`: a published checkpoint into a handvis model folder (model.safetensors + config.json)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from handvis.errors import ConfigError

HELP = "convert a published checkpoint (best.pt / best_hamer.pt) into a handvis model folder"
EXAMPLES = """  handvis convert best.pt --out models/hvd-wilor
  handvis convert best.pt --out models/hvd-wilor-full --include-backbone"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", help="the checkpoint (path or hub name, e.g. best.pt), or a handvis folder")
    parser.add_argument("--out", required=True, help="output folder (model.safetensors + config.json)")
    parser.add_argument("--backbone", default=None,
                        help="backbone weights (path or hub name; default: the backbone's published file)")
    parser.add_argument("--include-backbone", action="store_true",
                        help="store the backbone weights too (large) instead of a reference to them")
    parser.add_argument("--trust-checkpoint", action="store_true",
                        help="allow full unpickling of checkpoints that need it (runs code from the file)")
    parser.add_argument("--backbone-kwargs", default=None,
                        help="JSON dict of encoder sizes for non-standard models, e.g. '{\"depth\": 2}'")


def run(args: argparse.Namespace) -> int:
    from handvis.io.atomic import ensure_writable_dir
    from handvis.models.net import load_model

    ensure_writable_dir(Path(args.out).expanduser().resolve().parent, field="--out")  # before a long load
    kwargs = None
    if args.backbone_kwargs:
        try:
            kwargs = json.loads(args.backbone_kwargs)
        except json.JSONDecodeError as e:
            raise ConfigError(f"must be a JSON object ({e})", field="--backbone-kwargs") from None
        if not isinstance(kwargs, dict):
            raise ConfigError(f"must be a JSON object, got {type(kwargs).__name__} {args.backbone_kwargs!r}",
                              field="--backbone-kwargs")
    from handvis.cli.evaluate import with_flag_hint

    net = with_flag_hint(load_model, args.src, backbone=args.backbone, trust_checkpoint=args.trust_checkpoint,
                         backbone_kwargs=kwargs)
    prov = dict(net.provenance)
    prov["converted_from"] = str(args.src)
    out = net.save_pretrained(Path(args.out), include_backbone=args.include_backbone, provenance=prov)
    print(f"wrote {out} (backbone {net.config.backbone}, head {net.config.head}, "
          f"{'with' if args.include_backbone else 'without'} backbone weights)")
    return 0
