"""Which detection in which view is which hand: association across views by geometry.

Per frame, every pair of hand candidates from two different views is triangulated (21 joints,
visibility-weighted DLT) and scored by its reprojection error: two detections of the same
hand agree on all 21 joints, two different hands do not (a left/right label is never used
for this). A consistent pair seeds a hypothesis, which takes from every other view the
candidate that reprojects best (if below a threshold); the hypothesis is re-triangulated and
a member that still disagrees (the other hand, a false detection) is dropped.

Hypotheses are then given to the person's hands: the body's 3D wrists (MediaPipe Pose,
side-corrected, :mod:`handvis.capture.body`) anchor "left" and "right"; where there is no body,
the hand's own 3D position in the previous frame does; where there is neither, MediaPipe's
handedness, read as how the hand looks in each (unmirrored) view, votes. The best pair of
disjoint hypotheses (one per side) is kept.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from handvis.triangulation.dlt import triangulate
from handvis.triangulation.errors_stats import project_points

__all__ = ["Association", "associate", "SIDES"]

SIDES = ("left", "right")


@dataclass
class Association:
    """members (F, 2, V) candidate index of each view for the left (0) and right (1) hand, -1 =
    not used; pair_cost (F, 2) median reprojection error (px) of the chosen hypothesis; how
    (F, 2) what decided the side: 0 none, 1 body wrist, 2 previous frame, 3 handedness votes;
    dropped (F, V) candidates that were in a seed's reach but dropped as inconsistent."""

    members: np.ndarray
    pair_cost: np.ndarray
    how: np.ndarray
    dropped: np.ndarray


def _median_err(X: np.ndarray, P: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """X (..., 21, 3), pts (..., V, 21, 2) -> (..., V) median over joints of the reprojection error."""
    err = np.linalg.norm(project_points(X, P) - pts, axis=-1)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmedian(err, axis=-1)


def associate(cands: np.ndarray, vis: np.ndarray, looks_right: np.ndarray, projections: np.ndarray, *,
              body_wrists: np.ndarray | None = None, scale: float = float("nan"), pair_px: float = 20.0,
              add_px: float = 25.0, gate: float = 1.5) -> Association:
    """Associate hand candidates across views, frame by frame.

    cands (F, V, K, 21, 2) undistorted px (NaN rows = no candidate); vis (F, V, K, 21) visibility;
    looks_right (F, V, K) MediaPipe's side as seen in the image; projections (V, 3, 4);
    body_wrists (F, 2, 3) the body's left and right wrists in 3D (NaN where unknown); scale the
    body's forearm length (units of the calibration): a hypothesis whose wrist is more than
    ``gate * scale`` from the body wrist of a side cannot be that hand. pair_px / add_px:
    thresholds (median over joints, px) to seed with a pair and to add a view.
    """
    F, V, K = cands.shape[:3]
    P = np.asarray(projections, float)
    present = np.all(np.isfinite(cands[..., 0, :]), axis=-1)                 # (F, V, K)
    w = np.clip(vis, 0.05, 1.0) * present[..., None]
    pairs = [(a, i, b, j) for a, b in combinations(range(V), 2) for i in range(K) for j in range(K)]
    Q = len(pairs)
    pa, pi, pb, pj = (np.array(x) for x in zip(*pairs))
    # 1. every pair of candidates: triangulate from its two views
    pts = np.full((F, Q, V, 21, 2), np.nan)
    wq = np.zeros((F, Q, V, 21))
    q = np.arange(Q)
    pts[:, q, pa] = cands[:, pa, pi]
    pts[:, q, pb] = cands[:, pb, pj]
    wq[:, q, pa] = w[:, pa, pi]
    wq[:, q, pb] = w[:, pb, pj]
    ok_pair = present[:, pa, pi] & present[:, pb, pj]                         # (F, Q)
    X = triangulate(pts, P, wq, min_views=2, min_angle_deg=0.0, max_sv_ratio=np.inf).points_3d  # (F, Q, 21, 3)
    err2 = _median_err(X, P, pts)                                             # (F, Q, V)
    seed_cost = np.maximum(err2[:, q, pa], err2[:, q, pb])
    seed_ok = ok_pair & (seed_cost < pair_px)
    # 2. extend each seed with the best-fitting candidate of every other view
    proj = project_points(X, P)                                               # (F, Q, V, 21, 2)
    d = np.linalg.norm(proj[:, :, :, None] - cands[:, None], axis=-1)         # (F, Q, V, K, 21)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            dk = np.nanmedian(d, axis=-1)                                     # (F, Q, V, K)
    dk = np.where(np.isfinite(dk), dk, np.inf)
    best_k = np.argmin(dk, axis=-1)                                           # (F, Q, V)
    best_d = np.take_along_axis(dk, best_k[..., None], -1)[..., 0]
    members = np.where(best_d < add_px, best_k, -1)
    members[:, q, pa] = pi
    members[:, q, pb] = pj
    members[~seed_ok] = -1
    # 3. re-triangulate each hypothesis with all its members; drop members that disagree
    f_idx = np.arange(F)[:, None, None]
    v_idx = np.arange(V)[None, None, :]
    mk = np.maximum(members, 0)
    hp = np.where((members >= 0)[..., None, None], cands[f_idx, v_idx, mk], np.nan)   # (F, Q, V, 21, 2)
    hw = np.where((members >= 0)[..., None], w[f_idx, v_idx, mk], 0.0)
    Xh = triangulate(hp, P, hw, min_views=2, min_angle_deg=0.0, max_sv_ratio=np.inf).points_3d
    eh = _median_err(Xh, P, hp)                                               # (F, Q, V)
    bad = (members >= 0) & ~(eh < add_px)
    dropped_any = bad.any(1)
    members = np.where(bad, -1, members)
    n_views = (members >= 0).sum(-1)
    alive = seed_ok & (n_views >= 2)
    hp = np.where((members >= 0)[..., None, None], cands[f_idx, v_idx, np.maximum(members, 0)], np.nan)
    hw = np.where((members >= 0)[..., None], w[f_idx, v_idx, np.maximum(members, 0)], 0.0)
    Xh = triangulate(hp, P, hw, min_views=2, min_angle_deg=0.0, max_sv_ratio=np.inf).points_3d
    eh = _median_err(Xh, P, hp)
    n_err = ((members >= 0) & np.isfinite(eh)).sum(-1)
    sum_err = np.where((members >= 0) & np.isfinite(eh), eh, 0.0).sum(-1)
    cost = np.where(alive & (n_err > 0), sum_err / np.maximum(n_err, 1), np.inf)
    wrist = Xh[:, :, 0]                                                       # (F, Q, 3)
    votes = np.where(members >= 0, np.where(looks_right[f_idx, v_idx, np.maximum(members, 0)], 1, -1), 0).sum(-1)

    out = np.full((F, 2, V), -1)
    out_cost = np.full((F, 2), np.nan)
    how = np.zeros((F, 2), int)
    prev = np.full((2, 3), np.nan)
    lim = gate * scale if np.isfinite(scale) else np.inf
    for f in range(F):
        hyps = np.flatnonzero(alive[f])
        if len(hyps) == 0:
            prev[:] = np.nan
            continue
        # rank: more views first, then lower error; keep the top few per frame
        order = hyps[np.lexsort((cost[f, hyps], -n_views[f, hyps]))][:24]
        score = n_views[f, order] * 1000.0 - cost[f, order]
        anchors = np.full((2, 3), np.nan)
        src = np.zeros(2, int)
        if body_wrists is not None:
            anchors = body_wrists[f].copy()
            src[np.all(np.isfinite(anchors), -1)] = 1
        for s in range(2):
            if src[s] == 0 and np.all(np.isfinite(prev[s])):
                anchors[s], src[s] = prev[s], 2
        dist = np.linalg.norm(wrist[f, order][:, None] - anchors[None], axis=-1)   # (H, 2)
        allowed = np.where(np.isfinite(dist), dist < lim, False)
        for s in range(2):
            if src[s] == 0:  # no anchor: handedness votes (+ = looks right = the person's right hand)
                allowed[:, s] = (votes[f, order] > 0) == (s == 1)
        best, best_val = (None, None), -np.inf
        for a in range(len(order) + 1):          # a == len(order): no left hand
            for b in range(len(order) + 1):
                if a < len(order) and not allowed[a, 0]:
                    continue
                if b < len(order) and not allowed[b, 1]:
                    continue
                if a < len(order) and b < len(order):
                    ma, mb = members[f, order[a]], members[f, order[b]]
                    if a == b or np.any((ma >= 0) & (ma == mb)):
                        continue
                val = (score[a] if a < len(order) else 0.0) + (score[b] if b < len(order) else 0.0)
                # tie-break on closeness to the anchors
                val -= 1e-3 * ((dist[a, 0] if a < len(order) and np.isfinite(dist[a, 0]) else 0.0)
                               + (dist[b, 1] if b < len(order) and np.isfinite(dist[b, 1]) else 0.0)) / max(
                    lim if np.isfinite(lim) else 1.0, 1e-9)
                if val > best_val:
                    best, best_val = (a, b), val
        for s, h in enumerate(best):
            if h is not None and h < len(order):
                out[f, s] = members[f, order[h]]
                out_cost[f, s] = cost[f, order[h]]
                how[f, s] = src[s] if src[s] else 3
                prev[s] = wrist[f, order[h]]
            else:
                prev[s] = np.nan
    return Association(members=out, pair_cost=out_cost, how=how, dropped=dropped_any)
