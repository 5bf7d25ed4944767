"""False alarms and detection of the online camera change detector on 24 h of simulated tracks.

The tracks of a static red/blue target (1280x720 camera, 142 px between the
disk centres, 30 fps) are simulated with what a day beside a machine brings:

* tracker noise 0.02-0.03 px per coordinate (slowly varying), scaled up by
  light flicker (per-frame gain jitter of 5 % and dim flashes of 1-3 frames);
* vibration while the machine runs (cycles of 3-10 min on, 1-5 min off):
  0.1-0.3 px translation at 7.3 Hz (x) and 9.6 Hz (y), 0.002 deg rotation;
* occlusions of one disk (one every 10 min on average, 1-20 s): the disk is
  not found, and in the 2 frames on either side it is found off-centre by
  0.3-1.5 px (partly hidden);
* missing frames: 0.2 % of frames dropped at random, and a 0.5-3 s stream
  gap once an hour on average;
* slow thermal drift: 0.1 px/h in x, -0.06 px/h in y, 0.004 deg/h.

The reference is the pose of the first 30 frames (``--reference self``). The
per-frame rigid transforms go through :class:`~e2h_torch.changes.OnlineChangeDetector`
in chunks of 65536 frames. A first day without bumps counts false alarms; a
second day (same conditions, another seed) has a camera bump every minute,
cycling through 0.3, 0.5, 1, 2, 5 px (random direction) and 0.03, 0.05, 0.1,
0.2, 0.5 deg, each undone by the opposite bump a minute later (144 bumps of
each size). A bump counts as detected when a change is reported after it
and before the next bump, located within ``window`` frames of it (see
:func:`score_bumps`); latency is the reporting frame minus the first frame
that shows the bump with both disks found (frames, at the stream's rate).

    OMP_NUM_THREADS=1 python tools/false_alarms.py                 # 24 h, default settings
    OMP_NUM_THREADS=1 python tools/false_alarms.py --hours 1 --window 15
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from e2h_torch.changes import OnlineChangeDetector  # noqa: E402
from e2h_torch.geometry import image_center, rigid_from_pairs  # noqa: E402

H, W = 720, 1280
TRANSLATIONS_PX = (0.3, 0.5, 1.0, 2.0, 5.0)
ROTATIONS_DEG = (0.03, 0.05, 0.1, 0.2, 0.5)


def _episodes(g: np.random.Generator, n: int, mean_gap: float, lo: float, hi: float) -> List[Tuple[int, int]]:
    """Random [start, stop) frame intervals: exponential gaps of mean ``mean_gap`` frames, lengths U(lo, hi)."""
    out, t = [], 0.0
    while True:
        t += g.exponential(mean_gap)
        if t >= n:
            return out
        length = int(g.uniform(lo, hi))
        out.append((int(t), min(n, int(t) + max(1, length))))
        t += length


def _rotate(p: np.ndarray, deg: np.ndarray) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], 1)


def simulate(hours: float, fps: float, seed: int, bumps: bool) -> Dict[str, np.ndarray]:
    """Delivered frames of a day: frame, time_s, red, blue (NaN where not found), bump frames and sizes."""
    g = np.random.default_rng(seed)
    n = int(round(hours * 3600 * fps))
    t = np.arange(n) / fps
    cam = np.zeros((n, 3))
    cam[:, 0] = 0.004 * t / 3600
    cam[:, 1] = 0.1 * t / 3600
    cam[:, 2] = -0.06 * t / 3600
    on, k = True, 0
    while k < n:  # machine cycles: vibration while running
        length = int(g.uniform(180, 600) * fps) if on else int(g.uniform(60, 300) * fps)
        if on:
            s = slice(k, min(n, k + length))
            a = g.uniform(0.1, 0.3)
            ph = g.uniform(0, 2 * np.pi, 3)
            cam[s, 1] += a * np.sin(2 * np.pi * 7.3 * t[s] + ph[0])
            cam[s, 2] += a * np.sin(2 * np.pi * 9.6 * t[s] + ph[1])
            cam[s, 0] += 0.002 * np.sin(2 * np.pi * 7.3 * t[s] + ph[2])
        k += length
        on = not on
    bump_frames, bump_sizes = [], []
    if bumps:
        sizes = [(0.0, s) for s in TRANSLATIONS_PX] + [(s, 0.0) for s in ROTATIONS_DEG]
        for j, f in enumerate(range(int(60 * fps), n - int(5 * fps), int(60 * fps))):
            rot, px = sizes[(j // 2) % len(sizes)]
            if j % 2 == 0:
                a = g.uniform(0, 2 * np.pi)
                step = np.array([rot * (1 if g.random() < 0.5 else -1), px * math.cos(a), px * math.sin(a)])
            else:
                step = -bump_sizes[-1]
            cam[f:] += step
            bump_frames.append(f)
            bump_sizes.append(step)
    # Target (static) through the camera: p = R(dtheta)(p_ref - c) + c + d.
    c = np.array([(W - 1) / 2, (H - 1) / 2])
    mid, half, phi = np.array([640.0, 380.0]), 71.0, math.radians(20.0)
    u = np.array([math.cos(phi), math.sin(phi)])
    pts = []
    for p0 in (mid + half * u, mid - half * u):
        pts.append(_rotate(np.broadcast_to(p0 - c, (n, 2)), cam[:, 0]) + c + cam[:, 1:])
    red, blue = pts
    # Tracker noise, raised by flicker.
    sigma = 0.025 + 0.005 * np.sin(2 * np.pi * t / (3 * 3600) + g.uniform(0, 2 * np.pi))
    gain = 1.0 + 0.05 * g.standard_normal(n)
    for a, b in _episodes(g, n, 180 * fps, 1, 4):
        gain[a:b] = 0.6
    sigma = sigma / np.clip(gain, 0.3, None)
    red = red + sigma[:, None] * g.standard_normal((n, 2))
    blue = blue + sigma[:, None] * g.standard_normal((n, 2))
    # Occlusions of one disk: missing, off-centre at the edges.
    for a, b in _episodes(g, n, 600 * fps, 1 * fps, 20 * fps):
        disk = red if g.random() < 0.5 else blue
        ang = g.uniform(0, 2 * np.pi)
        off = g.uniform(0.3, 1.5) * np.array([math.cos(ang), math.sin(ang)])
        disk[a:b] = np.nan
        for s in (slice(max(0, a - 2), a), slice(b, min(n, b + 2))):
            disk[s] += off
    # Missing frames and stream gaps.
    keep = g.random(n) >= 0.002
    for a, b in _episodes(g, n, 3600 * fps, 0.5 * fps, 3 * fps):
        keep[a:b] = False
    keep[:30] = True
    idx = np.flatnonzero(keep)
    return {"frame": idx, "time_s": t[idx], "red": red[idx], "blue": blue[idx],
            "bump_frame": np.asarray(bump_frames, np.int64), "bump": np.asarray(bump_sizes).reshape(-1, 3)}


def camera_series(sim: Dict[str, np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    """(N, 3) rigid transforms against the pose of the first 30 frames, (N,) valid."""
    red, blue = torch.from_numpy(sim["red"]), torch.from_numpy(sim["blue"])
    ref_red = red[:30].nanmean(0)
    ref_blue = blue[:30].nanmean(0)
    cam, valid = rigid_from_pairs(ref_red, ref_blue, red, blue, image_center(H, W))
    return cam.numpy(), valid.numpy()


def run_detector(sim: Dict[str, np.ndarray], det: OnlineChangeDetector, chunk: int = 65536):
    """Feed the day's transforms in chunks; returns (changes, (N,) valid, detector seconds)."""
    cam, valid = camera_series(sim)
    t0 = time.perf_counter()
    changes = []
    for i in range(0, len(cam), chunk):
        s = slice(i, i + chunk)
        changes += det.update(cam[s], valid[s], frame=sim["frame"][s], time_s=sim["time_s"][s])
    return changes, valid, time.perf_counter() - t0


def score_bumps(sim: Dict[str, np.ndarray], valid: np.ndarray, changes, window: int,
                guard: int) -> Tuple[List[dict], list]:
    """Per bump size: detection rate, latency and location error (frames); and the unmatched changes.

    A bump is seen at the first frame at or after it with both disks found
    (a bump while a disk is hidden or the stream is down waits for it to come
    back). A change matches the bump when it is reported after the bump and
    before the next one, and located between ``window`` frames before the
    bump and ``window`` frames after the first frame the detector can use
    (the frame it is seen at, or ``guard`` measured frames later after a
    hidden disk); one change per bump. Latency counts from the frame the bump
    is seen at; the location error is the located frame minus that frame.
    """
    bf, bs = sim["bump_frame"], sim["bump"]
    seen = sim["frame"][valid]
    i_first = np.minimum(np.searchsorted(seen, bf), len(seen) - 1)
    first = seen[i_first]
    usable = np.where(first == bf, first, seen[np.minimum(i_first + guard, len(seen) - 1)])
    reported = np.array([c.frame for c in changes], np.int64)
    at = np.array([c.reported_at for c in changes], np.int64)
    matched = np.zeros(len(changes), bool)
    rows: Dict[Tuple[str, float], dict] = {}
    for j, f in enumerate(bf):
        nxt = bf[j + 1] if j + 1 < len(bf) else np.iinfo(np.int64).max
        hit = np.flatnonzero((reported >= f - window) & (reported <= usable[j] + window) & (at >= f) & (at < nxt)
                             & ~matched)
        rot, tr = abs(bs[j][0]), float(np.hypot(bs[j][1], bs[j][2]))
        key = ("deg", round(rot, 3)) if rot > 0 else ("px", round(tr, 3))
        r = rows.setdefault(key, {"unit": key[0], "size": key[1], "bumps": 0, "found": 0, "latency": [],
                                  "location": []})
        r["bumps"] += 1
        if hit.size:
            matched[hit[0]] = True
            r["found"] += 1
            r["latency"].append(int(at[hit[0]] - first[j]))
            r["location"].append(int(reported[hit[0]] - first[j]))
    out = []
    for key in sorted(rows):
        r = rows[key]
        lat = np.asarray(r.pop("latency"), np.float64)
        loc = np.abs(np.asarray(r.pop("location"), np.float64))
        r["rate"] = r["found"] / r["bumps"]
        r["latency_median"] = float(np.median(lat)) if lat.size else math.nan
        r["latency_max"] = float(lat.max()) if lat.size else math.nan
        r["location_error_median"] = float(np.median(loc)) if loc.size else math.nan
        r["location_error_max"] = float(loc.max()) if loc.size else math.nan
        out.append(r)
    return out, [c for c, m in zip(changes, matched) if not m]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hours", type=float, default=24.0)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--window", type=int, default=None, help="detector window (default: the detector's)")
    p.add_argument("--n-sigma", type=float, default=None, help="detector threshold (default: the detector's)")
    p.add_argument("--extend", type=int, default=None,
                   help="longer right parts tested besides the window (default: the detector's)")
    p.add_argument("--no-bumps", action="store_true", help="only the false-alarm day")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    a = p.parse_args(argv)
    kw = {k: v for k, v in (("window", a.window), ("n_sigma", a.n_sigma), ("extend", a.extend)) if v is not None}
    report: Dict[str, object] = {"hours": a.hours, "fps": a.fps, "settings": kw or "defaults"}
    t0 = time.perf_counter()
    sim = simulate(a.hours, a.fps, a.seed, bumps=False)
    tsim = time.perf_counter() - t0
    det = OnlineChangeDetector(**kw)
    changes, _, tdet = run_detector(sim, det)
    n = int(round(a.hours * 3600 * a.fps))
    per_day = len(changes) * 24.0 / a.hours
    print(f"no bumps: {n} frames ({len(sim['frame'])} delivered), seed {a.seed}, window {det.window}, "
          f"n_sigma {det.n_sigma:g}, extend {det.extend}: "
          f"{len(changes)} false alarm(s) = {per_day:.2f} per 24 h; simulated in {tsim:.1f} s, "
          f"detector {tdet:.1f} s ({len(sim['frame']) / tdet / 1e3:.0f} k frames/s)")
    for c in changes[:10]:
        print(f"  false alarm at frame {c.frame}: dtheta {c.dtheta_deg:+.4f} deg, dx {c.dx_px:+.3f}, dy {c.dy_px:+.3f} px")
    report.update(frames=n, false_alarms=len(changes), false_alarms_per_24h=per_day, detector_s=tdet)
    if not a.no_bumps:
        sim = simulate(a.hours, a.fps, a.seed + 1, bumps=True)
        changes, valid, tdet = run_detector(sim, OnlineChangeDetector(**kw))
        rows, extra = score_bumps(sim, valid, changes, det.window, det.guard)
        print(f"bumps: {len(sim['bump_frame'])}, changes matching no bump: {len(extra)}; latency bound window + 0.1 s "
              f"= {det.window + 0.1 * a.fps:.0f} frames")
        bf = sim["bump_frame"]
        for c in extra[:10]:
            j = int(np.argmin(np.abs(bf - c.frame)))
            print(f"  unmatched change at frame {c.frame} (reported at {c.reported_at}; bump at {bf[j]}, "
                  f"{sim['bump'][j].round(3).tolist()}): dtheta {c.dtheta_deg:+.4f} deg, dx {c.dx_px:+.3f}, "
                  f"dy {c.dy_px:+.3f} px")
        print("| bump | detected | latency median | latency max | location error median | max |")
        print("|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['size']:g} {r['unit']} | {r['found']}/{r['bumps']} = {100 * r['rate']:.1f} % | "
                  f"{r['latency_median']:.0f} | {r['latency_max']:.0f} | {r['location_error_median']:.0f} | "
                  f"{r['location_error_max']:.0f} |")
        big = [r for r in rows if r["size"] >= det.min_step[0 if r["unit"] == "deg" else 1] - 1e-9]
        lat_max = max((r["latency_max"] for r in big if r["found"]), default=math.nan)
        bound = det.window + 0.1 * a.fps
        print(f"bumps >= min_step: {sum(r['found'] for r in big)} of {sum(r['bumps'] for r in big)} detected, "
              f"latency at most {lat_max:.0f} frames (bound {bound:.0f})")
        report.update(bumps=rows, unmatched_changes_with_bumps=len(extra), latency_max_min_step=lat_max)
    print(f"total {time.perf_counter() - t0:.1f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
