"""One dispatcher for ops that run either as torch ops or as OpenCV kernels.

Shaped like torchvision v2's kernel registration: each implementation of an
op registers itself under ``(op, backend)`` with :func:`register_kernel`, and
the op asks :func:`get_kernel` for the one to run. ``backend`` is what the user
passes: ``"torch"`` (any device, differentiable), ``"opencv"`` (CPU only, not
differentiable, faster) or ``"auto"``, which picks ``"opencv"`` wherever the
OpenCV kernel applies to the input and ``"torch"`` elsewhere. Whether it
applies is the op's own rule (:func:`register_opencv_rule`: CPU tensors,
dtypes, no autograd recording...); asking for ``"opencv"`` where it does not
apply is a ``ValueError`` that says why.

OpenCV is imported on the first OpenCV kernel call (:func:`cv2`), so that
``import e2h_torch`` does not load it (a tenth of a second or more).
"""
from __future__ import annotations

import contextlib
import functools
import itertools
import os
import threading
import types
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, ContextManager, Dict, Iterator, List, Optional, Tuple

import numpy as np
import torch

from ._checks import check_choice

__all__ = ["BACKENDS", "cv2", "empty_cpu", "get_kernel", "map_images", "one_torch_thread", "opencv_per_image",
           "opencv_unusable_reason", "register_kernel", "register_opencv_rule", "registered", "resolve",
           "threads_by_size", "threads_for_pixels", "user_threads", "IMAGE_PIXELS_PER_THREAD",
           "TORCH_PIXELS_PER_THREAD"]

#: The backend names every dispatched op accepts.
BACKENDS = ("auto", "torch", "opencv")

#: ``rule(x, **context) -> None`` where the OpenCV kernel applies to ``x``, else the reason it does not
#: (completing "backend='opencv' needs ...").
Rule = Callable[..., Optional[str]]

_KERNELS: Dict[Tuple[str, str], Callable] = {}
_RULES: Dict[str, Rule] = {}
_HINTS: Dict[str, str] = {}


def register_kernel(op: str, backend: str) -> Callable[[Callable], Callable]:
    """Decorator: register the decorated function as ``op``'s kernel for ``backend`` (``"torch"`` or ``"opencv"``)."""
    check_choice(backend, "backend", BACKENDS[1:])

    def register(kernel: Callable) -> Callable:
        if (op, backend) in _KERNELS:
            raise ValueError(f"a {backend} kernel of {op!r} is registered already")
        _KERNELS[(op, backend)] = kernel
        return kernel

    return register


def register_opencv_rule(op: str, rule: Rule, hint: str = "use backend='torch' or 'auto'") -> None:
    """Set when ``op``'s OpenCV kernel applies (see :data:`Rule`); ``hint`` ends the error for an explicit
    ``backend='opencv'`` where it does not."""
    _RULES[op] = rule
    _HINTS[op] = hint


def opencv_unusable_reason(op: str, x: torch.Tensor, **context: object) -> Optional[str]:
    """None where ``op``'s OpenCV kernel applies to ``x`` (with the op's ``context``), else why not."""
    if (op, "opencv") not in _KERNELS:
        return "an OpenCV kernel, and none is registered"
    return _RULES[op](x, **context)


def resolve(op: str, backend: object, x: torch.Tensor, **context: object) -> str:
    """The backend ``op`` runs with on ``x``: ``"torch"`` or ``"opencv"``.

    ``backend`` is checked (``ValueError`` naming it for an unknown name, or
    for ``"opencv"`` where the op's OpenCV kernel does not apply); ``"auto"``
    is ``"opencv"`` where it applies, else ``"torch"``.
    """
    check_choice(backend, "backend", BACKENDS)
    if backend == "torch":
        return "torch"
    why = opencv_unusable_reason(op, x, **context)
    if backend == "opencv" and why is not None:
        raise ValueError(f"backend='opencv' needs {why}; {_HINTS.get(op, 'use backend=' + repr('torch'))}")
    return "torch" if why is not None else "opencv"


def get_kernel(op: str, backend: object, x: torch.Tensor, **context: object) -> Callable:
    """The kernel of ``op`` for :func:`resolve` ``(op, backend, x, **context)``."""
    return _KERNELS[(op, resolve(op, backend, x, **context))]


def registered(op: str, backend: str) -> Callable:
    """The kernel of ``op`` for a resolved ``backend`` (``"torch"`` or ``"opencv"``, unchecked)."""
    return _KERNELS[(op, backend)]


def records_autograd(x: torch.Tensor) -> bool:
    """Whether autograd records operations on ``x`` (OpenCV kernels are not differentiable)."""
    return torch.is_grad_enabled() and x.requires_grad


_cv2: Optional[types.ModuleType] = None


def cv2() -> types.ModuleType:
    """The ``cv2`` module, imported on first use."""
    global _cv2
    if _cv2 is None:
        import cv2 as module  # function-local on purpose: loading OpenCV only when a kernel runs keeps it out of
        # ``import e2h_torch`` and of the CLI's start-up

        _cv2 = module
    return _cv2


def empty_cpu(shape: Tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised CPU tensor whose memory NumPy allocates, for the large outputs of OpenCV kernels.

    NumPy asks Linux for transparent huge pages for arrays of 4 MB or more
    (``madvise(MADV_HUGEPAGE)``): the first touch of a fresh batch-sized
    output then faults 2 MB pages instead of 4 kB ones. With 4 kB pages the
    faults of two workers writing a 118 MB output (32 frames of 720p float32)
    contend in the kernel and can cost more than the computation. The tensor
    shares the array's memory (its storage cannot be resized); elsewhere it
    is an ordinary tensor.
    """
    return torch.from_numpy(np.empty(shape, dtype=torch.empty(0, dtype=dtype).numpy().dtype))


# --------------------------------------------------------------------------- image-level parallelism

#: The pool of :func:`map_images` and its size; rebuilt for another thread count and in a forked child.
_POOL: Optional[ThreadPoolExecutor] = None
_POOL_KEY: Tuple[int, int] = (0, 0)
_POOL_LOCK = threading.Lock()


def _pool(workers: int) -> ThreadPoolExecutor:
    global _POOL, _POOL_KEY
    key = (os.getpid(), workers)
    with _POOL_LOCK:
        if _POOL is None or _POOL_KEY != key:
            if _POOL is not None and _POOL_KEY[0] == key[0]:
                _POOL.shutdown(wait=False)
            _POOL = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="e2h-images")
            _POOL_KEY = key
        return _POOL


class _OpenCVThreadCap:
    """Caps OpenCV's own thread pool while entered (by any number of threads at once, each with its cap): to
    the smallest cap entered, or the user's setting if that is smaller; the user's setting comes back when the
    last one leaves.

    :func:`map_images` runs one image per worker with a cap of 1: OpenCV
    parallelising each call as well would put ``threads x
    cv2.getNumThreads()`` threads on the cores, which slows both. In the
    calling thread the cap is ``torch.get_num_threads()``: OpenCV's default
    (every core) ignores ``OMP_NUM_THREADS`` and ``torch.set_num_threads``.
    ``cv2.setNumThreads`` is called only where the effective count changes:
    each change stops or starts the threads of OpenCV's pool (see
    :func:`opencv_per_image`).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._caps: List[int] = []
        self._saved = 0

    def _apply(self, module: types.ModuleType, count: int) -> None:
        if module.getNumThreads() != count:
            module.setNumThreads(count)

    @contextlib.contextmanager
    def __call__(self, cap: int) -> Iterator[None]:
        module = cv2()
        cap = max(1, cap)
        with self._lock:
            if not self._caps:
                self._saved = module.getNumThreads()
            self._caps.append(cap)
            self._apply(module, min(self._saved, *self._caps))
        try:
            yield
        finally:
            with self._lock:
                self._caps.remove(cap)
                self._apply(module, min(self._saved, *self._caps) if self._caps else self._saved)


_CV2_CAP = _OpenCVThreadCap()


def opencv_per_image() -> ContextManager[None]:
    """A scope in which OpenCV's own thread pool stays at one thread: for a call that runs several OpenCV kernels
    through :func:`map_images` (one image per worker, each capped at one thread anyway).

    Each change of OpenCV's thread count stops or starts its pool's threads; every :func:`map_images` call
    changes it twice (to one thread and back to the user's setting). Entered once around such a call (the
    fiducial detector's), the count changes twice per call instead of twice per kernel; kernels that run in
    the calling thread inside the scope are single-threaded. The user's setting comes back on exit.
    """
    return _CV2_CAP(1)


@contextlib.contextmanager
def one_torch_thread(x: torch.Tensor) -> Iterator[None]:
    """A scope in which the calling thread's torch operations run on one thread when ``x`` is a CPU tensor: for
    work made of many operations on small tensors (the fine stage's fits on a few thousand points).

    ATen splits some operations over its threads from a few thousand
    elements (the float unary kernels that call MKL's VML, ``sqrt`` and
    ``log``, from 2048; LAPACK solves), and under ``OMP_WAIT_POLICY=PASSIVE``
    (the default e2h_torch sets) each such split wakes a sleeping thread,
    which costs more than it saves on these sizes. The caller's
    ``torch.get_num_threads()`` comes back on exit, after an error too; on
    other devices, or with one thread already, nothing changes.
    """
    count = torch.get_num_threads()
    if x.device.type != "cpu" or count == 1:
        yield
        return
    with _torch_threads_then(count):
        yield


@contextlib.contextmanager
def _torch_threads_then(count: int, inside: int = 1) -> Iterator[None]:
    """``torch.set_num_threads(inside)`` (default one thread) for the calling thread within the scope, ``count``
    on exit (after an error too)."""
    torch.set_num_threads(inside)
    try:
        yield
    finally:
        torch.set_num_threads(count)


#: ``width``: the threads of :func:`map_images` and of the hybrid median's tiles within :func:`threads_for_pixels`.
_CALL = threading.local()


def user_threads() -> int:
    """The threads :func:`map_images` and the hybrid median's tiles use: the user's torch thread count
    (``OMP_NUM_THREADS`` / ``torch.set_num_threads``), or fewer within :func:`threads_for_pixels`."""
    return getattr(_CALL, "width", 0) or torch.get_num_threads()


@contextlib.contextmanager
def threads_for_pixels(x: torch.Tensor, torch_pixels: int, image_pixels: int, *,
                       torch_frames: Optional[int] = None) -> Iterator[None]:
    """A scope that gives the work on the CPU images ``x`` (B, C, H, W) threads by its size: its torch
    operations one thread per ``torch_pixels`` pixels of ``x`` (of at most ``torch_frames`` of its images: the
    most that one torch operation holds, where the work runs in sub-batches; None: all of them),
    :func:`map_images` and the hybrid median's tiles one per ``image_pixels`` pixels of ``x`` (each at least one
    and at most the user's ``torch.get_num_threads()``).

    Each thread costs a wake-up per use: under ``OMP_WAIT_POLICY=PASSIVE``
    (the default e2h_torch sets) every operation that ATen splits over its
    threads wakes the sleeping ones, and each :func:`map_images` call hands
    work to its pool threads. On a few frames, a call's hundreds of such
    operations cost more in wake-ups than the splits save. The caller's
    ``torch.get_num_threads()`` comes back on exit, after an error too.
    Nothing changes on other devices, or inside another such scope (whether
    or not that one changed the counts).
    """
    user = torch.get_num_threads()
    frame = x.shape[-2] * x.shape[-1]
    held = x.shape[0] if torch_frames is None else min(x.shape[0], torch_frames)

    def share(pixels: int, per: int) -> int:
        return max(1, min(user, pixels // max(1, per)))

    count, width = share(held * frame, torch_pixels), share(x.shape[0] * frame, image_pixels)
    if x.device.type != "cpu" or getattr(_CALL, "width", 0):
        yield
        return
    _CALL.width = width  # also where nothing changes: a scope inside this one keeps this one's threads
    try:
        if count == user:
            yield
        else:
            with _torch_threads_then(user, count):
                yield
    finally:
        _CALL.width = 0


#: The thread rule of the CPU image ops made of many torch operations per call (the fiducial detector, the circle
#: Hough transform): their torch operations on one thread per this many pixels (32 720p frames), their per-image
#: kernels and hybrid median tiles on one per :data:`IMAGE_PIXELS_PER_THREAD` (one 720p frame): smaller operations
#: lose more in thread wake-ups than their split saves (docs/benchmarks.md, "Threads").
TORCH_PIXELS_PER_THREAD = 32 * 1280 * 720
IMAGE_PIXELS_PER_THREAD = 1280 * 720


def threads_by_size(x: torch.Tensor, *, torch_frames: Optional[int] = None) -> ContextManager[None]:
    """:func:`threads_for_pixels` of the images ``x`` with :data:`TORCH_PIXELS_PER_THREAD` and
    :data:`IMAGE_PIXELS_PER_THREAD` (read at each call) in eager execution; under ``torch.compile``, a scope that
    changes nothing (as :func:`threads_for_pixels` is on other devices)."""
    if torch.compiler.is_compiling():
        return contextlib.nullcontext()
    return threads_for_pixels(x, TORCH_PIXELS_PER_THREAD, IMAGE_PIXELS_PER_THREAD, torch_frames=torch_frames)


#: ``mapping``: whether this thread is running images of a :func:`map_images` call (a nested call then runs in it).
_IN_MAP = threading.local()


def map_images(fn: Callable[[int], None], n: int, threads: Optional[int] = None, *, opencv: bool = True) -> None:
    """Call ``fn(i)`` for ``i in range(n)``: the images of a batch on up to ``threads`` threads.

    For per-image kernels that release the GIL (OpenCV's): each image runs on
    one thread, so a batch keeps every core busy without nested thread pools
    (OpenCV's own pool is off while the workers run). ``threads`` defaults to
    :func:`user_threads` (the user's ``OMP_NUM_THREADS`` /
    ``torch.set_num_threads``, fewer within :func:`threads_for_pixels`); with one thread, one image, or when called
    from inside another call's ``fn``, the calls run in the calling thread, in
    order, with OpenCV's pool capped at ``threads``. Otherwise the calling
    thread and ``threads - 1`` pool threads each take the next image that no
    one has taken until none is left (one hand-off per pool thread: small
    images cost less in hand-offs than in work), so that a thread sharing its
    core with another busy thread (a neighbour process's, or an OpenMP thread
    still spinning after torch's last operation) takes fewer images instead of
    holding the others up. Each of these threads runs ``fn`` under the
    caller's autograd mode (grad, inference mode) with one torch thread
    (``torch.set_num_threads(1)``, the caller's count back afterwards): torch
    operations in ``fn`` (a filter's tile) then run on the thread that took the
    image, without waking torch's own pool for each of them. An exception of
    ``fn`` is raised here after every thread has stopped; after it, no thread
    takes another image. ``opencv=False``: ``fn`` runs no OpenCV kernel
    (torch operations only), and OpenCV's pool is neither imported nor
    capped. ``torch.compile`` does not trace into it: its threads and its
    ``fn`` (host-side NumPy and OpenCV work on CPU arrays) run as written, and
    the compiled caller has a graph break here.
    """
    if torch.compiler.is_compiling():
        _untraced_map_images()(fn, n, threads, opencv=opencv)
        return
    _map_images(fn, n, threads, opencv=opencv)


@functools.lru_cache(maxsize=None)
def _untraced_map_images() -> Callable[..., None]:
    """:func:`_map_images` behind ``torch.compiler.disable``, made on the first compiled call (the decorator
    imports ``torch._dynamo``, about a second, which eager use never pays)."""
    return torch.compiler.disable(_map_images)


def _map_images(fn: Callable[[int], None], n: int, threads: Optional[int], *, opencv: bool) -> None:
    """:func:`map_images`' work, outside ``torch.compile``."""
    allowed = user_threads() if threads is None else threads
    workers = min(n, allowed)
    if getattr(_IN_MAP, "mapping", False):  # inside another call's fn: OpenCV is capped at 1 already
        for i in range(n):
            fn(i)
        return
    cap = _CV2_CAP if opencv else (lambda count: contextlib.nullcontext())
    if workers <= 1:
        with cap(allowed):
            for i in range(n):
                fn(i)
        return
    taken = itertools.count()  # next() on it is atomic under the GIL
    failed = threading.Event()
    caller_threads = torch.get_num_threads()
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()

    def run() -> None:
        _IN_MAP.mapping = True
        try:
            # this thread's torch ops on one thread (no OpenMP team of their own), under the caller's autograd mode
            with _torch_threads_then(caller_threads), torch.inference_mode(inference), torch.set_grad_enabled(grad):
                while not failed.is_set():
                    i = next(taken)
                    if i >= n:
                        return
                    fn(i)
        except BaseException:
            failed.set()
            raise
        finally:
            _IN_MAP.mapping = False

    with cap(1):
        futures = [_pool(workers - 1).submit(run) for _ in range(workers - 1)]
        errors: List[Optional[BaseException]] = []
        try:
            run()
        except BaseException as e:  # raised below, once the pool threads have stopped
            errors.append(e)
        errors += [f.exception() for f in futures]  # waits for all
    for e in errors:
        if e is not None:
            raise e
