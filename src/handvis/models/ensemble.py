"""Ensembles of trained seeds: one model folder whose head averages the seeds' heads.

    handvis train lite data.root=data/synth      # seeds 0..3, then runs/lite/ensemble (ensemble: true)
    assemble_ensemble(["runs/lite/seed0/best", "runs/lite/seed1/best"], "runs/lite/ensemble")

The members must share the backbone (the same weights file) and the head's architecture;
only their trained weights differ.  The folder is an ordinary model folder (``members`` in its
config.json), loaded by ``load_model`` like any other.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from handvis.errors import CheckpointError



def assemble_ensemble(folders: list[str | Path], out: str | Path, *, provenance: dict | None = None) -> Path:
    """Write ``out``: a model folder whose head is the logit average of the heads in ``folders``.

    Args:
        folders: two or more model folders (e.g. ``<run>/seed<k>/best``) of one architecture.
        out: the folder to write (atomically; replaced if it exists).
        provenance: extra fields for config.json's provenance.
    Returns:
        ``out`` as a Path.
    """
    from handvis.models.heads import HeadEnsemble
    from handvis.models.net import load_model

    folders = [Path(f) for f in folders]
    if len(folders) < 2:
        raise CheckpointError(f"an ensemble needs at least 2 model folders, got {len(folders)}",
                              path=folders[0] if folders else None)
    nets = [load_model(f) for f in folders]
    first = nets[0]
    for f, net in zip(folders[1:], nets[1:]):
        if net.config.to_dict() != first.config.to_dict():
            raise CheckpointError(f"another architecture than {folders[0]} ({net.config.to_dict()} vs "
                                  f"{first.config.to_dict()})", path=f / "config.json", field="model")
        if getattr(net, "backbone_weights", None) != getattr(first, "backbone_weights", None):
            raise CheckpointError(f"trained on other backbone weights than {folders[0]}", path=f / "config.json",
                                  field="backbone_weights")
    # A member that stores its backbone (trained end to end, or one nothing could resolve again)
    # must store the same one as the others: one backbone pass serves all the heads.
    stored = [bool(_saved_config(f).get("include_backbone")) for f in folders]
    if any(stored):
        ref = first.backbone.state_dict()
        for f, net in zip(folders[1:], nets[1:]):
            state = net.backbone.state_dict()
            if state.keys() != ref.keys() or any(not torch.equal(state[k], ref[k]) for k in ref):
                raise CheckpointError(f"has other backbone weights than {folders[0]}; an ensemble shares one backbone",
                                      path=f / "model.safetensors")
    if first.config.members != 1:
        raise CheckpointError("is an ensemble already; pass the single-head folders it was made of",
                              path=folders[0] / "config.json", field="model.members")
    members = [_member_summary(f, getattr(net, "provenance", None) or {}) for f, net in zip(folders, nets)]
    base = {}
    experiment = (getattr(first, "provenance", None) or {}).get("experiment")
    if isinstance(experiment, dict):   # the recipe, with the seeds that were averaged
        base["experiment"] = {**experiment, "seeds": [m["seed"] for m in members if "seed" in m]}
    first.head = HeadEnsemble([net.head for net in nets])
    first.config = dataclasses.replace(first.config, members=len(nets))
    return Path(first.save_pretrained(out, include_backbone=any(stored),
                                      provenance={**base, **(provenance or {}), "ensemble_of": members}))


def _saved_config(folder: Path) -> dict:
    import json

    return json.loads((folder / "config.json").read_text())


def _member_summary(folder: Path, prov: dict) -> dict:
    """What a member's provenance (as training writes it) says about it: its seed, epoch and best scores."""
    out: dict = {"folder": str(folder)}
    seed = ((prov.get("experiment") or {}).get("train") or {}).get("seed")
    if isinstance(seed, int):
        out["seed"] = seed
    out.update({k: v for k, v in prov.items() if k == "epoch" or k.startswith("best_")})
    return out


__all__ = ["assemble_ensemble"]
