"""Speed of the procedural hand renderer, and the label statistics of its samples.

Prints images/s on one core for whole random samples (scene sampling + render + labels)
and for the rasteriser alone, against the baseline of the same rasteriser without
per-primitive pixel-window culling (every primitive ray cast over the full image), at two
resolutions. Then the fraction of each visibility label over --stats samples.

    python benchmarks/synthetic.py [--n 40] [--stats 1000]
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

import handvis.synth.hand_model as hm
from handvis.synth.appearance import random_skin
from handvis.synth.labels import LABELS
from handvis.synth.render import rasterize
from handvis.synth.samples import pinhole, render_hand_sample, sample_multiview
from handvis.synth.scenes import hand_scene, place_hand


def _scenes(n: int, size: int):
    """Fixed random hand scenes (camera = world) to time the rasteriser on."""
    out = []
    for i in range(n):
        rng = np.random.default_rng([99, i])
        pose = hm.sample_pose(rng)
        skel = hm.forward_kinematics(pose, bool(i % 2))
        f = size * 1.3
        cam = pinhole(f, size, size)
        R, T = place_hand(rng, skel, f, size, size, 0.6, np.array([size / 2, size / 2]))
        out.append((hand_scene(skel, R, T, random_skin(rng), 0, True), cam))
    return out


def _rate(fn, n: int) -> tuple[float, float]:
    """(images per CPU second of this process, images per wall second): CPU time is the
    per-core figure and does not depend on what else shares the machine."""
    fn(0)
    c, t = time.process_time(), time.perf_counter()
    for i in range(n):
        fn(i)
    return n / (time.process_time() - c), n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="images per timing")
    ap.add_argument("--stats", type=int, default=1000, help="samples for the label statistics (0 = skip)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"{'what':46s} {'size':>7s} {'img/CPU-s':>10s} {'img/wall-s':>11s}")
    for size in (128, 256):
        scenes = _scenes(args.n, size)
        naive = _rate(lambda i: rasterize(*scenes[i % len(scenes)], cull=False), max(4, args.n // 4))
        culled = _rate(lambda i: rasterize(*scenes[i % len(scenes)], cull=True), args.n)
        full = _rate(lambda i: render_hand_sample(np.random.default_rng([7, i]), size=size), args.n)
        for name, r in (("rasterise, full image per primitive (baseline)", naive),
                        ("rasterise, pixel-window culled", culled),
                        ("render_hand_sample (scene+render+labels)", full)):
            print(f"{name:46s} {size:7d} {r[0]:10.1f} {r[1]:11.1f}")
    mv = _rate(lambda i: sample_multiview(np.random.default_rng([8, i]), 4, 320, 240), max(4, args.n // 4))
    print(f"{'sample_multiview, 4 views (views/s)':46s} {'320x240':>7s} {4 * mv[0]:10.1f} {4 * mv[1]:11.1f}")

    if args.stats:
        counts = np.zeros(len(LABELS))
        for i in range(args.stats):
            s = render_hand_sample(np.random.default_rng([11, i]), size=256)
            counts += [(s.labels == lab).sum() for lab in LABELS]
        frac = counts / counts.sum()
        print(f"\nlabel fractions over {args.stats} samples x 21 joints (256 px):")
        for lab, f in zip(LABELS, frac):
            print(f"  {lab:16s} {f:6.3f}")


if __name__ == "__main__":
    main()
