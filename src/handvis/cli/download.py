"""`handvis download`: published weight files into the cache (names and bundles from the backbone specs)."""
from __future__ import annotations

import argparse

HELP = "fetch a published weight file (best.pt, wilor_final.ckpt, hamer.ckpt, ...) into the cache"
EXAMPLES = """  handvis download --list
  handvis download wilor"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from handvis.models import hub

    parser.add_argument("names", nargs="*", metavar="NAME",
                        help=f"weight names ({', '.join(sorted(hub.REGISTRY))}); a backbone name "
                             f"({', '.join(sorted(hub.bundles()))}) fetches everything that model needs")
    parser.add_argument("--force", action="store_true", help="download again even if cached")
    parser.add_argument("--list", action="store_true", help="list known names, their sources and cache state")


def run(args: argparse.Namespace) -> int:
    from handvis.models import hub

    if args.list or not args.names:
        print(f"cache: {hub.cache_dir()}")
        for name, e in sorted(hub.REGISTRY.items()):
            state = "cached" if hub.local_path(name).exists() else "missing"
            print(f"  {name:22s} {state:8s} {e.sources[0].describe()}  [{e.licence}]")
        return 0
    names = hub.expand_names(args.names)
    for name in names:
        path = hub.download(name, force=args.force, asked=True)
        print(f"{name}: {path}")
    return 0
