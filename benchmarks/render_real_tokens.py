"""What moves between renders and real crops in the inputs of `lite`'s joint-token head, label-free.

    python benchmarks/render_real_tokens.py --renders data/synth [--shared ../shared/data]
                                            [--cache .cache/tokens] [--every 5] [--threads 1]

`lite` reads each hand as 21 tokens (``models/joint_tokens.py``): local features of the landmark
network sampled at the joint, the ray-cast self-occlusion geometry, the joint's position, MediaPipe's
hand flag and handedness, the hand's size, the joint's identity.  The head's first layer is a
BatchNorm whose running statistics come from the renders.  This script builds the tokens

* of held-out renders (``TEST_synth_img``, read at the network's own landmarks, as evaluate does),
* of real crops without labels, found by the package's default detector (``BodyGuidedHandsDetector``,
  as ``handvis predict`` finds them) and read at its keypoints (predict's path): the Panoptic and
  FreiHAND images of ``real-hands/hands.jsonl`` and every ``--every``-th frame of the four
  pose2sim-demo and the four caliscope-charuco videos,
* of the labelled readable hands (``real-hands/readable.jsonl``, at the file's frozen keypoints),
  kept apart: they are only read by ``benchmarks/real_hands.py`` and the calibration checks,

and prints, per group of token channels, how far the real crops' mean lies from the renders' in
units of the renders' standard deviation (what the BatchNorm divides by), and how the head's mean
logit on the real crops (and on the readable hands) moves when that group alone is mapped onto the
renders' statistics (per channel and joint: standardised on its own set, rescaled to the renders').
A group whose mapping moves the logit a lot is a group whose shift drives the head's output.
``--checks`` adds what a calibration can and cannot do (docs/calibration.md): label-free estimates of
the real crops' visible rate, one bias against a bias plus the ray cast's own vote (leave-one-hand-out
on the readable hands), and the geometry of the other side for hands that look flipped.

The arrays are cached in ``--cache`` (``<set>.npz``: tokens (N, C, 21) float16, the members' logits
(N, M, 21), the landmarks (N, 21, 3)), so the calibration tools read them without rerunning anything.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT_SHARED = HERE.parent.parent / "shared" / "data"
VIDEOS = {"pose2sim": ("pose2sim-demo", ("cam01.mp4", "cam02.mp4", "cam03.mp4", "cam04.mp4")),
          "caliscope": ("caliscope-charuco", ("cam_0.mp4", "cam_1.mp4", "cam_2.mp4", "cam_3.mp4"))}


def token_groups() -> dict[str, slice]:
    """Channel ranges of a lite token (joint_tokens.joint_tokens' order)."""
    from handvis.models import occlusion_geometry as geo

    g = {"local 28x28 (t120)": slice(0, 40), "local 14x14 (t142)": slice(40, 152), "local 7x7 (t157)": slice(152, 344)}
    c = 344
    for name, width in (("geometry: capsule margin, cover", 2), ("geometry: palm margin, inside", 2),
                        ("geometry: relative depth", 1)):
        g[name] = slice(c, c + width)
        c += width
    assert c == 344 + geo.NUM_FEATURES
    for name in ("palm facing", "x", "y", "outside", "padding", "hand flag", "handedness", "hand size"):
        g[name] = slice(c, c + 1)
        c += 1
    g["joint identity"] = slice(c, c + 21)
    return g


def _members(head):
    return list(getattr(head, "members", [head]))


def tokens_of(net, crops: np.ndarray, keypoints: np.ndarray | None, batch: int = 32) -> dict[str, np.ndarray]:
    """crops (N, 256, 256, 3) uint8, keypoints (N, 21, 2) crop px or None -> tokens, logits, landmarks."""
    import torch

    from handvis.crop import to_tensor

    toks, logits, lms = [], [], []
    with torch.no_grad():
        for i in range(0, len(crops), batch):
            x = to_tensor(crops[i:i + batch])
            kp = None if keypoints is None else torch.as_tensor(keypoints[i:i + batch], dtype=torch.float32)
            feats, heads = (net.backbone.features_and_landmarks(x) if kp is None
                            else net.backbone.features_and_landmarks(x, landmarks=kp))
            toks.append(feats[..., 0].numpy().astype(np.float16))
            logits.append(np.stack([m.forward_outputs(feats)["visible"].numpy() for m in _members(net.head)], 1))
            lms.append(heads["landmarks"].float().numpy())
    return {"tokens": np.concatenate(toks), "logits": np.concatenate(logits), "landmarks": np.concatenate(lms)}


def detect_real(shared: Path, every: int) -> list[dict]:
    """The unlabelled real hands: dicts with source, image (RGB), box, is_right, keypoints (image px)."""
    from handvis.detectors.body_guided import BodyGuidedHandsDetector

    det = BodyGuidedHandsDetector()
    out = []

    def add(source, img):
        for d in det(img):
            if d.keypoints is not None and np.isfinite(d.keypoints).all():
                out.append({"source": source, "image": img, "box": d.box, "is_right": d.is_right,
                            "keypoints": d.keypoints})

    hands = shared / "real-hands" / "hands.jsonl"
    seen = set()
    for line in hands.read_text().splitlines():
        r = json.loads(line) if line.strip() else None
        if r is None or r["image"] in seen or not ("panoptic" in r["image"] or "freihand" in r["image"]):
            continue
        seen.add(r["image"])
        add("panoptic+freihand", cv2.cvtColor(cv2.imread(str(hands.parent / r["image"])), cv2.COLOR_BGR2RGB))
    for source, (folder, files) in VIDEOS.items():
        for f in files:
            cap = cv2.VideoCapture(str(shared / folder / f))
            k = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                if k % every == 0:
                    add(source, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                k += 1
            cap.release()
    det.close()
    return out


def crops_at(hands: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Crops (N, 256, 256, 3) and the keypoints in crop px (N, 21, 2), as predict makes them."""
    from handvis import crop as C

    crops, kps = [], []
    for h in hands:
        c, (win,) = C.crop_hands(h["image"], np.asarray(h["box"])[None], np.array([h["is_right"]]))
        crops.append(c[0])
        kps.append(C.image_to_crop(np.asarray(h["keypoints"], float), win))
    return np.stack(crops), np.stack(kps).astype(np.float32)


def collect(net, shared: Path, renders: Path | None, cache: Path, every: int) -> dict[str, dict]:
    """name -> arrays (cached): renders, real (unlabelled, by source), readable (labelled)."""
    cache.mkdir(parents=True, exist_ok=True)
    sets = {}
    f = cache / "real.npz"
    if not f.is_file():
        hands = detect_real(shared, every)
        crops, kps = crops_at(hands)
        arrays = tokens_of(net, crops, kps)
        arrays["source"] = np.array([h["source"] for h in hands])
        arrays["own_logits"] = tokens_of(net, crops, None)["logits"]
        np.savez(f, **arrays)
    sets["real"] = dict(np.load(f))
    f = cache / "readable.npz"
    readable = shared / "real-hands" / "readable.jsonl"
    if not f.is_file() and readable.is_file():
        rows = [json.loads(x) for x in readable.read_text().splitlines() if x.strip()]
        hands = [{"image": cv2.cvtColor(cv2.imread(str(readable.parent / r["image"])), cv2.COLOR_BGR2RGB),
                  "box": r["box_xyxy"], "is_right": r.get("side") != "left", "keypoints": r["keypoints"]}
                 for r in rows]
        crops, kps = crops_at(hands)
        arrays = tokens_of(net, crops, kps)
        arrays["target"] = np.array([[0 if v is None else v for v in r["visible"]] for r in rows], np.float32)
        arrays["mask"] = np.array([[v is not None for v in r["visible"]] for r in rows], np.float32)
        arrays["id"] = np.array([r.get("id", str(i)) for i, r in enumerate(rows)])
        np.savez(f, **arrays)
    if f.is_file():
        sets["readable"] = dict(np.load(f))
    f = cache / "renders.npz"
    if not f.is_file() and renders is not None:
        from handvis.data import build_dataset

        ds = build_dataset("hint", renders, subsets=["TEST_synth_img"], augment="none")
        items = [ds[i] for i in range(len(ds))]
        crops = np.stack([np.asarray(it["image"]).transpose(1, 2, 0) for it in items])
        arrays = tokens_of(net, crops, None)
        arrays["target"] = np.stack([it["target"] for it in items])
        arrays["mask"] = np.stack([it["mask"] for it in items])
        np.savez(f, **arrays)
    if f.is_file():
        sets["renders"] = dict(np.load(f))
    return sets


def head_logits(net, tokens: np.ndarray) -> np.ndarray:
    """The head's own (uncalibrated) visible logits (N, 21) for tokens (N, C, 21)."""
    import torch

    with torch.no_grad():
        t = torch.as_tensor(tokens.astype(np.float32))[..., None]
        return net.head.forward_outputs(t)["visible"].double().numpy()


def shift_table(net, renders: dict, real: dict, readable: dict | None) -> list[tuple]:
    """Per token group: (name, max and mean |shift| of the real crops' mean from the renders' over its
    channels x joints, in render stds; the change of the head's mean logit on the real crops, and on
    the readable hands, when that group alone is mapped onto the renders' per-(channel, joint) mean
    and std, each set standardised on its own statistics)."""
    r = renders["tokens"].astype(np.float32)
    mu_r, sd_r = r.mean(0), r.std(0) + 1e-6          # (C, 21)
    q = real["tokens"].astype(np.float32)
    z = np.abs(q.mean(0) - mu_r) / sd_r
    sets = [q] + ([readable["tokens"].astype(np.float32)] if readable is not None else [])
    base = [head_logits(net, x).mean() for x in sets]
    rows = []
    for name, sl in token_groups().items():
        if name == "joint identity":
            continue
        moved = []
        for x, b in zip(sets, base):
            mapped = x.copy()
            mapped[:, sl] = (x[:, sl] - x[:, sl].mean(0)) / (x[:, sl].std(0) + 1e-6) * sd_r[sl] + mu_r[sl]
            moved.append(head_logits(net, mapped).mean() - b)
        rows.append((name, float(z[sl].max()), float(z[sl].mean()), *moved))
    return rows


def _sig(x):
    return 1 / (1 + np.exp(-x))


def em_prior(logits: np.ndarray, prior: float, iterations: int = 500) -> float:
    """Label-free estimate of the visible rate of a set of crops (Saerens et al. 2002): the rate pi
    at which the head's posteriors, re-weighted from the training prior to pi, average to pi."""
    pi = prior
    lo = np.log(prior / (1 - prior))
    for _ in range(iterations):
        pi = float(np.clip(_sig(logits + np.log(pi / (1 - pi)) - lo).mean(), 1e-4, 1 - 1e-4))
    return pi


def geometry_logit(tokens: np.ndarray) -> np.ndarray:
    """The ray cast's own vote (N, 21): -8 x the larger of the capsule and palm margins (the logit of
    1 - occlusion_geometry.hidden_score), read from the tokens' geometry channels."""
    t = tokens.astype(np.float64)
    return np.clip(-8 * np.maximum(t[:, 344], t[:, 346]), -8, 8)


def flipped_geometry(tokens: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """The tokens with the geometry of the other side: each hand's depth mirrored about its mean (the
    3D hand that shows the camera its other face at the same 2D joints)."""
    import torch

    from handvis.models import occlusion_geometry as geo
    from handvis.models.joint_tokens import Z_SCALE

    lm = torch.as_tensor(landmarks, dtype=torch.float64)
    pts = torch.cat([lm[..., :2], lm[..., 2:] * Z_SCALE], -1)
    pts[..., 2] = 2 * pts[..., 2].mean(1, keepdim=True) - pts[..., 2]
    out = tokens.astype(np.float32).copy()
    out[:, 344:344 + geo.NUM_FEATURES] = geo.occlusion_features(pts).numpy().transpose(0, 2, 1)
    return out


def other_side_logits(net, readable: Path) -> np.ndarray:
    """(N, 21) the head's logits for the readable hands cropped as the other side (mirrored the
    other way), at the file's keypoints: the crop-level answer to "is the side wrong?"."""
    import torch

    from handvis import crop as C

    out = []
    for line in readable.read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        img = cv2.cvtColor(cv2.imread(str(readable.parent / r["image"])), cv2.COLOR_BGR2RGB)
        crops, (win,) = C.crop_hands(img, np.array([r["box_xyxy"]], float), np.array([r.get("side") == "left"]))
        kp = torch.as_tensor(C.image_to_crop(np.asarray(r["keypoints"], float), win)[None], dtype=torch.float32)
        with torch.no_grad():
            feats, _ = net.backbone.features_and_landmarks(C.to_tensor(crops), landmarks=kp)
        out.append(head_logits(net, feats[..., 0].numpy())[0])
    return np.stack(out)


def true_2d_tokens(net, root: Path) -> dict[str, np.ndarray]:
    """TEST_synth_img read at the renders' true 2D joints with the network's own depth (what a perfect
    2D detector would give): tokens, the head's logits, targets, mask."""
    import torch

    from handvis.data import build_dataset
    from handvis.data.base import collate

    ds = build_dataset("hint", root, subsets=["TEST_synth_img"], augment="none")
    out: dict[str, list] = {"tokens": [], "logits": [], "target": [], "mask": []}
    with torch.no_grad():
        for b in torch.utils.data.DataLoader(ds, batch_size=64, collate_fn=collate):
            feats, _ = net.backbone.features_and_landmarks(b["image"], landmarks=b["keypoints"].float())
            out["tokens"].append(feats[..., 0].numpy())
            out["logits"].append(head_logits(net, feats[..., 0].numpy()))
            out["target"].append(b["target"].numpy())
            out["mask"].append(b["mask"].numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def checks(net, sets: dict, prior: float, readable_file: Path | None = None, renders_root: Path | None = None) -> None:
    """What a post-hoc calibration can and cannot do, printed: label-free priors of the real crops,
    the one-bias calibration and a bias plus the ray cast's vote (both leave-one-hand-out on the
    readable hands), and scoring the geometry of the other side where the hand looks flipped."""
    from handvis import metrics as M
    from handvis.models.visibility_calibration import cross_validated, fit_bias

    real = sets["real"]
    z = real["logits"].mean(1).astype(np.float64)
    print(f"\nlabel-free visible rate of the real crops (EM from the renders' prior {prior:.3f}):")
    for s in ["all"] + sorted(set(real["source"].tolist())):
        sel = np.ones(len(z), bool) if s == "all" else real["source"] == s
        print(f"  {s:>18}: {em_prior(z[sel], prior):.3f} ({int(sel.sum())} hands, mean predicted {_sig(z[sel]).mean():.3f})")

    def line(name, logits, d):
        m = M.visibility_metrics(_sig(logits), d["target"], d["mask"])
        print(f"  {name:>44}: within-hand {m['within_hand_auc']:.3f}  ROC-AUC {m['roc_auc']:.3f}  AP(occ) "
              f"{m['ap_occluded']:.3f}  mAP {m['mAP']:.3f}  F1@0.5 {m['f1']:.3f}  ECE {m['ece']:.3f}")

    rd, rn = sets["readable"], sets["renders"]
    L, G, t, m = rd["logits"].mean(1).astype(np.float64), geometry_logit(rd["tokens"]), rd["target"], rd["mask"]
    print("\nreadable hands, leave-one-hand-out (each hand scored with parameters fitted on the other 30):")
    line("as trained", L, rd)
    line("one bias", cross_validated(L, t, m)[0], rd)

    def fit_geo(zz, gg, tt, mm, w_grid=np.linspace(0, 0.5, 26)):
        best = None
        for w in w_grid:
            b = fit_bias(zz + w * gg, tt, mm)
            p = np.clip(_sig(zz + w * gg + b)[mm > 0.5], 1e-9, 1 - 1e-9)
            nll = -np.sum(np.where(tt[mm > 0.5] > 0.5, np.log(p), np.log(1 - p)))
            best = (nll, w, b) if best is None or nll < best[0] else best
        return best[1], best[2]
    cv = np.empty_like(L)
    for i in range(len(L)):
        rest = np.arange(len(L)) != i
        w, b = fit_geo(L[rest], G[rest], t[rest], m[rest])
        cv[i] = L[i] + w * G[i] + b
    w, b = fit_geo(L, G, t, m)
    line(f"bias + {w:.2f} x the ray cast's vote", cv, rd)
    print(f"  renders with that vote added (w {w:.2f}; the renders' own path):")
    line("as trained", rn["logits"].mean(1), rn)
    line(f"+ {w:.2f} x the ray cast's vote", rn["logits"].mean(1) + w * geometry_logit(rn["tokens"]), rn)

    print("\nthe local features (channels 0-343) set to the renders' mean, as trained otherwise:")
    for name, d in (("readable", rd), ("renders", rn)):
        q = d["tokens"].astype(np.float32).copy()
        q[:, :344] = rn["tokens"][:, :344].astype(np.float32).mean(0)
        line(name, head_logits(net, q), d)
    if renders_root is not None:
        truth = true_2d_tokens(net, renders_root)
        print(f"  renders read at their true 2D joints (the network's own depth), with the ray cast's vote (w {w:.2f}):")
        line("as trained", truth["logits"], truth)
        line(f"+ {w:.2f} x the ray cast's vote", truth["logits"] + w * geometry_logit(truth["tokens"]), truth)

    print("\nhamer_test5's knuckles (MCP 5, 9; visible): the head's logit, and its change when one group of the "
          "hand's tokens is replaced by the renders' mean for that joint (groups that move it by 0.5 or more):")
    mu = rn["tokens"].astype(np.float32).mean(0)
    for i in [k for k, name in enumerate(rd["id"]) if str(name).startswith("hamer_test5")]:
        q = rd["tokens"][i:i + 1].astype(np.float32)
        base = head_logits(net, q)[0]
        hand = q[0, 355, 0]
        print(f"  {rd['id'][i]}: logits MCP5 {base[5]:+.1f}, MCP9 {base[9]:+.1f}; handedness {hand:.2f}, palm facing "
              f"{q[0, 349, 0]:+.2f} (> 0: the back towards the camera)")
        for name, sl in token_groups().items():
            moved = q.copy()
            moved[:, sl] = mu[None, sl]
            d = head_logits(net, moved)[0] - base
            if name != "joint identity" and max(abs(d[5]), abs(d[9])) >= 0.5:
                print(f"    {name:>34}: MCP5 {d[5]:+.1f}, MCP9 {d[9]:+.1f}")

    print("\nthe geometry of the other side, where MediaPipe's handedness on the (mirrored) crop says 'left':")
    for name, d in (("readable", rd), ("renders", rn)):
        hand = d["tokens"][:, 355, 0].astype(np.float64)
        flipped = head_logits(net, flipped_geometry(d["tokens"], d["landmarks"]))
        own = head_logits(net, d["tokens"])
        print(f"  {name}: {int((hand < 0.5).sum())} of {len(hand)} hands look flipped")
        line("as is", own, d)
        line("other side's geometry where they look flipped", np.where((hand < 0.5)[:, None], flipped, own), d)
        if name == "readable" and readable_file is not None and readable_file.is_file():
            other = other_side_logits(net, readable_file)
            line("cropped as the other side where they look flipped", np.where((hand < 0.5)[:, None], other, own), d)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--renders", type=Path, help="a `handvis synth` folder with TEST_synth_img")
    ap.add_argument("--shared", type=Path, default=DEFAULT_SHARED)
    ap.add_argument("--cache", type=Path, default=HERE.parent / ".cache" / "tokens")
    ap.add_argument("--every", type=int, default=5, help="every n-th video frame")
    ap.add_argument("--model", default="lite")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--checks", action="store_true", help="also: label-free priors, a bias with and without "
                                                          "the ray cast's vote (leave-one-hand-out), flipped sides")
    args = ap.parse_args(argv)
    import torch

    import handvis

    torch.set_num_threads(args.threads)
    t0 = time.time()
    net = handvis.load_model(args.model)
    sets = collect(net, args.shared, args.renders, args.cache, args.every)
    if "renders" not in sets:
        print("no renders: pass --renders (a `handvis synth` folder)", file=sys.stderr)
        return 2
    real = sets["real"]
    sources = sorted(set(real["source"].tolist()))
    print(f"renders: {len(sets['renders']['tokens'])} hands; real crops: {len(real['tokens'])} hands "
          + ", ".join(f"{s} {int((real['source'] == s).sum())}" for s in sources))
    for name, arr in (("renders", sets["renders"]), ("real (unlabelled)", real), ("readable (labelled)",
                                                                                   sets.get("readable"))):
        if arr is None:
            continue
        p = _sig(arr["logits"].mean(1))
        extra = ""
        if "target" in arr:
            m = arr["mask"] > 0.5
            extra = f", labelled visible rate {arr['target'][m].mean():.3f}"
        print(f"{name:>22}: mean predicted visible {p.mean():.3f} (the head's own logits){extra}")
    print("MediaPipe's hand flag, median: " + ", ".join(
        f"{n} {np.median(a['tokens'][:, 354, 0].astype(np.float64)):.2f}" for n, a in
        (("renders", sets["renders"]), ("real crops", real), ("readable", sets.get("readable"))) if a is not None))
    rows = shift_table(net, sets["renders"], real, sets.get("readable"))
    print(f"\n{'group mapped onto the renders':>36}  {'max |shift|':>11}  {'mean |shift|':>12}  "
          f"{'d logit real':>12}  {'d logit readable':>16}")
    for name, zmax, zmean, *moved in rows:
        print(f"{name:>36}  {zmax:11.2f}  {zmean:12.2f}  " + "  ".join(f"{v:+12.2f}" for v in moved))
    if args.checks and "readable" in sets:
        rn = sets["renders"]
        checks(net, sets, float(rn["target"][rn["mask"] > 0.5].mean()),
               args.shared / "real-hands" / "readable.jsonl", args.renders)
    print(f"\n{time.time() - t0:.0f} s, torch threads {args.threads}, load {os.getloadavg()[0]:.1f}, "
          f"cpu {torch.backends.cpu.get_cpu_capability()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
