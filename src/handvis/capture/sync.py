"""Integer frame offsets between views, from the reprojection error of detected keypoints.

Convention: ``offsets[v] = o`` means frame ``k`` of the capture is frame ``k + o`` of view v;
offsets are >= 0 with at least one 0. For pose2sim-demo the answer is (0, 0, 4, 0).

``estimate_offsets`` tries every shift of each view against a reference view (pairwise,
then one round of all-view refinement): for a shift, the keypoints of the overlapping frames
are triangulated (weighted DLT) and the cost is the median reprojection error. With the
right shift the views see the same instant, so the error drops sharply.
``estimate_offsets_hands`` does the same with hand candidates, whose identity across views is
not known yet: per frame, the pair of candidates (one per view) that triangulates best is
taken. Hands move faster and their keypoints are sharper than the body's, so their minimum
is much clearer (body landmarks of pose2sim-demo: 15 px at every shift within 1-2 frames).
Where a view's minimum is still unclear (clarity < 1.5), ``handvis.capture.run`` tries the
offsets around it with the whole reconstruction and keeps the one with the lowest
leave-one-view-out error (on pose2sim-demo: cam03, 2 -> 4). ``clarity`` is the
second-lowest cost away from the best (more than one frame off) divided by the best: 1 means
no preference, the demo's views give 2-5.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handvis.errors import ConfigError
from handvis.triangulation.dlt import triangulate
from handvis.triangulation.errors_stats import project_points

__all__ = ["SyncResult", "estimate_offsets", "estimate_offsets_hands", "parse_offsets", "clearly_better",
           "loo_costs", "refine_by_leaving_out", "check_pair_shift"]


@dataclass
class SyncResult:
    """offsets (V,) >= 0; shifts (S,) the relative shifts tried; costs (V, S) median reprojection
    error (px) of each view at each shift relative to the reference (NaN: too little overlap);
    clarity (V,) second-best / best cost (inf for the reference view); reference the view index."""

    offsets: np.ndarray
    shifts: np.ndarray
    costs: np.ndarray
    clarity: np.ndarray
    reference: int

    def describe(self, names: list[str] | None = None) -> str:
        names = names or [f"view{v}" for v in range(len(self.offsets))]
        parts = []
        for v, name in enumerate(names):
            if v == self.reference:
                parts.append(f"{name} {self.offsets[v]} (reference)")
            elif np.isfinite(self.clarity[v]):
                parts.append(f"{name} {self.offsets[v]} (next best shift {self.clarity[v]:.1f}x the cost)")
            else:  # no other shift could be scored (too few frames or bodies)
                parts.append(f"{name} {self.offsets[v]} (the only shift that could be scored)")
        return "offsets: " + ", ".join(parts)


def parse_offsets(text: str, num_views: int) -> np.ndarray | None:
    """'auto' -> None; '0,0,4,0' -> array; anything else -> ConfigError naming --offsets."""
    if text.strip().lower() == "auto":
        return None
    try:
        values = [int(x) for x in text.replace(" ", "").split(",") if x != ""]
    except ValueError:
        raise ConfigError(f"expected 'auto' or {num_views} comma-separated integers, got {text!r}",
                          field="--offsets") from None
    if len(values) != num_views:
        raise ConfigError(f"{len(values)} offsets for {num_views} videos", field="--offsets")
    arr = np.array(values)
    return arr - arr.min()


def _aligned_errors(points: list[np.ndarray], weights: list[np.ndarray], P: np.ndarray, shifts: np.ndarray
                    ) -> tuple[np.ndarray, int]:
    """Reprojection errors (F, V, J) (NaN where unused) of the views triangulated together with view v
    shifted by shifts[v] (frame k of view 0 = k + s_v), and the frame of view 0 where they start."""
    base = -int(shifts.min())
    starts = base + shifts
    F = max(min(len(p) - int(s) for p, s in zip(points, starts)), 0)
    pts = np.stack([p[int(s):int(s) + F] for p, s in zip(points, starts)], axis=1)   # (F, V, J, 2)
    w = np.stack([q[int(s):int(s) + F] for q, s in zip(weights, starts)], axis=1)    # (F, V, J)
    if F == 0:
        return np.full(w.shape, np.nan), base
    res = triangulate(pts, P, w, min_views=2)
    err = np.linalg.norm(project_points(res.points_3d, P) - pts, axis=-1)            # (F, V, J)
    return np.where((w > 0) & res.valid[:, None, :], err, np.nan), base


def _cost(points: list[np.ndarray], weights: list[np.ndarray], P: np.ndarray, shifts: np.ndarray,
          min_frames: int) -> float:
    """Median reprojection error with view v shifted by shifts[v] (frame k of view 0 = k + s_v)."""
    err, _ = _aligned_errors(points, weights, P, shifts)
    if len(err) < min_frames:
        return np.nan
    used = err[np.isfinite(err)]
    return float(np.median(used)) if used.size >= min_frames else np.nan


def estimate_offsets(points: list[np.ndarray], weights: list[np.ndarray], projections: np.ndarray, *,
                     max_offset: int = 10, reference: int = 0, min_frames: int = 10) -> SyncResult:
    """Offsets from keypoints seen in several views.

    points: per view (F_v, J, 2) undistorted pixels (NaN = missing); weights: per view (F_v, J)
    (e.g. pose visibility, 0 = unused); projections (V, 3, 4). Shifts in [-max_offset, max_offset]
    relative to ``reference`` are tried.
    """
    V = len(points)
    if V < 2:
        raise ConfigError("synchronisation needs at least 2 videos", field="videos")
    shifts = np.arange(-int(max_offset), int(max_offset) + 1)
    P = np.asarray(projections, float)
    current = np.zeros(V, int)
    costs = np.full((V, len(shifts)), np.nan)
    for v in range(V):  # pairwise against the reference
        if v == reference:
            continue
        idx = [reference, v]
        for i, s in enumerate(shifts):
            costs[v, i] = _cost([points[u] for u in idx], [weights[u] for u in idx], P[idx], np.array([0, s]),
                                min_frames)
        if np.isfinite(costs[v]).any():
            current[v] = shifts[np.nanargmin(costs[v])]
    if V > 2:  # one round of refinement with all views
        for v in range(V):
            if v == reference:
                continue
            for i, s in enumerate(shifts):
                trial = current.copy()
                trial[v] = s
                costs[v, i] = _cost(points, weights, P, trial - trial[reference], min_frames)
            if np.isfinite(costs[v]).any():
                current[v] = shifts[np.nanargmin(costs[v])]
    clarity = np.full(V, np.inf)
    for v in range(V):
        if v == reference or not np.isfinite(costs[v]).any():
            continue
        b = int(np.nanargmin(costs[v]))
        away = np.abs(np.arange(len(shifts)) - b) > 1
        rest = costs[v][away]
        clarity[v] = float(np.nanmin(rest) / costs[v, b]) if np.isfinite(rest).any() and costs[v, b] > 0 else np.inf
    rel = current - current[reference]
    return SyncResult(offsets=rel - rel.min(), shifts=shifts, costs=costs, clarity=clarity, reference=reference)


def _hand_pair_cost(ref: np.ndarray, other: np.ndarray, P2: np.ndarray, shift: int, min_frames: int) -> float:
    """Median over frames of the best candidate pair's median joint error; ref/other (F_v, K, 21, 2)."""
    a0, b0 = max(0, -shift), max(0, shift)
    F = min(len(ref) - a0, len(other) - b0)
    if F < min_frames:
        return np.nan
    A, B = ref[a0:a0 + F], other[b0:b0 + F]
    K = A.shape[1]
    pts = np.stack([np.repeat(A, K, axis=1), np.tile(B, (1, K, 1, 1))], axis=2)    # (F, K*K, 2, 21, 2)
    res = triangulate(pts, P2, min_views=2, min_angle_deg=0.0, max_sv_ratio=np.inf)
    err = np.linalg.norm(project_points(res.points_3d, P2) - pts, axis=-1).max(2)   # (F, K*K, 21)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            best = np.nanmin(np.nanmedian(err, axis=-1), axis=-1)                    # (F,)
    best = best[np.isfinite(best)]
    return float(np.median(best)) if len(best) >= min_frames else np.nan


def estimate_offsets_hands(cands: list[np.ndarray], projections: np.ndarray, *, max_offset: int = 10,
                           reference: int = 0, min_frames: int = 10, top_k: int = 2) -> SyncResult | None:
    """Offsets from hand candidates: cands per view (F_v, K, 21, 2) undistorted px (NaN = none).

    Every pair of views gives a cost curve over relative shifts (the best candidate pair per
    frame, see :func:`_hand_pair_cost`; the ``top_k`` best-scored candidates of each view). The
    offsets minimise the sum over pairs of each curve divided by its own minimum, so that no
    pair dominates and a pair with poor geometry (two cameras facing each other across the
    subject) is outvoted by the others. None when some pair shares too few hand frames.
    Returns ``costs[v]``: the summed cost as view v's offset varies, the others at their best.
    """
    from itertools import combinations, product

    V = len(cands)
    shifts = np.arange(-int(max_offset), int(max_offset) + 1)
    S = len(shifts)
    P = np.asarray(projections, float)
    cands = [c[:, :top_k] for c in cands]
    pairs = list(combinations(range(V), 2))
    curves = {}
    for a, b in pairs:
        c = np.array([_hand_pair_cost(cands[a], cands[b], P[[a, b]], int(sh), min_frames) for sh in shifts])
        if np.isfinite(c).any():
            curves[(a, b)] = c / np.nanmin(c)
    if not curves:
        return None
    others = [v for v in range(V) if v != reference]

    def total(rel: np.ndarray) -> float:
        t = 0.0
        for (a, b), c in curves.items():
            d = int(rel[b] - rel[a]) + int(max_offset)
            t += c[d] if 0 <= d < S and np.isfinite(c[d]) else 1e3
        return t

    best, best_t = np.zeros(V, int), np.inf
    for combo in product(shifts, repeat=len(others)):
        rel = np.zeros(V, int)
        rel[others] = combo
        t = total(rel)
        if t < best_t:
            best, best_t = rel, t
    costs = np.full((V, S), np.nan)
    clarity = np.full(V, np.inf)
    for v in others:
        for i, sh in enumerate(shifts):
            rel = best.copy()
            rel[v] = sh
            costs[v, i] = total(rel)
        b = int(np.nanargmin(costs[v]))
        rest = costs[v][np.abs(np.arange(S) - b) > 1]
        # clarity on the excess over the ideal (every pair at its own minimum = len(curves))
        ideal = len(curves)
        clarity[v] = float((np.nanmin(rest) - ideal + 1) / (costs[v, b] - ideal + 1)) if rest.size else np.inf
    return SyncResult(offsets=best - best.min(), shifts=shifts, costs=costs, clarity=clarity, reference=reference)


def clearly_better(candidate: np.ndarray, baseline: np.ndarray, *, min_frames: int = 10, alpha: float = 0.01,
                   min_gain: float = 0.10) -> tuple[bool, str]:
    """Whether per-frame errors ``candidate`` (F,) clearly beat ``baseline`` (F,) (same frames, NaN = none).

    Clearly = at least ``min_frames`` frames with both, a sign test over them (the candidate lower in
    more frames than chance allows: one-sided binomial p < ``alpha``) and a median at least
    ``min_gain`` below the baseline's. A shift of the frames is a strong claim (at 6 fps one frame is
    167 ms), so a small or inconsistent gain keeps the baseline. Returns (decision, one line of why).
    """
    from math import comb

    a, b = np.asarray(candidate, float), np.asarray(baseline, float)
    both = np.isfinite(a) & np.isfinite(b)
    n = int(both.sum())
    if n < min_frames:
        return False, f"cannot tell: {n} frames can be compared (need {min_frames})"
    wins = int((a[both] < b[both]).sum())
    p = sum(comb(n, k) for k in range(wins, n + 1)) / 2.0 ** n
    ma, mb = float(np.median(a[both])), float(np.median(b[both]))
    gain = 1.0 - ma / mb if mb > 0 else 0.0
    text = (f"median {ma:.1f} px against {mb:.1f} px ({100 * gain:+.0f} %), lower in {wins} of {n} frames "
            f"(sign test p = {p:.2g})")
    return bool(p < alpha and gain >= min_gain), text


def loo_costs(points: list[np.ndarray], weights: list[np.ndarray], projections: np.ndarray, view: int,
              offsets: np.ndarray, shifts: np.ndarray, *, min_views: int = 2) -> np.ndarray:
    """(S, F) how well the other views predict ``view`` at each shift: per capture frame, the median
    pixel distance between view's keypoints and the keypoints triangulated from the other views alone.

    points: per view (F_v, J, 2) undistorted px of keypoints with a known identity (the body's
    landmarks); weights (F_v, J) (0 = unused); the other views at ``offsets`` (capture frame k = their
    frame k + offsets[u]); ``view`` at frame k + shifts[s]. Leaving the view out is what makes the cost
    fair: a view triangulated with itself pulls the point towards its own, wrong, instant.
    """
    V = len(points)
    P = np.asarray(projections, float)
    others = [u for u in range(V) if u != view]
    F = min(len(points[u]) - int(offsets[u]) for u in others)
    out = np.full((len(shifts), max(F, 0)), np.nan)
    if F <= 0 or len(others) < min_views:
        return out
    pts = np.stack([points[u][int(offsets[u]):int(offsets[u]) + F] for u in others], axis=1)     # (F, V-1, J, 2)
    w = np.stack([weights[u][int(offsets[u]):int(offsets[u]) + F] for u in others], axis=1)
    res = triangulate(pts, P[others], w, min_views=min_views)
    pred = project_points(res.points_3d, P[view:view + 1])[:, 0]                                 # (F, J, 2)
    import warnings
    for i, s in enumerate(shifts):
        k = np.arange(F)
        idx = k + int(s)
        ok = (idx >= 0) & (idx < len(points[view]))
        tgt = points[view][idx[ok]]
        use = (weights[view][idx[ok]] > 0) & res.valid[ok]
        e = np.where(use, np.linalg.norm(pred[ok] - tgt, axis=-1), np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out[i, ok] = np.nanmedian(e, axis=-1)
    return out


def refine_by_leaving_out(points: list[np.ndarray], weights: list[np.ndarray], projections: np.ndarray,
                          offsets: np.ndarray, *, max_offset: int = 10, names: list[str] | None = None,
                          log=None) -> np.ndarray:
    """Offsets where each view's shift is the one the other views predict best, kept only where it
    clearly beats no shift (:func:`clearly_better`; else 0, the view's frames as they are)."""
    V = len(points)
    names = names or [f"view{v}" for v in range(V)]
    off = np.asarray(offsets, int) - int(np.min(offsets))
    ref = int(np.argmin(off))
    for v in range(V):
        if v == ref:
            continue
        base = off.copy()
        base[v] = 0
        shifts = np.arange(-int(max_offset), int(max_offset) + 1) + int(off[ref])
        costs = loo_costs(points, weights, projections, v, base, shifts)
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(costs, axis=1)
        if not np.isfinite(med).any():
            continue
        best = int(np.nanargmin(med))
        zero = int(np.flatnonzero(shifts == off[ref])[0])
        if best == zero:
            if off[v] != off[ref] and log:
                log(f"sync: {names[v]} not shifted: the other views predict it best with no shift (median "
                    f"{med[zero]:.1f} px; {int(off[v] - off[ref]):+d} frames, the first estimate: "
                    f"{med[int(np.flatnonzero(shifts == off[v])[0])] if (shifts == off[v]).any() else float('nan'):.1f} px)")
            off[v] = off[ref]
            continue
        better, why = clearly_better(costs[best], costs[zero])
        shift = int(shifts[best] - off[ref])
        if better:
            off[v] = shifts[best]
            if log:
                log(f"sync: {names[v]} shifted {shift:+d} frames: the other views predict it clearly better so "
                    f"({why})")
        else:
            off[v] = off[ref]
            if log:
                log(f"sync: {names[v]} not shifted: {shift:+d} frames would not be clearly better ({why})")
        if off.min() < 0:
            off -= off.min()
    return off - off.min()


def _frame_costs(points: list[np.ndarray], weights: list[np.ndarray], P: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """(F_0,) per frame of view 0, the median reprojection error of the views triangulated together with
    view v shifted by shifts[v] (NaN where a frame cannot be scored)."""
    err, base = _aligned_errors(points, weights, P, shifts)
    out = np.full(len(points[0]), np.nan)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out[base:base + len(err)] = np.nanmedian(err.reshape(len(err), -1), axis=1)
    return out


def check_pair_shift(points: list[np.ndarray], weights: list[np.ndarray], projections: np.ndarray,
                     offsets: np.ndarray, *, names: list[str] | None = None, log=None) -> np.ndarray:
    """Two views: keep the estimated shift only where it clearly beats no shift on the per-frame
    reprojection error of the keypoints triangulated from both (with two views no view can be left out)."""
    off = np.asarray(offsets, int)
    shift = int(off[1] - off[0])
    if shift == 0:
        return off - off.min()
    P = np.asarray(projections, float)
    a = _frame_costs(points, weights, P, np.array([0, shift]))
    b = _frame_costs(points, weights, P, np.array([0, 0]))
    better, why = clearly_better(a, b)
    name = (names or ["view0", "view1"])[1]
    if log:
        log(f"sync: {name} {'shifted' if better else 'not shifted'}: {shift:+d} frames "
            f"{'is' if better else 'would not be'} clearly better ({why})")
    return off - off.min() if better else np.zeros_like(off)
