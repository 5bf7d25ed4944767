"""Command-line interface: ``e2h-torch``.

Subcommands:
    demo    run the pipeline's stages on a generated frame and write PNGs.
    track   track the red/blue fiducial through a video: DIR/tracks.csv.
    correct compare a run with a reference run, detect camera changes, correct: DIR/*.csv, *.md, *.png.
    archive track (and correct) every video of folders or globs, resumably: DIR/summary.md.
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
    device = _device(args.device)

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


def cmd_track(args: argparse.Namespace) -> int:
    """Track the fiducial through a video and write DIR/tracks.csv."""
    from .config import load_config
    from .io import VideoError
    from .tracking import track_video

    cfg = load_config(args.config)
    if args.batch_size is not None:
        if args.batch_size < 1:
            raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
        cfg["video"]["batch_size"] = args.batch_size
    device = _device(args.device)
    out = Path(args.out)
    t0 = time.perf_counter()
    try:
        track = track_video(args.video, config=cfg, device=device, progress=None if not args.quiet else False)
    except VideoError as exc:
        raise ValueError(str(exc)) from None
    dt = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    track.to_csv(out / "tracks.csv")
    s = track.summary()
    print(f"{args.video}: {s['frames']} frames in {dt:.1f} s ({s['frames'] / max(dt, 1e-9):.1f} fps on {device}); "
          f"red found in {100 * s['found_red']:.1f}%, blue in {100 * s['found_blue']:.1f}% of frames; "
          f"mean theta {s['theta_mean_deg']:.3f} deg; red-blue distance {s['distance_px']:.2f} px "
          f"({track.calibration.to_mm(s['distance_px']):.3f} mm at {track.calibration.um_per_px:g} um/px)")
    print(f"wrote {out / 'tracks.csv'}")
    if track.error:
        print(f"e2h-torch track: error: {track.error} (the {s['frames']} frames before it are in tracks.csv)",
              file=sys.stderr)
        return 1
    return 0


def _size(text: Optional[str]):
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size must be WIDTHxHEIGHT, e.g. 1280x720, got {text!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"--size must be positive, got {text!r}")
    return h, w


def cmd_correct(args: argparse.Namespace) -> int:
    """Compare CURRENT with REF, detect camera changes, correct, and write the report into DIR."""
    from .config import load_config
    from .report import changes_markdown, run_correction

    if args.no_angle and args.no_position:
        raise ValueError("--no-angle and --no-position together leave nothing to correct")
    cfg = load_config(args.config)
    device = _device(args.device)
    t0 = time.perf_counter()
    rep = run_correction(args.current, args.reference, args.out, mode=args.mode,
                         angle=False if args.no_angle else None, position=False if args.no_position else None,
                         offset=args.offset, image_size=_size(args.size), config=cfg, device=device,
                         plots=not args.no_plots)
    r = rep.result
    h, w = rep.image_size
    print(f"{args.current} vs reference {args.reference}: {r.note}; mode {r.mode}; image {w}x{h} "
          f"({rep.image_size_from}); {time.perf_counter() - t0:.1f} s")
    print(rep.markdown, end="")
    print(f"{len(r.changes)} camera change(s):")
    print(changes_markdown(r.changes), end="")
    print(f"wrote {len(rep.files)} files to {args.out}")
    return 0


def _device(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device: unknown device {name!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: CUDA is not available on this machine")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError("--device mps: MPS is not available on this machine")
    return dev


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="e2h-torch", description="Eye-to-hand camera pose drift detection and correction.")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="run the pipeline on a generated frame and write PNGs")
    d.add_argument("--out", default="e2h_demo", help="output folder (created if missing)")
    d.add_argument("--config", default=None, help="YAML config overriding configs/default.yaml values")
    d.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=cmd_demo)
    t = sub.add_parser("track", help="track the red/blue fiducial through a video, write DIR/tracks.csv")
    t.add_argument("video", help="video file")
    t.add_argument("--out", required=True, help="output folder (created if missing)")
    t.add_argument("--config", default=None, help="YAML config overriding configs/default.yaml values")
    t.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1, mps ...")
    t.add_argument("--batch-size", type=int, default=None, help="frames per batch (default: config video.batch_size)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_track)
    c = sub.add_parser("correct", help="compare a run with a reference run, detect camera changes and correct them")
    c.add_argument("current", help="the current run: a video or a tracks.csv")
    c.add_argument("--reference", required=True, help="the reference run: a video or a tracks.csv")
    c.add_argument("--out", required=True, help="output folder (created if missing)")
    c.add_argument("--mode", choices=("first-frame", "segments", "per-frame"), default=None,
                   help="correction mode (default: config pose.mode, segments)")
    c.add_argument("--no-angle", action="store_true", help="do not correct the angle")
    c.add_argument("--no-position", action="store_true", help="do not correct positions")
    c.add_argument("--offset", type=int, default=None,
                   help="current frame = reference frame + OFFSET (default: estimated from the motion)")
    c.add_argument("--size", default=None,
                   help="image WIDTHxHEIGHT for the rotation centre (default: from a video input, else config)")
    c.add_argument("--config", default=None, help="YAML config overriding configs/default.yaml values")
    c.add_argument("--device", default="cpu", help="torch device: cpu, cuda, mps ...")
    c.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    c.set_defaults(func=cmd_correct)
    from .archive import add_parser as add_archive_parser

    add_archive_parser(sub)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"e2h-torch {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, FileNotFoundError, OSError, RuntimeError) as exc:
        print(f"e2h-torch {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
