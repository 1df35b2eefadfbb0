"""Training end to end on a small generated task in the real HInt layout, on cached features."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import handvis
from handvis.training.config import load_config
from handvis.errors import CacheMismatchError
from handvis.training.trainer import Trainer, lr_factor, run_training

from tests.colour_task import write_task


@pytest.fixture(scope="module")
def task(tmp_path_factory):
    root = tmp_path_factory.mktemp("hint")
    write_task(root, "TRAIN_gen_img", 320, 0)
    write_task(root, "VAL_gen_img", 48, 1)
    return root


def config(root: Path, out: Path, *overrides: str):
    return load_config(None, [
        f"data.root={root}", "data.train_subsets=[TRAIN_gen_img]", "data.val_subsets=[VAL_gen_img]",
        "data.test_subsets=[VAL_gen_img]", "data.num_workers=0", "data.augment=none",
        "model.backbone=tiny_cnn", "model.backbone_kwargs={feat_dim: 32}", "model.hidden_dim=32",
        "train.batch_size=16", "train.lr=0.02", "train.warmup_epochs=1", "train.cache_dtype=float32",
        f"out={out}", *overrides])


def test_lr_schedule_matches_reference():
    lrs = [1e-3 * lr_factor(e, 100, 3) for e in range(5)]
    np.testing.assert_allclose(lrs[:4], [1e-6, 3.34e-4, 6.67e-4, 1e-3], rtol=2e-3)
    assert lrs[4] < 1e-3


def test_training_learns(task, tmp_path):
    torch.manual_seed(0)
    run = run_training(config(task, tmp_path / "a", "train.epochs=10"), seed=0, progress=False)
    log = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == list(range(1, 11))
    # Half the labels are positive, so a model that learned nothing scores mAP ~0.5 on held-out data.
    assert log[-1]["val_mAP"] > 0.65, log[-1]
    assert log[-1]["train_loss"] < log[0]["train_loss"] - 0.05
    assert (run / "best" / "model.safetensors").exists() and (run / "config.yaml").exists()
    best = json.loads((run / "best" / "config.json").read_text())["provenance"]
    assert best["best_mAP"] == max(r["val_mAP"] for r in log)


def test_resume_after_interruption_gives_the_same_weights(task, tmp_path, monkeypatch):
    from safetensors.torch import load_file

    torch.manual_seed(0)
    run = run_training(config(task, tmp_path / "a", "train.epochs=4"), seed=0, progress=False)
    # Interrupted after 2 epochs, then resumed: same final weights as the uninterrupted run.
    cfg_b = config(task, tmp_path / "b", "train.epochs=4", f"train.cache_dir={tmp_path / 'a' / 'features'}")
    original_save = Trainer.save

    def save_then_die(self, folder, epoch):
        original_save(self, folder, epoch)
        if folder.name == "last" and epoch == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "save", save_then_die)
    torch.manual_seed(0)
    with pytest.raises(KeyboardInterrupt):
        run_training(cfg_b, seed=0, progress=False)
    monkeypatch.setattr(Trainer, "save", original_save)
    assert len((tmp_path / "b" / "seed0" / "metrics.jsonl").read_text().splitlines()) == 2
    torch.manual_seed(0)
    run_b = run_training(cfg_b, seed=0, progress=False)
    wa, wb = load_file(run / "last" / "model.safetensors"), load_file(run_b / "last" / "model.safetensors")
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    log_a = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    log_b = [json.loads(line) for line in (run_b / "metrics.jsonl").read_text().splitlines()]
    assert [r["val_mAP"] for r in log_b] == [r["val_mAP"] for r in log_a]


def test_feature_cache_resumes_and_refuses_mismatch(task, tmp_path):
    from handvis.training.feature_cache import FeatureCache
    from handvis.training.trainer import build_net, prepare_cache

    torch.manual_seed(0)
    cfg = config(task, tmp_path / "c", "train.epochs=1")
    net = build_net(cfg).eval()
    folder = tmp_path / "cache"
    cache = prepare_cache(net, cfg, "val", folder, device="cpu", progress=False)
    assert len(cache) == 48 and cache.feature_shape == (32, 8, 8)
    first = cache.load_all()
    # A shard lost (as if killed mid-write): the rerun recomputes it and gives the same features.
    shards = sorted(folder.glob("shard_*.labels.npz"))
    shards[-1].unlink()
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["complete"] = False
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CacheMismatchError, match="incomplete"):
        FeatureCache(folder)
    again = prepare_cache(net, cfg, "val", folder, device="cpu", progress=False)
    assert torch.equal(again.load_all(), first)
    # Another backbone (different weights) must not reuse these features.
    torch.manual_seed(1)
    other = build_net(cfg).eval()
    with pytest.raises(CacheMismatchError, match="weights_fingerprint"):
        prepare_cache(other, cfg, "val", folder, device="cpu", progress=False)


def test_cached_features_equal_backbone_output(task, tmp_path):
    from handvis.data import build_dataset
    from handvis.training.trainer import build_net, prepare_cache

    torch.manual_seed(0)
    cfg = config(task, tmp_path / "d", "train.cache_dtype=float16")
    net = build_net(cfg).eval()
    cache = prepare_cache(net, cfg, "val", tmp_path / "cache16", device="cpu", progress=False)
    ds = build_dataset("hint", task, subsets=["VAL_gen_img"], augment="none")
    x = torch.stack([torch.as_tensor(ds[i]["image"]) for i in range(4)])
    with torch.no_grad():
        ref = net.features(x)
    np.testing.assert_allclose(cache.features(np.arange(4)).numpy(), ref.numpy(), rtol=2e-3, atol=2e-3)
    assert list(cache.ids[:4]) == [ds[i]["meta"]["id"] for i in range(4)]


def test_on_the_fly_training_updates_and_saves_the_backbone(task, tmp_path):
    """The fine-tuned-backbone row trains without a cache: backbone weights change and are saved."""
    from safetensors.torch import load_file

    from handvis.training.trainer import build_net, init_seed

    cfg = config(task, tmp_path / "ft", "train.epochs=1", "train.cache=false", "model.freeze_backbone=false",
                 "model.pretrained=false", "data.augment=hint")
    torch.manual_seed(init_seed(cfg))
    before = {k: v.clone() for k, v in build_net(cfg).backbone.state_dict().items()}
    run = run_training(cfg, seed=0, progress=False)
    saved = load_file(run / "last" / "model.safetensors")
    bb = {k[len("backbone."):]: v for k, v in saved.items() if k.startswith("backbone.")}
    assert bb.keys() == before.keys()
    assert any(not torch.equal(bb[k], before[k]) for k in bb), "the backbone did not train"
    assert not (tmp_path / "ft" / "features").exists()
    assert not handvis.load_model(run / "last").config.freeze_backbone


def test_split_of_several_subsets_caches_each_subset_once(tmp_path):
    from handvis.training.feature_cache import CacheUnion, FeatureCache
    from handvis.training.trainer import build_datasets, build_net, prepare_cache

    root = tmp_path / "data"
    for name, n, seed in (("TRAIN_a_img", 20, 3), ("TRAIN_b_img", 12, 4), ("TRAIN_c_img", 8, 5), ("VAL_gen_img", 6, 6)):
        write_task(root, name, n, seed)
    copies = ("data.augment=hint", "data.augment_copies=1")
    cfg = config(root, tmp_path / "o", "data.train_subsets=[TRAIN_a_img,TRAIN_b_img]", *copies)
    torch.manual_seed(0)
    net = build_net(cfg).eval()
    cache = tmp_path / "cache"
    union = prepare_cache(net, cfg, "train", cache, device="cpu", progress=False)
    a, b = FeatureCache(cache / "TRAIN_a_img"), FeatureCache(cache / "TRAIN_b_img")
    assert (len(a), len(b), len(union)) == (40, 24, 64)
    # Copy-major over the subsets in order, as one cache of both would be.
    assert list(union.ids[:32]) == build_datasets(cfg, "train", augment=False).sample_ids()
    assert list(union.copy) == [0] * 32 + [1] * 32
    assert list(union.ids[32:52]) == list(a.ids[20:]) and list(union.ids[52:]) == list(b.ids[12:])
    every = union.load_all()
    assert torch.equal(every[:20], a.load_all()[:20]) and torch.equal(every[52:], b.load_all()[12:])
    np.testing.assert_array_equal(union.target[20:32], b.target[:12])
    pick = np.array([63, 0, 33, 21, 52])
    assert torch.equal(union.features(pick), every[torch.as_tensor(pick)])
    # Adding a subset extracts that subset only.
    written = {p: p.stat().st_mtime_ns for p in cache.rglob("shard_*")}
    more = config(root, tmp_path / "o", "data.train_subsets=[TRAIN_a_img,TRAIN_b_img,TRAIN_c_img]", *copies)
    bigger = prepare_cache(net, more, "train", cache, device="cpu", progress=False)
    assert len(bigger) == 80 and torch.equal(bigger.load_all()[:20], every[:20])
    assert {p: p.stat().st_mtime_ns for p in written} == written
    # A cache of both subsets in one folder (the layout before caches per subset) is named, not used.
    (cache / "manifest.json").write_text("{}")
    with pytest.warns(UserWarning, match="not used"):
        again = prepare_cache(net, cfg, "train", cache, device="cpu", progress=False)
    assert torch.equal(again.load_all(), every)
    # Parts that do not fit together are refused, naming the folder.
    val = prepare_cache(net, cfg, "val", tmp_path / "val", device="cpu", progress=False)
    with pytest.raises(CacheMismatchError, match="copies per sample"):
        CacheUnion(cache, [a, val])
