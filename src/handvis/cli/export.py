"""`handvis export`: a model as one self-contained file (:mod:`handvis.inference.export`)."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = "export a model to TorchScript, torch.export (.pt2) or ONNX, checked against the eager model"
EXAMPLES = """  handvis export lite --format pt2 --out lite.pt2
  handvis export synth --format torchscript
  handvis export synth --format onnx            # needs the onnx extra (README)"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from handvis.inference.export import FORMATS  # noqa: PLC0415 (imports torch: only when this verb is used)

    p.add_argument("model", help="model name ('synth', 'wilor', ...) or folder")
    p.add_argument("--format", default="pt2", choices=FORMATS, help="pt2 (torch.export; default), torchscript (deprecated by PyTorch), onnx")
    p.add_argument("--out", default=None,
                   help="output file, or a folder to write <model>.<ext> in (default: <model>.<ext> in the current "
                        "folder); a suffix of another format (.pt2, .onnx, .pt) is refused")
    p.add_argument("--trust-checkpoint", action="store_true", help="allow full unpickling of .pt checkpoints")


def output_path(args: argparse.Namespace) -> Path:
    """The file to write: --out, or <model>.<ext> in --out when it is a folder (as `cp` does) or here."""
    from handvis.inference.export import SUFFIXES  # noqa: PLC0415

    name = Path(args.model).name + SUFFIXES[args.format]
    if args.out is None:
        return Path(name)
    out = Path(args.out)
    return out / name if out.is_dir() else out


def run(args: argparse.Namespace) -> int:
    from handvis.io.atomic import ensure_writable_dir  # noqa: PLC0415
    from handvis.inference.export import check_output, export_model  # noqa: PLC0415
    from handvis.models.net import load_model

    # Refused before the model is loaded and exported (up to minutes), not when the file is renamed.
    out = output_path(args)
    check_output(out, args.format, field="--out")
    ensure_writable_dir(out.parent, field="--out")
    net = load_model(args.model, trust_checkpoint=args.trust_checkpoint)
    export_model(net, out, args.format)
    print(f"wrote {out} ({args.format}; input (B, 3, 256, 256) float crops in 0..255 -> logits (B, 21)"
          f"{' and presence logits (B, 21)' if net.config.presence else ''})")
    return 0
