"""Where named weight files live: the catalogue of published files, derived from the backbone specs.

Each published file has a short name (``best.pt``, ``wilor_final.ckpt``, ...)
mapped to where it is published, its licence and its checksum when known. The
entries come from the backbone specs (``handvis.models.backbones``: each spec
names its default weights, its published head and the files they need) plus the
files that belong to no backbone (WiLoR's hand detector). A name resolves, in order, to

1. an existing local path (if the name is a path),
2. ``$HANDVIS_CACHE/<name>`` (default ``~/.cache/handvis/<name>``),
3. a download into that cache (unless offline: ``HF_HUB_OFFLINE=1`` or
   ``HANDVIS_OFFLINE=1``, or the network is unreachable).

Checksums, the cache and downloading are in :mod:`handvis.io.weight_cache` (re-exported here).
"""
from __future__ import annotations

from handvis.io import weight_cache as cache
from handvis.io.weight_cache import (REGISTRY, HubFile, Source, cache_dir, download, is_offline, local_path, not_found,
                           resolve, sha256_file, verify)
from handvis.models.backbones import BACKBONES, canonical_name
from handvis.models.backbones.hand_vit import DETECTOR_PT

# Files that belong to no backbone.
OTHER_FILES = (cache.register_file(DETECTOR_PT),)


def bundles() -> dict[str, list[str]]:
    """Backbone name -> the files ``handvis download <name>`` fetches (its head, weights and their needs)."""
    return {name: spec.download_bundle for name, spec in BACKBONES.items() if spec.files}


def expand_names(names: list[str]) -> list[str]:
    """Weight names, with a backbone name standing for all its files (its bundle)."""
    out = []
    for n in names:
        try:
            spec = BACKBONES[canonical_name(n)] if n not in REGISTRY else None
        except ValueError:
            spec = None
        out.extend(spec.download_bundle if spec is not None and spec.files else [n])
    return out


__all__ = ["REGISTRY", "HubFile", "Source", "OTHER_FILES", "bundles", "cache_dir", "download", "expand_names",
           "is_offline", "local_path", "not_found", "resolve", "sha256_file", "verify"]
