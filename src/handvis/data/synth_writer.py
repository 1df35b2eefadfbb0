"""Moved to :mod:`handvis.synth.writer`; this module re-exports its public names for old imports."""
from __future__ import annotations

from handvis.synth.writer import (MULTIVIEW_DIR, SPLITS, SUBSET_SUFFIX, encode_jpeg, hint_paths, hint_record,
                                  multiview_record, run_parallel, sample_rng, sample_spec, write_hint_dataset,
                                  write_hint_sample, write_multiview_dataset, write_multiview_scene)

__all__ = ["MULTIVIEW_DIR", "SPLITS", "SUBSET_SUFFIX", "encode_jpeg", "hint_paths", "hint_record", "multiview_record",
           "run_parallel", "sample_rng", "sample_spec", "write_hint_dataset", "write_hint_sample",
           "write_multiview_dataset", "write_multiview_scene"]
