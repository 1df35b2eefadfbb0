"""The ``handvis`` command: one verb per task, each implemented in its own module.

Verb modules are imported lazily so that ``handvis --help`` stays fast and a
verb whose optional dependencies are missing does not break the others. Each
module defines ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__
from .errors import HandvisError

# verb -> (module, object holding HELP/add_arguments/run, or "" for the module itself)
VERBS: dict[str, tuple[str, str]] = {
    "demo": ("handvis.demo", ""),
    "predict": ("handvis.predict_cli", ""),
    "train": ("handvis.train_cli", ""),
    "evaluate": ("handvis.evaluate_cli", ""),
    "extract": ("handvis.features_cli", ""),
    "synth": ("handvis.data.synth_cli", ""),
    "triangulate": ("handvis.triangulation.cli", ""),
    "capture": ("handvis.capture.cli", ""),
    "download": ("handvis.weights_cli", "download"),
    "convert": ("handvis.weights_cli", "convert"),
    "serve": ("handvis.serve_cli", ""),
    "export": ("handvis.export", ""),
}


def _load(verb: str):
    module_name, attr = VERBS[verb]
    obj = importlib.import_module(module_name)
    if attr:
        obj = getattr(obj, attr)
    return obj.HELP, obj.add_arguments, obj.run


def build_parser(verbs: list[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="handvis", description="Per-joint hand visibility.")
    parser.add_argument("--version", action="version", version=f"handvis {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb in verbs if verbs is not None else VERBS:
        try:
            help_text, add_arguments, run = _load(verb)
        except ImportError as exc:  # a verb whose module or optional dependency is missing
            p = sub.add_parser(verb, help=f"(unavailable: {exc})")
            p.set_defaults(_run=_unavailable(verb, exc))
            continue
        p = sub.add_parser(verb, help=help_text, description=help_text)
        add_arguments(p)
        p.set_defaults(_run=run)
    return parser


def _unavailable(verb, exc):
    def run(args):
        raise HandvisError(f"'handvis {verb}' is unavailable here: {exc}")
    return run


def _verb_parser(verb: str) -> argparse.ArgumentParser:
    """A stand-alone parser for one verb, so that its flags and positionals may be intermixed."""
    try:
        help_text, add_arguments, run = _load(verb)
    except ImportError as exc:
        p = argparse.ArgumentParser(prog=f"handvis {verb}")
        p.set_defaults(_run=_unavailable(verb, exc), verb=verb)
        return p
    p = argparse.ArgumentParser(prog=f"handvis {verb}", description=help_text)
    add_arguments(p)
    p.set_defaults(_run=run, verb=verb)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in VERBS:
        parser = _verb_parser(argv[0])
        try:
            # `handvis train cfg.yaml --quiet key=value` works as well as flags first.
            args = parser.parse_intermixed_args(argv[1:])
        except TypeError:  # a verb whose arguments argparse cannot intermix
            args = parser.parse_args(argv[1:])
    else:
        parser = build_parser()
        args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    try:
        return int(args._run(args) or 0)
    except HandvisError as exc:
        print(f"handvis {args.verb}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"handvis {args.verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
