"""Training end to end on a small generated task in the real HInt layout, on cached features."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import handvis
from handvis.config import load_config
from handvis.errors import CacheMismatchError
from handvis.train import Trainer, lr_factor, run_training

# Joint j belongs to group 0 (wrist) or its finger 1..5; each group has a colour and a cell of the box.
# The published head pools over space without position terms, so a learnable task must tie labels to
# what is in the crop (a colour), not where: position information has to come from the backbone.
GROUP = np.array([0] + [1 + (j - 1) // 4 for j in range(1, 21)])
CELLS = [(r, c) for r in range(3) for c in range(2)]
COLOURS = [(255, 40, 40), (40, 255, 40), (40, 40, 255), (255, 255, 40), (255, 40, 255), (40, 255, 255)]


def write_task(root: Path, subset: str, n: int, seed: int) -> None:
    """Images whose joint j is 'visible' iff a square of its group's colour is in the hand box."""
    rng = np.random.default_rng(seed)
    folder = root / subset
    folder.mkdir(parents=True)
    for i in range(n):
        img = rng.integers(0, 60, (128, 128, 3), dtype=np.uint8)
        x0, y0, x1, y1 = 34, 14, 94, 114       # 60 x 100 box
        on = rng.random(len(CELLS)) < 0.5
        vis = on[GROUP]
        for g, (r, c) in enumerate(CELLS):
            if on[g]:
                cx, cy = x0 + 15 + 30 * c, y0 + 17 + 33 * r
                img[cy - 12:cy + 12, cx - 10:cx + 10] = COLOURS[g]
        side = "r" if i % 2 == 0 else "l"
        if side == "l":  # the crop mirrors left hands; mirror the picture so labels keep their cells
            img = np.ascontiguousarray(img[:, ::-1])
            x0, x1 = 128 - x1, 128 - x0
        base = f"{i:04d}_{side}"
        cv2.imwrite(str(folder / f"{base}.jpg"), img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        (folder / f"{base}.json").write_text(json.dumps({
            "keypoints": [[0.0, 0.0]] * 21, "bbox": [x0, y0, x1, y1],
            "occlusion": [int(not v) for v in vis], "existence": [1] * 21}))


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
    from handvis.features import FeatureCache
    from handvis.train import build_net, prepare_cache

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
    from handvis.data.base import build_dataset
    from handvis.train import build_net, prepare_cache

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

    from handvis.train import build_net, init_seed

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
