"""Side-by-side benchmark of e2h_torch stages against their peers (``e2h-torch bench``).

Every case runs on the same frames (synthetic ceiling-camera frames, 1280x720
unless ``--size WIDTHxHEIGHT``, see ``e2h_torch.synthetic.fiducial_frame``).
Ratios are "ours / peer" in time (below 1 means faster than the peer).

Timing modes (``--mode``; each table says which one produced it):

- ``fair`` (default): each case is timed as its users run it, in a warm loop
  of that case alone (one warm-up call, then ``--calls`` calls back to back,
  nothing else in between; the loop's median call is one repeat's figure),
  the order of the cases alternating between repeats; ``--isolate`` runs
  every such loop in a fresh subprocess;
- ``interleaved``: one call of each case per round, in a seeded random order,
  ``--repeat`` rounds; every call follows a foreign one (cold caches, another
  library's worker threads asleep), which penalises fast calls.

ms/frame is the median over ``--repeat`` repeats, with the minimum beside it;
the ratios use the medians (the JSON also holds the ratios of the minima).
Each row says how many torch / OpenCV threads its case ran with;
``--threads N`` sets both for every case, peers included. ``--clock cpu``
times with the CPU time of the process instead of wall time: on a machine
shared with other work it is charged less for waiting (with one thread it
is close to the wall time of an idle machine; with several it adds up the
threads, spinning included).

``--load N`` times the detector and its OpenCV peers a second time beside N
busy processes (each spins one core), and reports the share of the idle
frames/s each keeps.

    e2h-torch bench                               # all stages, batch 1 and 8, fair mode
    e2h-torch bench --stages median --threads 1 --json bench.json
    e2h-torch bench --stages detector --batch 8,32 --load 1
    e2h-torch bench --mode interleaved --memory
    python tools/bench.py ...                     # the same, from a checkout

Host synchronisations: for each of this project's cases, one extra call runs
under a dispatch mode that counts the operations which read data back to the
host (``.item()``, ``nonzero``, boolean-mask indexing, ``unique``,
``masked_select``, ``tolist``/``numpy``, copies from an accelerator to the
CPU). On CPU they cost little; on an accelerator each one is a stall. The
count is per call (a whole batch): it does not grow with the batch size.

Peers that are not installed (scikit-image is a ``dev`` extra) are skipped
with a printed note.

Peak memory (``--memory``) is measured in a fresh subprocess per case: the
peak resident set size during one call, minus the resident size before it,
minus the output itself, in MB and in multiples of the input's size.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import cv2
import numpy as np
import torch

from ._cli_common import add_bench_arguments, parse_size
from ._bench_timing import CLOCKS, MODES, alternating_orders, busy_processes, fair_times, interleaved_times, warm_loop


@dataclass
class Case:
    stage: str
    name: str
    ours: bool
    batch: int
    run: Callable[[], object]
    note: str = ""
    frames: Optional[int] = None  # frames one call processes (default: batch)
    ms_per_frame: float = float("nan")  # median over the repeats
    ms_min: float = float("nan")  # minimum over the repeats
    mode: str = ""
    clock: str = "wall"
    load: int = 0  # busy processes beside it
    threads: Tuple[int, int] = (0, 0)  # torch, OpenCV threads it ran with
    extra: Dict[str, float] = field(default_factory=dict)


#: Run-wide options of the benchmark (set by :func:`run`).
OPTIONS = {"compile": False}

_SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "unique", "_unique", "_unique2",
             "unique_consecutive", "unique_dim", "repeat_interleave", "equal", "is_nonzero"}


def count_syncs(fn: Callable[[], object]) -> int:
    """Operations of one call of ``fn`` that read device data back to the host.

    Counted in a dispatch mode (so every call inside the library is seen,
    whatever the device): ``.item()``/``int()``/``float()``/``bool()`` of a
    tensor, ``nonzero``, ``masked_select``, ``unique``, ``repeat_interleave``
    without ``output_size``, ``equal``, indexing or index assignment with a
    boolean mask, copies from a non-CPU device to the CPU; and, in a function
    mode, ``tolist()`` and ``numpy()``. On an accelerator each is a stall of
    the host until the device has caught up.
    """
    from torch.overrides import TorchFunctionMode
    from torch.utils._python_dispatch import TorchDispatchMode

    count = [0]

    class Dispatch(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            name = func.overloadpacket.__name__.rstrip("_")
            if name in _SYNC_OPS and not (name == "repeat_interleave" and kwargs.get("output_size") is not None):
                count[0] += 1
            elif name in ("index", "index_put") and any(
                    isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] or ()) if i is not None):
                count[0] += 1
            elif name in ("_to_copy", "copy") and _to_host(func, args, kwargs):
                count[0] += 1
            return func(*args, **kwargs)

    class Function(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            if func in (torch.Tensor.tolist, torch.Tensor.numpy):
                count[0] += 1
            return func(*args, **(kwargs or {}))

    with Function(), Dispatch():
        fn()
    return count[0]


def _to_host(func, args, kwargs) -> bool:
    """A copy from a non-CPU tensor into CPU memory."""
    src = args[1] if func.overloadpacket.__name__.startswith("copy") else args[0]
    if not isinstance(src, torch.Tensor) or src.device.type == "cpu":
        return False
    if func.overloadpacket.__name__.startswith("copy"):
        return args[0].device.type == "cpu"
    dev = kwargs.get("device")
    return dev is not None and torch.device(dev).type == "cpu"


def device_peak_mb(fn: Callable[[], object], device: torch.device) -> float:
    """Peak CUDA memory allocated during one call of ``fn``, above what was allocated before, in MB."""
    torch.cuda.synchronize(device)
    before = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    torch.cuda.synchronize(device)
    return (torch.cuda.max_memory_allocated(device) - before) / 2**20


def make_frames(batch: int, size: Tuple[int, int] = (720, 1280)) -> np.ndarray:
    """(B, H, W, 3) uint8 RGB synthetic frames of ``size`` = (H, W), the disks near the middle, moving by frame."""
    from e2h_torch.synthetic import fiducial_frame

    h, w = size
    frames = []
    for i in range(batch):
        f = fiducial_frame(h, w, red=(w / 2 + 60.4 + 3 * i, h / 2 - 29.3), blue=(w / 2 - 79.8, h / 2 + 30.1 + 2 * i),
                           seed=i)
        frames.append(f.permute(1, 2, 0).numpy())
    return np.stack(frames)


def median_cases(frames: np.ndarray, device: torch.device) -> List[Case]:
    import cv2
    import kornia

    from e2h_torch import hybrid_median_blur

    b = frames.shape[0]
    x8 = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous().to(device)
    xf = x8.float() / 255.0
    cases = [
        Case("median", "e2h hybrid_median_blur k=5 uint8", True, b, lambda: hybrid_median_blur(x8, 5)),
        Case("median", "e2h hybrid_median_blur k=5 float32", True, b, lambda: hybrid_median_blur(xf, 5)),
        Case("median", "e2h hybrid_median_blur k=3 uint8", True, b, lambda: hybrid_median_blur(x8, 3)),
        Case("median", "e2h hybrid_median_blur k=7 uint8", True, b, lambda: hybrid_median_blur(x8, 7)),
    ]
    if OPTIONS["compile"]:  # one fused kernel (docs/learning.md); compiled on the warm-up call
        compiled = torch.compile(hybrid_median_blur, dynamic=False)
        cases.append(Case("median", "e2h hybrid_median_blur k=5 float32 compiled", True, b,
                          lambda: compiled(xf, 5)))
    # OpenCV / scikit-image peers run on the CPU whatever --device is
    cases.append(Case("median", "cv2.medianBlur 5 uint8", False, b, lambda: [cv2.medianBlur(f, 5) for f in frames]))
    if b == 1:  # kornia's median unfolds 25 values per pixel: ~2 GB at batch 8
        cases.append(Case("median", "kornia median_blur 5x5 float32", False, b, lambda: kornia.filters.median_blur(xf, 5)))
    return cases


def canny_cases(frames: np.ndarray, device: torch.device) -> List[Case]:
    import cv2
    import kornia

    try:
        from e2h_torch import canny
    except ImportError:
        return []
    b = frames.shape[0]
    grey = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames])
    g8 = torch.from_numpy(grey)[:, None].contiguous().to(device)
    gf = g8.float() / 255.0
    # cv2 thresholds 50 / 100 on the unnormalised Sobel of 0..255 images are
    # 50 / (8 * 255) and 100 / (8 * 255) in e2h_torch's units.
    lo, hi = 50.0, 100.0
    elo, ehi = lo / (8 * 255), hi / (8 * 255)
    cases = [
        # the default backend "auto": OpenCV's kernels on CPU, the torch kernel elsewhere
        Case("canny", "e2h canny sigma=0 uint8", True, b, lambda: canny(g8, elo, ehi, sigma=0.0)),
        # the edges alone, what cv2.Canny computes (no dense float32 magnitude)
        Case("canny", "e2h canny sigma=0 uint8 edges only", True, b,
             lambda: canny(g8, elo, ehi, sigma=0.0, magnitude=False)),
        Case("canny", "e2h canny sigma=1 uint8", True, b, lambda: canny(g8, elo, ehi, sigma=1.0)),
        Case("canny", "e2h canny sigma=0 uint8 backend=torch", True, b,
             lambda: canny(g8, elo, ehi, sigma=0.0, backend="torch")),
    ]
    # OpenCV / scikit-image peers run on the CPU whatever --device is
    cases += [
        Case("canny", "cv2.Canny L2 (no blur)", False, b,
             lambda: [cv2.Canny(g, lo, hi, L2gradient=True) for g in grey]),
        Case("canny", "cv2.GaussianBlur s=1 + cv2.Canny L2", False, b,
             lambda: [cv2.Canny(cv2.GaussianBlur(g, (7, 7), 1.0), lo, hi, L2gradient=True) for g in grey]),
    ]
    cases.append(Case("canny", "kornia canny sigma=1 float32", False, b,
                      lambda: kornia.filters.canny(gf, elo * 8, ehi * 8, kernel_size=(7, 7), sigma=(1.0, 1.0))))
    return cases


def hysteresis_cases(frames: np.ndarray, device: torch.device) -> List[Case]:
    """Hysteresis on 720p Canny candidates plus a 45k-pixel spiral seeded at its inner end."""
    import cv2

    from e2h_torch import canny, hysteresis
    from e2h_torch.synthetic import spiral_mask

    b = frames.shape[0]
    grey = torch.from_numpy(np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]))[:, None]
    _, cand = canny(grey, 50 / 2040, 100 / 2040, sigma=1.0, hysteresis=False)
    spiral, (ey, ex) = spiral_mask(300)
    weak = cand.clone()
    weak[:, 0, 400:700, 50:350] |= torch.from_numpy(spiral)
    strong = torch.zeros_like(weak)
    strong[:, 0, 400 + ey, 50 + ex] = True
    weak, strong = weak.to(device), strong.to(device)
    cases = []
    backends = ("opencv", "torch") if device.type == "cpu" else ("torch",)
    for be in backends:
        cases.append(Case("hysteresis", f"e2h hysteresis backend={be} (+spiral)", True, b,
                          lambda be=be: hysteresis(weak, strong, backend=be)))
    return cases


def hough_cases(frames: np.ndarray, device: torch.device) -> List[Case]:
    import cv2

    from e2h_torch import hough_circles

    b = frames.shape[0]
    grey = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames])
    g8 = torch.from_numpy(grey)[:, None].contiguous().to(device)
    # The same edge thresholds as cv2.HoughCircles(param1=100): Canny(50, 100) on 0..255.
    lo, hi = 50 / 2040, 100 / 2040

    def ours(downsample: int, backend: str = "auto") -> Callable[[], object]:
        def call():
            with torch.inference_mode():
                return hough_circles(g8, (15, 35), max_circles=8, low_threshold=lo, high_threshold=hi,
                                     downsample=downsample, backend=backend)
        return call

    cases = [Case("hough", "e2h hough_circles r 15-35", True, b, ours(1)),
             Case("hough", "e2h hough_circles downsample=2", True, b, ours(2)),
             Case("hough", "e2h hough_circles downsample=3", True, b, ours(3))]
    if device.type == "cpu":  # what the OpenCV edge kernels of backend="auto" bring
        cases.append(Case("hough", "e2h downsample=2 backend=torch", True, b, ours(2, "torch")))
    # OpenCV / scikit-image peers run on the CPU whatever --device is. HoughCircles does not smooth (its
    # Canny has no blur), this project smooths with sigma = 1: "cv2 blur+GRADIENT" is the pipeline from the
    # same raw grey input (GaussianBlur sigma 1, then HoughCircles), "cv2 GRADIENT" times HoughCircles alone
    # on the pre-blurred frames.
    from e2h_torch.peers import cv2_hough_circles

    blurred = [cv2.GaussianBlur(g, (0, 0), 1.0) for g in grey]
    cases += [
        Case("hough", "cv2 blur+GRADIENT", False, b,
             lambda: [cv2_hough_circles(cv2.GaussianBlur(g, (0, 0), 1.0), 15, 35) for g in grey]),
        Case("hough", "cv2 GRADIENT (pre-blurred)", False, b, lambda: [cv2_hough_circles(g, 15, 35) for g in blurred]),
        Case("hough", "cv2 GRADIENT_ALT (pre-blurred)", False, b,
             lambda: [cv2_hough_circles(g, 15, 35, alt=True) for g in blurred]),
    ]
    if b == 1:
        def skimage_run():
            from skimage.feature import canny as sk_canny
            from skimage.transform import hough_circle, hough_circle_peaks

            e = sk_canny(grey[0].astype(np.float64) / 255.0, sigma=1.0, low_threshold=0.05, high_threshold=0.1)
            radii = np.arange(15, 36)
            return hough_circle_peaks(hough_circle(e, radii), radii, total_num_peaks=8)

        if importlib.util.find_spec("skimage") is not None:
            cases.append(Case("hough", "skimage canny+hough_circle", False, b, skimage_run))
        else:
            print("# skipped scikit-image hough_circle: scikit-image is not installed (pip install '.[dev]')")
    return cases


def detector_cases(frames: np.ndarray, device: torch.device) -> List[Case]:
    from e2h_torch.config import load_config
    from e2h_torch.peers import cv2_hough, cv2_moments

    from e2h_torch.fiducial import FiducialDetector

    b = frames.shape[0]
    det = FiducialDetector.from_config(load_config()).to(device).eval()
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous().to(device)

    def ours():
        with torch.inference_mode():
            return det(x)

    cases = [Case("detector", "e2h FiducialDetector", True, b, ours)]
    if OPTIONS["compile"]:
        print("# compiling FiducialDetector: about 60 graphs, minutes on a CPU (docs/learning.md)", flush=True)
        compiled = torch.compile(det, dynamic=False)

        def ours_compiled():
            with torch.no_grad():  # compiled under no_grad, as docs/learning.md measures it
                return compiled(x)

        cases.append(Case("detector", "e2h FiducialDetector compiled", True, b, ours_compiled))
    # OpenCV / scikit-image peers run on the CPU whatever --device is
    cases += [Case("detector", "cv2 median+HSV+HoughCircles", False, b, lambda: cv2_hough(frames, 15, 35)),
              Case("detector", "cv2 HSV+contour moments", False, b, lambda: cv2_moments(frames, 15, 35))]
    return cases


def colour_cases(frames: np.ndarray, device: torch.device) -> List[Case]:
    """Red and blue ink maps of full 720p frames: chromaticity evidence vs OpenCV HSV thresholds."""
    import cv2

    from e2h_torch.fiducial import ColourSegmenter
    from e2h_torch.peers import hsv_masks

    b = frames.shape[0]
    seg = ColourSegmenter().to(device)
    x8 = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous().to(device)

    def ours():
        with torch.inference_mode():
            return seg(x8)

    cases = [Case("colour", "e2h ColourSegmenter (2 maps)", True, b, ours)]
    # OpenCV / scikit-image peers run on the CPU whatever --device is
    cases.append(Case("colour", "cv2 BGR->HSV + 2 inRange masks", False, b,
                      lambda: [hsv_masks(cv2.cvtColor(f, cv2.COLOR_RGB2BGR)) for f in frames]))
    return cases


def decode_cases(frames: np.ndarray, device: torch.device) -> List[Case]:
    """Decoding an H.264 720p video of the frames (reported apart from the processing)."""
    import tempfile

    from e2h_torch.io import VideoReader, write_video

    b = frames.shape[0]
    path = os.path.join(tempfile.mkdtemp(), "bench.mp4")
    write_video(path, torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous(), fps=25, crf=18)

    def decode(backend: str):
        with VideoReader(path, chunk_size=b, backend=backend) as r:
            return [c.frames for c in r]

    return [Case("decode", f"decode H.264 ({be})", True, b, lambda be=be: decode(be)) for be in ("pyav", "opencv")]


def track_cases(frames: np.ndarray, device: torch.device) -> List[Case]:
    """``track_video`` on an H.264 720p video of 4 batches of the frames, decoding included,
    without and with the decode-ahead thread (config ``video.prefetch``)."""
    import tempfile

    from e2h_torch.config import load_config
    from e2h_torch.io import write_video
    from e2h_torch.tracking import track_video

    b = frames.shape[0]
    path = os.path.join(tempfile.mkdtemp(), "track.mp4")
    write_video(path, torch.from_numpy(np.concatenate([frames] * 4)).permute(0, 3, 1, 2).contiguous(), fps=25, crf=18)

    def track(depth: int):
        return track_video(path, config=load_config(overrides={"video": {"prefetch": depth}}), device=device,
                           batch_size=b)

    return [Case("track", f"e2h track_video, prefetch {d}", True, b, lambda d=d: track(d), frames=4 * b)
            for d in (0, 2)]


def pose_cases(frames: np.ndarray, device: torch.device) -> List[Case]:
    """ReferencePose on a whole run (1000 frames, from ground truth), per frame."""
    from e2h_torch.pose import ReferencePose
    from e2h_torch.simulation import RunConfig, measured_track

    def track(cfg: RunConfig):
        return measured_track(cfg, cfg.seed)

    base = RunConfig(program="shift_rotate", duration_s=40.0)
    ref = track(base)
    cur = track(RunConfig(program="shift_rotate", duration_s=40.0, camera=(0.3, 4.0, -2.0), bump_frame=500, seed=5))
    pose = ReferencePose(ref, (720, 1280), offset=0).to(device)
    n = len(cur)
    return [Case("pose", f"e2h ReferencePose, {n}-frame run", True, frames.shape[0], lambda: pose(cur), frames=n)]


STAGES: Dict[str, Callable[[np.ndarray, torch.device], List[Case]]] = {
    "median": median_cases,
    "canny": canny_cases,
    "hysteresis": hysteresis_cases,
    "hough": hough_cases,
    "colour": colour_cases,
    "detector": detector_cases,
    "decode": decode_cases,
    "track": track_cases,
    "pose": pose_cases,
}

# Cases whose peak memory --memory measures, as code run in a subprocess.
MEMORY_SNIPPETS = {
    "e2h hybrid_median_blur k=5 uint8": "from e2h_torch import hybrid_median_blur as f; x = X8; run = lambda: f(x, 5)",
    "e2h hybrid_median_blur k=5 float32": "from e2h_torch import hybrid_median_blur as f; x = X8.float() / 255; run = lambda: f(x, 5)",
    "cv2.medianBlur 5 uint8": "import cv2; fr = X8.permute(0, 2, 3, 1).contiguous().numpy(); run = lambda: [cv2.medianBlur(a, 5) for a in fr]",
    **{name: ("from e2h_torch import hough_circles; from e2h_torch.colour import rgb_to_grey; "
              "x = (rgb_to_grey(X8) * 255).round().to(torch.uint8); "
              f"run = lambda: hough_circles(x, (15, 35), low_threshold=50 / 2040, high_threshold=100 / 2040, "
              f"downsample={f})")
       for name, f in (("e2h hough_circles r 15-35", 1), ("e2h hough_circles downsample=2", 2),
                       ("e2h hough_circles downsample=3", 3))},
    "e2h FiducialDetector": ("from e2h_torch.fiducial import FiducialDetector; det = FiducialDetector().eval(); x = X8; "
                             "run = lambda: det(x)"),
}

_MEMORY_CHILD = r"""
import sys, torch
B = int(sys.argv[1])
from e2h_torch.bench import make_frames
torch.set_grad_enabled(False)
X8 = torch.from_numpy(make_frames(B, (int(sys.argv[2]), int(sys.argv[3])))).permute(0, 3, 1, 2).contiguous()
{snippet}
def rss_kb(field):
    for line in open('/proc/self/status'):
        if line.startswith(field):
            return int(line.split()[1])
run()  # warm-up: imports, caches
x_bytes = (x.numel() * x.element_size()) if 'x' in dir() else X8.numel()
with open('/proc/self/clear_refs', 'w') as fh:
    fh.write('5')  # reset the peak RSS counter
before = rss_kb('VmRSS')
out = run()
peak = rss_kb('VmHWM')
outs = out if isinstance(out, (list, tuple)) else [out]
out_bytes = sum(o.numel() * o.element_size() if hasattr(o, 'numel') else getattr(o, 'nbytes', 0) for o in outs)
print((peak - before) * 1024 - out_bytes, x_bytes)
"""


def measure_memory(name: str, batch: int, size: Tuple[int, int] = (720, 1280)) -> Optional[Dict[str, float]]:
    snippet = MEMORY_SNIPPETS.get(name)
    if snippet is None:
        return None
    code = _MEMORY_CHILD.replace("{snippet}", snippet)
    # A fixed mmap threshold makes glibc return large blocks to the OS when freed,
    # so the peak RSS of the measured call counts memory the warm-up call had freed.
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", MALLOC_TRIM_THRESHOLD_="0")
    res = subprocess.run([sys.executable, "-c", code, str(batch), str(size[0]), str(size[1])], capture_output=True,
                         text=True, env=env)
    if res.returncode != 0:
        return {"error": res.stderr.strip().splitlines()[-1] if res.stderr else "failed"}
    extra, x_bytes = (float(v) for v in res.stdout.split())
    return {"extra_mb": extra / 2**20, "input_mb": x_bytes / 2**20, "extra_in_inputs": extra / x_bytes}


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_bench_arguments(p)
    return run(p.parse_args(argv), p.error)


def _thread_counts() -> Tuple[int, int]:
    return torch.get_num_threads(), cv2.getNumThreads()


def _set_threads(threads: Optional[int]) -> None:
    if threads:
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)


_CHILD = "import sys; from e2h_torch.bench import isolated_child; isolated_child(sys.argv[1])"


def isolated_child(spec: str) -> None:
    """Subprocess side of ``--isolate``: one warm loop of one case; prints its figure as JSON.

    ``spec``: JSON with stage, name, batch, size, device, calls, threads, compile, clock.
    """
    job = json.loads(spec)
    OPTIONS["compile"] = job["compile"]
    _set_threads(job["threads"])
    device = torch.device(job["device"])
    frames = make_frames(job["batch"], tuple(job["size"]))
    case = next(c for c in STAGES[job["stage"]](frames, device) if c.name == job["name"])
    ms = warm_loop(case.run, job["calls"], device, clock=CLOCKS[job["clock"]])
    t, c = _thread_counts()
    print(json.dumps({"ms": ms, "torch_threads": t, "cv2_threads": c}))


def _isolated_times(cases: List[Case], args: argparse.Namespace, size: Tuple[int, int]) -> List[List[float]]:
    times: List[List[float]] = [[] for _ in cases]
    for order in alternating_orders(len(cases), args.repeat):
        for i in order:
            c = cases[i]
            spec = json.dumps({"stage": c.stage, "name": c.name, "batch": c.batch, "size": list(size),
                               "device": args.device, "calls": args.calls, "threads": args.threads,
                               "compile": OPTIONS["compile"], "clock": args.clock})
            res = subprocess.run([sys.executable, "-c", _CHILD, spec], capture_output=True, text=True)
            if res.returncode != 0:
                tail = res.stderr.strip().splitlines()[-1:] or ["no output"]
                raise RuntimeError(f"isolated run of {c.name!r} failed: {tail[0]}")
            out = json.loads(res.stdout.strip().splitlines()[-1])
            times[i].append(out["ms"])
            c.threads = (out["torch_threads"], out["cv2_threads"])
    return times


def _time_cases(cases: List[Case], args: argparse.Namespace, size: Tuple[int, int], device: torch.device) -> None:
    """Time ``cases`` (of one stage and batch) in ``args.mode``; fills their figures."""
    if args.mode == "interleaved":
        times = interleaved_times([c.run for c in cases], args.repeat, device, CLOCKS[args.clock])
    elif args.isolate:
        times = _isolated_times(cases, args, size)
    else:
        times = fair_times([c.run for c in cases], args.repeat, args.calls, device, CLOCKS[args.clock])
    for case, t in zip(cases, times):
        n = case.frames or case.batch
        case.mode = args.mode + (" isolated" if args.isolate else "")
        case.clock = args.clock
        case.ms_per_frame = statistics.median(t) / n
        case.ms_min = min(t) / n
        if not args.isolate:
            case.threads = _thread_counts()


def _mode_line(args: argparse.Namespace) -> str:
    clock = "wall time" if args.clock == "wall" else "CPU time of the process (all threads)"
    if args.mode == "interleaved":
        return (f"mode interleaved: one call of each case per round, random order, {args.repeat} rounds; "
                f"ms/frame = median (min) over the rounds, {clock}")
    where = "each loop in a fresh subprocess" if args.isolate else "in this process"
    return (f"mode fair: a warm loop of each case alone ({args.calls} calls after a warm-up, {where}), "
            f"case order alternating over {args.repeat} repeats; ms/frame = median (min) over the repeats, {clock}")


def _print_table(title: str, rows: List[Case], idle: Optional[Dict[str, Case]] = None) -> None:
    peers = [c for c in rows if not c.ours]
    print(f"\n## {title}")
    head = f"{'case':44s} {'ms/frame':>9s} {'(min)':>8s} {'fps':>8s} {'threads':>8s}"
    if idle is not None:
        head += f" {'idle fps':>9s} {'kept':>6s}"
    print(head + "".join(f" {'vs ' + c.name[:27]:>31s}" for c in peers))
    for c in rows:
        line = (f"{c.name:44s} {c.ms_per_frame:9.2f} {c.ms_min:8.2f} {1e3 / c.ms_per_frame:8.1f} "
                f"{c.threads[0]:>4d}/{c.threads[1]:<3d}")
        if idle is not None and c.name in idle:
            line += f" {1e3 / idle[c.name].ms_per_frame:9.1f} {idle[c.name].ms_per_frame / c.ms_per_frame:6.0%}"
        if c.ours:
            line += "".join(f" {c.ms_per_frame / pc.ms_per_frame:30.3f}x" for pc in peers)
        if "syncs_per_call" in c.extra:
            line += f"   host syncs {c.extra['syncs_per_call']}/call"
        if "device_peak_mb" in c.extra:
            line += f"   device peak {c.extra['device_peak_mb']:.1f} MB"
        if "extra_mb" in c.extra:
            line += f"   peak extra {c.extra['extra_mb']:.1f} MB = {c.extra['extra_in_inputs']:.2f} x input"
        print(line)


def _row(c: Case, results: List[Case]) -> Dict[str, object]:
    group = [p for p in results if p.stage == c.stage and p.batch == c.batch and p.load == c.load]
    row: Dict[str, object] = {
        "stage": c.stage, "name": c.name, "ours": c.ours, "batch": c.batch, "mode": c.mode, "clock": c.clock,
        "load": c.load,
        "ms_per_frame": c.ms_per_frame, "ms_per_frame_min": c.ms_min, "fps": 1e3 / c.ms_per_frame,
        "torch_threads": c.threads[0], "cv2_threads": c.threads[1]}
    if c.ours:
        row["vs"] = {p.name: c.ms_per_frame / p.ms_per_frame for p in group if not p.ours}
        row["vs_min"] = {p.name: c.ms_min / p.ms_min for p in group if not p.ours}
    if c.load:
        idle = next(p for p in results if p.stage == c.stage and p.batch == c.batch and p.load == 0
                    and p.name == c.name)
        row["kept_of_idle_fps"] = idle.ms_per_frame / c.ms_per_frame
    row.update(c.extra)
    return row


def run(args: argparse.Namespace, error: Callable[[str], None]) -> int:
    """Run the benchmark with parsed ``args``; ``error(message)`` reports a bad option."""
    OPTIONS["compile"] = bool(getattr(args, "compile", False))
    device = torch.device(args.device)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    for s in stages:
        if s not in STAGES:
            error(f"unknown stage {s!r}; choose from {', '.join(STAGES)}")
    try:
        batches = [int(v) for v in args.batch.split(",")]
    except ValueError:
        error(f"--batch must be comma-separated integers, got {args.batch!r}")
    if not batches or min(batches) < 1:
        error(f"--batch sizes must be >= 1, got {args.batch!r}")
    if args.repeat < 1:
        error(f"--repeat must be >= 1, got {args.repeat}")
    if args.calls < 1:
        error(f"--calls must be >= 1, got {args.calls}")
    if args.load < 0:
        error(f"--load must be >= 0, got {args.load}")
    if args.threads is not None and args.threads < 1:
        error(f"--threads must be >= 1, got {args.threads}")
    if args.isolate and args.mode != "fair":
        error("--isolate needs --mode fair")
    try:
        size = parse_size(args.size, minimum=64)
    except ValueError as exc:
        error(str(exc))
    if args.load and "detector" not in stages:
        stages.append("detector")
    _set_threads(args.threads)

    t, c = _thread_counts()
    print(f"# e2h_torch bench: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"torch {torch.__version__} ({t} threads), OpenCV {cv2.__version__} ({c} threads), device {device}")
    print(f"# {_mode_line(args)}")
    results: List[Case] = []
    for b in batches:
        frames = make_frames(b, size)
        for s in stages:
            cases = list(STAGES[s](frames, device))
            _time_cases(cases, args, size, device)
            for case in cases:
                if case.ours and not args.no_syncs:
                    case.extra["syncs_per_call"] = count_syncs(case.run)
                if case.ours and args.memory and device.type == "cuda":
                    case.extra["device_peak_mb"] = device_peak_mb(case.run, device)
            results += cases
            if s == "detector" and args.load:
                loaded = [dataclasses.replace(case, load=args.load, extra={}) for case in cases]
                with busy_processes(args.load):
                    _time_cases(loaded, args, size, device)
                results += loaded
    if args.memory:
        bmax = max(batches)
        for case in results:
            if case.batch == bmax and not case.load:
                mem = measure_memory(case.name, bmax, size)
                if mem:
                    case.extra.update(mem)

    size_text = f"{size[1]}x{size[0]}"
    mode = results[0].mode if results else args.mode
    for s in stages:
        for b in batches:
            rows = [c for c in results if c.stage == s and c.batch == b and not c.load]
            if rows:
                _print_table(f"{s}, batch {b}, {size_text}, mode {mode}, {args.clock} clock", rows)
            loaded = [c for c in results if c.stage == s and c.batch == b and c.load]
            if loaded:
                n = args.load
                _print_table(f"{s} beside {n} busy process{'es' if n > 1 else ''}, batch {b}, {size_text}, "
                             f"mode {mode}, {args.clock} clock", loaded, idle={c.name: c for c in rows})
    if args.json:
        with open(args.json, "w") as fh:
            json.dump([_row(c, results) for c in results], fh, indent=1)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
