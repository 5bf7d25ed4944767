"""Ground-truth accuracy and speed of e2h_torch.hough_circles vs OpenCV and scikit-image.

Accuracy (default): anti-aliased disks and rings (``synthetic.disk_coverage``:
8x8 supersampling, then area average) at random sub-pixel centres, radii
8-60 px, bright or dark, on a textured background (``smooth_texture``), as
uint8 grey images; four conditions: clean, Gaussian noise (sigma = 5 grey
levels), Gaussian blur (sigma = 1.5 px), blur + noise. Every method gets the
same image and the same radius range ``[0.85 r, 1.15 r]`` and its strongest
circle is compared with the truth (for rings, with the nearer of the outer
and inner edge circles, both true circles of the image); a result more than
3 px from the truth is a miss. RMSEs are over hits; the hit rate is shown.

Peer parameters (the documented, fair choice; every method smooths with a
Gaussian of about 1 px, as this project's default ``sigma=1.0``):

* ``cv2.HoughCircles(HOUGH_GRADIENT)``: on ``GaussianBlur(sigma=1)``,
  ``dp=1``, ``minDist=r_min``, ``param1=100`` (Canny high; low = 50),
  ``param2=15`` (accumulator threshold, low so that faint circles are found;
  the strongest is taken), ``minRadius=floor(r_lo)``, ``maxRadius=ceil(r_hi)``.
* ``cv2.HoughCircles(HOUGH_GRADIENT_ALT)``: on ``GaussianBlur(sigma=1)``,
  ``dp=1.5``, ``param1=300``, ``param2=0.8`` (OpenCV's recommended 1.5/300/0.9,
  perfectness relaxed to 0.8 for the noisy cases), same distance and radii.
* scikit-image: ``feature.canny(sigma=1.0, low_threshold=0.05,
  high_threshold=0.1)`` on the [0, 1] image, ``transform.hough_circle`` at every
  integer radius of the range (the radii it supports), ``hough_circle_peaks(
  total_num_peaks=1)``.
* this project: ``hough_circles(u8, (r_lo, r_hi), max_circles=1,
  threshold=0.1)``, otherwise its defaults (sigma=1, edge thresholds, least-
  squares refinement); threshold 0.1 = a full circle of ~26 grey levels of
  edge contrast, low for the blurred cases as the peers' accumulator
  thresholds are; and the same with ``downsample=2`` and ``3`` (coarse-to-fine:
  found on the image area-averaged by 2 or 3, located in full-resolution crops;
  an image whose ``r_lo / f < 4`` px uses the largest factor that fits, down to
  1). ``--backend`` sets ``hough_circles(backend=...)`` (default ``auto``:
  OpenCV's edge kernels on CPU; ``torch``: the torch ops).

Speed (``--speed``): 720x1280 frames with 4 circles (r 15-35) on texture with
rectangles, lines and noise; radius range 15-35; ms per frame (best of
``--repeat``), this project on batches of 8 (under ``torch.inference_mode``;
full resolution, ``downsample=2`` and ``3``), OpenCV and scikit-image per
frame; peak extra memory from ``ru_maxrss`` in a fresh subprocess per method
(after imports and frame creation), per frame; the circles found, those
within 3 px (centre and radius) of a drawn disk, and the false ones.
For speed, this project gets the edge thresholds OpenCV's ``HOUGH_GRADIENT``
uses internally: ``param1=100`` means ``Canny(50, 100)`` with the 3x3 Sobel
(gain 8) on 0..255 grey levels, i.e. gradient magnitudes of 50 / (8 * 255) and
100 / (8 * 255) in this project's units (intensity per pixel on the [0, 1]
scale): ``low_threshold=50/2040, high_threshold=100/2040`` (``SPEED_EDGE``).

Usage::

    python tools/accuracy_hough.py [--n 40] [--seed 0] [--backend auto|torch|opencv]
    python tools/accuracy_hough.py --speed-only [--repeat 3] [--threads 1]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

CONDITIONS = ("clean", "noise", "blur", "blur+noise")
#: Edge hysteresis thresholds of the speed benchmark: those of OpenCV's
#: HOUGH_GRADIENT with param1=100 (Canny 50/100 on 0..255 with a gain-8 Sobel).
SPEED_EDGE = dict(low_threshold=50.0 / 2040.0, high_threshold=100.0 / 2040.0)


# --------------------------------------------------------------------------- scenes


def make_image(rng: np.random.Generator, condition: str, size: int = 160) -> Tuple[np.ndarray, List[Tuple[float, float, float]], float]:
    """One uint8 grey image with one disk or ring; returns (image, true circles, r)."""
    import torch

    from e2h_torch.synthetic import disk_coverage, smooth_texture

    r = float(rng.uniform(8.0, 60.0))
    h = w = max(size, int(2 * r + 40))
    cx = float(rng.uniform(r + 8, w - r - 8))
    cy = float(rng.uniform(r + 8, h - r - 8))
    ring = bool(rng.random() < 0.4)
    inner = r - max(4.0, 0.3 * r) if ring else 0.0
    g = torch.Generator().manual_seed(int(rng.integers(1 << 31)))
    bg = float(rng.uniform(60, 130)) + 10.0 * smooth_texture(h, w, scale=float(rng.uniform(4, 10)), generator=g)[0]
    # bright or dark disk, contrast 50-110 grey levels, kept inside [10, 245]
    # (a colour outside [0, 255] would be clipped and move the anti-aliased edge)
    m = float(bg.mean())
    fg = m + float(rng.uniform(50, 110)) if rng.random() < 0.5 else m - float(rng.uniform(40, m - 10))
    a = disk_coverage(h, w, cx, cy, r, inner_radius=inner)
    img = bg * (1 - a) + fg * a
    if "blur" in condition:
        import cv2

        img = torch.from_numpy(cv2.GaussianBlur(img.numpy(), (0, 0), 1.5))
    if "noise" in condition:
        img = img + 5.0 * torch.randn(h, w, generator=g, dtype=torch.float64)
    u8 = img.round().clamp(0, 255).to(torch.uint8).numpy()
    truth = [(cx, cy, r)] + ([(cx, cy, inner)] if ring else [])
    return u8, truth, r


# --------------------------------------------------------------------------- methods


#: ``hough_circles(backend=...)`` of this project's methods (``--backend``).
BACKEND = "auto"


def ours(img: np.ndarray, lo: float, hi: float, downsample: int = 1) -> Optional[Tuple[float, float, float]]:
    import torch

    from e2h_torch.hough import hough_circles

    f = max(1, min(downsample, int(lo // 4)))  # the coarse-to-fine mode needs r_min / f >= 4
    res = hough_circles(torch.from_numpy(img)[None, None], (lo, hi), max_circles=1, threshold=0.1, downsample=f,
                        backend=BACKEND)
    if not bool(res.valid[0, 0]):
        return None
    return tuple(float(v) for v in res.circles[0, 0])  # type: ignore[return-value]


def cv2_gradient(img: np.ndarray, lo: float, hi: float, alt: bool = False) -> Optional[Tuple[float, float, float]]:
    import cv2

    from e2h_torch.peers import cv2_hough_circles

    c = cv2_hough_circles(cv2.GaussianBlur(img, (0, 0), 1.0), lo, hi, alt)
    if c is None or len(c[0]) == 0:
        return None
    x, y, r = c[0][0][:3]
    return float(x), float(y), float(r)


def skimage_hough(img: np.ndarray, lo: float, hi: float) -> Optional[Tuple[float, float, float]]:
    from skimage.feature import canny
    from skimage.transform import hough_circle, hough_circle_peaks

    e = canny(img.astype(np.float64) / 255.0, sigma=1.0, low_threshold=0.05, high_threshold=0.1)
    radii = np.arange(int(math.floor(lo)), int(math.ceil(hi)) + 1)
    hs = hough_circle(e, radii)
    _, xs, ys, rs = hough_circle_peaks(hs, radii, total_num_peaks=1)
    if len(xs) == 0:
        return None
    return float(xs[0]), float(ys[0]), float(rs[0])


METHODS: Dict[str, Callable] = {
    "e2h_torch": ours,
    "e2h_torch downsample=2": lambda i, lo, hi: ours(i, lo, hi, downsample=2),
    "e2h_torch downsample=3": lambda i, lo, hi: ours(i, lo, hi, downsample=3),
    "cv2 HOUGH_GRADIENT": cv2_gradient,
    "cv2 HOUGH_GRADIENT_ALT": lambda i, lo, hi: cv2_gradient(i, lo, hi, alt=True),
    "skimage": skimage_hough,
}


def accuracy(n: int, seed: int) -> None:
    rows = []
    for cond in CONDITIONS:
        rng = np.random.default_rng(seed)
        errs: Dict[str, List[Tuple[float, float]]] = {m: [] for m in METHODS}
        for _ in range(n):
            img, truth, r = make_image(rng, cond)
            lo, hi = 0.85 * r, 1.15 * r
            for name, fn in METHODS.items():
                out = fn(img, lo, hi)
                if out is None:
                    continue
                x, y, rr = out
                best = min(truth, key=lambda t: math.hypot(x - t[0], y - t[1]) + abs(rr - t[2]))
                dc = math.hypot(x - best[0], y - best[1])
                if dc <= 3.0 and abs(rr - best[2]) <= 3.0:
                    errs[name].append((dc, rr - best[2]))
        for name in METHODS:
            e = np.array(errs[name]) if errs[name] else np.zeros((0, 2))
            c_rmse = float(np.sqrt((e[:, 0] ** 2).mean())) if len(e) else float("nan")
            r_rmse = float(np.sqrt((e[:, 1] ** 2).mean())) if len(e) else float("nan")
            rows.append((cond, name, c_rmse, r_rmse, len(e), n))
    print(f"\nCircle accuracy vs ground truth ({n} images per condition, one disk or ring each, r 8-60 px)")
    print(f"{'condition':<11} {'method':<24} {'centre RMSE px':>15} {'radius RMSE px':>15} {'found':>8}")
    for cond, name, c, r, k, total in rows:
        print(f"{cond:<11} {name:<24} {c:>15.4f} {r:>15.4f} {k:>4}/{total:<3}")
    print("\nCentre-error ratio (best OpenCV method / e2h_torch):")
    for cond in CONDITIONS:
        mine = [c for cd, nm, c, *_ in rows if cd == cond and nm == "e2h_torch"][0]
        cv = min(c for cd, nm, c, *_ in rows if cd == cond and nm.startswith("cv2"))
        print(f"  {cond:<11} {cv / mine:6.1f}x")


# --------------------------------------------------------------------------- speed


def make_frames(n: int, seed: int = 0, h: int = 720, w: int = 1280,
                disks: Optional[List[List[Tuple[float, float, float]]]] = None) -> np.ndarray:
    """uint8 (n, H, W) frames: texture, 30 rectangles, 20 lines, 4 circles r 15-35, noise.

    ``disks``: if given, each frame's disks (x, y, r) are appended to it (a
    later disk may cover part of an earlier one)."""
    import cv2

    out = []
    for i in range(n):
        rng = np.random.default_rng(seed + i)
        img = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 8)
        img = (img - img.mean()) / img.std() * 20 + 110
        for _ in range(30):
            x, y = rng.integers(0, w), rng.integers(0, h)
            a, b = rng.integers(20, 200, 2)
            cv2.rectangle(img, (int(x), int(y)), (int(x + a), int(y + b)), float(rng.uniform(40, 200)), -1)
        for _ in range(20):
            p = rng.integers(0, [w, h], size=(2, 2))
            cv2.line(img, tuple(int(v) for v in p[0]), tuple(int(v) for v in p[1]), float(rng.uniform(0, 255)),
                     int(rng.integers(1, 4)), cv2.LINE_AA)
        drawn = []
        for _ in range(4):
            centre, r = (int(rng.integers(50, w - 50)), int(rng.integers(50, h - 50))), int(rng.integers(15, 36))
            cv2.circle(img, centre, r, float(rng.choice([20.0, 235.0])), -1, cv2.LINE_AA)
            drawn.append((float(centre[0]), float(centre[1]), float(r)))
        if disks is not None:
            disks.append(drawn)
        out.append(np.clip(img + rng.normal(0, 5, img.shape), 0, 255).astype(np.uint8))
    return np.stack(out)


def _speed_worker(method: str, repeat: int, threads: int) -> None:
    """Run one method in this (fresh) process; print JSON with ms/frame and memory."""
    import cv2
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    truth: List[List[Tuple[float, float, float]]] = []
    frames = make_frames(8, disks=truth)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    if method.startswith("e2h_torch"):
        from e2h_torch.hough import hough_circles

        x = torch.from_numpy(frames)[:, None]
        f = int(method.rsplit("=", 1)[1]) if "downsample=" in method else 1

        def run() -> List[List[Tuple[float, float, float]]]:
            with torch.inference_mode():
                res = hough_circles(x, (15, 35), max_circles=8, downsample=f, **SPEED_EDGE)
            return [res.circles[i][res.valid[i]].tolist() for i in range(res.circles.shape[0])]
        per = 8
    elif method.startswith("cv2"):
        alt = method.endswith("ALT")

        def run() -> List[List[Tuple[float, float, float]]]:
            out = []
            for f in frames:
                c = cv2_gradient_frame(f, alt)
                out.append([] if c is None else c[0].tolist())
            return out
        per = 8
    else:
        def run() -> List[List[Tuple[float, float, float]]]:
            return [skimage_frame(frames[0])]
        per = 1
    best = math.inf
    found: List[List[Tuple[float, float, float]]] = []
    for _ in range(repeat):
        t = time.perf_counter()
        found = run()
        best = min(best, time.perf_counter() - t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # a detection is true if its centre and radius are within 3 px of a drawn disk's
    true = sum(any(math.hypot(x - a, y - b) <= 3 and abs(r - c) <= 3 for a, b, c in disks)
               for rows, disks in zip(found, truth) for x, y, r in rows)
    n = sum(len(rows) for rows in found)
    print(json.dumps({"method": method, "ms_per_frame": 1000 * best / per, "found": n, "true": true,
                      "disks": sum(len(d) for d in truth[:per]), "frames": per,
                      "extra_mb_per_frame": (peak - base) / 1024 / per}))


def cv2_gradient_frame(f: np.ndarray, alt: bool):
    import cv2

    from e2h_torch.peers import cv2_hough_circles

    return cv2_hough_circles(cv2.GaussianBlur(f, (0, 0), 1.0), 15, 35, alt)


def skimage_frame(f: np.ndarray):
    from skimage.feature import canny
    from skimage.transform import hough_circle, hough_circle_peaks

    e = canny(f.astype(np.float64) / 255.0, sigma=1.0, low_threshold=0.05, high_threshold=0.1)
    radii = np.arange(15, 36)
    _, cx, cy, r = hough_circle_peaks(hough_circle(e, radii), radii, total_num_peaks=8)
    return [(float(a), float(b), float(c)) for a, b, c in zip(cx, cy, r)]


def speed(repeat: int, threads: int) -> None:
    results = []
    for method in ("e2h_torch", "e2h_torch downsample=2", "e2h_torch downsample=3", "cv2 HOUGH_GRADIENT",
                   "cv2 HOUGH_GRADIENT_ALT", "skimage"):
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", method, "--repeat",
                              str(repeat if method != "skimage" else 1), "--threads", str(threads)],
                             capture_output=True, text=True, check=True)
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"\nSpeed on 720x1280 uint8 frames, radius 15-35, {threads} thread(s), best of {repeat}")
    print(f"{'method':<24} {'ms/frame':>10} {'extra MB/frame':>15} {'circles':>8} {'true':>9} {'false':>6} {'batch':>6}")
    for r in results:
        true = f"{r['true']}/{r['disks']}"
        print(f"{r['method']:<24} {r['ms_per_frame']:>10.1f} {r['extra_mb_per_frame']:>15.1f} {r['found']:>8} "
              f"{true:>9} {r['found'] - r['true']:>6} {r['frames']:>6}")
    print("true: detections within 3 px (centre and radius) of a drawn disk, of the disks drawn; false: the others")
    mine = results[0]
    print("Ratios (method / e2h_torch): time per frame, extra memory per frame")
    for r in results[1:]:
        print(f"  {r['method']:<24} time {r['ms_per_frame'] / mine['ms_per_frame']:8.2f}x   "
              f"memory {r['extra_mb_per_frame'] / max(mine['extra_mb_per_frame'], 1e-9):6.2f}x")


def main(argv: Optional[List[str]] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, default=40, help="images per condition (default 40)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--speed", action="store_true", help="run the 720x1280 speed/memory benchmark too")
    p.add_argument("--speed-only", action="store_true")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--threads", type=int, default=1,
                   help="threads for torch and OpenCV alike (default 1: on a shared, oversubscribed CPU "
                        "torch's OpenMP pool degrades badly with more)")
    p.add_argument("--backend", choices=("auto", "torch", "opencv"), default="auto",
                   help="edge backend of this project's hough_circles (default auto: OpenCV's kernels on CPU)")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    global BACKEND
    BACKEND = a.backend
    if a.worker:
        _speed_worker(a.worker, a.repeat, a.threads)
        return
    if not a.speed_only:
        accuracy(a.n, a.seed)
    if a.speed or a.speed_only:
        speed(a.repeat, a.threads)


if __name__ == "__main__":
    main()
