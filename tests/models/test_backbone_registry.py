"""The backbone specs, what is derived from them, and the model owning its preprocessing.

The "old path" numbers are recomputed here by hand: the crop normalised in float32 numpy
((x / 255 - mean) / std, what crop.to_tensor did before the models took it over), then the
backbone's layers without their own normalisation.
"""
import argparse
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from handvis.models import hub
from handvis.io import weights as W
from handvis.crop import crop_hands, to_tensor
from handvis.errors import ConfigError
from handvis.models.backbones import BACKBONES, IMAGENET_MEAN, IMAGENET_STD, build_backbone
from handvis.models.net import ModelConfig, build_model

TINY = dict(depth=2, embed_dim=64, num_heads=4)


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HANDVIS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("HANDVIS_OFFLINE", "1")
    warnings.simplefilter("ignore", UserWarning)   # "no published sha256 is known" for tiny stand-ins


def _crops(n=2, seed=0) -> np.ndarray:
    img = np.random.default_rng(seed).integers(0, 256, (180, 240, 3), dtype=np.uint8)
    crops, _ = crop_hands(img, [[20, 30, 120, 150], [100, 10, 230, 170]][:n], [True, False][:n])
    return crops


def _old_normalisation(crops: np.ndarray) -> torch.Tensor:
    """The pre-refactor crop.to_tensor: float32 numpy (x / 255 - mean) / std, then NCHW."""
    x = (crops.astype(np.float32) / np.float32(255.0) - np.array(IMAGENET_MEAN, np.float32)) / np.array(
        IMAGENET_STD, np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


# --------------------------------------------------------------------------- specs and what is derived

def test_every_spec_has_what_the_hub_and_download_list_need():
    assert {"wilor", "hamer", "resnet50", "cspnext_m", "vit_b_16", "mediapipe_hand", "mediapipe_joints",
            "tiny_cnn"} <= set(BACKBONES)
    files = set()
    for name, spec in BACKBONES.items():
        assert spec.name == name and callable(spec.builder)
        assert len(spec.mean) == 3 and len(spec.std) == 3 and all(s > 0 for s in spec.std)
        assert spec.feat_dim is None or spec.feat_dim > 0
        assert spec.bundled or spec.weights is not None or spec.licence, name   # where its weights come from
        for f in spec.files:
            assert f.sources and f.what and f.licence, (name, f.name)
            assert hub.REGISTRY[f.name] is f
            files.add(f.name)
    assert set(hub.REGISTRY) == files | {f.name for f in hub.OTHER_FILES}
    assert "detector.pt" in hub.REGISTRY
    assert hub.bundles()["wilor"] == ["best.pt", "wilor_final.ckpt", "mano_mean_params.npz"]
    assert hub.bundles()["hamer"] == ["best_hamer.pt", "hamer.ckpt"]
    assert hub.expand_names(["hamer", "resnet18.pth"]) == ["best_hamer.pt", "hamer.ckpt", "resnet18.pth"]
    # the widths in error messages come from the specs
    assert W.describe_state_dict({"conv_in.weight": torch.zeros(8, 2048, 1, 1)}).endswith(
        "(e.g. resnet50/resnet101/resnet152)")


def test_download_list_shows_every_file_with_its_licence(capsys):
    from handvis.cli import download

    assert download.run(argparse.Namespace(list=True, names=[], force=False)) == 0
    out = capsys.readouterr().out
    for name, entry in hub.REGISTRY.items():
        line = next(line for line in out.splitlines() if line.split()[:1] == [name])
        assert "missing" in line and f"[{entry.licence}]" in line


@pytest.mark.parametrize("value", ["[1, 2]", "3", "{bad json"])
def test_convert_refuses_backbone_kwargs_that_are_not_an_object(value, tmp_path):
    from handvis.cli import convert

    args = argparse.Namespace(src="best.pt", out=str(tmp_path / "o"), backbone=None, include_backbone=False,
                              trust_checkpoint=False, backbone_kwargs=value)
    with pytest.raises(ConfigError, match="--backbone-kwargs") as exc:
        convert.run(args)
    assert "JSON object" in str(exc.value)


# --------------------------------------------------------------------------- published layouts of the CNNs

def test_torchvision_resnet_file_loads(tmp_path):
    ref = build_backbone("resnet18", pretrained=False).eval()
    inv = {0: "conv1", 1: "bn1", 4: "layer1", 5: "layer2", 6: "layer3", 7: "layer4"}
    tv = {f"{inv[int(k.split('.')[1])]}.{k.split('.', 2)[2]}": v for k, v in ref.state_dict().items()}
    tv.update({"fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)})
    torch.save(tv, tmp_path / "r18.pth")
    bb = build_backbone("resnet18", weights=tmp_path / "r18.pth").eval()
    x = to_tensor(_crops())
    with torch.no_grad():
        assert torch.equal(bb(x), ref(x))
    assert bb.weights_ref["name"] == "r18.pth" and len(bb.weights_ref["sha256"]) == 64


def test_mmdet_cspnext_file_loads(tmp_path):
    ref = build_backbone("cspnext_tiny", pretrained=False).eval()
    sd = {f"backbone.{k}": v for k, v in ref.state_dict().items() if not k.endswith("num_batches_tracked")}
    sd["head.fc.weight"] = torch.zeros(1000, 384)   # the classifier of the ImageNet checkpoint: not ours
    torch.save({"meta": {"epoch": 600}, "state_dict": sd}, tmp_path / "csp.pth")
    bb = build_backbone("cspnext_tiny", weights=tmp_path / "csp.pth").eval()
    x = to_tensor(_crops())
    with torch.no_grad():
        assert torch.equal(bb(x), ref(x))


def test_torchvision_vit_passes_trust_and_kwargs_on(monkeypatch, tmp_path):
    """The builder used to drop trust_checkpoint and backbone_kwargs; here torchvision is a stand-in."""
    from handvis.models.backbones import tv_vit

    seen = {}

    class FakeViT(torch.nn.Module):
        def __init__(self, image_size=224, **kw):
            super().__init__()
            if kw:
                raise TypeError(f"unexpected {sorted(kw)}")
            self.hidden_dim, self.image_size, self.patch_size = 768, image_size, 16
            self.w = torch.nn.Parameter(torch.zeros(1))

    class FakeModels:
        @staticmethod
        def vit_b_16(weights=None, **kw):
            seen["kwargs"] = kw
            return FakeViT(**kw)

    monkeypatch.setattr(tv_vit, "_torchvision", lambda: argparse.Namespace(models=FakeModels))
    real_read = W.read_checkpoint
    monkeypatch.setattr(W, "read_checkpoint", lambda p, trust_checkpoint=False: seen.setdefault(
        "trust", trust_checkpoint) is not None and real_read(p))
    torch.save({"w": torch.ones(1)}, tmp_path / "vit.pth")
    bb = build_backbone("vit_b_16", weights=tmp_path / "vit.pth", trust_checkpoint=True, image_size=64)
    assert seen == {"kwargs": {"image_size": 64}, "trust": True}
    assert bb.grid == 4 and float(bb.vit.w) == 1.0
    with pytest.raises(ConfigError, match="backbone_kwargs"):
        build_backbone("vit_b_16", pretrained=False, depth=3)


# --------------------------------------------------------------------------- the model owns its preprocessing

@pytest.mark.parametrize("name, kw", [("wilor", TINY), ("hamer", TINY), ("tiny_cnn", {}), ("resnet18", {})])
def test_uint8_crops_give_the_old_logits_bit_for_bit(name, kw):
    net = build_model(ModelConfig(name, backbone_kwargs=kw, dropout=0.0, presence=True), pretrained=False).eval()
    crops = _crops()
    old_input = _old_normalisation(crops)
    bb = net.backbone
    with torch.no_grad():
        if name in ("wilor", "hamer"):
            old_feat = bb.encoder(old_input[..., 32:-32])
        else:
            old_feat = bb.body(old_input)
        old = net.head_outputs(old_feat)
        new = net.forward_outputs(to_tensor(crops))
        new_float = net.forward_outputs(to_tensor(crops).float())   # float crops in 0..255 are the same input
    for k in ("visible", "presence"):
        assert torch.equal(new[k], old[k]) and torch.equal(new_float[k], old[k])
    assert torch.equal(net.predict_proba(to_tensor(crops)), torch.sigmoid(old["visible"]))


@pytest.mark.parametrize("name", ["synth", "lite"])
def test_shipped_models_give_the_old_probabilities(name):
    """MediaPipe's input used to be undone from the ImageNet-normalised crop; now it is pixel / 255 directly."""
    import handvis
    from handvis.models import joint_tokens as JT
    from handvis.models.mediapipe_hand import crop_to_input

    net = handvis.load_model(name)
    crops = _crops()
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    old_img = F.interpolate((_old_normalisation(crops) * std + mean).clamp(0, 1), size=(224, 224),
                            mode="bilinear", align_corners=False)
    mp = net.backbone.model
    with torch.no_grad():
        if name == "synth":
            old_feat = mp(old_img)
        else:
            heads, maps = mp.forward_taps(old_img, JT.TAPS)
            old_feat = JT.joint_tokens(old_img, heads, maps)
        old = torch.sigmoid(net.head_outputs(old_feat)["visible"])
        new = net.predict_proba(to_tensor(crops))
        # the network now sees exactly MediaPipe's own input for the crop
        assert torch.equal(net.backbone.network_input(to_tensor(crops)), crop_to_input(crops))
    torch.testing.assert_close(new, old, atol=1e-5, rtol=0)


# --------------------------------------------------------------------------- one model config

def test_experiment_model_section_is_the_model_config(tmp_path):
    from handvis.training.config import BUNDLED_CONFIGS, load_config, save_config

    for path in sorted(BUNDLED_CONFIGS.rglob("*.yaml")):
        cfg = load_config(path)
        assert isinstance(cfg.model, ModelConfig), path
    cfg = load_config("hint", ["model.backbone=resnet18", "model.pretrained=false", "model.backbone_weights=x.pth"])
    assert (cfg.model.backbone, cfg.model.pretrained, cfg.model.backbone_weights) == ("resnet18", False, "x.pth")
    save_config(cfg, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml").model == cfg.model   # a run's config.yaml reads back
    # a saved model keeps the architecture only: how a fresh backbone was initialised is not part of it
    net = build_model(ModelConfig("tiny_cnn", backbone_kwargs={"feat_dim": 8}, pretrained=False))
    assert set(net.config.to_dict()) == {"backbone", "head", "hidden_dim", "dropout", "presence",
                                         "freeze_backbone", "backbone_kwargs", "members"}
    with pytest.raises(ConfigError) as exc:
        load_config("hint", ["model.backbone=resnet9"])
    assert "field 'model.backbone'" in str(exc.value) and "hint.yaml" in str(exc.value)


def test_one_collate_drops_unreadable_samples_and_names_them():
    from handvis.data.base import collate
    from handvis.training.trainer import _collate as train_collate

    good = {"image": torch.zeros(3, 4, 4, dtype=torch.uint8), "target": np.ones(21, np.float32),
            "mask": np.ones(21, np.float32), "meta": {"id": "a"}}
    batch = collate([good, {"unreadable": "x.jpg: broken", "index": 1}, dict(good, meta={"id": "b"})])
    assert batch["image"].shape == (2, 3, 4, 4) and batch["image"].dtype == torch.uint8
    assert batch["ids"] == ["a", "b"] and batch["unreadable"] == ["x.jpg: broken"]
    assert torch.equal(batch["presence"], batch["mask"]) and batch["meta"][1] == {"id": "b"}
    assert collate([{"unreadable": "y: gone", "index": 0}]) == {"ids": [], "unreadable": ["y: gone"]}
    tensors, unreadable = train_collate([good])
    assert [t.shape for t in tensors] == [(1, 3, 4, 4), (1, 21), (1, 21), (1, 21)] and unreadable == []
    assert train_collate([{"unreadable": "z", "index": 0}]) == (None, ["z"])


def test_bfloat16_backbones_normalise_with_float32_constants():
    net = build_model(ModelConfig("tiny_cnn", dropout=0.0), pretrained=False).eval()
    crops = to_tensor(_crops())
    net.to_dtype(torch.bfloat16)
    got = net.backbone.normalise(crops)
    assert got.dtype == torch.bfloat16
    assert torch.equal(got, _old_normalisation(_crops()).to(torch.bfloat16))   # float32 arithmetic, then rounded
    assert net.backbone.pixel_mean == IMAGENET_MEAN


def test_config_and_cache_import_without_torch():
    """training/config.py reads the model section with ModelConfig, yet stays light (CLI start-up, --help)."""
    import subprocess
    import sys

    code = "import sys, handvis.training.config, handvis.io.weight_cache; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
