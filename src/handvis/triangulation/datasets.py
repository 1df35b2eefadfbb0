"""Former home of the multi-view dataset readers, kept so old imports work: see :mod:`handvis.triangulation.readers`."""
from __future__ import annotations

from handvis.triangulation.readers import (DATASETS, HO3D_MULTIVIEW_TEST, MultiViewFrame, dexycb_rig, h2o_rig,
                                           ho3d_rig, read_dataset, read_dexycb, read_h2o, read_ho3d, read_multiview,
                                           safe_load_pickle, stack_frames)

__all__ = ["MultiViewFrame", "read_dexycb", "read_ho3d", "read_h2o", "read_multiview", "read_dataset",
           "stack_frames", "safe_load_pickle", "dexycb_rig", "ho3d_rig", "h2o_rig", "DATASETS", "HO3D_MULTIVIEW_TEST"]
