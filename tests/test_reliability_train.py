"""A killed `handvis train` resumes to the same weights as an uninterrupted run (issue 13 point 12),
configs are validated one field at a time (point 15), and train's own messages (issue 14 point 8).

The task is tests/colour_task.py, small enough that a whole run of the tiny test backbone
takes a few seconds: 12 epochs of cached head training on 48 crops. Most of the kill test's
time is process start-up (torch, and torch._dynamo, which the optimizer imports).
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

from tests.colour_task import write_task
from handvis.training.config import load_config
from handvis.errors import CheckpointError, ConfigError

EPOCHS = 12


def experiment(root: Path, out: Path, **train) -> dict:
    return {
        "name": "kill-test", "out": str(out), "seeds": [0],
        "model": {"backbone": "tiny_cnn", "pretrained": False, "backbone_kwargs": {"feat_dim": 8}, "hidden_dim": 8},
        "data": {"kind": "hint", "root": str(root), "train_subsets": ["TRAIN_k_img"], "val_subsets": ["VAL_k_img"],
                 "test_subsets": ["VAL_k_img"], "augment": "hint", "augment_copies": 1, "num_workers": 0},
        "train": {"epochs": EPOCHS, "batch_size": 8, "lr": 0.02, "warmup_epochs": 2, "cache_dtype": "float32",
                  "device": "cpu", **train},
    }


@pytest.fixture(scope="module")
def task(tmp_path_factory):
    root = tmp_path_factory.mktemp("killtask") / "data"
    write_task(root, "TRAIN_k_img", 48, seed=1)
    write_task(root, "VAL_k_img", 16, seed=2)
    return root


@pytest.fixture(scope="module")
def reference(task, tmp_path_factory):
    """An uninterrupted run, in this process (one thread, as the subprocesses use)."""
    from handvis.training.trainer import run_training

    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("reference")
    return run_training(load_config(write_config(base, task, base / "run")), progress=False)


def write_config(folder: Path, root: Path, out: Path, **train) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "exp.yaml"
    path.write_text(yaml.safe_dump(experiment(root, out, **train)))
    return path


def train_cmd(config: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "handvis", "train", str(config), "--quiet", *extra]


ENV = {**os.environ, "HANDVIS_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def weights(run: Path) -> dict[str, dict[str, torch.Tensor]]:
    return {name: load_file(str(run / name / "model.safetensors")) for name in ("last", "best")}


def log_without_times(run: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


def leftovers(folder: Path) -> list[str]:
    """Temp files and folders of atomic writes anywhere under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.name.startswith(".") and (".tmp" in p.name or p.name.endswith(".old")))


def assert_same_run(a: Path, b: Path) -> None:
    wa, wb = weights(a), weights(b)
    for name in ("last", "best"):
        assert wa[name].keys() == wb[name].keys()
        for key in wa[name]:
            assert torch.equal(wa[name][key], wb[name][key]), (name, key)
    assert log_without_times(a) == log_without_times(b)
    best_a = json.loads((a / "best" / "config.json").read_text())["provenance"]
    best_b = json.loads((b / "best" / "config.json").read_text())["provenance"]
    assert best_a["epoch"] == best_b["epoch"] and best_a["best_mAP"] == best_b["best_mAP"]


def test_killed_training_resumes_to_identical_weights_without_leftovers(task, reference, tmp_path):
    cfg = write_config(tmp_path / "kill", task, tmp_path / "kill" / "run")
    run = tmp_path / "kill" / "run" / "seed0"
    rng = random.Random(13)
    # Kill moments: once at a random time after the start (start-up or feature extraction), then inside
    # random epochs (each epoch ends with two checkpoint saves, so a random delay after a new log line
    # often lands in the middle of one).
    targets = [None] + sorted(rng.sample(range(1, EPOCHS - 1), 2))
    kills = 0
    for target in targets:
        p = subprocess.Popen(train_cmd(cfg), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        start = time.monotonic()
        delay = rng.uniform(0.5, 4.0)
        while p.poll() is None and time.monotonic() < start + 90:
            if target is None:
                ready = time.monotonic() > start + delay
            else:
                log = run / "metrics.jsonl"
                ready = log.is_file() and len(log.read_text().splitlines()) >= target
            if ready:
                time.sleep(rng.uniform(0.0, 0.05) if target is not None else 0.0)
                p.send_signal(signal.SIGKILL)
                break
            time.sleep(0.002)
        if p.wait(30) == -signal.SIGKILL:
            kills += 1
    assert kills >= 2, f"only {kills} of the runs were killed before they finished"
    proc = subprocess.run(train_cmd(cfg), env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert_same_run(reference, run)
    assert leftovers(tmp_path / "kill") == []


def test_a_crash_inside_a_checkpoint_save_resumes_to_the_same_weights(task, reference, tmp_path, monkeypatch):
    """In process and deterministic: the two moments that broke resuming before the fix."""
    from handvis.io import atomic
    from handvis.training.trainer import run_training

    torch.set_num_threads(1)

    class Killed(BaseException):
        pass

    def crash_on_call(target, name, n):
        """Make ``target.name`` raise Killed on its n-th call (a kill at that moment)."""
        real, calls = getattr(target, name), {"n": 0}

        def wrapped(*a, **k):
            calls["n"] += 1
            if calls["n"] == n:
                raise Killed()
            return real(*a, **k)
        monkeypatch.setattr(target, name, wrapped)

    cfg_path = write_config(tmp_path / "crash", task, tmp_path / "crash" / "run")
    # 1) After the weights of epoch 3 were written, before its trainer state (the old two-step save).
    crash_on_call(torch, "save", 5)
    with pytest.raises(Killed):
        run_training(load_config(cfg_path), progress=False)
    monkeypatch.undo()
    # 2) Between the two renames that swap a checkpoint in: no last/ at all for a moment.
    crash_on_call(atomic.os, "rename", 6)
    with pytest.raises(Killed):
        run_training(load_config(cfg_path), progress=False)
    monkeypatch.undo()
    run = tmp_path / "crash" / "run" / "seed0"
    assert not (run / "last").exists() or not (run / "best").exists() or leftovers(run)  # the crash left a mess
    out = run_training(load_config(cfg_path), progress=False)
    assert_same_run(reference, out)
    assert leftovers(tmp_path / "crash") == []


def test_a_truncated_trainer_state_names_the_way_out(task, tmp_path):
    from handvis.training.trainer import run_training

    cfg_path = write_config(tmp_path / "t", task, tmp_path / "t" / "run", epochs=2)
    run = run_training(load_config(cfg_path), progress=False)
    state = run / "last" / "trainer_state.pt"
    state.write_bytes(state.read_bytes()[:300])
    with pytest.raises(CheckpointError, match="--no-resume") as exc:
        run_training(load_config(cfg_path), progress=False)
    assert "trainer_state.pt" in str(exc.value)
    assert run_training(load_config(cfg_path), progress=False, resume=False) == run  # and it works


@pytest.mark.parametrize("override, field", [
    ("train.epochs=-5", "train.epochs"), ("train.epochs=0", "train.epochs"),
    ("train.batch_size=0", "train.batch_size"), ("train.lr=-1", "train.lr"), ("train.lr=nan", "train.lr"),
    ("train.lr=.inf", "train.lr"), ("train.cache_dtype=int8", "train.cache_dtype"),
    ("train.weight_decay=-0.1", "train.weight_decay"), ("data.kind=csv", "data.kind"),
    ("data.augment=strong", "data.augment"), ("model.head=mlp", "model.head"), ("model.dropout=1.5", "model.dropout"),
    ("model.backbone=resnet9", "model.backbone"), ("train.select_metric=loss", "train.select_metric"),
    ("data.num_workers=-1", "data.num_workers"), ("train.device=gpu", "train.device"),
    ("data.landmarks=true", "data.landmarks"), ("data.landmark_noise=0.1", "data.landmark_noise"),
    ("data.landmark_noise=0.1,-1", "data.landmark_noise"),
])
def test_bad_config_values_are_one_line_errors_naming_the_field(override, field):
    with pytest.raises(ConfigError) as exc:
        load_config("synth", [override])
    msg = str(exc.value)
    assert f"field '{field}'" in msg and "\n" not in msg, msg


def run_cli(*args, capsys) -> tuple[int, str, str]:
    """`handvis ...` in this process (as the command line runs it): exit status, stdout, stderr."""
    from handvis import cli

    code = cli.main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def one_error_line(result: tuple[int, str, str], *needles: str) -> str:
    code, out, err = result
    assert code == 2, (code, out, err)
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert len(errors) == 1, err
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


def test_command_line_values_are_checked_in_one_line(task, tmp_path, capsys):
    cfg = write_config(tmp_path, task, tmp_path / "run", epochs=1)
    one_error_line(run_cli("train", cfg, "--seeds", "a,b", "--quiet", capsys=capsys), "--seeds", "a,b")
    one_error_line(run_cli("extract", cfg, "--splits", "foo", "--quiet", capsys=capsys), "--splits", "foo")
    one_error_line(run_cli("train", cfg, "train.epochs=-5", "--quiet", capsys=capsys), "train.epochs")
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_train_names_a_missing_data_root_before_the_backbone_weights(tmp_path, capsys, monkeypatch):
    # table1/ours needs WiLoR's 2.5 GB checkpoint, which is not here; data.root is unset.
    monkeypatch.setenv("HANDVIS_OFFLINE", "1")
    monkeypatch.setenv("HANDVIS_CACHE", str(tmp_path / "cache"))
    line = one_error_line(run_cli("train", "table1/ours", f"out={tmp_path / 'r'}", "--quiet", capsys=capsys),
                          "data.root")
    assert "wilor" not in line.lower()


def test_train_prints_the_best_score_rounded(task, tmp_path, capsys):
    torch.set_num_threads(1)
    cfg = write_config(tmp_path, task, tmp_path / "run", epochs=2)
    code, out, err = run_cli("train", cfg, "--quiet", capsys=capsys)
    assert code == 0, err
    line = next(line for line in out.splitlines() if line.startswith("seed 0:"))
    value = line.split("best mAP = ")[1].rstrip(")")
    assert len(value.split(".")[1]) == 3, line
