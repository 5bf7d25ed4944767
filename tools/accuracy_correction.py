#!/usr/bin/env python
"""Correction accuracy on rendered, tracked runs: the rigid camera model beside the per-segment models.

Each case renders a reference run and a current run of the ``sweep`` program
(the target goes once round the field) through a pinhole camera tilted
``tilt`` degrees over the bed; the current camera is bumped (pan, tilt, roll)
at ``bump_at`` of the run. Both runs are tracked with
:class:`e2h_torch.FiducialDetector` (default config, radius range scaled to the
frame size) straight from the rendered frames (no video codec). The current
run is corrected with ``ReferencePose(offset=None)`` (the offset is
estimated) for each camera model, and per model the tool prints:

- ``offset``: the estimated time offset (true: 0) and whether it was flagged;
- ``changes``: detected changes, ``ok`` if exactly the bump, to +-1 frame;
- ``RMS``: the point RMS (mm) of the corrected current centres against what
  the reference camera measures for the same program: the reference run's
  truth plus its own tracking bias (reference tracked - truth) smoothed over
  15 frames; ``floor``: the current run's own tracking noise (tracked - truth
  minus its 15-frame smoothing), the best any correction can do;
- ``kept``: machine errors injected into the current tracks (a shift along
  x, in image px of 0.05 mm): a short stretch, most of the segment after the
  bump, and a slow drift of 0.02 mm over the run; the share of each that the
  corrected track keeps (the difference of the corrected tracks with and
  without it, projected on it, the run's mean removed from both: a constant
  is indistinguishable from a camera offset).

It also prints the ellipse-centre bias of the tracker against the truth
(RMS of the smoothed reference tracking bias, mm). The ``in-plane`` case is
an untilted camera with a rigid camera offset and bump (the 2-D scene).

    python tools/accuracy_correction.py                 # 1280x720, 100 frames per run, 5 cases
    python tools/accuracy_correction.py --size 640x360 --cases 18deg   # a quick run
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from e2h_torch._cli_common import parse_size
from e2h_torch.config import load_config
from e2h_torch.fiducial import FiducialDetector
from e2h_torch.pinhole import PinholeCamera
from e2h_torch.pose import ReferencePose
from e2h_torch.simulation import RunConfig, render_run
from e2h_torch.track import Track

#: name -> (tilt_deg, (pan, tilt, roll) bump in degrees); None tilt: the untilted 2-D scene.
CASES: Dict[str, Tuple[Optional[float], Tuple[float, float, float]]] = {
    "18deg": (18.0, (0.2, -0.12, 0.4)),
    "15deg": (15.0, (-0.1, 0.3, 0.2)),
    "22deg": (22.0, (0.3, 0.2, -0.1)),
    "25deg": (25.0, (0.4, -0.2, 0.1)),
    "in-plane": (None, (0.0, 0.0, 0.0)),
}
MODELS = ("rigid", "auto", "auto+f")


def _configs(name: str, size: Tuple[int, int], n_frames: int, bump_at: float) -> Tuple[RunConfig, RunConfig, int]:
    h, w = size
    um = 281.25 * 1280 / w
    fps = 25.0
    base = RunConfig(height=h, width=w, um_per_px=um, fps=fps, duration_s=n_frames / fps, program="sweep", seed=3)
    bump_frame = int(round(n_frames * bump_at))
    tilt, bump = CASES[name]
    if tilt is None:
        ref = replace(base, camera=(0.0, 0.0, 0.0))
        cur = replace(base, camera=(0.3, 3.0 * w / 1280, -2.0 * w / 1280), bump_frame=bump_frame,
                      bump=(0.4, 3.0 * w / 1280, 2.0 * w / 1280), seed=4)
        return ref, cur, bump_frame
    cam = PinholeCamera(focal_px=1400.0 * w / 1280, tilt_deg=tilt)
    ref = replace(base, pinhole=cam)
    cur = replace(base, pinhole=replace(cam, bump_frame=bump_frame, bump_rotation_deg=bump), seed=4)
    return ref, cur, bump_frame


def _track(cfg: RunConfig, detector: FiducialDetector) -> Tuple[Track, Dict[str, torch.Tensor]]:
    parts, truth = [], []
    start = 0
    with torch.inference_mode():
        for frames, t in render_run(cfg):
            n = frames.shape[0]
            idx = torch.arange(start, start + n)
            parts.append(Track.from_result(detector(frames), idx, idx.double() / cfg.fps))
            truth.append(t)
            start += n
    cols = {k: torch.cat([getattr(p, k) for p in parts]) for k in ("frame", "time_s", "red", "blue", "radius",
                                                                  "theta_deg", "found", "score")}
    tr = {k: torch.cat([t[k] for t in truth]) for k in ("x_red", "y_red", "x_blue", "y_blue")}
    track = replace(parts[0], **cols, source=f"sweep-{cfg.seed}")
    return track, tr


def _truth_points(t: Dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.stack([torch.stack([t["x_red"], t["y_red"]], -1), torch.stack([t["x_blue"], t["y_blue"]], -1)], 1)


def _smooth(x: np.ndarray, span: int = 15) -> np.ndarray:
    """Centred moving average along axis 0 (NaN-aware, shorter at the ends)."""
    out = np.empty_like(x)
    h = span // 2
    for i in range(len(x)):
        out[i] = np.nanmean(x[max(0, i - h):i + h + 1], axis=0)
    return out


def _points(track: Track) -> np.ndarray:
    return torch.stack([track.red, track.blue], 1).double().numpy()


def _kept(base: Track, moved: Track, inj_px: np.ndarray) -> float:
    d = ((moved.red[:, 0] + moved.blue[:, 0]) - (base.red[:, 0] + base.blue[:, 0])).double().numpy() / 2
    ok = np.isfinite(d)
    a, b = d[ok] - d[ok].mean(), inj_px[ok] - inj_px[ok].mean()
    return float((a * b).sum() / (b * b).sum())


def _inject(track: Track, inj_px: np.ndarray) -> Track:
    sh = torch.zeros(len(track), 2, dtype=track.red.dtype)
    sh[:, 0] = torch.from_numpy(inj_px).to(track.red.dtype)
    return replace(track, red=track.red + sh, blue=track.blue + sh)


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT (default 1280x720; 640x360 for quick runs)")
    p.add_argument("--frames", type=int, default=100, help="frames per run (25 fps)")
    p.add_argument("--bump-at", type=float, default=0.5, help="bump position as a fraction of the run")
    p.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    p.add_argument("--models", nargs="*", default=list(MODELS), choices=("rigid", "auto", "auto+f", "similarity",
                                                                         "affine", "homography"),
                   help="camera models to run (auto+f: auto with the true focal length given)")
    p.add_argument("--cache", default=None, help="folder to keep tracked runs in (reruns skip rendering)")
    args = p.parse_args(argv)
    try:
        h, w = parse_size(args.size, minimum=64)
    except ValueError as exc:
        p.error(str(exc))
    cfg = load_config()
    cfg["fiducial"]["radius_range"] = [15.0 * w / 1280, 35.0 * w / 1280]
    detector = FiducialDetector.from_config(cfg)
    print(f"sweep program, {w}x{h}, {args.frames} frames per run, bump at frame "
          f"{int(round(args.frames * args.bump_at))}; tracked with FiducialDetector (no codec)")
    for name in args.cases:
        t0 = time.perf_counter()
        ref_cfg, cur_cfg, bump_frame = _configs(name, (h, w), args.frames, args.bump_at)
        mm = ref_cfg.mm_per_px
        runs = {}
        for which, c in (("ref", ref_cfg), ("cur", cur_cfg)):
            path = Path(args.cache) / f"{name}-{w}x{h}-{args.frames}-{which}.pt" if args.cache else None
            if path is not None and path.exists():
                runs[which] = torch.load(path, weights_only=False)
            else:
                runs[which] = _track(c, detector)
                if path is not None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    torch.save(runs[which], path)
        (ref, ref_t), (cur, cur_t) = runs["ref"], runs["cur"]
        ref_bias = _smooth(_points(ref) - _truth_points(ref_t).numpy())
        target = _truth_points(ref_t).numpy() + ref_bias
        cur_err = _points(cur) - _truth_points(cur_t).numpy()
        floor = math.sqrt(np.nanmean(np.sum((cur_err - _smooth(cur_err)) ** 2, -1))) * mm
        bias = math.sqrt(np.nanmean(np.sum(ref_bias ** 2, -1))) * mm
        n = len(cur)
        t = np.arange(n, dtype=np.float64)
        seg_len = n - bump_frame
        injections = {
            "short": ((t >= 0.2 * bump_frame) & (t < 0.2 * bump_frame + 10)) * 0.05 / mm,
            "most-seg": ((t >= bump_frame + 0.25 * seg_len) & (t < n - 2)) * 0.05 / mm,
            "drift": 0.02 * t / (n - 1) / mm,
        }
        print(f"\n{name}: tilt {CASES[name][0]}, bump {CASES[name][1]}; ellipse-centre bias of the tracker "
              f"{bias:.4f} mm RMS; floor {floor:.4f} mm ({time.perf_counter() - t0:.0f} s to render and track)")
        print("model        offset  changes        RMS mm   kept short / most-seg / drift")
        for model in args.models:
            for mode in ("segments",) + (("per-frame",) if model == "rigid" else ()):
                focal = cur_cfg.pinhole.focal_px if (model == "auto+f" and cur_cfg.pinhole is not None) else None
                try:
                    pose = ReferencePose(ref, (h, w), camera_model=model.replace("+f", ""), mode=mode,
                                         focal_px=focal)
                    res = pose(cur)
                except ValueError as exc:
                    print(f"{model:12s} refused: {exc}")
                    continue
                cor = _points(res.corrected)
                rms = math.sqrt(np.nanmean(np.sum((cor - target) ** 2, -1))) * mm
                found = [c.frame for c in res.changes]
                ok = "ok" if len(found) == 1 and abs(found[0] - bump_frame) <= 1 else "WRONG"
                kept = []
                for inj in injections.values():
                    moved = pose(_inject(cur, inj), offset=res.offset).corrected
                    base = pose(cur, offset=res.offset).corrected
                    kept.append(100 * _kept(base, moved, inj))
                label = model if mode == "segments" else "per-frame"
                print(f"{label:12s} {res.offset:4d}{'?' if res.offset_ambiguous else ' '}  {str(found):10s} {ok:5s} "
                      f"{rms:.4f}   {kept[0]:4.0f}% / {kept[1]:4.0f}% / {kept[2]:4.0f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
