"""The dataset writer: HInt fields, parallel == serial byte for byte, resume, multi-view scene.json."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from handvis.synth import writer as sw


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_hint_writer_fields_determinism_parallel_and_resume(tmp_path):
    n = 6
    a, b = tmp_path / "serial", tmp_path / "parallel"
    assert sw.write_hint_dataset(a, n, seed=5, size=96, workers=1, val_frac=0.3, test_frac=0.3) == n
    assert sw.write_hint_dataset(b, n, seed=5, size=96, workers=2, val_frac=0.3, test_frac=0.3) == n
    files_a, files_b = _tree(a), _tree(b)
    assert files_a == files_b  # parallel == serial, byte for byte
    assert len(files_a) == 2 * n and not any(".tmp" in k for k in files_a)
    # Resuming writes nothing new and changes nothing.
    assert sw.write_hint_dataset(a, n, seed=5, size=96, workers=1, val_frac=0.3, test_frac=0.3) == 0
    assert _tree(a) == files_a
    # Another seed gives other images.
    c = tmp_path / "other"
    sw.write_hint_dataset(c, 2, seed=6, size=96, val_frac=0.3, test_frac=0.3)
    assert set(_tree(c).values()).isdisjoint(files_a.values())

    for name, data in files_a.items():
        sub, fname = name.split("/")
        assert sub in {f"{s}_synth_img" for s in sw.SPLITS}
        stem, ext = fname.rsplit(".", 1)
        assert stem[-2:] in ("_r", "_l") and ext in ("jpg", "json")
        assert (stem + (".json" if ext == "jpg" else ".jpg")) in {n.split("/")[1] for n in files_a}
        if ext != "json":
            continue
        rec = json.loads(data)
        assert set(rec) == {"keypoints", "bbox", "occlusion", "existence", "labels", "is_right",
                            "joints_3d", "K"}
        assert np.asarray(rec["keypoints"]).shape == (21, 2)
        assert len(rec["occlusion"]) == len(rec["existence"]) == len(rec["labels"]) == 21
        assert rec["is_right"] == (stem[-2:] == "_r")
        x0, y0, x1, y1 = rec["bbox"]
        assert x1 - x0 >= 20 and y1 - y0 >= 20  # the HInt loader keeps it
        occ, ex = np.asarray(rec["occlusion"]), np.asarray(rec["existence"])
        labels = np.asarray(rec["labels"])
        target = (ex > 0.5) & (occ < 0.5)
        assert np.array_equal(target, labels == "visible")
        assert np.array_equal(ex == 0, labels == "outside")
        assert not np.any((labels == "outside") & (occ == 1))
        # The 3D joints are the camera-frame hand whose projection is the 2D keypoints.
        X, K = np.asarray(rec["joints_3d"]), np.asarray(rec["K"])
        uvw = X @ K.T
        assert np.all(X[:, 2] > 0)
        np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:], rec["keypoints"], atol=0.05)


def test_multiview_scene_parses_and_keypoints_are_projections(tmp_path):
    assert sw.write_multiview_scene(tmp_path, seed=2, index=0, n_views=3, width=128, height=96)
    folder = tmp_path / sw.MULTIVIEW_DIR / "scene_00000"
    scene = json.loads((folder / "scene.json").read_text())
    assert scene["format"] == "handvis-multiview" and scene["version"] == 1 and scene["units"] == "m"
    cams = scene["cameras"]
    assert len(cams) == 3
    hand = scene["frames"][0]["hands"][0]
    X = np.asarray(hand["joints_3d"])
    assert X.shape == (21, 3) and len(hand["views"]) == 3
    for cam, view in zip(cams, hand["views"]):
        K, R, t = np.asarray(cam["K"]), np.asarray(cam["R"]), np.asarray(cam["t"])
        xc = X @ R.T + t
        assert np.all(xc[:, 2] > 0.3)  # cameras are 0.4-0.8 m from the hand
        uv = xc @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        assert np.allclose(uv, np.asarray(view["keypoints_2d"]), atol=0.01)
        vis, lab = np.asarray(view["visibility"]), np.asarray(view["label"])
        assert np.array_equal(vis == 1, lab == "visible")
        assert (folder / view["image"]).is_file()
        assert view["box"] is None or (view["box"][2] > view["box"][0] and view["box"][3] > view["box"][1])
    assert not sw.write_multiview_scene(tmp_path, seed=2, index=0, n_views=3, width=128, height=96)


def test_a_subset_name_changes_the_folders_not_the_renders(tmp_path):
    """`handvis synth --name new`: a second seed's images beside the first, in TRAIN_new_img."""
    from handvis import cli

    assert cli.main(["synth", "--out", str(tmp_path / "a"), "--n", "3", "--seed", "7", "--val-frac", "0",
                     "--test-frac", "0", "--size", "64"]) == 0
    assert cli.main(["synth", "--out", str(tmp_path / "b"), "--n", "3", "--seed", "7", "--val-frac", "0",
                     "--test-frac", "0", "--size", "64", "--name", "new"]) == 0
    a = sorted((tmp_path / "a" / "TRAIN_synth_img").iterdir())
    b = sorted((tmp_path / "b" / "TRAIN_new_img").iterdir())
    assert [p.name for p in a] == [p.name for p in b] and len(a) == 6
    assert all(p.read_bytes() == q.read_bytes() for p, q in zip(a, b))
    assert cli.main(["synth", "--out", str(tmp_path / "c"), "--n", "1", "--name", "../x"]) == 2


def test_cli_occluders_all_puts_objects_in_front_of_every_hand(tmp_path):
    from handvis.cli import main

    counts = {}
    for choice in ("all", "none"):
        assert main(["synth", "--out", str(tmp_path / choice), "--n", "8", "--size", "96", "--seed", "3",
                     "--val-frac", "0", "--test-frac", "0", "--occluders", choice]) == 0
        labels = [json.loads(p.read_text())["labels"] for p in (tmp_path / choice / "TRAIN_synth_img").glob("*.json")]
        counts[choice] = sum(lab.count("object_occluded") for lab in labels)
    # Held objects (grasp and pinch poses) can hide joints either way; occluders add many more.
    assert counts["all"] > 3 * max(counts["none"], 5), counts
