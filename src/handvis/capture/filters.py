"""Temporal filters for 3D trajectories: zero-phase Butterworth low-pass and the one-euro filter.

Both work on (F, ..., 3) arrays with NaN gaps and filter each run of consecutive finite frames
on its own (nothing is invented inside a gap; runs shorter than ``min_run`` stay as they are).

* ``butterworth``: 2nd-order sections of a Butterworth low-pass run forward then backward
  (zero phase, like scipy's ``filtfilt``; the usual choice in biomechanics, e.g. Pose2Sim's
  default 6 Hz, order 4). The effective order doubles through the two passes; the cut-off is
  corrected for that so that ``cutoff_hz`` stays the -3 dB point of the whole filter.
* ``one_euro``: Casiez et al.'s speed-adaptive low-pass (causal: suited to live use).
"""
from __future__ import annotations

import numpy as np

from handvis.errors import ConfigError

__all__ = ["butterworth", "one_euro", "smooth", "choose_filter", "FILTERS", "DEFAULT_CUTOFF_HZ"]

FILTERS = ("butterworth", "one-euro", "none")
# The default low-pass cut-off: hand and finger movement in everyday tasks lies mostly below it
# (Pose2Sim's body default is 6 Hz). A recording must hold it well below its Nyquist frequency
# for a low-pass there to remove noise rather than movement: at least MIN_FPS_FOR_DEFAULT fps.
DEFAULT_CUTOFF_HZ = 8.0
NYQUIST_FRACTION = 0.8
MIN_FPS_FOR_DEFAULT = 2 * DEFAULT_CUTOFF_HZ / NYQUIST_FRACTION   # 20 fps


def choose_filter(method: str, fps: float, cutoff_hz: float | None = None) -> tuple[str, float, str]:
    """The filter a recording at ``fps`` gets: (method, cutoff_hz, why), ``why`` one line for the summary.

    ``cutoff_hz`` None = the default: ``DEFAULT_CUTOFF_HZ`` where the frame rate holds it (>= 20 fps),
    else no filter. Below 20 fps the frames are too far apart for a low-pass to tell noise from
    movement (at 6 fps the Nyquist frequency is 3 Hz: a cut-off below it removes real hand movement,
    one near it removes nothing), so the raw triangulation is kept. A ``cutoff_hz`` given by the user
    must be below the Nyquist frequency (ConfigError naming --cutoff).
    """
    if method not in FILTERS:
        raise ConfigError(f"unknown filter {method!r}; choose one of {', '.join(FILTERS)}", field="--filter")
    nyquist = fps / 2.0
    if method == "none":
        return "none", float("nan"), "none (--filter none)"
    if cutoff_hz is not None:
        if not (np.isfinite(cutoff_hz) and cutoff_hz > 0):
            raise ConfigError(f"must be a number > 0, got {cutoff_hz}", field="--cutoff")
        if method == "butterworth" and cutoff_hz >= nyquist:
            raise ConfigError(f"must be below {nyquist:g} Hz, the Nyquist frequency of this recording "
                              f"({fps:g} fps), got {cutoff_hz:g}", field="--cutoff")
        return method, float(cutoff_hz), f"{method}, {cutoff_hz:g} Hz (--cutoff)"
    if method == "one-euro":   # speed-adaptive, works at any frame rate
        return method, DEFAULT_CUTOFF_HZ, f"one-euro, min cut-off {DEFAULT_CUTOFF_HZ / 4:g} Hz (default)"
    if fps >= MIN_FPS_FOR_DEFAULT:
        return method, DEFAULT_CUTOFF_HZ, f"butterworth, {DEFAULT_CUTOFF_HZ:g} Hz (default at {fps:g} fps)"
    return "none", float("nan"), (f"none: at {fps:g} fps (Nyquist {nyquist:g} Hz) a low-pass would remove hand "
                                  f"movement, not noise; the default {DEFAULT_CUTOFF_HZ:g} Hz needs >= "
                                  f"{MIN_FPS_FOR_DEFAULT:g} fps (give --cutoff X to filter anyway)")


def _runs(finite: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of the runs of True in a 1-D bool array."""
    d = np.diff(np.concatenate([[0], finite.astype(int), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _biquads(order: int, cutoff_hz: float, fps: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Digital Butterworth low-pass as second-order sections (b, a) via the bilinear transform."""
    if order < 2 or order % 2:
        raise ConfigError(f"the Butterworth order must be an even number >= 2, got {order}", field="order")
    nyq = fps / 2.0
    if not 0 < cutoff_hz < nyq:
        raise ConfigError(f"the cut-off must be between 0 and the Nyquist frequency {nyq:g} Hz, got {cutoff_hz:g}",
                          field="cutoff")
    # forward-backward squares the magnitude: move the single-pass cut-off so that |H|^2 = 1/2 at cutoff
    corr = (2 ** 0.5 - 1) ** (-1.0 / (2 * order))
    wc = np.tan(np.pi * min(cutoff_hz * corr, 0.99 * nyq) / fps)              # pre-warped analogue cut-off
    sections = []
    for k in range(order // 2):
        theta = np.pi * (2 * k + 1) / (2 * order)
        q = 2 * np.sin(theta)                                                  # s^2 + q s + 1 (normalised)
        a0 = 1 + q * wc + wc * wc
        b = np.array([wc * wc, 2 * wc * wc, wc * wc]) / a0
        a = np.array([1.0, (2 * wc * wc - 2) / a0, (1 - q * wc + wc * wc) / a0])
        sections.append((b, a))
    return sections


def _lfilter(b: np.ndarray, a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Direct-form II transposed biquad along axis 0, started in steady state at x[0]."""
    y = np.empty_like(x)
    # steady-state initial conditions for a constant input x[0] (no start-up transient)
    gain = b.sum() / a.sum()
    z1 = x[0] * (gain - b[0])
    z2 = x[0] * (b[2] - a[2] * gain)
    for n in range(len(x)):
        xn = x[n]
        yn = b[0] * xn + z1
        z1 = b[1] * xn - a[1] * yn + z2
        z2 = b[2] * xn - a[2] * yn
        y[n] = yn
    return y


def butterworth(x: np.ndarray, fps: float, cutoff_hz: float = 8.0, order: int = 4, min_run: int = 12) -> np.ndarray:
    """Zero-phase low-pass of x (F, ...) along frames, each finite run separately."""
    x = np.asarray(x, float)
    out = x.copy()
    sections = _biquads(order, cutoff_hz, fps)
    flat = out.reshape(len(x), -1)
    src = x.reshape(len(x), -1)
    finite_rows = np.isfinite(src)
    groups: dict[tuple[int, int], list[int]] = {}
    for c in range(flat.shape[1]):  # columns sharing a run are filtered together
        for s, e in _runs(finite_rows[:, c]):
            if e - s >= min_run:
                groups.setdefault((int(s), int(e)), []).append(c)
    for (s, e), cols in groups.items():
        seg = src[s:e][:, cols]                                               # (n, m)
        # pad by odd reflection so that the ends are not pulled towards a constant
        pad = min(3 * order, e - s - 1)
        seg = np.concatenate([2 * seg[:1] - seg[pad:0:-1], seg, 2 * seg[-1:] - seg[-2:-pad - 2:-1]])
        for b, a in sections:
            seg = _lfilter(b, a, seg)
            seg = _lfilter(b, a, seg[::-1])[::-1]
        flat[s:e, cols] = seg[pad:pad + (e - s)]
    return out


def one_euro(x: np.ndarray, fps: float, min_cutoff: float = 1.5, beta: float = 0.05, d_cutoff: float = 1.0,
             min_run: int = 2) -> np.ndarray:
    """One-euro filter of x (F, ...) along frames (causal), each finite run restarted."""
    x = np.asarray(x, float)
    out = x.copy()
    flat = out.reshape(len(x), -1)
    src = x.reshape(len(x), -1)
    te = 1.0 / fps

    def alpha(cut):
        r = 2 * np.pi * cut * te
        return r / (r + 1)

    for c in range(flat.shape[1]):
        for s, e in _runs(np.isfinite(src[:, c])):
            if e - s < min_run:
                continue
            prev, dprev = src[s, c], 0.0
            for n in range(s + 1, e):
                dx = (src[n, c] - prev) / te
                dprev = dprev + alpha(d_cutoff) * (dx - dprev)
                a = alpha(min_cutoff + beta * abs(dprev))
                prev = prev + a * (src[n, c] - prev)
                flat[n, c] = prev
    return out


def smooth(points: np.ndarray, fps: float, method: str = "butterworth", cutoff_hz: float = 8.0) -> np.ndarray:
    """Filter (F, ..., 3) trajectories with ``method`` in FILTERS ("none" returns a copy)."""
    if method == "none":
        return np.array(points, float)
    if method == "butterworth":
        return butterworth(points, fps, cutoff_hz=cutoff_hz)
    if method == "one-euro":
        return one_euro(points, fps, min_cutoff=cutoff_hz / 4.0)
    raise ConfigError(f"unknown filter {method!r}; choose one of {', '.join(FILTERS)}", field="--filter")
