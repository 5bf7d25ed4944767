#!/usr/bin/env python
"""Learn the colour segmentation by gradient descent through the differentiable path.

The red/blue ink evidence of :class:`e2h_torch.ColourSegmenter` (a sigmoid of
the chromaticity excess with a learnable threshold and softness per colour)
starts from deliberately bad parameters (threshold 0.6: most blue ink and the
anti-aliased rims fall below it) and is fitted with Adam to the ground-truth ink
coverage of synthetic frames (binary cross-entropy against the supersampled
disk coverage). On 640x360 frames the loss falls from 0.0046 to 0.0003 in 80
steps (below 0.001 within 30), and the detector built with the learnt segmenter
finds all disks again (4 of 8 before).

    python tools/train_colour.py                 # 640x360 frames, 80 steps
    python tools/train_colour.py --steps 40 --size 320x180
"""
from __future__ import annotations

import argparse
import sys
from typing import List, Optional

import torch
import torch.nn.functional as F

from e2h_torch.fiducial import ColourSegmenter, FiducialDetector
from e2h_torch.simulation import RunConfig, render_run
from e2h_torch.synthetic import disk_coverage


def training_data(width: int, height: int, frames: int, seed: int = 0):
    cfg = RunConfig(height=height, width=width, um_per_px=281.25 * 1280 / width, fps=10.0, duration_s=frames / 10,
                    flicker=0.05, light_drift=0.2, blur_sigma=0.7, noise_sigma=3.0, seed=seed)
    x, truth = next(render_run(cfg, chunk_size=frames))
    target = torch.zeros(frames, 2, height, width)
    for i in range(frames):
        for k, c in enumerate(("red", "blue")):
            target[i, k] = disk_coverage(height, width, float(truth[f"x_{c}"][i]), float(truth[f"y_{c}"][i]),
                                         float(truth[f"r_{c}"][i]), dtype=torch.float32)
    return x, target, truth


def train(steps: int = 80, width: int = 640, height: int = 360, frames: int = 4, lr: float = 0.05,
          echo=print) -> dict:
    """Fit the segmenter; returns the first and final loss and the disks found before and after."""
    torch.manual_seed(0)
    x, target, truth = training_data(width, height, frames)
    seg = ColourSegmenter(red={"threshold": 0.6, "softness": 0.1}, blue={"threshold": 0.6, "softness": 0.1})
    opt = torch.optim.Adam(seg.parameters(), lr=lr)
    radii = (0.6 * float(truth["r_red"][0]), 1.4 * float(truth["r_red"][0]))

    def loss_now() -> torch.Tensor:
        return F.binary_cross_entropy(seg(x).clamp(1e-6, 1 - 1e-6), target)

    def detected() -> int:
        with torch.no_grad():
            return int(FiducialDetector(radii, segmenter=seg)(x).found.sum())

    found_before = detected()
    with torch.no_grad():
        first = float(loss_now())
    for step in range(steps):
        opt.zero_grad()
        loss = loss_now()
        loss.backward()
        opt.step()
        if step % 10 == 0 or step == steps - 1:
            echo(f"step {step:3d}  loss {float(loss.detach()):.5f}  threshold {seg.threshold.detach().tolist()}  "
                 f"softness {seg.log_softness.detach().exp().tolist()}")
    with torch.no_grad():
        final = float(loss_now())
    found_after = detected()
    echo(f"loss {first:.5f} -> {final:.5f}; disks found {found_before} -> {found_after} of {2 * frames}")
    return {"first": first, "final": final, "found_before": found_before, "found_after": found_after,
            "disks": 2 * frames}


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--size", default="640x360", help="WIDTHxHEIGHT")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--lr", type=float, default=0.05)
    args = p.parse_args(argv)
    w, h = (int(v) for v in args.size.split("x"))
    train(args.steps, w, h, args.frames, args.lr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
