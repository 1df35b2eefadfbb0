"""Evaluation: run models over dataset subsets and write tables and plots.

For each model (e.g. the three seeds of one experiment) and each subset, the
probabilities are saved (``predictions/<model>/<subset>.npz``) so that any
metric can be recomputed independently; then metrics per subset and overall
("overall" concatenates the subsets, as the paper does), per joint, and the
F1-versus-threshold sweep are written as CSV, JSON and Markdown, aggregated
over models as mean +- std, plus PR/ROC curves, the threshold figure,
per-joint AP bars, a reliability diagram (fraction visible against the mean predicted
probability in 10 bins, with each bin's count; its expected calibration error is a column of
the tables, next to the AP of the occluded class) and example crops; a baseline row gives the
figures of calling every joint visible.  On rendered data
(``handvis synth`` writes each joint's finer label: visible / self_occluded /
object_occluded / outside) the tables also say how often each kind of joint is
called visible, because one mAP hides whether the misses are hands hidden behind
the palm or behind an object.

Models that share a frozen backbone share its features: the backbone runs once
per subset, each head once more on the stored features.
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from handvis._check import check_choice
from handvis.io.atomic import atomic_path, write_json, write_text
from handvis.data.base import SkipUnreadable, collate, warn_unreadable
from handvis.errors import HandvisError
from handvis.training.feature_cache import module_fingerprint
from handvis.joints import VISIBLE_THRESHOLD
from handvis.metrics import METRIC_KEYS  # the one list of headline metrics
from handvis.synth.labels import LABELS as RENDER_LABELS  # the renderer's finer per-joint labels


@dataclass
class SubsetPredictions:
    probs: np.ndarray            # (N, J) visible probabilities
    target: np.ndarray           # (N, J)
    mask: np.ndarray             # (N, J)
    ids: np.ndarray              # (N,)
    presence: np.ndarray | None = None          # (N, J) presence probabilities
    presence_target: np.ndarray | None = None   # (N, J)
    skipped: list[str] = field(default_factory=list)  # samples that could not be read ("file: reason")


def _loader(dataset, batch_size: int, num_workers: int):
    # Unreadable samples (an undecodable image) are skipped and named instead of aborting the pass.
    return torch.utils.data.DataLoader(SkipUnreadable(dataset), batch_size=batch_size, num_workers=num_workers,
                                       collate_fn=collate)


@torch.no_grad()
def _backbone_key(backbone: torch.nn.Module) -> str:
    """Frozen backbones with this key give the same features, so their nets share one pass: the
    weights and the module's own settings (two backbones on the same weights can read different
    crops, e.g. ``upright``)."""
    settings = sorted((k, v) for k, v in vars(backbone).items()
                      if isinstance(v, (bool, int, float, str)) and k != "training")
    return f"{type(backbone).__name__}:{settings}:{module_fingerprint(backbone)}"


READ_AT = ("auto", "landmarks", "keypoints")


def _given_keypoints(batch: dict, read_at: str) -> torch.Tensor | None:
    """(B, 21, 2) crop-pixel keypoints to read each hand at (NaN rows: at the model's own landmarks), or None."""
    kp = batch.get("keypoints")
    if read_at == "landmarks" or kp is None:
        return None
    rows = torch.isfinite(kp).all(-1).all(-1)
    if read_at == "auto":
        rows = rows & batch["keypoints_given"].bool()
    if not rows.any():
        return None
    return torch.where(rows[:, None, None], kp, torch.full_like(kp, float("nan")))


@torch.no_grad()
def predict_subsets(nets: dict[str, torch.nn.Module], datasets: dict[str, Any], *, batch_size: int = 64,
                    num_workers: int = 0, device: str = "cpu", progress: bool = True, read_at: str = "auto"
                    ) -> dict[str, dict[str, SubsetPredictions]]:
    """Probabilities of every net on every subset: ``result[model][subset]``.

    read_at: where a model that reads keypoints (``reads_keypoints``: the embedded models) scores each
    hand's joints: "auto" at the dataset's keypoints where they are a detector's (JSONL
    ``keypoints_from``: the points ``handvis predict`` reads), else at its own landmarks; "keypoints" at
    any keypoints the dataset has; "landmarks" always at its own."""
    check_choice(read_at, READ_AT, "read_at")
    groups: dict[str, list[str]] = {}
    for name, net in nets.items():
        net.eval()
        frozen = not any(p.requires_grad for p in net.backbone.parameters()) or getattr(net, "frozen", False)
        key = _backbone_key(net.backbone) if frozen else f"own:{name}"
        groups.setdefault(key, []).append(name)
    result: dict[str, dict[str, SubsetPredictions]] = {n: {} for n in nets}
    for subset, ds in datasets.items():
        for names in groups.values():
            first = nets[names[0]]
            acc: dict[str, dict[str, list]] = {n: {"p": [], "q": []} for n in names}
            labels: dict[str, list] = {"t": [], "m": [], "pt": [], "ids": []}
            skipped: list[str] = []
            for batch in tqdm(_loader(ds, batch_size, num_workers), desc=f"evaluate {subset}", leave=False,
                              disable=not progress or None):
                skipped.extend(batch["unreadable"])
                if not batch["ids"]:
                    continue
                keypoints = _given_keypoints(batch, read_at)
                feat = None
                for n in names:
                    net = nets[n]
                    if keypoints is not None and getattr(net, "reads_keypoints", False):
                        out = net.outputs_and_landmarks(batch["image"].to(device), keypoints.to(device))[0]
                    else:
                        feat = first.features(batch["image"].to(device)) if feat is None else feat
                        out = net.head_outputs(feat)
                    acc[n]["p"].append(torch.sigmoid(out["visible"].float()).cpu().numpy())
                    if "presence" in out:
                        acc[n]["q"].append(torch.sigmoid(out["presence"].float()).cpu().numpy())
                labels["t"].append(batch["target"])
                labels["m"].append(batch["mask"])
                labels["pt"].append(batch["presence"])
                labels["ids"].extend(batch["ids"])
            if not labels["ids"]:
                why = f" that could be read ({'; '.join(skipped[:3])})" if skipped else ""
                raise HandvisError(f"subset {subset!r} has no samples{why}", field="subsets")
            if names is next(iter(groups.values())):  # once per subset, not once per backbone group
                warn_unreadable(skipped, f"evaluate {subset}")
            t, m, pt = (np.concatenate(labels[k]).astype(np.float32) for k in ("t", "m", "pt"))
            for n in names:
                q = np.concatenate(acc[n]["q"]) if acc[n]["q"] else None
                result[n][subset] = SubsetPredictions(np.concatenate(acc[n]["p"]), t, m, np.array(labels["ids"]),
                                                      q, pt if q is not None else None, list(skipped))
    return result


def _concat(preds: Sequence[SubsetPredictions]) -> SubsetPredictions:
    has_q = all(p.presence is not None for p in preds)
    return SubsetPredictions(
        np.concatenate([p.probs for p in preds]), np.concatenate([p.target for p in preds]),
        np.concatenate([p.mask for p in preds]), np.concatenate([p.ids for p in preds]),
        np.concatenate([p.presence for p in preds]) if has_q else None,
        np.concatenate([p.presence_target for p in preds]) if has_q else None)


def renderer_labels(dataset) -> dict[str, np.ndarray] | None:
    """id -> (21,) finer labels (RENDER_LABELS) from each annotation's ``labels`` field.

    Only ``handvis synth`` writes that field; a dataset where any kept annotation lacks it (real
    data) gives None, and so does one whose labels are not 21 known names (then the field is not
    ours to read)."""
    import json

    out: dict[str, np.ndarray] = {}
    for rec in getattr(dataset, "records", []):
        try:
            obj = json.loads(Path(rec.source).read_text())
        except (OSError, ValueError):
            return None
        obj = obj[0] if isinstance(obj, list) and obj else obj
        labels = obj.get("labels") if isinstance(obj, dict) else None
        if not isinstance(labels, list) or len(labels) != len(rec.target) or not set(labels) <= set(RENDER_LABELS):
            return None
        out[rec.id] = np.array(labels)
    return out or None


def called_visible_by_label(probs: np.ndarray, kinds: np.ndarray, threshold: float) -> dict[str, dict[str, float]]:
    """probs (N, J), kinds (N, J) renderer labels -> for each label present: the share of its joints
    called visible (p >= threshold) and their count.

    For "visible" this is the recall of visible joints; for the hidden kinds, one minus their recall."""
    called = probs >= threshold
    return {k: {"called_visible": float(called[kinds == k].mean()), "n": int((kinds == k).sum())}
            for k in RENDER_LABELS if (kinds == k).any()}


def metrics_table(result: dict[str, dict[str, SubsetPredictions]], *, threshold: float = VISIBLE_THRESHOLD,
                  labels: dict[str, dict[str, np.ndarray]] | None = None) -> dict[str, Any]:
    """Metrics per model x subset (+ overall), and their mean/std over models.

    labels: subset -> renderer_labels(dataset) (None or missing for subsets without them); where
    every subset has them, each row gets ``called_visible_by_label``."""
    from handvis.metrics import aggregate_seeds, threshold_sweep, visibility_metrics

    per_model: dict[str, dict[str, dict[str, Any]]] = {}
    sweeps: dict[str, dict[str, Any]] = {}
    labels = labels or {}
    for model, subsets in result.items():
        rows = {}
        # (N, J) renderer labels aligned with each subset's predictions; the overall row concatenates them.
        kinds = ({s: np.stack([labels[s][str(i)] for i in p.ids]) for s, p in subsets.items()}
                 if all(labels.get(s) for s in subsets) else None)
        if kinds is not None:
            kinds["overall"] = np.concatenate(list(kinds.values()))
        for subset, p in list(subsets.items()) + [("overall", _concat(list(subsets.values())))]:
            m = visibility_metrics(p.probs, p.target, p.mask, threshold=threshold)
            row = {k: float(m[k]) for k in METRIC_KEYS}
            row["n_samples"] = int(len(p.ids))
            row["n_labelled"], row["n_occluded"] = m["n_labelled"], m["n_occluded"]
            row["per_joint_ap"] = [float(x) for x in m["per_joint_ap"]]
            if p.presence is not None:
                pm = visibility_metrics(p.presence, p.presence_target, p.mask, threshold=threshold)
                row["presence_mAP"], row["presence_f1"] = float(pm["mAP"]), float(pm["f1"])
            if kinds is not None:
                row["called_visible_by_label"] = called_visible_by_label(p.probs, kinds[subset], threshold)
            rows[subset] = row
        per_model[model] = rows
        allp = _concat(list(subsets.values()))
        sw = threshold_sweep(allp.probs, allp.target, allp.mask, thresholds=np.round(np.arange(0.1, 0.91, 0.05), 2))
        sweeps[model] = {k: np.asarray(v).tolist() for k, v in sw.items()}
    subsets = list(next(iter(per_model.values())).keys())
    aggregate = {}
    for subset in subsets:
        agg = aggregate_seeds([{k: per_model[m][subset][k] for k in METRIC_KEYS} for m in per_model])
        aggregate[subset] = {k: {"mean": float(v[0]), "std": float(v[1])} for k, v in agg.items()}
        aggregate[subset]["n_samples"] = per_model[next(iter(per_model))][subset]["n_samples"]
    # The baseline row: every labelled joint called visible (p = 1), the F1 a model has to beat.
    first = result[next(iter(result))]
    baseline = {}
    for subset, p in list(first.items()) + [("overall", _concat(list(first.values())))]:
        m = visibility_metrics(np.ones_like(p.probs), p.target, p.mask, threshold=threshold)
        baseline[subset] = {k: float(m[k]) for k in METRIC_KEYS}
        baseline[subset]["n_samples"] = int(len(p.ids))
    return {"threshold": threshold, "models": list(per_model), "per_model": per_model, "aggregate": aggregate,
            "baseline": baseline, "threshold_sweep": sweeps}


def _fmt(mean: float, std: float, with_std: bool = True) -> str:
    if mean != mean:
        return "nan"
    return f"{mean:.3f} ± {std:.3f}" if with_std else f"{mean:.3f}"


def write_tables(table: dict[str, Any], out: Path, name: str = "metrics") -> list[Path]:
    """``<name>.json``, ``<name>.csv`` (one row per model x subset) and ``<name>.md`` (mean +- std)."""
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / f"{name}.json", table)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["model", "subset", "n_samples", *METRIC_KEYS])
    for model, rows in table["per_model"].items():
        for subset, row in rows.items():
            w.writerow([model, subset, row["n_samples"], *(f"{row[k]:.6f}" for k in METRIC_KEYS)])
    write_text(out / f"{name}.csv", buf.getvalue())
    over = f"mean ± std over {len(table['models'])}" if len(table["models"]) > 1 else "one model"
    lines = [f"Models: {', '.join(table['models'])} ({over}); "
             f"F1/precision/recall/accuracy at threshold {table['threshold']}.", "",
             "| subset | n | " + " | ".join(METRIC_KEYS) + " |", "|---" * (len(METRIC_KEYS) + 2) + "|"]
    for subset, agg in table["aggregate"].items():
        lines.append(f"| {subset} | {agg['n_samples']} | " +
                     " | ".join(_fmt(agg[k]["mean"], agg[k]["std"], len(table["models"]) > 1)
                                for k in METRIC_KEYS) + " |")
    if len(table["models"]) > 1:  # different models are compared row by row (the mean is for seeds)
        lines += ["", "Per model:", "", "| model | subset | n | " + " | ".join(METRIC_KEYS) + " |",
                  "|---" * (len(METRIC_KEYS) + 3) + "|"]
        for model, rows in table["per_model"].items():
            for subset, row in rows.items():
                lines.append(f"| {model} | {subset} | {row['n_samples']} | "
                             + " | ".join(_fmt(row[k], 0.0, False) for k in METRIC_KEYS) + " |")
    if table.get("baseline"):
        lines += ["", "Baseline: every labelled joint called visible (its F1 is what a model's F1 has to beat; "
                      "its ECE is the share of occluded joints).", "",
                  "| subset | n | " + " | ".join(METRIC_KEYS) + " |", "|---" * (len(METRIC_KEYS) + 2) + "|"]
        for subset, row in table["baseline"].items():
            lines.append(f"| {subset} | {row['n_samples']} | "
                         + " | ".join(_fmt(row[k], 0.0, False) for k in METRIC_KEYS) + " |")
    lines += _called_visible_lines(table)
    write_text(out / f"{name}.md", "\n".join(lines) + "\n")
    return [out / f"{name}.{ext}" for ext in ("json", "csv", "md")]


def _called_visible_lines(table: dict[str, Any]) -> list[str]:
    """Markdown rows: per subset, the share of each renderer label's joints called visible (mean over models)."""
    first = next(iter(table["per_model"].values()))
    if not all("called_visible_by_label" in row for row in first.values()):
        return []
    shown = [k for k in RENDER_LABELS if any(k in row["called_visible_by_label"] for row in first.values())]
    lines = ["", f"Called visible (p >= {table['threshold']}) by the renderer's label: for `visible` the recall, "
                 "for the hidden kinds one minus it (the number of joints in brackets).", "",
             "| subset | " + " | ".join(shown) + " |", "|---" * (len(shown) + 1) + "|"]
    for subset, row in first.items():
        cells = []
        for k in shown:
            rates = [rows[subset]["called_visible_by_label"].get(k) for rows in table["per_model"].values()]
            rates = [r["called_visible"] for r in rates if r is not None]
            n = row["called_visible_by_label"].get(k, {}).get("n", 0)
            cells.append(f"{100 * float(np.mean(rates)):.1f} % ({n})" if rates else "-")
        lines.append(f"| {subset} | " + " | ".join(cells) + " |")
    return lines


def save_predictions(result: dict[str, dict[str, SubsetPredictions]], out: Path) -> None:
    for model, subsets in result.items():
        for subset, p in subsets.items():
            with atomic_path(out / "predictions" / model / f"{subset}.npz") as tmp:
                with open(tmp, "wb") as fh:
                    arrays = {"probs": p.probs, "target": p.target, "mask": p.mask, "ids": p.ids.astype(str)}
                    if p.presence is not None:
                        arrays.update(presence=p.presence, presence_target=p.presence_target)
                    np.savez(fh, **arrays)


def write_plots(result: dict[str, dict[str, SubsetPredictions]], table: dict[str, Any], out: Path,
                datasets: dict[str, Any] | None = None, num_examples: int = 10) -> list[Path]:
    """PR/ROC curves, F1 vs threshold, per-joint AP, calibration, example crops (needs matplotlib)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("matplotlib is not installed: skipping plots (pip install 'handvis[plots]')")
        return []
    from handvis.evaluation import plots

    first = table["models"][0]
    subsets = result[first]
    curves = {s: (p.probs, p.target, p.mask) for s, p in subsets.items()}
    allp = _concat(list(subsets.values()))
    curves["overall"] = (allp.probs, allp.target, allp.mask)
    paths = [plots.plot_pr_curves(curves, out / "pr_curves.png"),
             plots.plot_roc_curves(curves, out / "roc_curves.png"),
             plots.plot_threshold_sweep({m: {s: np.asarray(v) for s, v in sw.items()}
                                         for m, sw in table["threshold_sweep"].items()}, out / "f1_vs_threshold.png"),
             plots.plot_per_joint_ap(np.array([table["per_model"][m]["overall"]["per_joint_ap"]
                                               for m in table["models"]]), out / "per_joint_ap.png"),
             plots.plot_calibration(allp.probs, allp.target, allp.mask, out / "calibration.png",
                                    title=f"Reliability, {first}, overall")]
    if datasets and num_examples:
        crops, gts, prs = [], [], []
        per = max(num_examples // max(len(datasets), 1), 1)
        for subset, ds in datasets.items():
            p = result[first][subset]
            # Rows of p are the readable samples only: find each one's dataset index through its id.
            where = {sid: k for k, sid in enumerate(ds.sample_ids())} if hasattr(ds, "sample_ids") else None
            for i in np.linspace(0, len(p.ids) - 1, num=min(per, len(p.ids))).astype(int):
                crops.append(_as_uint8_crop(ds[where[str(p.ids[i])] if where else int(i)]["image"]))
                gts.append(p.target[i])
                prs.append(p.probs[i])
        paths.append(plots.plot_examples(np.stack(crops), np.stack(gts), np.stack(prs), out / "examples.png"))
    return [p for p in paths if p is not None]


def _as_uint8_crop(image) -> np.ndarray:
    from handvis.crop import to_uint8

    t = torch.as_tensor(image)
    return to_uint8(t[None])[0] if t.ndim == 3 and t.shape[0] == 3 else t.numpy()  # (3, S, S) or (S, S, 3)
