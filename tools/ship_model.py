"""Package a trained run as an embedded model (`lite`, the default, or `synth`), with its model-card numbers.

    handvis synth --out data/synth --n 5000 --seed 0 --val-frac 0.1 --test-frac 0.15
    handvis train lite data.root=data/synth          # or: handvis train synth ...
    python tools/ship_model.py runs/lite/ensemble --data data/synth --name lite    # or runs/<name>/seed0

Takes a run folder (``<out>/seed<k>``: its best checkpoint) or a model folder (``<out>/ensemble``,
the seeds' heads averaged). Evaluates it on the validation split and on the held-out
TEST_synth_img split (never used for training or selection), breaks the errors down by the
renderer's finer labels, and copies
model.safetensors + config.json into src/handvis/assets/<name>/ with the figures in
config.json's provenance (tests/models/test_embedded_model.py checks them against fresh renders).
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import torch

import handvis
from handvis.io.atomic import write_json
from handvis.data import build_dataset
from handvis.evaluation.evaluate import called_visible_by_label, renderer_labels
from handvis.metrics import visibility_metrics

ASSETS = Path(handvis.__file__).parent / "assets"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="run folder (<out>/seed<k>) or model folder (<out>/ensemble)")
    ap.add_argument("--data", required=True, help="the synthetic HInt-layout folder the run was trained on")
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--val-frac", type=float, default=0.1)
    ap.add_argument("--test-frac", type=float, default=0.15)
    ap.add_argument("--name", default="lite", choices=["lite", "synth"], help="which embedded model to replace")
    args = ap.parse_args()
    ASSET = ASSETS / args.name
    run = Path(args.run)
    best = run if (run / "config.json").is_file() else run / "best"
    net = handvis.load_model(best)
    val_ds = build_dataset("hint", args.data, subsets=["VAL_synth_img"], augment="none")
    val_vis, _ = _predict(net, val_ds)
    val_labels = val_ds.labels()
    val = visibility_metrics(val_vis, val_labels["target"], val_labels["mask"])
    ds = build_dataset("hint", args.data, subsets=["TEST_synth_img"], augment="none")
    vis, pres = _predict(net, ds)
    labels = ds.labels()
    m = visibility_metrics(vis, labels["target"], labels["mask"])
    pm = visibility_metrics(pres, labels["presence"], labels["mask"])
    # Finer labels from the renderer: how often each kind of joint is called visible (p >= 0.5).
    by_id = renderer_labels(ds)
    if by_id is None:
        raise SystemExit(f"{args.data}: TEST_synth_img has no renderer labels (not written by handvis synth?)")
    kinds = np.stack([by_id[r.id] for r in ds.records])
    rates = called_visible_by_label(vis, kinds, 0.5)
    called_visible = {k: v["called_visible"] for k, v in rates.items()}
    fraction = {k: v["n"] / kinds.size for k, v in rates.items()}
    test = {"n_samples": len(ds), **{k: float(m[k]) for k in ("mAP", "f1", "precision", "recall", "accuracy",
                                                               "roc_auc", "pr_auc", "within_hand_auc")},
            "per_joint_ap": [float(a) for a in m["per_joint_ap"]], "presence_mAP": float(pm["mAP"]),
            "presence_f1": float(pm["f1"]), "called_visible_by_label": called_visible,
            "label_fraction": fraction, "label_prior_visible": float(labels["target"].mean())}
    ASSET.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(best / "model.safetensors", ASSET / "model.safetensors")
    config = json.loads((best / "config.json").read_text())
    prov = config.get("provenance", {})
    config["provenance"] = {
        "trained_with": f"handvis train {args.name} (see tools/ship_model.py)",
        "data": {"generator": "handvis synth", "n": args.n, "seed": args.seed, "val_frac": args.val_frac,
                 "test_frac": args.test_frac, "size": 256},
        "train_data": _data_section(prov),
        **({"ensemble_of": [{k: member[k] for k in ("seed", "epoch", "best_mAP") if k in member}
                            for member in prov["ensemble_of"]]}
           if "ensemble_of" in prov else {"epoch": prov.get("epoch"), "best_val_mAP": prov.get("best_mAP")}),
        "val_metrics": {"n_samples": len(val_ds), "mAP": float(val["mAP"]), "within_hand_auc": float(val["within_hand_auc"])},
        "test_metrics": test,
    }
    write_json(ASSET / "config.json", config)
    print(json.dumps(test, indent=1))


def _predict(net, ds) -> tuple[np.ndarray, np.ndarray]:
    """Visibility and presence probabilities (N, 21) each, for every hand of ``ds``."""
    vis, pres = [], []
    with torch.inference_mode():
        for i in range(0, len(ds), 64):
            x = torch.stack([torch.as_tensor(ds[j]["image"]) for j in range(i, min(i + 64, len(ds)))])
            out = net.forward_outputs(x)
            vis.append(torch.sigmoid(out["visible"]).numpy())
            pres.append(torch.sigmoid(out["presence"]).numpy())
    return np.concatenate(vis), np.concatenate(pres)


def _data_section(prov: dict) -> dict:
    """The training data settings (subsets, landmark source and noise), from the experiment the model records."""
    data = (prov.get("experiment") or {}).get("data", {})
    return {k: data[k] for k in ("train_subsets", "landmarks", "landmark_noise", "augment_copies") if k in data}


if __name__ == "__main__":
    main()
