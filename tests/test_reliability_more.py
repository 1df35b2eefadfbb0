"""More bad inputs of the same kinds as issue 13's audit: each gets one clear error and loses nothing."""
from __future__ import annotations

import fcntl
import json

import numpy as np
import pytest
import torch

from tests.colour_task import write_task
from tests.helpers import edit_hint_annotation
from handvis import cli
from handvis.errors import CacheMismatchError, CheckpointError, ConfigError
from handvis.models.net import ModelConfig, build_model, load_model


def test_a_second_train_on_the_same_run_folder_is_refused(tmp_path):
    from tests.test_reliability_data import config
    from handvis.training.config import load_config
    from handvis.training.trainer import run_training

    root = tmp_path / "data"
    write_task(root, "TRAIN_x_img", 4, seed=0)
    write_task(root, "TEST_x_img", 4, seed=1)
    cfg = load_config(config(tmp_path, root))
    run = tmp_path / "run" / "seed0"
    run.mkdir(parents=True)
    with open(run / ".lock", "a+") as held:  # another process training this run right now
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        with pytest.raises(ConfigError, match="another handvis train"):
            run_training(cfg, progress=False)
    assert run_training(cfg, progress=False) == run  # once it is gone, training works


def test_evaluate_checks_its_flags_and_output_first(tmp_path, model_dir, capsys):
    (tmp_path / "taken").write_text("a file, not a folder")
    for extra, field in ((["--batch-size", "0"], "--batch-size"), (["--threshold", "1.5"], "--threshold"),
                         (["--out", str(tmp_path / "taken")], "--out")):
        code = cli.main(["evaluate", str(model_dir), "--root", str(tmp_path), *extra, "--quiet"])
        err = capsys.readouterr().err
        assert code == 2 and field in err and "Traceback" not in err, err


def test_predict_flags_are_checked(tmp_path):
    from tests.test_pipeline import _predict_args

    for flag, value in (("threshold", 2), ("conf", -0.1), ("batch_size", 0), ("max_frames", 0)):
        cli_mod, args = _predict_args([tmp_path], tmp_path / "out", **{flag: value})
        with pytest.raises(ConfigError, match="--" + flag.replace("_", "-")):
            cli_mod.run(args)


def test_the_same_input_twice_is_predicted_once(tmp_path, model_dir, capsys):
    import cv2
    from tests.test_pipeline import _predict_args, boxes_json, scene

    model = model_dir
    img, boxes, sides = scene(0, n_hands=1)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    entries = {"a.png": [{"box": [float(v) for v in boxes[0]], "is_right": True}]}
    cli_mod, args = _predict_args([tmp_path / "a.png", tmp_path / "a.png"], tmp_path / "out", model=model,
                                  boxes=boxes_json(tmp_path, entries))
    assert cli_mod.run(args) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.json", "a.png"]


def test_a_broken_feature_cache_names_the_fix(tmp_path):
    from handvis.training.feature_cache import FeatureCache

    (tmp_path / "manifest.json").write_text('{"complete": tr')
    with pytest.raises(CacheMismatchError, match="delete the folder"):
        FeatureCache(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"complete": True, "num_shards": 1,
                                                        "settings": {"dtype": "float32"}}))
    (tmp_path / "shard_00000.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(CacheMismatchError, match="shard"):
        FeatureCache(tmp_path)


def test_hand_edited_model_configs_are_checkpoint_errors(tmp_path, model_dir):
    cfg = json.loads((model_dir / "config.json").read_text())
    for key, value in (("format_version", "abc"), ("model", {**cfg["model"], "backbone_kwargs": {"feat_dim": "x"}})):
        (model_dir / "config.json").write_text(json.dumps({**cfg, key: value}))
        with pytest.raises(CheckpointError, match="config.json"):
            load_model(model_dir)
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointError, match="not a folder"):
        build_model(ModelConfig("tiny_cnn"), pretrained=False).save_pretrained(tmp_path / "file")


def test_a_huge_box_in_a_dataset_is_skipped_not_a_memory_error(tmp_path, model_dir, capsys):
    root = tmp_path / "data"
    write_task(root, "TEST_x_img", 6, seed=0)
    edit_hint_annotation(root / "TEST_x_img" / "0002_r.json", "bbox", [0, 0, 1e9, 1e9])
    with pytest.warns(UserWarning, match="0002_r.json"):
        code = cli.main(["evaluate", str(model_dir), "--root", str(root), "--out", str(tmp_path / "e"),
                         "--workers", "0", "--examples", "0", "--quiet"])
    assert code == 0 and "skipped 1 unreadable" in capsys.readouterr().err
    with np.load(tmp_path / "e" / "predictions" / "model" / "TEST_x_img.npz") as z:
        assert len(z["ids"]) == 5


def test_a_full_disk_during_a_checkpoint_keeps_the_previous_one(tmp_path, monkeypatch):
    import errno

    import safetensors.torch
    from tests.test_reliability_data import config
    from handvis.training.config import load_config
    from handvis.training.trainer import run_training

    root = tmp_path / "data"
    write_task(root, "TRAIN_x_img", 8, seed=0)
    write_task(root, "TEST_x_img", 4, seed=1)
    cfg_path = config(tmp_path, root, epochs=3)
    real, calls = safetensors.torch.save_file, {"n": 0}

    def save_file(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:  # epoch 2's first checkpoint
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*a, **k)
    monkeypatch.setattr(safetensors.torch, "save_file", save_file)
    with pytest.raises(CheckpointError, match="No space left on device.*previous one is kept"):
        run_training(load_config(cfg_path), progress=False)
    monkeypatch.undo()
    run = tmp_path / "run" / "seed0"
    state = torch.load(run / "last" / "trainer_state.pt", weights_only=True)
    assert state["epoch"] == 0  # epoch 1's checkpoint, whole
    run_training(load_config(cfg_path), progress=False)
    assert torch.load(run / "last" / "trainer_state.pt", weights_only=True)["epoch"] == 2


def test_unwritable_outputs_of_extract_and_convert_are_one_line_errors(tmp_path, model_dir, capsys):
    from tests.test_reliability_data import config

    root = tmp_path / "data"
    write_task(root, "TRAIN_x_img", 4, seed=0)
    (tmp_path / "blocked").write_text("a file where a folder should be")
    code = cli.main(["extract", str(config(tmp_path, root)), f"train.cache_dir={tmp_path / 'blocked' / 'f'}",
                     "--splits", "train", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "train.cache_dir" in err and "Traceback" not in err, err
    code = cli.main(["convert", str(model_dir), "--out", str(tmp_path / "blocked" / "m")])
    err = capsys.readouterr().err
    assert code == 2 and "--out" in err and "Traceback" not in err, err
