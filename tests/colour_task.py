"""A small learnable visibility task in the real HInt layout, for training tests.

Joint j is 'visible' iff a square of its group's colour (wrist, or its finger) is inside the
hand box. The published head pools over space without position terms, so a learnable task
must tie labels to *what* is in the crop (a colour), not *where*: position has to come from
the backbone, and the random test backbone has none to give.
"""
import json
from pathlib import Path

import cv2
import numpy as np

GROUP = np.array([0] + [1 + (j - 1) // 4 for j in range(1, 21)])   # wrist, then 4 joints per finger
CELLS = [(r, c) for r in range(3) for c in range(2)]
COLOURS = [(255, 40, 40), (40, 255, 40), (40, 40, 255), (255, 255, 40), (255, 40, 255), (40, 255, 255)]


def write_task(root: Path, subset: str, n: int, seed: int, *, list_every: int = 0) -> None:
    """``n`` image/JSON pairs in ``root/subset``; every ``list_every``-th JSON is a one-element list."""
    rng = np.random.default_rng(seed)
    folder = Path(root) / subset
    folder.mkdir(parents=True)
    for i in range(n):
        img = rng.integers(0, 60, (128, 128, 3), dtype=np.uint8)
        x0, y0, x1, y1 = 34, 14, 94, 114       # 60 x 100 box
        on = rng.random(len(CELLS)) < 0.5
        for g, (r, c) in enumerate(CELLS):
            if on[g]:
                cx, cy = x0 + 15 + 30 * c, y0 + 17 + 33 * r
                img[cy - 12:cy + 12, cx - 10:cx + 10] = COLOURS[g]
        side = "r" if i % 2 == 0 else "l"
        if side == "l":  # the crop mirrors left hands; mirror the picture so labels keep their cells
            img = np.ascontiguousarray(img[:, ::-1])
            x0, x1 = 128 - x1, 128 - x0
        base = f"{i:04d}_{side}"
        cv2.imwrite(str(folder / f"{base}.jpg"), img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        ann = {"keypoints": [[0.0, 0.0]] * 21, "bbox": [x0, y0, x1, y1],
               "occlusion": [int(not v) for v in on[GROUP]], "existence": [1] * 21}
        as_list = list_every and i % list_every == 0
        (folder / f"{base}.json").write_text(json.dumps([ann] if as_list else ann))
