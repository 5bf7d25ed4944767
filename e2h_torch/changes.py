"""Sudden camera pose changes in a series of per-frame rigid transforms.

The camera transform series (one row per frame: ``dtheta_deg, dx_px, dy_px``,
see :mod:`e2h_torch.geometry`) of a fixed camera is piecewise constant: steps where
the camera was bumped, plus measurement noise (hundredths of a pixel) and
vibration (a sub-pixel oscillation). The target's own motion is not in it,
because each frame is compared with the reference at the same moment of the
repeated motion program.

Offline detection (:func:`detect_changes`, and the warm-up of
:class:`OnlineChangeDetector`):

* noise scale per channel ``sigma``: the MAD of first differences over
  sqrt(2) (robust to the steps themselves; vibration counts as noise);
* at each split ``k`` between consecutive valid samples, the difference of the
  medians of the ``window`` samples after and before ``k`` (fewer near the
  ends and next to an earlier change, never fewer than ``min_segment``);
* a change is a split where, in any channel, that difference exceeds
  ``max(n_sigma * 1.2533 * sigma * sqrt(1/n_before + 1/n_after), min_step)``
  (1.2533 sigma / sqrt(n) is the standard error of a median);
* its frame is located by a least-squares step fit around the detection
  (the first frame with the new pose), and its size is the difference of the
  medians of the whole stretches before and after it.

The online detector (:class:`OnlineChangeDetector`) tests the trimmed mean
of the last ``window`` frames against the mean of the current stretch before
them, with the statistic's spread measured on the stream; it reports a change
at the latest ``window - 1 + guard`` valid frames after it (see its docstring).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from ._checks import check_number

__all__ = ["CameraChange", "robust_noise", "noise_scales", "detect_changes", "OnlineChangeDetector", "segment_index",
           "changes_columns"]

#: Standard error of a sample median relative to sigma / sqrt(n) (Gaussian noise).
_MEDIAN_SE = math.sqrt(math.pi / 2)
#: Channel order of a camera transform series.
CHANNELS = ("dtheta_deg", "dx_px", "dy_px")


@dataclass(frozen=True)
class CameraChange:
    """One sudden camera pose change.

    Attributes:
        index: row of the series (0-based) where the new pose starts.
        frame: its frame number (the first frame with the new pose).
        time_s: that frame's time, s (NaN if unknown).
        dtheta_deg, dx_px, dy_px: the step (after - before) of the camera
            transform parameters.
        dx_mm, dy_mm: the same translation step in mm (NaN without a scale).
        reported_at: the frame whose arrival raised it (online mode), else None.
        se_dtheta_deg, se_dx_px, se_dy_px: standard errors of the step
            (online mode: from the noise scale and the frames on either
            side; NaN otherwise).
    """

    index: int
    frame: int
    time_s: float
    dtheta_deg: float
    dx_px: float
    dy_px: float
    dx_mm: float = math.nan
    dy_mm: float = math.nan
    reported_at: Optional[int] = None
    se_dtheta_deg: float = math.nan
    se_dx_px: float = math.nan
    se_dy_px: float = math.nan

    @property
    def latency(self) -> Optional[int]:
        """Frames between the change and its report (online mode)."""
        return None if self.reported_at is None else self.reported_at - self.frame

    def as_dict(self) -> Dict[str, object]:
        return asdict(self)


def _as_numpy(camera: Union[torch.Tensor, np.ndarray, Sequence], valid=None) -> Tuple[np.ndarray, np.ndarray]:
    x = camera.detach().cpu().double().numpy() if isinstance(camera, torch.Tensor) else np.asarray(camera, np.float64)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"camera must have shape (T, 3) of (dtheta_deg, dx_px, dy_px), got {tuple(x.shape)}")
    ok = np.all(np.isfinite(x), axis=1)
    if valid is not None:
        v = valid.detach().cpu().numpy() if isinstance(valid, torch.Tensor) else np.asarray(valid)
        v = np.broadcast_to(v.astype(bool).reshape(-1), (len(x),)) if v.size in (1, len(x)) else None
        if v is None:
            raise ValueError(f"valid must have one entry per row of camera ({len(x)})")
        ok = ok & v
    return x, ok


def robust_noise(camera, valid=None, floor: Sequence[float] = (1e-6, 1e-6, 1e-6)) -> np.ndarray:
    """Robust per-channel noise scale of a transform series: 1.4826 MAD(diff) / sqrt(2).

    Args:
        camera: (T, 3) series; valid: (T,) bool mask of measured rows.
        floor: the smallest scale returned per channel.

    Returns:
        (3,) float64 sigmas (``floor`` where fewer than 3 valid rows).
    """
    x, ok = _as_numpy(camera, valid)
    x = x[ok]
    fl = np.asarray(floor, np.float64)
    if len(x) < 3:
        return fl.copy()
    d = np.diff(x, axis=0)
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return np.maximum(1.4826 * mad / math.sqrt(2.0), fl)


def _threshold(scale: np.ndarray, min_step: np.ndarray, n_sigma: float, nl, nr, window: int) -> np.ndarray:
    """Per split and channel: max(n_sigma * scale * sqrt((1/nl + 1/nr) * window / 2), min_step)."""
    f = np.sqrt((1.0 / np.asarray(nl, np.float64) + 1.0 / np.asarray(nr, np.float64)) * window / 2.0)
    return np.maximum(n_sigma * np.multiply.outer(f, scale), min_step)


def _scale(x: np.ndarray, sigma: np.ndarray, window: int, n_sigma: float, min_step: np.ndarray,
           m: int) -> np.ndarray:
    """Robust scale of the two-window median difference at full windows (see :func:`noise_scales`)."""
    white = _MEDIAN_SE * sigma * math.sqrt(2.0 / window)
    n = len(x)
    ks = np.arange(window, n - window + 1)
    if len(ks) < 2 * window:
        return white
    # Remove the steps found with the white-noise scale first, so they do not inflate the estimate.
    splits, _ = _detect(x, sigma, white, window, n_sigma, min_step, m)
    r = x.copy()
    edges = [0] + list(splits) + [n]
    for a, b in zip(edges[:-1], edges[1:]):
        r[a:b] -= np.median(x[a:b], axis=0)
    d, _, _ = _two_window(r, ks, np.zeros(len(ks), int), window)
    emp = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return np.maximum(emp, 0.5 * white)


def noise_scales(camera, valid=None, window: int = 10, n_sigma: float = 5.0,
                 min_step: Sequence[float] = (0.05, 0.5, 0.5), min_segment: int = 3) -> Tuple[np.ndarray, np.ndarray]:
    """Per-channel noise of a transform series and of the detection statistic.

    Returns:
        ``(sigma, scale)``: :func:`robust_noise`, and the robust scale
        (1.4826 MAD) of the two-window median difference at full windows over
        the series, never below half its white-noise value
        ``1.2533 sigma sqrt(2 / window)`` (that value itself when the series
        is shorter than ``4 * window - 1`` rows). Steps found with the
        white-noise value are removed before measuring. For vibration (a fast
        oscillation) the measured scale is well below the white-noise one,
        which is why it is measured.
    """
    window, n_sigma, ms, m = _params(window, n_sigma, min_step, min_segment)
    x, ok = _as_numpy(camera, valid)
    sigma = robust_noise(x, ok)
    return sigma, _scale(x[ok], sigma, window, n_sigma, ms, m)


def _two_window(x: np.ndarray, ks: np.ndarray, lo: np.ndarray, window: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median difference right - left at splits ``ks``; left windows start at >= ``lo``."""
    n = len(x)
    d = np.empty((len(ks), x.shape[1]))
    nl = np.empty(len(ks))
    nr = np.empty(len(ks))
    for j, (k, a) in enumerate(zip(ks, lo)):
        left = x[max(a, k - window):k]
        right = x[k:min(n, k + window)]
        d[j] = np.median(right, axis=0) - np.median(left, axis=0)
        nl[j], nr[j] = len(left), len(right)
    return d, nl, nr


def _locate(x: np.ndarray, sigma: np.ndarray, a: int, b: int, k_lo: int, k_hi: int) -> int:
    """Least-squares single step in x[a:b], split searched in [k_lo, k_hi]."""
    y = x[a:b] / sigma
    n = len(y)
    cs = np.cumsum(y, axis=0)
    total = cs[-1]
    best, best_k = -1.0, k_lo
    for k in range(max(k_lo, a + 1), min(k_hi, b - 1) + 1):
        i = k - a
        ml = cs[i - 1] / i
        mr = (total - cs[i - 1]) / (n - i)
        s = float(np.sum((ml - mr) ** 2) * i * (n - i) / n)
        if s > best:
            best, best_k = s, k
    return best_k


def _sizes(x: np.ndarray, splits: List[int]) -> np.ndarray:
    edges = [0] + list(splits) + [len(x)]
    meds = [np.median(x[edges[j]:edges[j + 1]], axis=0) for j in range(len(edges) - 1)]
    return np.array([meds[j + 1] - meds[j] for j in range(len(splits))]).reshape(-1, 3)


def _params(window, n_sigma, min_step, min_segment) -> Tuple[int, float, np.ndarray, int]:
    check_number(window, "window", minimum=2, integer=True)
    check_number(n_sigma, "n_sigma", minimum=0.0, strict=True)
    check_number(min_segment, "min_segment", minimum=1, integer=True)
    ms = np.asarray(min_step, np.float64).reshape(-1)
    if ms.shape != (3,) or not np.all(np.isfinite(ms)) or np.any(ms < 0):
        raise ValueError(f"min_step must be 3 non-negative numbers (deg, px, px), got {min_step!r}")
    return int(window), float(n_sigma), ms, min(int(min_segment), int(window))


def _detect(x: np.ndarray, sigma: np.ndarray, scale: np.ndarray, window: int, n_sigma: float,
            min_step: np.ndarray, m: int) -> Tuple[List[int], np.ndarray]:
    """Changes in a compact (n, 3) series: split indices and step sizes."""
    n = len(x)
    if n < 2 * m:
        return [], np.zeros((0, 3))
    ks = np.arange(m, n - m + 1)
    d, nl, nr = _two_window(x, ks, np.zeros(len(ks), int), window)
    z = np.max(np.abs(d) / _threshold(scale, min_step, n_sigma, nl, nr, window), axis=1)
    hits = ks[z > 1.0]
    splits: List[int] = []
    if hits.size:
        groups: List[List[int]] = [[int(hits[0])]]
        for k in hits[1:]:
            if k - groups[-1][-1] <= window:
                groups[-1].append(int(k))
            else:
                groups.append([int(k)])
        peaks = [g[int(np.argmax(z[np.asarray(g) - m]))] for g in groups]
        for j, p in enumerate(peaks):
            lo = splits[-1] if splits else 0
            hi = peaks[j + 1] if j + 1 < len(peaks) else n
            a, b = max(lo, p - 2 * window), min(hi, p + 2 * window)
            k = _locate(x, sigma, a, b, max(lo + m, p - window), min(hi - m, p + window))
            if lo + m <= k <= n - m and (not splits or k > splits[-1]):
                splits.append(k)
    # Keep only changes whose step between the whole stretches is significant.
    while splits:
        sizes = _sizes(x, splits)
        edges = [0] + splits + [n]
        nb = np.array([edges[j + 1] - edges[j] for j in range(len(splits))])
        na = np.array([edges[j + 2] - edges[j + 1] for j in range(len(splits))])
        thr = _threshold(scale, min_step, n_sigma, np.minimum(nb, window), np.minimum(na, window), window)
        keep = np.any(np.abs(sizes) > thr, axis=1) & (nb >= m) & (na >= m)
        if keep.all():
            return splits, sizes
        splits = [s for s, k in zip(splits, keep) if k]
    return [], np.zeros((0, 3))


def _make_changes(splits, sizes, rows, frame, time_s, mm_per_px, reported_at=None) -> List[CameraChange]:
    out = []
    for k, s in zip(splits, sizes):
        r = int(rows[k])
        out.append(CameraChange(
            index=r, frame=int(frame[r]), time_s=float(time_s[r]),
            dtheta_deg=float(s[0]), dx_px=float(s[1]), dy_px=float(s[2]),
            dx_mm=float(s[1]) * mm_per_px, dy_mm=float(s[2]) * mm_per_px, reported_at=reported_at))
    return out


def _frames_times(n: int, frame, time_s) -> Tuple[np.ndarray, np.ndarray]:
    f = np.arange(n) if frame is None else np.asarray(
        frame.detach().cpu().numpy() if isinstance(frame, torch.Tensor) else frame).reshape(-1)
    t = np.full(n, np.nan) if time_s is None else np.asarray(
        time_s.detach().cpu().numpy() if isinstance(time_s, torch.Tensor) else time_s, np.float64).reshape(-1)
    if len(f) != n or len(t) != n:
        raise ValueError(f"frame and time_s must have one entry per row of camera ({n})")
    return f.astype(np.int64), t


def detect_changes(
    camera,
    valid=None,
    *,
    frame=None,
    time_s=None,
    window: int = 10,
    n_sigma: float = 5.0,
    min_step: Sequence[float] = (0.05, 0.5, 0.5),
    min_segment: int = 3,
    noise: Optional[Sequence[float]] = None,
    scale: Optional[Sequence[float]] = None,
    mm_per_px: float = math.nan,
) -> List[CameraChange]:
    """Find the sudden changes in a camera transform series (offline, whole series).

    Args:
        camera: (T, 3) per-frame transforms (dtheta_deg, dx_px, dy_px); rows
            that are not finite, or where ``valid`` is False, are skipped.
        valid: (T,) bool, rows with a measurement.
        frame, time_s: (T,) frame numbers and times for the report (default
            0..T-1 and NaN).
        window: frames in each of the two median windows.
        n_sigma: threshold in standard errors of the median difference.
        min_step: smallest change reported, per channel (deg, px, px).
        min_segment: fewest frames on either side of a change.
        noise: per-channel noise scale; default :func:`robust_noise`.
        scale: per-channel scale of the statistic at full windows; default
            measured on the series (:func:`noise_scales`).
        mm_per_px: scale for the mm sizes.

    Returns:
        The changes in frame order.
    """
    window, n_sigma, ms, m = _params(window, n_sigma, min_step, min_segment)
    x, ok = _as_numpy(camera, valid)
    frames, times = _frames_times(len(x), frame, time_s)
    rows = np.flatnonzero(ok)
    xc = x[rows]
    sigma = robust_noise(xc) if noise is None else np.asarray(noise, np.float64).reshape(3)
    sc = _scale(xc, sigma, window, n_sigma, ms, m) if scale is None else np.asarray(scale, np.float64).reshape(3)
    splits, sizes = _detect(xc, sigma, sc, window, n_sigma, ms, m)
    return _make_changes(splits, sizes, rows, frames, times, float(mm_per_px))


def segment_index(n: int, changes: Sequence[CameraChange]) -> torch.Tensor:
    """(n,) int64 segment number of each row: 0 before the first change, 1 after it, ..."""
    seg = torch.zeros(n, dtype=torch.int64)
    for c in changes:
        seg[c.index:] += 1
    return seg


def changes_columns(changes: Sequence[CameraChange]) -> Dict[str, np.ndarray]:
    """The camera_changes.csv columns: frame, time_s, dx_px, dy_px, dtheta_deg, dx_mm, dy_mm."""
    cols = {"frame": np.array([c.frame for c in changes], np.int64)}
    for k in ("time_s", "dx_px", "dy_px", "dtheta_deg", "dx_mm", "dy_mm"):
        cols[k] = np.array([getattr(c, k) for c in changes], np.float64)
    return cols


def _trimmed_mean_factor(window: int, trim: int) -> float:
    """Variance of the ``trim``-trimmed mean of ``window`` Gaussian samples, in units of sigma^2 / window."""
    g = np.random.default_rng(12345)
    s = np.sort(g.standard_normal((20000, window)), axis=1)[:, trim:window - trim].mean(axis=1)
    return float(s.var() * window)


class OnlineChangeDetector:
    """Camera change detection on frames as they arrive (a live camera).

    Feed per-frame transforms with :meth:`update` (one row, a small batch, or
    hours of rows at once: the work is vectorised over the batch and the
    result does not depend on how the rows are split into batches); it
    returns the changes raised by those rows.

    Statistic, per channel, at each valid frame once the current stretch (the
    frames since the last change) holds ``2 * window`` of them: ``d`` = the
    trimmed mean of the last ``window`` valid frames (the ``trim`` largest and
    smallest values dropped) minus the mean of the stretch's frames before
    them (up to ``history - window``). The same statistic is formed with the
    last ``window + 1`` … ``window + extend`` valid frames as the right part
    (same ``trim``), so a step close to the threshold that the test misses
    when the window has just filled is decided by the tests of the next
    ``extend`` frames, which see more frames of the new pose against a left
    part that holds none of them. A change is raised where, for any of these
    lengths and in any channel, ``|d| > max(n_sigma * scale_d, floor *
    min_step)``: ``scale_d`` is the spread of that ``d`` measured on the
    stream itself (1.4826 MAD of its last ``pool`` values, refreshed every
    ``refresh`` valid frames, so vibration and the noise level of the day
    are in it), never below a quarter of its white-noise value. A short
    excursion of up to ``trim``
    frames (a disk partly hidden for a moment) moves the trimmed mean
    little; a lasting step of ``min_step`` moves it by ``min_step``; the
    ``guard`` measured frames on either side of a frame without a
    measurement are not used (a disk is found off-centre while partly hidden,
    going out of view and coming back), so each frame is used once the
    ``guard`` frames after it have arrived. The slow drift of a warming
    machine moves the stretch mean with it.

    A change's frame is located by a least-squares step fit over the test
    window (the first frame used with the new pose), its size is the median of
    the new stretch so far minus the median of the previous stretch. It is
    raised ``window - 1 + guard`` valid frames after the change
    (:attr:`latency`) once the test window is filled with its new pose, a
    large step sooner (once ``trim + 1`` frames show it), one close to the
    threshold up to ``extend`` frames later. After a change the detector is blind for ``2 * window - 1`` valid
    frames (a stretch of its own must build up).

    Args:
        window: frames in the test window.
        n_sigma: threshold in measured spreads of the statistic.
        min_step: the size of change to catch, per channel (deg, px, px).
        min_segment: fewest frames on either side of a change found in the warm-up.
        noise, scale: per-channel noise and statistic scales as
            :func:`noise_scales` returns them (for example measured on an
            earlier run): the starting values. Neither: both are measured on
            the first ``warmup`` valid frames, and no change is raised before
            (changes within them are found as :func:`detect_changes` finds
            them and raised when it ends).
        warmup: valid frames for that estimate (default ``4 * window``).
        history: frames kept of the current stretch (default ``10 * window``).
        mm_per_px: scale for the mm sizes.
        trim: values dropped at each end of the test window (default ``(window - 1) // 3``).
        floor: the smallest threshold as a fraction of ``min_step``.
        refresh, pool: how often (valid frames) and from how many values of
            ``d`` its spread is measured.
        guard: rows not used before and after each row without a
            measurement (a disk going out of view or coming back is found
            off-centre while partly hidden).
        extend: longer right parts tested besides the window (``window + 1``
            … ``window + extend`` frames), 0 to ``window``.
    """

    def __init__(self, window: int = 10, n_sigma: float = 6.0, min_step: Sequence[float] = (0.05, 0.5, 0.5),
                 min_segment: int = 3, noise: Optional[Sequence[float]] = None,
                 scale: Optional[Sequence[float]] = None, warmup: Optional[int] = None,
                 history: Optional[int] = None, mm_per_px: float = math.nan, trim: Optional[int] = None,
                 floor: float = 0.5, refresh: int = 256, pool: int = 4096, guard: int = 2,
                 extend: int = 2) -> None:
        self.window, self.n_sigma, self.min_step, self.min_segment = _params(window, n_sigma, min_step, min_segment)
        self.warmup = 4 * self.window if warmup is None else int(
            check_number(warmup, "warmup", minimum=2 * self.window, integer=True))
        self.history = max(10 * self.window, self.warmup) if history is None else int(
            check_number(history, "history", minimum=3 * self.window, integer=True))
        self.trim = (self.window - 1) // 3 if trim is None else int(
            check_number(trim, "trim", minimum=0, maximum=(self.window - 1) // 2, integer=True))
        self.floor = float(check_number(floor, "floor", minimum=0.0))
        self.refresh = int(check_number(refresh, "refresh", minimum=1, integer=True))
        self.pool = int(check_number(pool, "pool", minimum=16, integer=True))
        self.guard = int(check_number(guard, "guard", minimum=0, integer=True))
        self.extend = int(check_number(extend, "extend", minimum=0, maximum=self.window, integer=True))
        self._lengths = self.window + np.arange(self.extend + 1)  # right-part lengths tested
        if scale is not None and noise is None:
            raise ValueError("scale needs noise as well (see noise_scales)")
        self._noise0 = None if noise is None else np.asarray(noise, np.float64).reshape(3)
        self._scale0 = None if scale is None else np.asarray(scale, np.float64).reshape(3)
        self._vfac = np.array([_trimmed_mean_factor(int(n), self.trim) for n in self._lengths])
        self.mm_per_px = float(mm_per_px)
        self.reset()

    @property
    def latency(self) -> int:
        """Valid frames after a change's frame by which it is raised once the full test window shows it.

        A step close to the threshold that this test misses is decided by
        the longer right parts, up to :attr:`extend` frames later.
        """
        return self.window - 1 + self.guard

    @property
    def noise(self) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """``(noise, scale)`` in use (scale: of ``d`` over ``window`` frames with a full left part), None during the warm-up."""
        return None if self._noise is None else (self._noise.copy(), self._scale[0].copy())

    def reset(self) -> None:
        """Forget everything seen (keeps given scales)."""
        self._noise = None if self._noise0 is None else self._noise0.copy()
        self._scale = None
        if self._noise is not None:
            self._scale = self._white() if self._scale0 is None else self._from_offline(self._scale0)
        self._x = np.zeros((0, 3))       # the last ``history`` rows of the current stretch
        self._f = np.zeros(0, np.int64)  # their frames
        self._t = np.zeros(0)            # their times
        self._len = 0                    # rows in the current stretch
        self._rows = 0                   # valid rows seen
        self._d = np.zeros((0, self.extend + 1, 3))  # the last ``pool`` values of d per length (full-left scale)
        self._n = 0
        self._since_bad = self.guard + 1
        self._held = (np.zeros((0, 3)), np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, np.int64), np.zeros(0))
        self.changes: List[CameraChange] = []

    def _white(self, nl: Optional[np.ndarray] = None) -> np.ndarray:
        """White-noise standard deviation of ``d``: (lengths, 3); (n, lengths, 3) for left lengths ``nl`` (n, lengths)."""
        nl = self.history - self._lengths if nl is None else nl
        f = np.sqrt(self._vfac / self._lengths + 1.0 / np.asarray(nl, np.float64))
        return np.multiply.outer(f, self._noise)

    def _from_offline(self, scale: np.ndarray) -> np.ndarray:
        """The scale of ``d`` from that of the two-window median difference (:func:`noise_scales`)."""
        white = self._white()
        ratio = white / (_MEDIAN_SE * self._noise * math.sqrt(2.0 / self.window))
        return np.maximum(scale * ratio, 0.25 * white)

    def update(self, camera, valid=None, frame=None, time_s=None) -> List[CameraChange]:
        """Feed rows (T, 3) or one row (3,); returns the changes they raise.

        A row is used once the ``guard`` rows after it have arrived (it is
        not used when one of them, or of the ``guard`` rows before it, has no
        measurement), so a change's ``reported_at`` is the frame of the row
        whose arrival raised it, ``guard`` rows after the row tested last.
        """
        x, ok = _as_numpy(camera, valid)
        if frame is None:
            frame = np.arange(self._n, self._n + len(x))
        frames, times = _frames_times(len(x), frame, time_s)
        self._n = int(frames[-1]) + 1 if len(frames) else self._n
        release = frames
        if self.guard:
            x, ok, frames, times, release = self._release(x, ok, frames, times)
        x, frames, times, release = x[ok], frames[ok], times[ok], release[ok]
        out: List[CameraChange] = []
        i = 0
        while i < len(x):
            if self._noise is None:  # warm-up: collect, then estimate and look back
                j = min(len(x), i + self.warmup - self._len)
                self._append(x[i:j], frames[i:j], times[i:j])
                i = j
                if self._len >= self.warmup:
                    out += [replace(c, reported_at=int(release[j - 1])) for c in self._end_warmup()]
                continue
            j = min(len(x), i + self.refresh - self._rows % self.refresh)
            used, change = self._scan(x[i:j], frames[i:j], times[i:j])
            if change is not None:
                out.append(replace(change, reported_at=int(release[i + used - 1])))
            i += used
            if self._rows % self.refresh == 0:
                self._remeasure()
        self.changes += out
        return out

    def _release(self, x, ok, frames, times):
        """Rows whose ``guard`` followers have arrived, usable or not; the others are held for the next call.

        Returns x, usable, frames, times and, per row, the frame of the row
        that released it.
        """
        g = self.guard
        before = ok & self._unguarded(ok)  # not within ``guard`` rows after a row without a measurement
        hx, hok, hbefore, hf, ht = self._held
        X, OK, B = np.concatenate([hx, x]), np.concatenate([hok, ok]), np.concatenate([hbefore, before])
        F, T = np.concatenate([hf, frames]), np.concatenate([ht, times])
        n = len(X)
        done = max(0, n - g)
        cb = np.concatenate([[0], np.cumsum(~OK)])
        pos = np.arange(done)
        after_bad = cb[np.minimum(pos + g + 1, n)] - cb[pos + 1] > 0
        self._held = (X[done:], OK[done:], B[done:], F[done:], T[done:])
        return X[:done], B[:done] & ~after_bad, F[:done], T[:done], F[np.minimum(pos + g, n - 1)]

    # ----------------------------------------------------------------- internals
    def _unguarded(self, ok: np.ndarray) -> np.ndarray:
        """False for the first ``guard`` rows after each row without a measurement (this batch and the last)."""
        pos = np.arange(len(ok))
        bad = np.where(~ok, pos, -1)
        last_bad = np.maximum.accumulate(bad) if len(ok) else bad
        since = np.where(last_bad >= 0, pos - last_bad, self._since_bad + pos + 1)
        if len(ok):
            self._since_bad = int(since[-1])
        return since > self.guard

    def _append(self, x: np.ndarray, f: np.ndarray, t: np.ndarray) -> None:
        h = self.history
        self._x = np.concatenate([self._x, x])[-h:]
        self._f = np.concatenate([self._f, f])[-h:]
        self._t = np.concatenate([self._t, t])[-h:]
        self._len += len(x)
        self._rows += len(x)

    def _end_warmup(self) -> List[CameraChange]:
        w, m = self.window, self.min_segment
        x = self._x
        self._noise = robust_noise(x)
        sc = _scale(x, self._noise, w, self.n_sigma, self.min_step, m)
        splits, sizes = _detect(x, self._noise, sc, w, self.n_sigma, self.min_step, m)
        self._scale = self._from_offline(sc)
        out = [self._change(int(self._f[k]), float(self._t[k]), s, int(self._f[-1])) for k, s in zip(splits, sizes)]
        if splits:
            self._restart(splits[-1])
        return out

    def _remeasure(self) -> None:
        if len(self._d) >= 256:
            d = self._d
            emp = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0)
            self._scale = np.maximum(emp, 0.25 * self._white())

    def _restart(self, k: int) -> None:
        """Rows k.. of the kept rows become the current stretch."""
        self._x, self._f, self._t = self._x[k:], self._f[k:], self._t[k:]
        self._len = len(self._x)

    def _statistic(self, X: np.ndarray, j: np.ndarray, idx: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """d at rows ``j`` of X (stretch indices ``idx``) per right-part length: d, its scale factor, tested.

        All three are (n, lengths, ...): ``d`` (n, lengths, 3), the factor by
        which the spread of ``d`` exceeds its full-left value (a shorter
        left part) (n, lengths, 3), and whether the stretch is long enough
        for that length (``window`` rows on the left at least) (n, lengths).
        """
        w, L = self.window, self._lengths
        tested = idx[:, None] >= w - 1 + L[None, :]
        nl = np.clip(idx[:, None] + 1 - L[None, :], 1, self.history - L[None, :])
        cs = np.concatenate([np.zeros((1, 3)), np.cumsum(X, axis=0)])
        start = np.maximum(j[:, None] - L[None, :] + 1, 0)  # first row of the right part in X
        left = (cs[start] - cs[np.maximum(start - nl, 0)]) / nl[..., None]
        d = np.empty((len(j), len(L), 3))
        for m, n in enumerate(L):
            win = np.lib.stride_tricks.sliding_window_view(X, int(n), axis=0)[np.maximum(j - n + 1, 0)]  # (n, 3, len)
            d[:, m] = np.sort(win, axis=-1)[..., self.trim:n - self.trim].mean(axis=-1) - left[:, m]
        return d, self._white(nl) / self._white(), tested

    def _scan(self, x: np.ndarray, f: np.ndarray, t: np.ndarray) -> Tuple[int, Optional[CameraChange]]:
        """Test the rows x (appended to the stretch) up to the first alarm; returns (rows used, change)."""
        w = self.window
        n0 = len(self._x)
        X = np.concatenate([self._x, x])
        base = self._len - n0  # stretch index of X[0]
        idx = base + np.arange(n0, len(X))  # stretch index of each new row
        test = idx >= 2 * w - 1
        change = None
        used = len(x)
        if test.any():
            j = np.arange(n0, len(X))[test]  # positions in X
            d, full, tested = self._statistic(X, j, idx[test])
            thr = np.maximum(self.n_sigma * full * self._scale, self.floor * self.min_step)
            hit = np.flatnonzero(np.any((np.abs(d) > thr) & tested[..., None], axis=(1, 2)))
            stop = len(d) if hit.size == 0 else int(hit[0]) + 1
            every = tested[:stop].all(axis=1)  # rows where each length is tested feed the spreads
            self._d = np.concatenate([self._d, (d[:stop] / full[:stop])[every]])[-self.pool:]
            if hit.size:
                p = int(j[hit[0]])  # alarm row in X
                used = p - n0 + 1
                change = self._raise(X[:p + 1], np.concatenate([self._f, f[:used]]),
                                     np.concatenate([self._t, t[:used]]))
                return used, change
        self._append(x, f, t)
        return used, change

    def _raise(self, X: np.ndarray, F: np.ndarray, T: np.ndarray) -> CameraChange:
        w, n = self.window, len(X)
        # The alarm comes once the test window shows the step: it lies among the window's rows (or just before).
        k = _locate(X, self._noise, max(0, n - 3 * w), n, max(1, n - w - max(self.trim, self.extend)), n - 1)
        size = np.median(X[k:], axis=0) - np.median(X[:k], axis=0)
        se = _MEDIAN_SE * self._noise * math.sqrt(1.0 / k + 1.0 / (n - k))
        change = self._change(int(F[k]), float(T[k]), size, int(F[-1]), se)
        h = self.history
        self._rows += n - len(self._x)
        self._x, self._f, self._t = X[k:][-h:], F[k:][-h:], T[k:][-h:]
        self._len = n - k
        return change

    def _change(self, f: int, t: float, size: np.ndarray, now: int, se: Optional[np.ndarray] = None) -> CameraChange:
        se = self._noise * _MEDIAN_SE * math.sqrt(2.0 / self.window) if se is None else se
        return CameraChange(index=-1, frame=f, time_s=t, dtheta_deg=float(size[0]), dx_px=float(size[1]),
                            dy_px=float(size[2]), dx_mm=float(size[1]) * self.mm_per_px,
                            dy_mm=float(size[2]) * self.mm_per_px, reported_at=now, se_dtheta_deg=float(se[0]),
                            se_dx_px=float(se[1]), se_dy_px=float(se[2]))
