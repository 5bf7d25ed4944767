"""Command-line interface: ``e2h-torch``.

Subcommands:
    demo    run the pipeline's stages on a generated frame and write PNGs.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import List, Optional

import torch


def _write_png(path: Path, image_hwc_rgb) -> None:
    import cv2
    import numpy as np

    img = np.ascontiguousarray(image_hwc_rgb)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def cmd_demo(args: argparse.Namespace) -> int:
    """Generate a ceiling-camera frame, filter it, find its edges, write PNGs."""
    import numpy as np

    from .config import load_config
    from .edges import canny
    from .filters import hybrid_median_blur
    from .synthetic import fiducial_frame

    cfg = load_config(args.config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(args.device)

    frame = fiducial_frame(noise_sigma=8.0, seed=args.seed)[None].to(device)  # (1, 3, H, W) uint8
    # Salt-and-pepper specks, the kind of noise a median filter removes.
    g = torch.Generator().manual_seed(args.seed)
    specks = torch.rand(frame.shape[-2:], generator=g) < 0.01
    frame[..., specks.to(device)] = 255

    t0 = time.perf_counter()
    filtered = hybrid_median_blur(frame, cfg["filter"]["kernel_size"])
    t1 = time.perf_counter()
    e = cfg["edges"]
    magnitude, edges = canny(filtered, e["low_threshold"], e["high_threshold"], sigma=e["sigma"], relative=e["relative"])
    t2 = time.perf_counter()

    rgb = frame[0].permute(1, 2, 0).cpu().numpy()
    flt = filtered[0].permute(1, 2, 0).cpu().numpy()
    edge_img = (edges[0, 0].cpu().numpy().astype(np.uint8) * 255)
    _write_png(out / "demo_input.png", rgb)
    _write_png(out / "demo_filtered.png", flt)
    _write_png(out / "demo_edges.png", edge_img)
    panel = np.concatenate([rgb, flt, np.repeat(edge_img[..., None], 3, axis=2)], axis=1)
    _write_png(out / "demo.png", panel)
    print(f"frame {rgb.shape[1]}x{rgb.shape[0]} on {device}: hybrid median {1e3 * (t1 - t0):.1f} ms, "
          f"edges {1e3 * (t2 - t1):.1f} ms, {int(edges.sum())} edge pixels "
          f"(max magnitude {float(magnitude.max()):.3f} per px)")
    print(f"wrote {out / 'demo.png'} (input | hybrid median | edges) and the three stages as separate PNGs")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="e2h-torch", description="Eye-to-hand camera pose drift detection and correction.")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="run the pipeline on a generated frame and write PNGs")
    d.add_argument("--out", default="e2h_demo", help="output folder (created if missing)")
    d.add_argument("--config", default=None, help="YAML config overriding configs/default.yaml values")
    d.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, TypeError, FileNotFoundError, OSError, RuntimeError) as exc:
        print(f"e2h-torch {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
