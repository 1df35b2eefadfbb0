"""Loading the published checkpoint layouts (tiny random weights), errors, our format, the hub cache."""
import argparse
import json
import warnings

import numpy as np
import pytest
import torch

from handvis.models import hub
from handvis.io import weights as W
from handvis.errors import CheckpointError, UnsafeCheckpointError, WeightsNotFoundError
from handvis.models.backbones import build_backbone
from handvis.models.heads import VisibilityHead
from handvis.models.net import ModelConfig, build_model, load_model

TINY = dict(depth=2, embed_dim=64, num_heads=4)
X = torch.randn(2, 3, 256, 256, generator=torch.Generator().manual_seed(1))


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HANDVIS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("HANDVIS_OFFLINE", "1")
    monkeypatch.delenv(W.TRUST_ENV, raising=False)
    torch.manual_seed(0)
    warnings.simplefilter("ignore", UserWarning)   # "no published sha256 is known" for tiny stand-ins


def _random_vit_state(mano: bool) -> dict:
    bb = build_backbone("wilor" if mano else "hamer", pretrained=False, **TINY)
    sd = bb.encoder.state_dict()
    for k in ("init_hand_pose", "init_betas", "init_cam"):
        if k in sd:
            sd[k] = torch.randn_like(sd[k])
    return sd


def _wilor_ckpt(path, *, with_init=True):
    vit = _random_vit_state(True)
    sd = {f"backbone.{k}": v for k, v in vit.items() if with_init or not k.startswith("init_")}
    sd.update({"refine_net.dec.weight": torch.randn(4, 4), "mano.faces_tensor": torch.zeros(3, 3),
               "discriminator.fc.weight": torch.randn(2, 2)})
    torch.save({"state_dict": sd, "epoch": 7, "global_step": 70}, path)
    return vit


def _hamer_ckpt(path):
    vit = _random_vit_state(False)
    sd = {f"backbone.{k}": v for k, v in vit.items()}
    sd["mano_head.decpose.weight"] = torch.randn(6, 8)
    torch.save({"state_dict": sd}, path)
    return vit


def _best_pt(path, head_state, backbone="wilor", head_only=True, hidden=256):
    cfg = {"model": {"backbone": backbone, "hidden_dim": hidden, "dropout": 0.1, "freeze_backbone": True},
           "train": {"lr": 1e-3}}
    torch.save({"model": head_state, "config": cfg, "head_only": head_only, "epoch": 3, "best_map": 0.5,
                "optim": {"state": {}, "param_groups": [{"lr": 1e-3}]}}, path)


def _reference_net(vit_state, head_state, backbone="wilor"):
    net = build_model(ModelConfig(backbone, backbone_kwargs=TINY, dropout=0.0), pretrained=False)
    net.backbone.encoder.load_state_dict(vit_state)
    net.head.load_state_dict(head_state)
    return net.eval()


# --------------------------------------------------------------------------- published layouts

def test_wilor_lightning_checkpoint_loads_and_reports_ignored(tmp_path):
    vit = _wilor_ckpt(tmp_path / "wilor_final.ckpt")
    bb = build_backbone("wilor", weights=tmp_path / "wilor_final.ckpt", **TINY)
    for k, v in vit.items():
        assert torch.equal(bb.encoder.state_dict()[k], v), k
    assert bb.load_report.ignored == {"refine_net": 1, "mano": 1, "discriminator": 1}
    assert bb.weights_ref["name"] == "wilor_final.ckpt" and len(bb.weights_ref["sha256"]) == 64


def test_wilor_init_buffers_from_npz_when_absent(tmp_path):
    _wilor_ckpt(tmp_path / "w.ckpt", with_init=False)
    with pytest.raises(WeightsNotFoundError) as e:
        build_backbone("wilor", weights=tmp_path / "w.ckpt", **TINY)
    assert "mano_mean_params.npz" in str(e.value) and "warmshao/WiLoR-mini" in str(e.value)
    pose, shape, cam = np.random.rand(96), np.random.rand(10), np.random.rand(3)
    np.savez(tmp_path / "mean.npz", pose=pose, shape=shape, cam=cam)
    bb = build_backbone("wilor", weights=tmp_path / "w.ckpt", mano_mean=tmp_path / "mean.npz", **TINY)
    np.testing.assert_allclose(bb.encoder.init_betas.numpy()[0], shape, rtol=1e-6)
    np.testing.assert_allclose(bb.encoder.init_hand_pose.numpy()[0], pose, rtol=1e-6)


def test_hvd_head_only_checkpoints_reproduce_outputs(tmp_path):
    for bb_name, ck_name, writer in [("wilor", "wilor_final.ckpt", _wilor_ckpt), ("hamer", "hamer.ckpt", _hamer_ckpt)]:
        vit = writer(tmp_path / ck_name)
        head = VisibilityHead(64).state_dict()
        _best_pt(tmp_path / f"best_{bb_name}.pt", head, backbone=bb_name)
        net = load_model(bb_name, head=tmp_path / f"best_{bb_name}.pt", backbone=tmp_path / ck_name,
                         backbone_kwargs=TINY)
        assert not net.training and not net.backbone.training
        with torch.no_grad():
            assert torch.equal(net(X), _reference_net(vit, head, bb_name)(X))
        # The same head file, named directly (backbone from its config).
        net2 = load_model(tmp_path / f"best_{bb_name}.pt", backbone=tmp_path / ck_name, backbone_kwargs=TINY)
        with torch.no_grad():
            assert torch.equal(net2(X), net(X))


def test_hvd_full_checkpoints(tmp_path):
    for bb_name, prefix in [("wilor", "backbone.backbone."), ("hamer", "backbone.vit.")]:
        ref = build_model(ModelConfig(bb_name, backbone_kwargs=TINY, dropout=0.0), pretrained=False).eval()
        sd = ref.state_dict()
        assert any(k.startswith(prefix) for k in sd) and any(k.startswith("head.") for k in sd)
        _best_pt(tmp_path / "full.pt", sd, backbone=bb_name, head_only=False)
        net = load_model(tmp_path / "full.pt", backbone_kwargs=TINY)
        with torch.no_grad():
            assert torch.equal(net(X), ref(X))


# --------------------------------------------------------------------------- errors

def test_strict_errors_list_missing_and_unexpected(tmp_path):
    _wilor_ckpt(tmp_path / "w.ckpt")
    head = VisibilityHead(64).state_dict()
    head.pop("gau.gamma")
    head["gau.extra"] = torch.zeros(1)
    _best_pt(tmp_path / "bad.pt", head)
    with pytest.raises(CheckpointError) as e:
        load_model("wilor", head=tmp_path / "bad.pt", backbone=tmp_path / "w.ckpt", backbone_kwargs=TINY)
    msg = str(e.value)
    assert "bad.pt" in msg and "missing keys: gau.gamma (1)" in msg and "unexpected keys: gau.extra (1)" in msg


def test_truncated_and_not_a_checkpoint(tmp_path):
    _wilor_ckpt(tmp_path / "w.ckpt")
    data = (tmp_path / "w.ckpt").read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cut.ckpt.*(corrupt|truncated)"):
        build_backbone("wilor", weights=tmp_path / "cut.ckpt", **TINY)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_model(tmp_path / "junk.pt")


def test_unsafe_pickle_is_refused_until_trusted(tmp_path, monkeypatch):
    head = VisibilityHead(64).state_dict()
    cfg = argparse.Namespace(model="wilor")   # an object weights_only refuses to unpickle
    torch.save({"model": head, "config": {"model": {"backbone": "wilor"}}, "head_only": True, "args": cfg},
               tmp_path / "unsafe.pt")
    with pytest.raises(UnsafeCheckpointError) as e:
        W.read_hvd_checkpoint(tmp_path / "unsafe.pt")
    for hint in ("trust_checkpoint=True", W.TRUST_ENV, "unsafe.pt"):  # no CLI flag: not every verb has one
        assert hint in str(e.value)
    ck = W.read_hvd_checkpoint(tmp_path / "unsafe.pt", trust_checkpoint=True)
    assert torch.equal(ck.head_state["fc.weight"], head["fc.weight"])
    monkeypatch.setenv(W.TRUST_ENV, "1")
    assert W.read_hvd_checkpoint(tmp_path / "unsafe.pt").backbone == "wilor"


def test_checkpoint_for_another_backbone_is_named(tmp_path):
    _hamer_ckpt(tmp_path / "hamer.ckpt")
    with pytest.raises(CheckpointError, match="(?i)hamer"):
        build_backbone("wilor", weights=tmp_path / "hamer.ckpt", **TINY)
    _wilor_ckpt(tmp_path / "wilor.ckpt")
    with pytest.raises(CheckpointError, match="WiLoR"):
        build_backbone("hamer", weights=tmp_path / "wilor.ckpt", **TINY)
    _best_pt(tmp_path / "r50_head.pt", VisibilityHead(2048).state_dict(), backbone="wilor")
    with pytest.raises(CheckpointError) as e:
        load_model("wilor", head=tmp_path / "r50_head.pt", backbone=tmp_path / "wilor.ckpt", backbone_kwargs=TINY)
    assert "C=2048" in str(e.value) and "resnet50" in str(e.value)
    _best_pt(tmp_path / "hamer_head.pt", VisibilityHead(64).state_dict(), backbone="hamer")
    with pytest.raises(CheckpointError, match="trained on backbone 'hamer'"):
        load_model("wilor", head=tmp_path / "hamer_head.pt", backbone=tmp_path / "wilor.ckpt", backbone_kwargs=TINY)
    with pytest.raises(CheckpointError, match="best.pt layout"):
        build_backbone("wilor", weights=tmp_path / "hamer_head.pt", **TINY)


def test_describe_state_dict():
    assert "WiLoR" in W.describe_state_dict({"backbone.pose_emb.weight": 0})
    assert "C=1280" in W.describe_state_dict(VisibilityHead().state_dict())
    assert "ResNet" in W.describe_state_dict({"conv1.weight": 0, "layer1.0.conv1.weight": 0})


# --------------------------------------------------------------------------- our format

def test_safetensors_round_trip_with_and_without_backbone(tmp_path):
    cache = hub.cache_dir()
    cache.mkdir(parents=True)
    vit = _wilor_ckpt(cache / "wilor_final.ckpt")   # stands in for the published file, by name
    head = VisibilityHead(64, presence=True).state_dict()
    net = build_model(ModelConfig("wilor", backbone_kwargs=TINY, presence=True), backbone_weights="wilor_final.ckpt")
    net.head.load_state_dict(head)
    net.eval()
    with torch.no_grad():
        want = net.forward_outputs(X)

    full = net.save_pretrained(tmp_path / "full", include_backbone=True, provenance={"run": "test"})
    light = net.save_pretrained(tmp_path / "light")
    cfg = json.loads((light / "config.json").read_text())
    assert cfg["backbone_weights"]["name"] == "wilor_final.ckpt"
    assert cfg["backbone_weights"]["sha256"] == hub.sha256_file(cache / "wilor_final.ckpt")
    assert cfg["model"]["backbone"] == "wilor" and cfg["outputs"] == ["visible", "presence"]
    assert sorted(p.name for p in light.iterdir()) == ["config.json", "model.safetensors"]
    for folder in (full, light):
        back = load_model(folder)
        with torch.no_grad():
            got = back.forward_outputs(X)
        assert torch.equal(got["visible"], want["visible"]) and torch.equal(got["presence"], want["presence"])
    assert json.loads((full / "config.json").read_text())["provenance"] == {"run": "test"}

    # A different file under the same name: the recorded sha256 no longer matches.
    _wilor_ckpt(tmp_path / "other.ckpt")
    with pytest.raises(CheckpointError, match="sha256"):
        load_model(light, backbone=tmp_path / "other.ckpt")
    del vit


def test_convert_verb(tmp_path):
    from handvis.cli import convert

    vit = _wilor_ckpt(tmp_path / "w.ckpt")
    head = VisibilityHead(64).state_dict()
    _best_pt(tmp_path / "best.pt", head)
    parser = argparse.ArgumentParser()
    convert.add_arguments(parser)
    args = parser.parse_args([str(tmp_path / "best.pt"), "--out", str(tmp_path / "conv"), "--backbone",
                              str(tmp_path / "w.ckpt"), "--backbone-kwargs", json.dumps(TINY)])
    assert convert.run(args) == 0
    back = load_model(tmp_path / "conv", backbone=tmp_path / "w.ckpt", backbone_kwargs=TINY)
    with torch.no_grad():
        assert torch.equal(back(X), _reference_net(vit, head)(X))
    assert json.loads((tmp_path / "conv" / "config.json").read_text())["provenance"]["format"] == "hvd"


# --------------------------------------------------------------------------- hub / cache

def test_offline_message_names_file_hub_id_and_local_path():
    with pytest.raises(WeightsNotFoundError) as e:
        hub.resolve("hamer.ckpt")
    msg = str(e.value)
    assert "hamer.ckpt" in msg and "geopavlakos/HaMeR" in msg and "_DATA/hamer_ckpts/checkpoints/hamer.ckpt" in msg
    assert str(hub.local_path("hamer.ckpt")) in msg and "offline" in msg
    with pytest.raises(WeightsNotFoundError, match="ryhara/hand-visibility-detector"):
        load_model("wilor")
    assert "run `handvis download hamer.ckpt` with network access" in msg  # the advice where weights are needed


def test_the_download_command_itself_advises_unsetting_offline_and_copying_the_file():
    with pytest.raises(WeightsNotFoundError) as e:
        hub.download("hamer.ckpt", asked=True)
    msg = str(e.value)
    assert "unset it to download" in msg and f"Copy it to {hub.local_path('hamer.ckpt')}" in msg
    assert "run `handvis download" not in msg and "Set HANDVIS_OFFLINE" not in msg


def test_cache_sidecar_detects_changes_and_known_prefix(tmp_path):
    cache = hub.cache_dir()
    cache.mkdir(parents=True)
    f = cache / "best.pt"
    f.write_bytes(b"x" * 1000)
    assert hub.resolve("best.pt") == f
    assert (cache / "best.pt.sha256").read_text().split()[0] == hub.sha256_file(f)
    f.write_bytes(b"x" * 500)   # truncated after download
    with pytest.raises(CheckpointError, match="truncated"):
        hub.resolve("best.pt")
    (cache / "resnet18.pth").write_bytes(b"not the torchvision file")
    with pytest.raises(CheckpointError, match="f37072fd"):
        hub.resolve("resnet18.pth")


def test_shipped_synth_name_resolves_to_the_assets_folder():
    from handvis.models.net import SHIPPED

    assert SHIPPED["synth"].parts[-3:] == ("handvis", "assets", "synth")
    if not W.is_pretrained_folder(SHIPPED["synth"]):
        with pytest.raises(CheckpointError, match="synth"):
            load_model("synth")
