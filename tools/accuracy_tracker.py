#!/usr/bin/env python
"""Tracker accuracy against ground truth, side by side with two OpenCV pipelines.

For each condition a synthetic run (``e2h_torch.simulation``) is rendered,
encoded as H.264 (the codec is part of the test: it alone limits an ideal
estimator to about 0.03 px), decoded once, and the same decoded frames go to:

- ``e2h``: :class:`e2h_torch.FiducialDetector` with the default config;
- ``cv2-hough``: what a practitioner writes with OpenCV: ``medianBlur(5)``,
  HSV masks (red: H <= 10 or H >= 170; blue: 100 <= H <= 130; S >= 90,
  V >= 40), ``GaussianBlur`` of the mask, ``HoughCircles(HOUGH_GRADIENT,
  dp=1, minDist=2 r_max, param1=100, param2=12, radius range)``, strongest
  circle per colour;
- ``cv2-moments``: the same HSV masks, the largest external contour, its
  centroid from ``cv2.moments`` (found if its area is at least 30% of a disk
  of radius r_min).

Per method and condition it prints centre RMSE (px and mm) and theta RMSE
(deg) over frames where the disk is at least 70% visible and found,
detection rate on those frames, false detections (found while less than 30%
visible, or more than 3 px from the truth), and frames per second (decode
excluded).

    python tools/accuracy_tracker.py                  # all conditions, 2 s each
    python tools/accuracy_tracker.py --duration 4 --json accuracy.json
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

import cv2
import numpy as np
import torch

from e2h_torch.config import load_config
from e2h_torch.fiducial import FiducialDetector
from e2h_torch.io import VideoReader, write_video
from e2h_torch.peers import cv2_hough, cv2_moments
from e2h_torch.simulation import RunConfig, render_run

CONDITIONS: Dict[str, dict] = {
    "normal (rotation)": dict(program="rotation"),
    "shift+rotate 0.5 mm": dict(program="shift_rotate"),
    "fine shift 0.05 mm": dict(program="fine_shift"),
    "vibration + bump": dict(program="rotation", vibration_px=0.4, bump_frame=25),
    "blur 1 px": dict(program="rotation", blur_sigma=1.0),
    "hard: noise 8": dict(program="rotation", noise_sigma=8.0),
    "hard: flicker + drift": dict(program="rotation", flicker=0.08, light_drift=0.25),
    "hard: tool over red": dict(program="static", tool=True),
}
HARD = {k for k in CONDITIONS if k.startswith("hard")}


def e2h(detector: FiducialDetector) -> Callable[[np.ndarray, float, float], np.ndarray]:
    def run(frames: np.ndarray, r_min: float, r_max: float) -> np.ndarray:
        out = []
        with torch.inference_mode():
            x = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()
            for s in range(0, len(x), 16):
                res = detector(x[s : s + 16])
                out.append(torch.stack([res.red, res.blue], dim=1).double().numpy())
        return np.concatenate(out)

    return run


def score(est: np.ndarray, truth: Dict[str, np.ndarray], mm_per_px: float) -> Dict[str, float]:
    true = np.stack([np.stack([truth["x_red"], truth["y_red"]], 1), np.stack([truth["x_blue"], truth["y_blue"]], 1)], 1)
    vis = np.stack([truth["visible_red"], truth["visible_blue"]], 1)
    found = np.isfinite(est).all(axis=2)
    err = np.linalg.norm(np.where(found[..., None], est - true, 0.0), axis=2)
    gross = found & (err > 3.0)
    false = (found & (vis < 0.3)) | (gross & (vis >= 0.3))
    eligible = vis >= 0.7
    good = eligible & found & ~gross
    rmse = float(np.sqrt(np.mean(err[good] ** 2))) if good.any() else math.nan
    both = good.all(axis=1)
    if both.any():
        th = np.degrees(np.arctan2(est[both, 0, 1] - est[both, 1, 1], est[both, 0, 0] - est[both, 1, 0]))
        dth = (th - truth["theta_deg"][both] + 180) % 360 - 180
        th_rmse = float(np.sqrt(np.mean(dth ** 2)))
    else:
        th_rmse = math.nan
    return {"rmse_px": rmse, "rmse_mm": rmse * mm_per_px, "theta_rmse_deg": th_rmse,
            "detection_rate": float((found & eligible).sum() / max(1, eligible.sum())), "false": int(false.sum())}


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=2.0, help="seconds per condition")
    p.add_argument("--fps", type=float, default=25.0)
    p.add_argument("--crf", type=int, default=18, help="H.264 quality of the test videos")
    p.add_argument("--conditions", default=None, help="comma-separated subset of condition names")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    cfg = load_config()
    det = FiducialDetector.from_config(cfg).eval()
    r_min, r_max = cfg["fiducial"]["radius_range"]
    methods = {"e2h": e2h(det), "cv2-hough": cv2_hough, "cv2-moments": cv2_moments}
    names = list(CONDITIONS) if not args.conditions else [c.strip() for c in args.conditions.split(",")]
    results = []
    print(f"# tracker accuracy: 1280x720 H.264 crf {args.crf}, {args.duration:g} s at {args.fps:g} fps per condition; "
          f"torch {torch.__version__} ({torch.get_num_threads()} threads), OpenCV {cv2.__version__}")
    print(f"{'condition':24s} {'method':12s} {'RMSE px':>8s} {'RMSE mm':>8s} {'theta deg':>9s} {'detect':>7s} "
          f"{'false':>5s} {'fps':>7s}")
    with tempfile.TemporaryDirectory() as tmp:
        for k, name in enumerate(names):
            run = RunConfig(duration_s=args.duration, fps=args.fps, seed=10 + k, **CONDITIONS[name])
            truth: Dict[str, List[np.ndarray]] = {}
            frames = []
            for f, rows in render_run(run):
                frames.append(f)
                for c, v in rows.items():
                    truth.setdefault(c, []).append(v.numpy())
            t = {c: np.concatenate(v) for c, v in truth.items()}
            video = Path(tmp) / f"c{k}.mp4"
            write_video(video, torch.cat(frames), fps=run.fps, crf=args.crf)
            with VideoReader(video, chunk_size=1000) as r:
                decoded = torch.cat([c.frames for c in r]).permute(0, 2, 3, 1).contiguous().numpy()
            for m, fn in methods.items():
                t0 = time.perf_counter()
                est = fn(decoded, r_min, r_max)
                dt = time.perf_counter() - t0
                s = score(est, t, run.mm_per_px)
                s.update(condition=name, method=m, fps=len(decoded) / dt, hard=name in HARD)
                results.append(s)
                print(f"{name:24s} {m:12s} {s['rmse_px']:8.4f} {s['rmse_mm']:8.5f} {s['theta_rmse_deg']:9.4f} "
                      f"{100 * s['detection_rate']:6.1f}% {s['false']:5d} {s['fps']:7.1f}")
    print("\nratios of centre RMSE (peer / e2h):")
    for name in names:
        rows = {r["method"]: r for r in results if r["condition"] == name}
        base = rows["e2h"]["rmse_px"]
        print(f"  {name:24s} " + "  ".join(f"{m} {rows[m]['rmse_px'] / base:6.1f}x" for m in rows if m != "e2h"))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
