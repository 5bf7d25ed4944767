"""Command-line interface: ``e2h-torch``.

Subcommands:
    demo    generate runs with camera offsets and a bump, track, correct, print the BC/AC tables.
    track   track the red/blue fiducial through a video: DIR/tracks.csv.
    correct compare a run with a reference run, detect camera changes, correct: DIR/*.csv, *.md, *.png.
    bench   side-by-side benchmark of each stage against its peers.
    archive track (and correct) every video of folders or globs, resumably: DIR/summary.md.
    watch   watch a live camera, stream or file for camera changes: DIR/events.jsonl, DIR/tracks.csv.

The parser imports neither torch nor the library, so ``--help`` answers at
once; each handler imports the modules it runs (here, and only here,
function-local imports are the rule).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import List, Optional

from ._cli_common import add_bench_arguments, add_common_arguments, parse_size


def cmd_demo(args: argparse.Namespace) -> int:
    """Three motion programs, reference and repeated runs, tracking and correction, reports."""
    from ._checks import check_device
    from .config import load_config
    from .demo import run_demo

    run_demo(Path(args.out), quick=args.quick, device=str(check_device(args.device, "--device")), seed=args.seed,
             config=load_config(args.config))
    return 0


def cmd_track(args: argparse.Namespace) -> int:
    """Track the fiducial through a video and write DIR/tracks.csv."""
    from ._checks import check_device
    from .io.video import VideoError
    from .tracking import track_video

    cfg = _config(args)
    if args.batch_size is not None:
        if args.batch_size < 1:
            raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
        cfg["video"]["batch_size"] = args.batch_size
    device = check_device(args.device, "--device")
    out = Path(args.out)
    _check_out(out)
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
    if s["corrupt"]:
        print(f"{s['corrupt']} frame(s) marked damaged by the decoder: flagged in the corrupt column of tracks.csv "
              "and left out of the statistics above and of corrections", file=sys.stderr)
    print(f"wrote {out / 'tracks.csv'}")
    if track.error:
        print(f"e2h-torch track: error: {track.error} (the {s['frames']} frames before it are in tracks.csv)",
              file=sys.stderr)
        return 1
    if not bool(track.found.all(dim=1).any()):
        from .tracking import not_found_hint

        print(f"e2h-torch track: error: the target (red and blue disk together) is never found in {args.video}; "
              f"check the disks' size against fiducial.radius_range and the colour.* thresholds; "
              f"{not_found_hint(args.video, cfg)}", file=sys.stderr)
        return 3
    return 0


def _config(args: argparse.Namespace) -> dict:
    """The command's config (``--config`` over the defaults); a warning names keys the command never reads."""
    from .config import load_config, unused_keys

    cfg = load_config(args.config)
    unused = unused_keys(args.config, args.command)
    if unused:
        print(f"e2h-torch {args.command}: warning: config key(s) {', '.join(unused)} in {args.config} have no "
              f"effect on this command (they are read by e2h-torch demo)", file=sys.stderr)
    return cfg


def _check_out(out: Path) -> None:
    """Refuse an --out that cannot become a writable folder, before any work (nothing is created here)."""
    import os

    p = out
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise ValueError(f"--out {out}: {p} exists and is not a folder")
    if not os.access(p, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: the folder {p} is not writable")


def _size(text: Optional[str]):
    return None if text is None else parse_size(text)


def cmd_correct(args: argparse.Namespace) -> int:
    """Compare CURRENT with REF, detect camera changes, correct, and write the report into DIR."""
    from ._checks import check_device
    from .report import changes_markdown, run_correction

    if args.no_angle and args.no_position:
        raise ValueError("--no-angle and --no-position together leave nothing to correct")
    cfg = _config(args)
    if args.focal_px is not None:
        if not args.focal_px > 0:
            raise ValueError(f"--focal-px must be > 0, got {args.focal_px}")
        cfg["pose"]["focal_px"] = args.focal_px
    device = check_device(args.device, "--device")
    _check_out(Path(args.out))
    t0 = time.perf_counter()
    rep = run_correction(args.current, args.reference, args.out, mode=args.mode,
                         angle=False if args.no_angle else None, position=False if args.no_position else None,
                         offset=args.offset, camera_model=args.camera_model, image_size=_size(args.size),
                         config=cfg, device=device, plots=not args.no_plots, scale_reference=args.scale_reference)
    r = rep.result
    h, w = rep.image_size
    flag = "; TIME ALIGNMENT AMBIGUOUS (pass --offset)" if r.offset_ambiguous else ""
    print(f"{args.current} vs reference {args.reference}: {r.note}; mode {r.mode}, camera model "
          f"{r.camera_model}{flag}; image {w}x{h} "
          f"({rep.image_size_from}); {time.perf_counter() - t0:.1f} s")
    print(rep.markdown, end="")
    print(f"{len(r.changes)} camera change(s):")
    print(changes_markdown(r.changes), end="")
    print(f"wrote {len(rep.files)} files to {args.out}")
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    """Watch a live source; events on stdout and in DIR/events.jsonl, corrected tracks in DIR/tracks.csv."""
    import signal

    from ._checks import check_device
    from .config import load_config
    from .monitor import Monitor

    det = {k: v for k, v in (("window", args.window), ("n_sigma", args.n_sigma)) if v is not None}
    mon = Monitor(args.source, args.reference, args.out, offset=args.offset, config=load_config(args.config),
                  device=check_device(args.device, "--device"), realtime=args.realtime,
                  drop_frames=False if args.no_drop else None, batch=args.batch, queue_size=args.queue,
                  self_frames=args.self_frames,
                  target_timeout_s=args.target_timeout, max_frames=args.max_frames, duration_s=args.duration,
                  webhook=args.webhook, status=None if args.quiet else sys.stderr, echo=sys.stdout, detector=det)
    previous = {sig: signal.signal(sig, lambda *_: mon.stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        s = mon.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"e2h-torch watch: {s['frames']} frames in {s['seconds']:.1f} s ({s['fps']:.1f} fps), {s['dropped']} dropped, "
          f"{s['gaps']} gap(s), {s['changes']} camera change(s); median latency {s['latency_ms_median']:.0f} ms",
          file=sys.stderr)
    return 0


def cmd_archive(args: argparse.Namespace) -> int:
    """Track (and correct) every video of the inputs into DIR, resumably; exit 1 unless all succeeded."""
    from ._checks import check_device
    from .archive import run_archive

    cfg = _config(args)
    device = str(check_device(args.device, "--device"))
    t0 = time.perf_counter()
    rows = run_archive(args.inputs, args.out, reference=args.reference, workers=args.workers, engine=args.engine,
                       device=device, config=cfg, ray_address=args.ray_address)
    dt = time.perf_counter() - t0
    ok = [r for r in rows if r["status"] == "done"]
    print(f"{len(ok)} of {len(rows)} videos done in {dt:.1f} s; summary in {Path(args.out) / 'summary.md'}")
    for r in rows:
        if r["status"] != "done":
            print(f"  failed: {r['video']}: {r['reason']}")
    return 0 if len(ok) == len(rows) else 1


def add_archive_parser(sub) -> None:
    """Register ``e2h-torch archive`` on an argparse subparsers object."""
    a = sub.add_parser("archive", help="track (and correct) every video of folders or globs, resumably")
    a.add_argument("inputs", nargs="+", help="video files, folders (searched recursively) or glob patterns")
    a.add_argument("--out", required=True, help="output folder: videos/<name>/, manifest.json, summary.csv/.md")
    a.add_argument("--reference", default=None, help="reference run (video or tracks.csv) to correct against")
    a.add_argument("--workers", type=int, default=1, help="parallel videos (default 1)")
    a.add_argument("--engine", choices=("local", "ray"), default="local")
    a.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    add_common_arguments(a)
    a.set_defaults(func=cmd_archive)



def add_watch_parser(sub) -> None:
    w = sub.add_parser("watch", help="watch a live camera, stream or file for camera changes")
    w.add_argument("source", help="camera device (/dev/video0 or 0), rtsp://, http(s)://, udp://, tcp:// URL, or a video")
    w.add_argument("--reference", required=True, help="'self' (the first frames' pose), a reference tracks.csv or video")
    w.add_argument("--out", required=True, help="output folder (created; events.jsonl and tracks.csv are appended)")
    w.add_argument("--offset", type=int, default=None, help="current frame = reference frame + OFFSET (default: estimated)")
    w.add_argument("--realtime", action="store_true", help="play a video file at its own frame rate")
    w.add_argument("--no-drop", action="store_true",
                   help="never drop frames: the source waits for processing (a stream is held back; latency grows)")
    w.add_argument("--webhook", default=None, help="POST each event as JSON to this URL")
    w.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    w.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    w.add_argument("--window", type=int, default=None, help="change detector window, frames (default 10)")
    w.add_argument("--n-sigma", type=float, default=None, help="change detector threshold (default 6)")
    w.add_argument("--batch", type=int, default=8, help="most frames per detector batch")
    w.add_argument("--queue", type=int, default=None,
                   help="frames held between decoding and processing (default 2 x --batch)")
    w.add_argument("--self-frames", type=int, default=30, help="frames of the 'self' reference pose")
    w.add_argument("--target-timeout", type=float, default=10.0, help="error if the target is not seen within S s")
    w.add_argument("--quiet", action="store_true", help="no live status line")
    add_common_arguments(w)
    w.set_defaults(func=cmd_watch)



def cmd_bench(args: argparse.Namespace, error) -> int:
    """Run the benchmark; ``error(message)`` reports a bad option."""
    from . import bench

    return bench.run(args, error)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="e2h-torch", description="Eye-to-hand camera pose drift detection and correction.")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="generate runs with camera offsets and a bump, track, correct, report")
    d.add_argument("--out", default="e2h_demo", help="output folder (created if missing)")
    add_common_arguments(d)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--quick", action="store_true", help="640x360 frames, for a fast check")
    d.set_defaults(func=cmd_demo)
    t = sub.add_parser("track", help="track the red/blue fiducial through a video, write DIR/tracks.csv")
    t.add_argument("video", help="video file")
    t.add_argument("--out", required=True, help="output folder (created if missing)")
    add_common_arguments(t)
    t.add_argument("--batch-size", type=int, default=None, help="frames per batch (default: config video.batch_size)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_track)
    c = sub.add_parser("correct", help="compare a run with a reference run, detect camera changes and correct them")
    c.add_argument("current", help="the current run: a video or a tracks.csv")
    c.add_argument("--reference", required=True, help="the reference run: a video or a tracks.csv")
    c.add_argument("--out", required=True, help="output folder (created if missing)")
    c.add_argument("--mode", choices=("first-frame", "segments", "per-frame"), default=None,
                   help="correction mode (default: config pose.mode, segments)")
    c.add_argument("--camera-model", choices=("auto", "rigid", "similarity", "affine", "homography"), default=None,
                   help="camera model per segment in segments mode (default: config pose.camera_model, rigid); "
                        "auto: the largest the segment's point spread supports and needs")
    c.add_argument("--focal-px", type=float, default=None,
                   help="the camera's focal length in px, for homography steps (default: config pose.focal_px, "
                        "else estimated)")
    c.add_argument("--no-angle", action="store_true", help="do not correct the angle")
    c.add_argument("--no-position", action="store_true", help="do not correct positions")
    c.add_argument("--offset", type=int, default=None,
                   help="current frame = reference frame + OFFSET (default: estimated from the motion)")
    c.add_argument("--size", default=None,
                   help="image WIDTHxHEIGHT for the rotation centre (default: from a video input, else config)")
    add_common_arguments(c)
    c.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    c.add_argument("--scale-reference", action="store_true",
                   help="if the runs' frame sizes differ, rescale the reference to the current size "
                        "(default: refuse; see docs/reliability.md)")
    c.set_defaults(func=cmd_correct)
    bn = sub.add_parser("bench", help="side-by-side benchmark of each stage against OpenCV / kornia / scikit-image")
    add_bench_arguments(bn)
    bn.set_defaults(func=lambda a: cmd_bench(a, bn.error))
    add_archive_parser(sub)
    add_watch_parser(sub)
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
