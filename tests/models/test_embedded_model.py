"""The shipped offline models: they load by name and score what their model cards say on held-out data."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import handvis
from handvis.data import build_dataset
from handvis.metrics import visibility_metrics
from handvis.synth.writer import sample_spec, write_hint_sample

ASSETS = Path(handvis.__file__).parent / "assets"
BACKBONE = {"lite": "mediapipe_joints", "synth": "mediapipe_hand"}


@pytest.fixture(scope="module", params=["lite", "synth"])
def name(request):
    return request.param


@pytest.fixture(scope="module")
def card(name):
    return json.loads((ASSETS / name / "config.json").read_text())["provenance"]


def test_loads_by_name_and_is_small(name, card):
    net = handvis.load_model(name)
    assert net.config.backbone == BACKBONE[name] and net.config.presence
    assert sum(p.stat().st_size for p in (ASSETS / name).iterdir()) < 30e6
    assert card["test_metrics"]["n_samples"] > 500


def test_the_default_model_is_lite():
    assert handvis.load_model().config.backbone == "mediapipe_joints"


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    """The first 120 held-out TEST images, re-rendered (each sample is seeded by its index)."""
    card = json.loads((ASSETS / "synth" / "config.json").read_text())["provenance"]
    data = card["data"]
    root = tmp_path_factory.mktemp("synth")
    indices = [i for i in range(data["n"]) if sample_spec(data["seed"], i, data["val_frac"], data["test_frac"])[0]
               == "TEST"][:120]
    for i in indices:
        write_hint_sample(root, data["seed"], i, val_frac=data["val_frac"], test_frac=data["test_frac"])
    ds = build_dataset("hint", root, subsets=["TEST_synth_img"], augment="none")
    assert len(ds) == len(indices)
    return ds


def test_reaches_the_reported_held_out_map(name, card, held_out):
    import torch

    assert card["data"] == json.loads((ASSETS / "synth" / "config.json").read_text())["provenance"]["data"]
    net = handvis.load_model(name)
    with torch.inference_mode():
        x = torch.stack([torch.as_tensor(held_out[i]["image"]) for i in range(len(held_out))])
        out = net.forward_outputs(x)
    probs = torch.sigmoid(out["visible"]).numpy()
    labels = held_out.labels()
    m = visibility_metrics(probs, labels["target"], labels["mask"])
    reported = card["test_metrics"]["mAP"]
    # 120 of the held-out images: the sampling noise of mAP is about 0.02.
    assert abs(m["mAP"] - reported) < 0.05, (m["mAP"], reported)
    prior = float(labels["target"].mean())
    assert m["mAP"] > prior + 0.1


def test_evaluation_reports_visible_and_presence(held_out):
    """Both outputs are evaluated; 'visible' keeps the paper's meaning (occluded or outside = 0)."""
    from sklearn.metrics import average_precision_score

    from handvis.evaluation.evaluate import metrics_table, predict_subsets

    result = predict_subsets({"synth": handvis.load_model("synth")}, {"TEST": held_out}, progress=False)
    pred = result["synth"]["TEST"]
    labels = held_out.labels()
    assert np.array_equal(pred.target, labels["target"]) and np.array_equal(pred.presence_target, labels["presence"])
    assert np.all(pred.target <= pred.presence_target)   # a joint outside the image is never visible
    row = metrics_table(result)["per_model"]["synth"]["TEST"]
    aps = [average_precision_score(pred.presence_target[:, j], pred.presence[:, j])
           for j in range(21) if 0 < pred.presence_target[:, j].sum() < len(pred.ids)]
    assert aps and row["presence_mAP"] == pytest.approx(float(np.mean(aps)), abs=1e-9)
    assert 0 < row["mAP"] < 1


def test_demo_runs_offline_and_writes_its_outputs(tmp_path):
    out = tmp_path / "demo"
    env = {"HANDVIS_OFFLINE": "1", "HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-m", "handvis", "demo", "--scenes", "3", "--views", "3", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "visibility" in proc.stdout and "unweighted" in proc.stdout
    assert len(list((out / "overlays").glob("*.png"))) == 9
    results = json.loads((out / "results.json").read_text())
    assert len(results["scenes"]) == 3 and {r["scheme"] for r in results["triangulation"]} >= {
        "unweighted", "visibility", "oracle"}
    for name in ("triangulation.md", "triangulation.csv", "triangulation.png", "detections.npz"):
        assert (out / name).exists(), name
    det = np.load(out / "detections.npz")
    assert det["points_2d"].shape == (3, 3, 21, 2)
