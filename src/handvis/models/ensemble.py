"""Ensembles of trained seeds: one model folder whose head averages the seeds' heads.

    handvis train lite data.root=data/synth      # seeds 0..3, then runs/lite/ensemble (ensemble: true)
    assemble_ensemble(["runs/lite/seed0/best", "runs/lite/seed1/best"], "runs/lite/ensemble")

The members must share the backbone (the same weights file) and the head's architecture;
only their trained weights differ.  The folder is an ordinary model folder (``members`` in its
config.json), loaded by ``load_model`` like any other.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch

from handvis.errors import CheckpointError


def assemble_ensemble(folders: list[str | Path], out: str | Path, *, provenance: dict | None = None) -> Path:
    """Write ``out``: a model folder whose head is the logit average of the heads in ``folders``.

    Only the first folder's network is built; the others give their heads (a WiLoR backbone is
    2.5 GB: loading it once per member would cost that much memory again each time).

    Args:
        folders: two or more model folders (e.g. ``<run>/seed<k>/best``) of one architecture.
        out: the folder to write (atomically; replaced if it exists).
        provenance: extra fields for config.json's provenance.
    Returns:
        ``out`` as a Path.
    """
    from handvis.io import weights as W
    from handvis.models.heads import HeadEnsemble, build_head
    from handvis.models.net import load_model

    folders = [Path(f) for f in folders]
    if len(folders) < 2:
        raise CheckpointError(f"an ensemble needs at least 2 model folders, got {len(folders)}",
                              path=folders[0] if folders else None)
    first = load_model(folders[0])          # the one backbone all the heads will share
    cfg = first.config
    if cfg.members != 1:
        raise _already_an_ensemble(folders[0])
    saved0 = json.loads((folders[0] / W.CONFIG_FILE).read_text())   # load_model has checked it
    backbone0 = ({f"backbone.{k}": v for k, v in first.backbone.state_dict().items()}
                 if saved0.get("include_backbone") else {})
    heads = [first.head]
    members = [_member_summary(folders[0], first.provenance)]
    for f in folders[1:]:
        saved, state = W.read_pretrained(f)
        other = _model_config(saved, f)
        if other.members != 1:
            raise _already_an_ensemble(f)
        if other.to_dict() != cfg.to_dict():
            raise CheckpointError(f"another architecture than {folders[0]} ({other.to_dict()} vs "
                                  f"{cfg.to_dict()})", path=f / W.CONFIG_FILE, field="model")
        # One backbone pass serves all the heads: the same referenced file, or the same stored tensors.
        if saved.get("backbone_weights") != saved0.get("backbone_weights") or not _same_backbone(state, backbone0):
            raise CheckpointError(f"has other backbone weights than {folders[0]}; an ensemble shares one backbone",
                                  path=f / W.WEIGHTS_FILE, field="backbone_weights")
        head = build_head(cfg.head, in_channels=first.feat_dim, hidden_dim=cfg.hidden_dim, presence=cfg.presence)
        W.load_strict(head, {k[5:]: v for k, v in state.items() if k.startswith("head.")},
                      path=f / W.WEIGHTS_FILE, what=f"the '{cfg.head}' head")
        heads.append(head.eval())
        members.append(_member_summary(f, saved.get("provenance") or {}))
    base = {}
    experiment = first.provenance.get("experiment")
    if isinstance(experiment, dict):   # the recipe, with the seeds that were averaged
        base["experiment"] = {**experiment, "seeds": [m["seed"] for m in members if "seed" in m]}
    first.head = HeadEnsemble(heads)
    first.config = dataclasses.replace(cfg, members=len(heads))
    return Path(first.save_pretrained(out, include_backbone=bool(saved0.get("include_backbone")),
                                      provenance={**base, **(provenance or {}), "ensemble_of": members}))


def _already_an_ensemble(folder: Path) -> CheckpointError:
    return CheckpointError("is an ensemble already; pass the single-head folders it was made of",
                           path=folder / "config.json", field="model.members")


def _model_config(saved: dict, folder: Path):
    """The architecture a folder's config.json describes (normalised: defaults filled in)."""
    from handvis.io import weights as W
    from handvis.errors import ConfigError
    from handvis.models.config import ModelConfig

    try:
        return ModelConfig.from_dict(dict(W.check_model_config(saved["model"], folder / W.CONFIG_FILE)))
    except (ConfigError, TypeError, ValueError) as e:
        raise CheckpointError(f"bad model config ({e})", path=folder / W.CONFIG_FILE, field="model") from None


def _same_backbone(state: dict, ref: dict) -> bool:
    """Whether a folder's stored backbone tensors (none when referenced by file) equal ``ref``'s."""
    a = {k: v for k, v in state.items() if k.startswith("backbone.")}
    return a.keys() == ref.keys() and all(torch.equal(a[k], ref[k]) for k in a)


def _member_summary(folder: Path, prov: dict) -> dict:
    """What a member's provenance (as training writes it) says about it: its seed, epoch and best scores."""
    out: dict = {"folder": str(folder)}
    seed = ((prov.get("experiment") or {}).get("train") or {}).get("seed")
    if isinstance(seed, int):
        out["seed"] = seed
    out.update({k: v for k, v in prov.items() if k == "epoch" or k.startswith("best_")})
    return out


__all__ = ["assemble_ensemble"]
