"""The ``handvis`` command: one verb per task, each implemented in its own module.

Verb modules are imported lazily so that ``handvis --help`` stays fast and a
verb whose optional dependencies are missing does not break the others. Each
module defines ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

from handvis import __version__
from handvis.errors import HandvisError, HandvisWarning

# verb -> its module, which defines HELP, EXAMPLES, add_arguments(parser) and run(args).
# One module per verb under handvis.cli; library modules never parse arguments.
VERBS: dict[str, str] = {
    "demo": "handvis.cli.demo",
    "predict": "handvis.cli.predict",
    "train": "handvis.cli.train",
    "evaluate": "handvis.cli.evaluate",
    "extract": "handvis.cli.extract",
    "synth": "handvis.cli.synth",
    "triangulate": "handvis.cli.triangulate",
    "capture": "handvis.cli.capture",
    "download": "handvis.cli.download",
    "convert": "handvis.cli.convert",
    "serve": "handvis.cli.serve",
    "export": "handvis.cli.export",
}


def verb_module(verb: str):
    """The module that implements ``verb``: it has HELP, EXAMPLES, add_arguments(parser) and run(args)."""
    return importlib.import_module(VERBS[verb])


def examples(verb: str) -> str:
    """The examples shown at the end of `handvis VERB --help` (every verb has at least one)."""
    return getattr(verb_module(verb), "EXAMPLES", "")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the examples' layout and shows each option's default where its help does not."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (action.option_strings and _has_default(default) and "default" not in text.lower()
                and not isinstance(action, argparse._HelpAction)):
            text = f"{text} (default: %(default)s)".strip()
        return text


def _has_default(value) -> bool:
    """A default worth printing (0 is one; None, False and SUPPRESS are not)."""
    return not (value is None or value is False or value is argparse.SUPPRESS)


def _show_defaults(p: argparse.ArgumentParser) -> None:
    """Options that came without help still show their default (HelpFormatter skips empty help)."""
    for action in p._actions:
        if action.help is None and action.option_strings and _has_default(action.default):
            action.help = "(default: %(default)s)"


def _epilog(verb: str) -> str | None:
    ex = examples(verb)
    return f"examples:\n{ex}" if ex else None


# Verbs whose work is many small forward passes (one hand crop at a time, or a few): on a small or
# busy machine torch's default of one intra-op thread per core makes them 15-50x slower (threads
# wait for each other and for the CPU), so they start with a small thread count instead.
THREADED_VERBS = ("demo", "predict", "serve")
THREADS_ENV = "HANDVIS_THREADS"


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask, else the machine's count)."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def default_threads(cpus: int | None = None, load: float | None = None) -> int:
    """Intra-op threads for small forwards: 1 on 1-3 free cores, then one per 2 free cores, at most 4.

    ``cpus`` defaults to the cores this process may use, ``load`` to the 1-minute load average
    (the cores other processes keep busy).
    """
    if cpus is None:
        cpus = usable_cores()
    if load is None:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    free = max(cpus - load, 1.0)
    return int(min(max(free // 2, 1), 4))


def configure_threads(explicit: int | None = None) -> int | None:
    """Set torch's intra-op threads; return the count set, or None where torch keeps its own.

    Order: ``explicit`` (``--threads``), then ``$HANDVIS_THREADS``, then an explicit
    ``$OMP_NUM_THREADS`` (torch already honours it; never overridden), then default_threads().
    ``--threads`` and ``$HANDVIS_THREADS`` are capped at the usable cores (with a note on stderr).
    """
    if explicit is None and os.environ.get(THREADS_ENV, "").strip():
        try:
            explicit = int(os.environ[THREADS_ENV])
        except ValueError:
            raise HandvisError(f"${THREADS_ENV} must be a whole number, got {os.environ[THREADS_ENV]!r}") from None
    if explicit is not None and explicit < 1:
        raise HandvisError(f"--threads / ${THREADS_ENV} must be at least 1, got {explicit}")
    if explicit is not None and explicit > usable_cores():
        # More threads than cores only wait for each other; thousands would fail to start (memory for
        # their stacks) before the verb writes anything.
        print(f"handvis: --threads / ${THREADS_ENV} {explicit} capped at the {usable_cores()} cores", file=sys.stderr)
        explicit = usable_cores()
    if explicit is None and os.environ.get("OMP_NUM_THREADS", "").strip():
        return None
    n = explicit if explicit is not None else default_threads()
    import torch  # noqa: PLC0415 (the threaded verbs import it anyway)

    torch.set_num_threads(n)
    return n


def _add_threads_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=int, default=None,
                   help=f"torch CPU threads (default: ${THREADS_ENV}, else $OMP_NUM_THREADS, else 1-4 "
                        "from the free cores; small forwards are fastest on few threads)")


def _load(verb: str):
    obj = verb_module(verb)
    return obj.HELP, obj.add_arguments, obj.run


def build_parser(verbs: list[str] | None = None) -> argparse.ArgumentParser:
    """The top-level parser: the verbs with one line each.

    A verb's own options come from ``_verb_parser``, which ``main`` uses whenever the command line
    starts with a verb; so this parser does not build them, and `handvis --help` imports no verb's
    dependencies (torch, the backbone registry).
    """
    parser = argparse.ArgumentParser(prog="handvis", description="Per-joint hand visibility.",
                                     epilog="`handvis VERB --help` shows each verb's options and examples; "
                                            "start with `handvis demo`.")
    parser.add_argument("--version", action="version", version=f"handvis {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb in verbs if verbs is not None else VERBS:
        try:
            help_text, _, run = _load(verb)
        except ImportError as exc:  # a verb whose module or optional dependency is missing
            p = sub.add_parser(verb, help=f"(unavailable: {exc})")
            p.set_defaults(_run=_unavailable(verb, exc))
            continue
        sub.add_parser(verb, help=help_text, description=help_text, epilog=_epilog(verb),
                       formatter_class=HelpFormatter).set_defaults(_run=run)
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
    p = argparse.ArgumentParser(prog=f"handvis {verb}", description=help_text, epilog=_epilog(verb),
                                formatter_class=HelpFormatter)
    add_arguments(p)
    if verb in THREADED_VERBS:
        _add_threads_option(p)
    _show_defaults(p)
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
    # FFmpeg's own lines ("moov atom not found") before handvis's one-line error on a broken video
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warnings(args.verb, warnings.showwarning)
        try:
            if args.verb in THREADED_VERBS:
                configure_threads(getattr(args, "threads", None))
            return int(args._run(args) or 0)
        except HandvisError as exc:
            print(f"handvis {args.verb}: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"handvis {args.verb}: interrupted", file=sys.stderr)
            return 130


def _one_line_warnings(verb: str, original):
    """handvis's own warnings as one line on stderr, ``handvis VERB: warning: ...`` (no source line);
    others as before."""
    def showwarning(message, category, filename, lineno, file=None, line=None):
        if isinstance(category, type) and issubclass(category, HandvisWarning):
            print(f"handvis {verb}: warning: {message}", file=sys.stderr)
        else:
            original(message, category, filename, lineno, file, line)
    return showwarning


if __name__ == "__main__":
    sys.exit(main())
