#!/usr/bin/env python
"""Where FiducialDetector's time goes, stage by stage, on the frames of the accuracy tools.

Renders the runs of ``tools/accuracy_tracker.py`` (H.264-encoded and decoded
once; decoding is not timed), then runs the detector (default config, under
``torch.inference_mode``, the way ``e2h-torch track`` runs it) in batches of
``--batch`` frames under ``torch.profiler`` and prints, per stage, the time
per frame (the range's duration on the calling thread, whatever the number of
threads) and its share of the detector's wall time. The profiler adds a few
microseconds to each torch operation, most to the stages made of many small
ones (the fits). The stages are the detector's ``record_function`` ranges:

- ``downsample``, ``filter``, ``colour``, ``coarse_hough``, ``ellipse_start``:
  the coarse stage (area average, hybrid median, ink evidence, circle Hough,
  the ellipse fit's start from the evidence moments);
- ``fine``: the fine stage, split into ``crops`` (crops, their filter and
  luma), ``edge_points`` (sub-pixel Canny points), ``circle_fit`` and
  ``ellipse_fit``; the rest of ``fine`` is its host-side glue;
- ``other``: what lies outside these ranges (argument checks, sub-batching,
  the result's assembly).

It also prints the timed pass's kernel (system) time and minor page faults per
frame: ``E2H_TORCH_MALLOC=default`` runs it with glibc's own malloc thresholds
instead of the ones importing e2h_torch sets (``e2h_torch._allocator``).

    OMP_NUM_THREADS=1 python tools/profile_detector.py              # 1 thread
    E2H_TORCH_MALLOC=default OMP_NUM_THREADS=1 python tools/profile_detector.py
    python tools/profile_detector.py --batch 8 --duration 2 --threads 2
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy_tracker import CONDITIONS, render_decoded  # noqa: E402  (a sibling tool)

from e2h_torch import _allocator  # noqa: E402
from e2h_torch.config import load_config  # noqa: E402
from e2h_torch.fiducial import FiducialDetector  # noqa: E402
from e2h_torch.simulation import RunConfig  # noqa: E402

COARSE = ("downsample", "filter", "colour", "coarse_hough", "ellipse_start")
FINE = ("crops", "edge_points", "circle_fit", "ellipse_fit")


def stage_times(detector: FiducialDetector, frames: torch.Tensor, batch: int) -> Dict[str, float]:
    """Seconds per stage over one pass of ``frames`` (T, 3, H, W) in batches of ``batch``; "wall": the pass."""
    with torch.inference_mode():
        for s in range(0, min(len(frames), 2 * batch), batch):  # warm-up (first-call allocations)
            detector(frames[s : s + batch])
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            r0 = resource.getrusage(resource.RUSAGE_SELF)
            t0 = time.perf_counter()
            for s in range(0, len(frames), batch):
                detector(frames[s : s + batch])
            wall = time.perf_counter() - t0
            r1 = resource.getrusage(resource.RUSAGE_SELF)
    out: Dict[str, float] = defaultdict(float)
    for e in prof.key_averages():
        for prefix in ("e2h.fiducial.", "e2h.fine."):
            if e.key.startswith(prefix):
                out[e.key[len(prefix):]] += e.cpu_time_total / 1e6
    out["wall"] = wall
    out["faults"] = float(r1.ru_minflt - r0.ru_minflt)
    out["system"] = r1.ru_stime - r0.ru_stime
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=32, help="frames per detector call (e2h-torch track: 32)")
    p.add_argument("--duration", type=float, default=2.0, help="seconds per condition")
    p.add_argument("--fps", type=float, default=25.0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: as the environment sets)")
    p.add_argument("--conditions", default=None, help="comma-separated subset of the accuracy tool's conditions")
    args = p.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    names = list(CONDITIONS) if not args.conditions else [c.strip() for c in args.conditions.split(",")]
    detector = FiducialDetector.from_config(load_config()).eval()
    totals: Dict[str, float] = defaultdict(float)
    n = 0
    with tempfile.TemporaryDirectory() as tmp:
        for k, name in enumerate(names):
            run = RunConfig(duration_s=args.duration, fps=args.fps, seed=10 + k, **CONDITIONS[name])
            decoded, _ = render_decoded(run, Path(tmp) / f"p{k}.mp4", 18)
            frames = torch.from_numpy(decoded).permute(0, 3, 1, 2).contiguous()
            for key, v in stage_times(detector, frames, args.batch).items():
                totals[key] += v
            n += len(frames)
    wall = totals["wall"]
    print(f"# FiducialDetector stages: {n} frames of {len(names)} accuracy-tool runs, batch {args.batch}, "
          f"torch {torch.__version__} ({torch.get_num_threads()} threads); decoding not timed")
    print(f"{'stage':22s} {'ms/frame':>9s} {'share':>7s}")
    rows: List[str] = []
    inside = 0.0
    for key in COARSE + ("fine",):
        inside += totals[key]
        rows.append(f"{key:22s} {1e3 * totals[key] / n:9.2f} {100 * totals[key] / wall:6.1f}%")
        if key == "fine":
            parts = sum(totals[f] for f in FINE)
            for f in FINE:
                rows.append(f"  {f:20s} {1e3 * totals[f] / n:9.2f} {100 * totals[f] / wall:6.1f}%")
            rows.append(f"  {'host-side glue':20s} {1e3 * (totals['fine'] - parts) / n:9.2f} "
                        f"{100 * (totals['fine'] - parts) / wall:6.1f}%")
    rows.append(f"{'other':22s} {1e3 * max(0.0, wall - inside) / n:9.2f} {100 * max(0.0, wall - inside) / wall:6.1f}%")
    rows.append(f"{'detector (wall)':22s} {1e3 * wall / n:9.2f} {100.0:6.1f}%  ({n / wall:.1f} frames/s)")
    rows.append(f"kernel (system) time {1e3 * totals['system'] / n:.2f} ms/frame, {totals['faults'] / n:.0f} minor page "
                f"faults/frame; glibc malloc thresholds {'set' if _allocator.APPLIED else 'as glibc sets them'} "
                f"(E2H_TORCH_MALLOC=default keeps glibc's)")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
