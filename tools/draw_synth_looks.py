"""Draw the same rendered scenes in the three looks, plain above photo above small, for the README.

    python tools/draw_synth_looks.py [--seeds 0,1,2,3] [--out docs/images/synth_looks.jpg]

With one seed every look draws the same hand, pose, camera, light and background (the photo
look's own draws come after), so each column differs only by what ``handvis.synth.photo`` adds.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from handvis.io.atomic import write_bytes
from handvis.synth.samples import render_hand_sample


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0,1,2,3")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--out", type=Path, default=Path("docs/images/synth_looks.jpg"))
    args = ap.parse_args(argv)
    rows = {"plain": [], "photo": [], "small": []}
    for seed in (int(s) for s in args.seeds.split(",")):
        for look in rows:
            rows[look].append(render_hand_sample(np.random.default_rng(seed), size=args.size, look=look).image)
    grid = np.vstack([np.hstack(images) for images in rows.values()])
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(grid, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88])
    write_bytes(args.out, buf.tobytes())
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
