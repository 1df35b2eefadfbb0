"""Multi-view hand dataset readers, one file each: DexYCB, HO3D v3 (multi-camera), H2O, handvis-multiview.

Every reader yields :class:`MultiViewFrame` objects (see :mod:`.frame`); on-disk layouts follow
the official toolkits. Malformed files raise AnnotationError / CalibrationError naming the file
and the field. ``read_dataset(name, root)`` picks the reader.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

from handvis.errors import AnnotationError
from handvis.triangulation.readers.dexycb import dexycb_rig, read_dexycb
from handvis.triangulation.readers.frame import MultiViewFrame, stack_frames
from handvis.triangulation.readers.h2o import h2o_rig, read_h2o
from handvis.triangulation.readers.ho3d import HO3D_MULTIVIEW_TEST, ho3d_rig, read_ho3d
from handvis.triangulation.readers.multiview import read_multiview
from handvis.triangulation.readers.safe_pickle import safe_load_pickle

__all__ = ["MultiViewFrame", "read_dexycb", "read_ho3d", "read_h2o", "read_multiview", "read_dataset",
           "stack_frames", "safe_load_pickle", "dexycb_rig", "ho3d_rig", "h2o_rig", "DATASETS", "READERS",
           "HO3D_MULTIVIEW_TEST"]

READERS = {"dexycb": read_dexycb, "ho3d": read_ho3d, "h2o": read_h2o, "multiview": read_multiview}
DATASETS = tuple(READERS)


def read_dataset(name: str, root: str | Path, **kwargs: Any) -> Iterator[MultiViewFrame]:
    """Dispatch to the reader of ``name`` (one of DATASETS)."""
    if name not in READERS:
        raise AnnotationError(f"unknown dataset '{name}' (choose from {', '.join(DATASETS)})", field="dataset")
    return READERS[name](root, **kwargs)
