#!/usr/bin/env python
"""FiducialDetector's CPU time per frame under other thread rules, side by side in one run.

A detector call on CPU gives its torch operations and its per-image work
(OpenCV kernels, hybrid median tiles) threads by the frames' size
(``_backends.TORCH_PIXELS_PER_THREAD`` per torch thread, counted on one
coarse sub-batch of at most ``fiducial.CPU_CHUNK`` frames;
``_backends.IMAGE_PIXELS_PER_THREAD`` per image thread). This tool times
the same call with those constants set otherwise, the rules in turn (a warm
loop of each, the order alternating over the repeats, as ``e2h-torch bench``
times its fair mode), on the synthetic frames of ``e2h-torch bench``:

- ``default``: the module's constants;
- ``torch-4``: one torch thread per four 720p frames of a sub-batch (two
  threads for a sub-batch of eight 720p frames on a 2-core machine);
- ``torch-all``: the torch operations on all the user's threads;
- ``torch-1``: the torch operations on one thread, the per-image work as by
  default;
- ``one``: everything on one thread.

It prints ms per frame (median and minimum over the repeats) and each rule's
ratio to ``default``. ``--load N`` runs it beside N busy processes (one core's
worth of pure-Python spin each), as ``e2h-torch bench --load`` does.

    python tools/detector_threads.py --batch 8 --size 720x1280
    python tools/detector_threads.py --batch 8,32 --load 1
    python tools/detector_threads.py --batch 2,8 --size 2160x3840
"""
from __future__ import annotations

import argparse
import statistics
import time
from typing import Dict, List, Tuple

import torch

import e2h_torch.fiducial as fid
from e2h_torch import _backends
from e2h_torch._bench_timing import alternating_orders, busy_processes
from e2h_torch.bench import make_frames
from e2h_torch.config import load_config

P720 = 1280 * 720


def rules() -> Dict[str, Tuple[int, int]]:
    """Name -> (TORCH_PIXELS_PER_THREAD, IMAGE_PIXELS_PER_THREAD)."""
    default = (_backends.TORCH_PIXELS_PER_THREAD, _backends.IMAGE_PIXELS_PER_THREAD)
    return {"default": default, "torch-4": (4 * P720, default[1]), "torch-all": (1, default[1]),
            "torch-1": (2**62, default[1]), "one": (2**62, 2**62)}


def time_rules(batch: int, size: Tuple[int, int], repeat: int, calls: int) -> Dict[str, List[float]]:
    """ms per frame of each rule, one figure per repeat (the median call of a warm loop)."""
    det = fid.FiducialDetector.from_config(load_config()).eval()
    x = torch.from_numpy(make_frames(batch, size)).permute(0, 3, 1, 2).contiguous()
    named = rules()
    names = list(named)
    out: Dict[str, List[float]] = {n: [] for n in names}
    saved = (_backends.TORCH_PIXELS_PER_THREAD, _backends.IMAGE_PIXELS_PER_THREAD)
    try:
        with torch.inference_mode():
            for order in alternating_orders(len(names), repeat):
                for i in order:
                    _backends.TORCH_PIXELS_PER_THREAD, _backends.IMAGE_PIXELS_PER_THREAD = named[names[i]]
                    det(x)  # warm-up
                    times = []
                    for _ in range(calls):
                        t0 = time.perf_counter()
                        det(x)
                        times.append(time.perf_counter() - t0)
                    out[names[i]].append(1e3 * statistics.median(times) / batch)
    finally:
        _backends.TORCH_PIXELS_PER_THREAD, _backends.IMAGE_PIXELS_PER_THREAD = saved
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", default="8", help="comma-separated batch sizes")
    p.add_argument("--size", default="720x1280", help="frame size HxW")
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--calls", type=int, default=3, help="timed calls per warm loop")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: as the environment sets)")
    p.add_argument("--load", type=int, default=0, help="busy processes beside the timing")
    args = p.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.lower().split("x"))
    print(f"# FiducialDetector ms/frame by thread rule: {w}x{h}, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), {args.load} busy processes; median (min) over {args.repeat} "
          f"repeats of {args.calls} calls")
    print(f"{'batch':>5s}  {'rule':10s} {'ms/frame':>9s} {'(min)':>8s} {'vs default':>11s}")
    with busy_processes(args.load):
        for b in (int(v) for v in args.batch.split(",")):
            res = time_rules(b, (h, w), args.repeat, args.calls)
            base = statistics.median(res["default"])
            for name, v in res.items():
                med = statistics.median(v)
                print(f"{b:5d}  {name:10s} {med:9.2f} {min(v):8.2f} {med / base:10.2f}x")


if __name__ == "__main__":
    main()
