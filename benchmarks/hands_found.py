"""How many of the hands a person sees does the `body` detector find, and how many false hands does it give?

    python benchmarks/hands_found.py [--shared ../shared/data] [--looks masked masked,flipped]
                                     [--footage-frames 10] [--presence] [--threads 1]

Rows: the detector without a second look (the baseline: `body` as it was), then one row per
``--looks`` (the passes of ``handvis.detectors.second_look``; "masked" is the default of `body`
on still images). Each design runs on each image in turn, in one process, so the times compare.

1. ``real-hands/images/readable`` (24 photos: hand-object and hand-hand contact from HaMeR's and
   WiLoR-mini's demos, gesture photos) against ``tests/data/hands_seen.json``: the hands a person
   sees there, counted by eye, with rough boxes. found / seen, and false (a detection matched to
   no seen hand at IoU >= 0.3 and not on a place marked unsure; a second detection of one hand is
   false too): ``handvis.evaluation.hands_found.count_found``. Per image and in total.
2. The other real photos (COCO-WholeBody val, CMU Panoptic, FreiHAND: ``real-hands/hands.jsonl``,
   one row per distinct image) against their labelled hands (COCO's 1000 and 38829 have more,
   tiny, unlabelled ones). Totals only, and the detections that match no labelled hand, listed to
   be looked at by eye (when this was written there was one, in every design: a forearm next to a
   labelled hand in COCO 18380).
3. With ``--footage-frames N``: the first N frames of each pose2sim-demo camera (1080x1920, one
   person) as still images: detections whose wrist is more than 60 px from both body wrists of
   MediaPipe Pose are off the person's wrists (there, feet and knees: false hands).
4. With ``--presence``: the hand-presence score (``second_look.HandPresence``) of every hand that
   `body` with both passes and no presence threshold gives on the photos of 1 and 2, grouped by
   where it came from (first pass / second look) and whether it lies on a seen (labelled) hand:
   the evidence for ``second_look.MIN_PRESENCE``.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SEEN = HERE.parent / "tests" / "data" / "hands_seen.json"
AT_WRIST_PX = 60.0


def read_rgb(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path))
    if image is None:
        raise SystemExit(f"{path}: cannot read the image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def other_images(shared: Path) -> list[tuple[str, np.ndarray]]:
    """(image path relative to real-hands/, labelled boxes), one per distinct image: Panoptic's
    _l/_r files are one frame, labelled one hand each."""
    import hashlib

    root = shared / "real-hands"
    by_image: dict[str, list] = {}
    for line in (root / "hands.jsonl").read_text().splitlines():
        d = json.loads(line)
        by_image.setdefault(d["image"], []).append(d["box_xyxy"])
    by_content: dict[str, list[str]] = {}
    for name in by_image:
        by_content.setdefault(hashlib.md5((root / name).read_bytes()).hexdigest(), []).append(name)
    out = []
    for names in by_content.values():
        name = sorted(names)[0]
        out.append((name, np.asarray([b for n in names for b in by_image[n]], float).reshape(-1, 4)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", type=Path, default=HERE.parent.parent / "shared" / "data")
    ap.add_argument("--looks", nargs="*", default=["masked", "masked,flipped"],
                    help="second-look designs to compare with the baseline, each a comma-separated list of passes")
    ap.add_argument("--footage-frames", type=int, default=0, help="pose2sim-demo frames per camera (0: skip)")
    ap.add_argument("--presence", action="store_true", help="print the presence scores behind min_presence")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from handvis.detectors import BodyGuidedHandsDetector
    from handvis.evaluation.hands_found import count_found, load_hands_seen

    print(f"CPU capability {torch.backends.cpu.get_cpu_capability()}, torch threads {args.threads}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load average at start "
          f"{tuple(round(v, 2) for v in os.getloadavg())}", flush=True)
    designs = {"baseline (no second look)": ()}
    designs.update({f"second look: {spec}": tuple(spec.split(",")) for spec in args.looks})
    dets = {name: BodyGuidedHandsDetector(second_look=looks) for name, looks in designs.items()}

    def run(image):
        out = {}
        for name, det in dets.items():
            t0 = time.perf_counter()
            hands = det(image)
            out[name] = ([h.box for h in hands], time.perf_counter() - t0)
        return out

    # 1. readable
    seen = load_hands_seen(SEEN)
    folder = args.shared / "real-hands" / "images" / "readable"
    totals = {name: None for name in designs}
    secs = {name: [] for name in designs}
    print(f"\n## {folder} against {SEEN.name} (found / seen, false)\n")
    print("| image | seen | " + " | ".join(designs) + " |")
    print("|---|---|" + "---|" * len(designs))
    for image_name, (boxes, unsure) in seen.items():
        res = run(read_rgb(folder / image_name))
        cells = []
        for name, (found, sec) in res.items():
            c = count_found(found, boxes, unsure)
            totals[name] = c if totals[name] is None else totals[name] + c
            secs[name].append(sec)
            cells.append(f"{c.found} / {c.seen}, {c.false}" + (f" (+{c.unsure} unsure)" if c.unsure else ""))
        print(f"| {image_name} | {len(boxes)} | " + " | ".join(cells) + " |")
    print("| **total** | " + f"{totals[next(iter(designs))].seen} | " + " | ".join(
        f"**{t.found} / {t.seen} ({100 * t.found / t.seen:.0f} %), {t.false}**" for t in totals.values()) + " |")
    print("| ms per image, median (mean) | | " + " | ".join(
        f"{1000 * np.median(s):.0f} ({1000 * np.mean(s):.0f})" for s in secs.values()) + " |")
    print(f"\nload average after part 1: {tuple(round(v, 2) for v in os.getloadavg())}")

    # 2. other real photos
    print("\n## other real photos (COCO-WholeBody val, CMU Panoptic, FreiHAND), one row per distinct image\n")
    tot2 = {name: None for name in designs}
    secs2 = {name: [] for name in designs}
    unmatched = {name: [] for name in designs}
    others = other_images(args.shared)
    for image_name, boxes in others:
        res = run(read_rgb(args.shared / "real-hands" / image_name))
        for name, (found, sec) in res.items():
            c = count_found(found, boxes)
            tot2[name] = c if tot2[name] is None else tot2[name] + c
            secs2[name].append(sec)
            unmatched[name] += [f"{image_name} {np.round(found[i]).astype(int).tolist()}" for i in c.false_idx]
    print(f"{len(others)} images\n\n| design | found / labelled | unmatched | ms per image, median (mean) |\n|---|---|---|---|")
    for name, t in tot2.items():
        print(f"| {name} | {t.found} / {t.seen} | {t.false} | {1000 * np.median(secs2[name]):.0f} "
              f"({1000 * np.mean(secs2[name]):.0f}) |")
    for name, items in unmatched.items():
        print(f"  unmatched, {name}: {items or 'none'}")

    # 3. footage
    if args.footage_frames > 0:
        footage(args.shared / "pose2sim-demo", args.footage_frames, dets)
    for det in dets.values():
        det.close()
    # 4. presence scores
    if args.presence:
        photos = [(folder / n, b, u) for n, (b, u) in seen.items()]
        photos += [(args.shared / "real-hands" / n, b, np.zeros((0, 4))) for n, b in others]
        presence_table(photos)
    print(f"\nload average at the end: {tuple(round(v, 2) for v in os.getloadavg())}")


def presence_table(photos: list[tuple[Path, np.ndarray, np.ndarray]]) -> None:
    from handvis.detectors import BodyGuidedHandsDetector
    from handvis.detectors.second_look import HandPresence
    from handvis.evaluation.hands_found import count_found

    det = BodyGuidedHandsDetector(second_look=("masked", "flipped"), min_presence=0.0)
    presence = HandPresence()
    groups: dict[str, list[float]] = {}
    for path, boxes, unsure in photos:
        image = read_rgb(path)
        hands = det(image)
        scores = presence(image, [h.keypoints for h in hands])
        c = count_found([h.box for h in hands], boxes, unsure)
        on_seen = {i for i, _ in c.matched}
        for i, (h, p) in enumerate(zip(hands, scores)):
            where = "on a seen hand" if i in on_seen else "false" if i in c.false_idx else "on an unsure place"
            groups.setdefault(f"{'second look' if h.extra['second_look'] else 'first pass'}, {where}", []).append(p)
    det.close()
    print(f"\n## hand-presence scores, {len(photos)} photos (body, both passes, no presence threshold)\n")
    for name, values in sorted(groups.items()):
        print(f"- {name} ({len(values)}): {np.round(np.sort(values), 2).tolist()}")


def footage(folder: Path, frames: int, dets: dict) -> None:
    from handvis.detectors.body_guided import BODY_WRIST
    from handvis.inference.video import read_frames

    videos = sorted(folder.glob("cam*.mp4"))
    if not videos:
        print(f"\n{folder}: no cam*.mp4; footage skipped")
        return
    counts = {name: [0, 0] for name in dets}   # hands, off the wrists
    n = 0
    for video in videos:
        for _, frame in read_frames(video, max_frames=frames):
            n += 1
            for name, det in dets.items():
                hands = det(frame)
                wrists = det.body[[BODY_WRIST["left"], BODY_WRIST["right"]]]
                wrists = wrists[np.isfinite(wrists).all(1)]
                counts[name][0] += len(hands)
                counts[name][1] += sum(not len(wrists) or np.linalg.norm(wrists - h.keypoints[0], axis=1).min()
                                       > AT_WRIST_PX for h in hands)
    print(f"\n## pose2sim-demo, {n} frames as still images ({len(videos)} cameras)\n")
    print("| design | hands | off the body's wrists |\n|---|---|---|")
    for name, (k, off) in counts.items():
        print(f"| {name} | {k} | {off} |")


if __name__ == "__main__":
    main()
