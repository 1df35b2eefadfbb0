"""Ensembles of trained seeds: HeadEnsemble averages logits; assemble_ensemble writes a loadable model folder."""
import json

import pytest
import torch

import handvis
from handvis.errors import CheckpointError, ConfigError
from handvis.models.ensemble import assemble_ensemble
from handvis.models.heads import HeadEnsemble, JointTokenHead, VisibilityHead, build_head
from handvis.models.net import build_model


def test_ensemble_averages_the_members_logits_for_every_output():
    torch.manual_seed(0)
    heads = [JointTokenHead(40, hidden_dim=16, presence=True).eval() for _ in range(3)]
    ens = HeadEnsemble(heads).eval()
    feat = torch.randn(4, 40, 21, 1)
    with torch.no_grad():
        outs = [h.forward_outputs(feat) for h in heads]
        got = ens.forward_outputs(feat)
    for key in ("visible", "presence"):
        assert torch.allclose(got[key], sum(o[key] for o in outs) / 3, atol=1e-6)
        assert not torch.allclose(got[key], outs[0][key])          # the members really differ
    assert ens.presence


def test_ensemble_refuses_mixed_or_single_heads():
    with pytest.raises(ValueError, match="at least 2"):
        HeadEnsemble([JointTokenHead(40, hidden_dim=16)])
    with pytest.raises(ValueError, match="one kind"):
        HeadEnsemble([JointTokenHead(40, hidden_dim=16), VisibilityHead(40, hidden_dim=16)])
    with pytest.raises(ValueError, match="one kind"):
        HeadEnsemble([JointTokenHead(40, hidden_dim=16, presence=True), JointTokenHead(40, hidden_dim=16)])
    assert isinstance(build_head("joint", 40, 16, members=2), HeadEnsemble)
    with pytest.raises(ConfigError, match="members"):
        build_model({"backbone": "tiny_cnn", "backbone_kwargs": {"feat_dim": 8}, "hidden_dim": 8, "members": 0})


TINY = {"backbone": "tiny_cnn", "backbone_kwargs": {"feat_dim": 16}, "hidden_dim": 16, "presence": True}


def _trained_like(tmp_path, name, seed, config=TINY):
    """A model folder as training leaves it (the tiny backbone, the same for every seed, stored with the head)."""
    torch.manual_seed(0)
    net = build_model(config)
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in net.head.parameters():
            p.normal_(0, 0.1)
    return net.save_pretrained(tmp_path / name, include_backbone=True,
                               provenance={"experiment": {"train": {"seed": seed}}, "epoch": 3 + seed,
                                           "best_mAP": 0.5 + seed / 10})


def test_assembled_folder_loads_and_predicts_the_average(tmp_path):
    # Same backbone weights in both members (the frozen, shared one), different heads.
    torch.manual_seed(0)
    a = build_model(TINY)
    b = build_model(TINY)
    b.backbone.load_state_dict(a.backbone.state_dict())
    fa = a.save_pretrained(tmp_path / "s0", include_backbone=True,
                           provenance={"experiment": {"train": {"seed": 0}}, "epoch": 4, "best_mAP": 0.61})
    fb = b.save_pretrained(tmp_path / "s1", include_backbone=True,
                           provenance={"experiment": {"train": {"seed": 1}}, "epoch": 2, "best_mAP": 0.66})
    out = assemble_ensemble([fa, fb], tmp_path / "ens")
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["model"]["members"] == 2
    assert [m["seed"] for m in cfg["provenance"]["ensemble_of"]] == [0, 1]
    assert [m["best_mAP"] for m in cfg["provenance"]["ensemble_of"]] == [0.61, 0.66]
    ens = handvis.load_model(out)
    crops = torch.randint(0, 255, (3, 3, 256, 256), dtype=torch.uint8)
    with torch.no_grad():
        want = {k: (handvis.load_model(fa).forward_outputs(crops)[k] + handvis.load_model(fb).forward_outputs(crops)[k]) / 2
                for k in ("visible", "presence")}
        got = ens.forward_outputs(crops)
    for k in want:
        assert torch.allclose(got[k], want[k], atol=1e-5), k


def test_assemble_names_the_folder_that_does_not_fit(tmp_path):
    fa = _trained_like(tmp_path, "s0", 0)
    wider = _trained_like(tmp_path, "wide", 1, {**TINY, "hidden_dim": 32})
    with pytest.raises(CheckpointError, match="another architecture") as e:
        assemble_ensemble([fa, wider], tmp_path / "ens")
    assert "wide" in str(e.value)
    with pytest.raises(CheckpointError, match="at least 2"):
        assemble_ensemble([fa], tmp_path / "ens")
    fb = _trained_like(tmp_path, "s1", 1)
    ens = assemble_ensemble([fa, fb], tmp_path / "ens")
    with pytest.raises(CheckpointError, match="ensemble already"):
        assemble_ensemble([ens, ens], tmp_path / "ens2")
    assert not (tmp_path / "ens2").exists()
    torch.manual_seed(5)
    other = build_model(TINY).save_pretrained(tmp_path / "other", include_backbone=True)
    with pytest.raises(CheckpointError, match="other backbone weights") as e:
        assemble_ensemble([fa, other], tmp_path / "ens3")
    assert "other" in str(e.value) and not (tmp_path / "ens3").exists()
