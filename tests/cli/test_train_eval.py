"""`handvis extract`, `handvis train` and `handvis evaluate` end to end, as a user runs them.

Every command runs as a subprocess (``python -m handvis ...``) on a small generated
task in the real HInt layout, with a few broken entries mixed in. The metrics that
`evaluate` reports are recomputed here with scikit-learn from its saved predictions.

The task (tests/colour_task.py): joint j is 'visible' iff a square of its finger's
colour is inside the hand box. The published head pools over space without position
terms, so labels are tied to colours, not to where things are in the crop.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from sklearn import metrics as sklearn_metrics  # a test requirement (requirements/test.txt): missing is a failure

from tests.colour_task import write_task

SIZES = {"TRAIN_gen_img": 128, "VAL_gen_img": 32, "TEST_gen_img": 32}
COPIES = 1          # augmented feature copies of each training sample
EPOCHS = 4


def write_subset(root: Path, subset: str, n: int, seed: int) -> None:
    write_task(root, subset, n, seed, list_every=5)  # the HInt JSON may also be a one-element list
    folder = root / subset
    # Broken entries that every command must skip: no image, unparseable, a box under 20 px.
    good = json.loads((folder / "0000_r.json").read_text())
    good = good[0] if isinstance(good, list) else good
    (folder / "9990_r.json").write_text(json.dumps(good))                       # no 9990_r.jpg
    cv2.imwrite(str(folder / "9991_l.jpg"), np.zeros((64, 64, 3), np.uint8))
    (folder / "9991_l.json").write_text('{"bbox": [1, 2, 3')                      # broken JSON
    cv2.imwrite(str(folder / "9992_r.jpg"), np.zeros((64, 64, 3), np.uint8))
    (folder / "9992_r.json").write_text(json.dumps({**good, "bbox": [10, 10, 22, 50]}))   # 12 px wide


def run_cli(*args, cwd: Path, expect: int | None = 0) -> subprocess.CompletedProcess:
    # One thread: on a loaded shared machine, OpenMP threads that spin-wait slow tiny ops 50x.
    env = {**os.environ, "HANDVIS_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-m", "handvis", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)
    if expect is not None:
        assert proc.returncode == expect, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return proc


def assert_clean_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit status 2 and a one-line message (naming ``needles``), no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if ": error: " in line]
    assert len(errors) == 1, proc.stderr
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli")
    root = base / "hint"
    for k, (subset, n) in enumerate(SIZES.items()):
        write_subset(root, subset, n, seed=k)
    cfg = {
        "name": "cli-test", "out": str(base / "run"), "seeds": [0],
        "model": {"backbone": "tiny_cnn", "backbone_kwargs": {"feat_dim": 32}, "hidden_dim": 32},
        "data": {"kind": "hint", "root": str(root), "train_subsets": ["TRAIN_gen_img"],
                 "val_subsets": ["VAL_gen_img"], "test_subsets": ["TEST_gen_img"],
                 "augment": "hint", "augment_copies": COPIES, "num_workers": 0},
        "train": {"epochs": EPOCHS, "batch_size": 16, "lr": 0.02, "warmup_epochs": 1, "cache_dtype": "float32"},
    }
    config = base / "exp.yaml"
    config.write_text(yaml.safe_dump(cfg))
    return {"base": base, "root": root, "config": config, "out": base / "run"}


@pytest.fixture(scope="module")
def extracted(world):
    proc = run_cli("extract", world["config"], "--quiet", cwd=world["base"])
    assert "train: " in proc.stdout and "val: " in proc.stdout
    return world


@pytest.fixture(scope="module")
def trained(extracted):
    run_cli("train", extracted["config"], "--quiet", cwd=extracted["base"])
    return extracted


def files_state(folder: Path) -> dict:
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(folder.iterdir()) if p.is_file()}


def test_extract_builds_caches_reuses_them_and_refuses_other_settings(extracted):
    w = extracted
    feats = w["out"] / "features"
    train = json.loads((feats / "train" / "manifest.json").read_text())
    val = json.loads((feats / "val" / "manifest.json").read_text())
    assert train["complete"] and val["complete"]
    # The 3 broken entries per subset are skipped; train holds the clean pass plus COPIES augmented ones.
    assert train["num_samples"] == SIZES["TRAIN_gen_img"] * (1 + COPIES)
    assert val["num_samples"] == SIZES["VAL_gen_img"]
    assert train["settings"]["backbone"] == "tiny_cnn" and train["settings"]["copies"] == COPIES
    before = {s: files_state(feats / s) for s in ("train", "val")}
    # A rerun is a no-op: the same rows reported, no file rewritten.
    proc = run_cli("extract", w["config"], "--quiet", cwd=w["base"])
    assert f"train: {SIZES['TRAIN_gen_img'] * (1 + COPIES)} rows" in proc.stdout
    assert {s: files_state(feats / s) for s in ("train", "val")} == before
    # Another backbone, cache precision or set of crops must not reuse these features.
    for override, field in [("model.backbone_kwargs.feat_dim=16", "settings.weights_fingerprint"),
                            ("train.cache_dtype=float16", "settings.dtype"),
                            ("data.min_bbox_side=5", "settings.sample_ids_sha")]:  # keeps the tiny box
        proc = run_cli("extract", w["config"], override, "--quiet", cwd=w["base"], expect=None)
        line = assert_clean_error(proc, str(feats / "train" / "manifest.json"), field)
        assert "delete" in line
    assert {s: files_state(feats / s) for s in ("train", "val")} == before


def test_train_writes_run_folder_and_resumes_without_more_epochs(trained):
    run = trained["out"] / "seed0"
    for name in ("metrics.jsonl", "config.yaml", "best/model.safetensors", "best/config.json",
                 "last/model.safetensors", "last/trainer_state.pt"):
        assert (run / name).is_file(), name
    log = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == list(range(1, EPOCHS + 1))
    assert all(np.isfinite(r["train_loss"]) and 0 <= r["val_mAP"] <= 1 for r in log)
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["model"]["backbone"] == "tiny_cnn" and saved["train"]["epochs"] == EPOCHS
    best = json.loads((run / "best" / "config.json").read_text())["provenance"]
    assert best["best_mAP"] == max(r["val_mAP"] for r in log)
    # Training used the cache built by `handvis extract` (same backbone: not rebuilt).
    manifest = json.loads((trained["out"] / "features" / "train" / "manifest.json").read_text())
    assert manifest["complete"]
    last_before = files_state(run / "last")
    log_before = (run / "metrics.jsonl").read_text()
    run_cli("train", trained["config"], "--quiet", cwd=trained["base"])
    assert (run / "metrics.jsonl").read_text() == log_before
    assert files_state(run / "last") == last_before
    # Asking for one more epoch (in a copy of the run) resumes from last/ and runs exactly that one.
    import shutil

    more = trained["base"] / "more"
    shutil.copytree(run, more / "seed0")
    run_cli("train", trained["config"], f"train.epochs={EPOCHS + 1}", f"out={more}",
            f"train.cache_dir={trained['out'] / 'features'}", "--quiet", cwd=trained["base"])
    log_more = (more / "seed0" / "metrics.jsonl").read_text().splitlines()
    assert log_more[:EPOCHS] == log_before.splitlines() and len(log_more) == EPOCHS + 1
    assert json.loads(log_more[-1])["epoch"] == EPOCHS + 1


def sklearn_reference(probs: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """The published evaluation's definitions, computed with scikit-learn."""
    valid = mask > 0.5
    t = target > 0.5
    aps = []
    for j in range(probs.shape[1]):
        pj, tj = probs[valid[:, j], j], t[valid[:, j], j]
        if pj.size < 2 or tj.all() or not tj.any():
            continue
        aps.append(sklearn_metrics.average_precision_score(tj, pj))
    pv, tv = probs[valid].astype(np.float64), t[valid]
    pred = pv >= 0.5
    return {
        "mAP": float(np.mean(aps)) if aps else float("nan"),
        "f1": sklearn_metrics.f1_score(tv, pred, zero_division=0),
        "precision": sklearn_metrics.precision_score(tv, pred, zero_division=0),
        "recall": sklearn_metrics.recall_score(tv, pred, zero_division=0),
        "accuracy": sklearn_metrics.accuracy_score(tv, pred),
        "roc_auc": sklearn_metrics.roc_auc_score(tv, pv),
        "pr_auc": sklearn_metrics.average_precision_score(tv, pv),
    }


def load_predictions(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder) as z:
        return {k: z[k] for k in z.files}


def check_metrics_against_sklearn(evaldir: Path, model: str, subsets: list[str]) -> dict[str, dict]:
    table = json.loads((evaldir / "metrics.json").read_text())
    rows = table["per_model"][model]
    assert list(rows) == subsets + ["overall"]
    preds = {s: load_predictions(evaldir / "predictions" / model / f"{s}.npz") for s in subsets}
    preds["overall"] = {k: np.concatenate([preds[s][k] for s in subsets]) for k in ("probs", "target", "mask", "ids")}
    out = {}
    for subset, p in preds.items():
        assert p["probs"].shape == p["target"].shape == p["mask"].shape == (len(p["ids"]), 21)
        ref = sklearn_reference(p["probs"], p["target"], p["mask"])
        for key, value in ref.items():
            assert rows[subset][key] == pytest.approx(value, abs=1e-9, nan_ok=True), (subset, key)
        assert rows[subset]["n_samples"] == len(p["ids"])
        out[subset] = ref
    return out


def test_evaluate_writes_tables_plots_and_metrics_match_sklearn(trained, tmp_path):
    w = trained
    evaldir = tmp_path / "eval"
    subsets = ["TEST_gen_img", "VAL_gen_img"]
    proc = run_cli("evaluate", w["out"] / "seed0", "--root", w["root"], "--subsets", ",".join(subsets),
                   "--out", evaldir, "--workers", "0", "--quiet", cwd=w["base"])
    for name in ("metrics.csv", "metrics.json", "metrics.md", "pr_curves.png", "roc_curves.png",
                 "f1_vs_threshold.png", "per_joint_ap.png", "calibration.png", "examples.png"):
        assert (evaldir / name).stat().st_size > 0, name
    for name in ("pr_curves.png", "examples.png"):
        assert cv2.imread(str(evaldir / name)) is not None, name
    ref = check_metrics_against_sklearn(evaldir, "seed0", subsets)
    # Broken entries skipped; every clean hand evaluated exactly once.
    for s in subsets:
        ids = load_predictions(evaldir / "predictions" / "seed0" / f"{s}.npz")["ids"]
        assert len(ids) == len(set(ids)) == SIZES[s]
    # The best checkpoint (head + its backbone) scores the validation subset as it did in training.
    best = json.loads((w["out"] / "seed0" / "best" / "config.json").read_text())["provenance"]
    assert ref["VAL_gen_img"]["mAP"] == pytest.approx(best["best_mAP"], abs=1e-3)
    with open(evaldir / "metrics.csv") as fh:
        lines = fh.read().splitlines()
    assert lines[0].split(",")[:3] == ["model", "subset", "n_samples"]
    assert [line.split(",")[1] for line in lines[1:]] == subsets + ["overall"]
    assert "| overall |" in proc.stdout


def test_multiple_seeds_train_and_evaluate_as_mean_and_std(trained, tmp_path):
    w = trained
    run_cli("train", w["config"], "--seeds", "0,1", "--quiet", cwd=w["base"])
    log0 = (w["out"] / "seed0" / "metrics.jsonl").read_text().splitlines()
    log1 = (w["out"] / "seed1" / "metrics.jsonl").read_text().splitlines()
    assert len(log0) == len(log1) == EPOCHS
    assert log0 != log1  # another seed: another head init and batch order
    evaldir = tmp_path / "eval2"
    subsets = ["TEST_gen_img"]
    run_cli("evaluate", w["out"] / "seed0", w["out"] / "seed1", "--root", w["root"], "--subsets", subsets[0],
            "--out", evaldir, "--workers", "0", "--examples", "0", "--quiet", cwd=w["base"])
    per_seed = [check_metrics_against_sklearn(evaldir, m, subsets) for m in ("seed0", "seed1")]
    md = (evaldir / "metrics.md").read_text()
    assert "mean ± std over 2" in md
    table = json.loads((evaldir / "metrics.json").read_text())
    keys = ["mAP", "f1", "precision", "recall", "accuracy", "roc_auc", "pr_auc"]
    for subset in subsets + ["overall"]:
        row = next(line for line in md.splitlines() if line.startswith(f"| {subset} |"))
        cells = [c.strip() for c in row.strip("|").split("|")][2:]
        for key, cell in zip(keys, cells):
            values = np.array([r[subset][key] for r in per_seed])
            assert table["aggregate"][subset][key]["mean"] == pytest.approx(values.mean(), abs=1e-9)
            assert table["aggregate"][subset][key]["std"] == pytest.approx(values.std(), abs=1e-9)
            assert cell == f"{values.mean():.3f} ± {values.std():.3f}", (subset, key, cell)


def test_ensemble_true_writes_the_seeds_average_once_all_are_trained(trained, tmp_path):
    w = trained
    # Asked for before the other seed exists: says so and writes nothing.
    proc = run_cli("train", w["config"], "ensemble=true", "seeds=[0,7]", "--seeds", "0", "--quiet", cwd=w["base"])
    assert "seed7 not trained" in proc.stdout and not (w["out"] / "ensemble").exists()
    proc = run_cli("train", w["config"], "ensemble=true", "seeds=[0,1]", "--quiet", cwd=w["base"])
    assert f"ensemble of seeds 0, 1: {w['out'] / 'ensemble'}" in proc.stdout
    cfg = json.loads((w["out"] / "ensemble" / "config.json").read_text())
    assert cfg["model"]["members"] == 2 and [m["seed"] for m in cfg["provenance"]["ensemble_of"]] == [0, 1]
    # Evaluated like any model: its probabilities are the sigmoid of the seeds' mean logit.
    evaldir = tmp_path / "eval_ens"
    run_cli("evaluate", w["out"] / "seed0", w["out"] / "seed1", w["out"] / "ensemble", "--root", w["root"],
            "--subsets", "TEST_gen_img", "--out", evaldir, "--workers", "0", "--examples", "0", "--quiet",
            cwd=w["base"])
    p = {m: load_predictions(evaldir / "predictions" / m / "TEST_gen_img.npz") for m in ("seed0", "seed1", "ensemble")}
    logit = lambda q: np.log(q.astype(np.float64)) - np.log1p(-q.astype(np.float64))
    assert (p["ensemble"]["ids"] == p["seed0"]["ids"]).all()
    want = 1 / (1 + np.exp(-(logit(p["seed0"]["probs"]) + logit(p["seed1"]["probs"])) / 2))
    assert np.abs(p["ensemble"]["probs"] - want).max() < 1e-4
    assert np.abs(p["seed0"]["probs"] - p["seed1"]["probs"]).max() > 1e-3      # not trivially equal
    # Training configs keep one head per seed; the ensemble needs two seeds.
    assert_clean_error(run_cli("train", w["config"], "model.members=2", cwd=w["base"], expect=None), "model.members")
    assert_clean_error(run_cli("train", w["config"], "ensemble=true", "seeds=[0]", cwd=w["base"], expect=None),
                       "ensemble")


def test_bad_inputs_give_one_line_errors(world, tmp_path):
    w = world
    bad = yaml.safe_load(w["config"].read_text())
    bad["train"]["epoks"] = 3
    bad_cfg = tmp_path / "bad.yaml"
    bad_cfg.write_text(yaml.safe_dump(bad))
    assert_clean_error(run_cli("train", bad_cfg, "--quiet", cwd=tmp_path, expect=None), str(bad_cfg), "train.epoks")
    assert_clean_error(run_cli("extract", bad_cfg, "--quiet", cwd=tmp_path, expect=None), "train.epoks")
    missing = tmp_path / "no_such_root"
    proc = run_cli("train", w["config"], f"data.root={missing}", f"out={tmp_path / 'r'}", "--quiet",
                   cwd=tmp_path, expect=None)
    assert_clean_error(proc, str(missing), "data.root")
    proc = run_cli("evaluate", tmp_path / "no_such_model", "--root", w["root"], "--subsets", "TEST_gen_img",
                   "--out", tmp_path / "e", "--quiet", cwd=tmp_path, expect=None)
    assert_clean_error(proc, str(tmp_path / "no_such_model"))
    assert not (tmp_path / "e" / "metrics.json").exists()
