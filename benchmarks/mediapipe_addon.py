"""Time per frame: MediaPipe Hands alone vs MediaPipe + handvis's visibility add-on (CPU).

Frames are rendered synthetic hands (handvis.synth) composited into 640x480
frames, kept only where MediaPipe (complexity 1) finds exactly the wanted number of hands,
so both sides of the comparison see the same frames and the same hands in the same run.

Rows, per frame (median over frames x repeats, ms):
  mediapipe        mp.solutions.hands ...process() (static_image_mode=True: palm detector +
                   landmark network every frame; "video": static_image_mode=False, tracking)
  add-on           MediaPipeVisibility(model)(frame, results): crop + one batched forward
  one-pass         OnePassTracker.predict: handvis crop + ported landmark network giving
                   landmarks AND visibility in one forward (replaces MediaPipe on tracked frames)
with the add-on's torch forward at 1 thread (its default, num_threads=1) and at torch's
default thread count (num_threads=None).  MediaPipe keeps its own threads in both.

    python benchmarks/mediapipe_addon.py [--frames 6] [--repeats 5] [--model synth]
"""
from __future__ import annotations

import argparse
import time
import warnings

import cv2
import numpy as np
import torch

warnings.filterwarnings("ignore", message="SymbolDatabase.GetPrototype")


def load_net(name: str):
    import handvis

    try:
        return handvis.load_model(name), name
    except Exception as exc:  # the embedded model may not be built yet: same architecture, random head
        print(f"# load_model({name!r}) failed ({exc}); using mediapipe_hand + random presence head")
        return handvis.build_model(handvis.ModelConfig(backbone="mediapipe_hand", presence=True)).eval(), \
            "mediapipe_hand (random head)"


def make_frames(n_hands: int, count: int, hands_static, seed: int = 0, max_tries: int = 200):
    """``count`` 640x480 frames with ``n_hands`` rendered hands that MediaPipe detects."""
    from handvis.synth.samples import render_hand_sample

    rng = np.random.default_rng(seed + n_hands)
    frames, tries = [], 0
    while len(frames) < count and tries < max_tries:
        tries += 1
        frame = np.full((480, 640, 3), 0, np.uint8)
        frame[:] = rng.integers(60, 200, 3, dtype=np.uint8)
        side = 300 if n_hands == 1 else 290
        slots = [(90, 170)] if n_hands == 1 else [(90, 20), (90, 330)]
        for y, x in slots:
            s = render_hand_sample(rng, size=256, occluders=False)
            frame[y:y + side, x:x + side] = cv2.resize(s.image, (side, side), interpolation=cv2.INTER_LINEAR)
        res = hands_static.process(frame)
        if res.multi_hand_landmarks and len(res.multi_hand_landmarks) == n_hands:
            frames.append(frame)
    return frames


def timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6, help="frames per hand count")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--model", default="synth")
    args = ap.parse_args()

    import mediapipe as mp

    from handvis.integrations.mediapipe import MediaPipeVisibility, OnePassTracker

    net, model_name = load_net(args.model)
    static = mp.solutions.hands.Hands(static_image_mode=True, max_num_hands=2, model_complexity=1,
                                      min_detection_confidence=0.3)
    default_threads = torch.get_num_threads()
    print(f"# mediapipe {mp.__version__}, torch {torch.__version__}, model {model_name}, "
          f"torch default threads {default_threads}")
    settings = [(1, 1), (None, default_threads)]  # (num_threads argument, threads it runs with)
    addons = {n: MediaPipeVisibility(net, num_threads=n) for n, _ in settings}
    one_pass = {n: OnePassTracker(net, num_threads=n) for n, _ in settings}

    rows = []
    for n_hands in (1, 2):
        frames = make_frames(n_hands, args.frames, static)
        if not frames:
            print(f"# no frames with {n_hands} detected hands")
            continue
        video = mp.solutions.hands.Hands(static_image_mode=False, max_num_hands=2, model_complexity=1,
                                         min_detection_confidence=0.3)
        for f in frames:  # warm up both MediaPipe graphs and the torch kernels
            res = static.process(f)
            for a in addons.values():
                a(f, res)
            video.process(f)
        times = {k: [] for k in ("mp", "video", *(f"add{n}" for n, _ in settings), *(f"one{n}" for n, _ in settings))}
        for f in frames:
            for _ in range(args.repeats):  # the same frame in a row: MediaPipe's video mode tracks it
                res, ms = timed(static.process, f)
                times["mp"].append(ms)
                _, ms = timed(video.process, f)
                times["video"].append(ms)
                for n, _ in settings:
                    _, ms = timed(addons[n], f, res)
                    times[f"add{n}"].append(ms)
                hands = addons[1](f, res, return_hands=True)[1]
                for n, _ in settings:
                    _, ms = timed(one_pass[n].predict, f, [h.box for h in hands], [h.is_right for h in hands])
                    times[f"one{n}"].append(ms)
        med = {k: float(np.median(v)) for k, v in times.items()}
        for n, threads in settings:
            rows.append((n_hands, len(frames), threads,
                         dict(mp=med["mp"], video=med["video"], add=med[f"add{n}"], one=med[f"one{n}"])))
        video.close()

    print()
    print("| hands | frames | add-on torch threads | MediaPipe static ms | MediaPipe video ms | add-on ms "
          "| add-on / static | add-on / video | MP static + add-on ms | one-pass ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n_hands, n_frames, threads, m in rows:
        print(f"| {n_hands} | {n_frames} | {threads} | {m['mp']:.1f} | {m['video']:.1f} | {m['add']:.1f} "
              f"| {m['add'] / m['mp']:.2f} | {m['add'] / m['video']:.2f} | {m['mp'] + m['add']:.1f} "
              f"| {m['one']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
