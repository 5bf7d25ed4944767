"""The torch-or-OpenCV dispatcher: the choices of "auto", the errors of an explicit "opencv"."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch

import e2h_torch.filters  # noqa: F401  (importing the ops registers their kernels; e2h_torch loads them lazily)
import e2h_torch.hough  # noqa: F401
from e2h_torch import _backends


def test_auto_picks_opencv_on_cpu_inference_only():
    x = torch.rand(1, 1, 8, 8)
    assert _backends.resolve("edge_points", "auto", x, relative=False) == "opencv"
    assert _backends.resolve("edge_points", "auto", x, relative=True) == "torch"
    assert _backends.resolve("edge_points", "auto", x.double(), relative=False) == "torch"
    assert _backends.resolve("edge_points", "auto", x.requires_grad_(True), relative=False) == "torch"
    with torch.no_grad():
        assert _backends.resolve("edge_points", "auto", x, relative=False) == "opencv"
    assert _backends.resolve("edge_points", "torch", x, relative=False) == "torch"
    u8 = torch.zeros(1, 3, 8, 8, dtype=torch.uint8)
    assert _backends.resolve("area_downsample", "auto", u8, factor=3) == "opencv"
    assert _backends.resolve("area_downsample", "auto", u8, factor=4) == "torch"
    assert _backends.resolve("area_downsample", "auto", u8.float(), factor=3) == "torch"
    assert _backends.resolve("hysteresis", "auto", u8.bool()) == "opencv"
    for op in ("edge_points", "edge_features"):  # one rule: CPU, uint8 / float32, no autograd, absolute thresholds
        assert _backends.resolve(op, "auto", u8, relative=False) == "opencv"
        assert _backends.resolve(op, "auto", u8.half(), relative=False) == "torch"
        assert _backends.resolve(op, "auto", u8.float().requires_grad_(True), relative=False) == "torch"


def test_explicit_opencv_says_why_it_does_not_apply():
    x = torch.rand(1, 1, 8, 8, dtype=torch.float64)
    with pytest.raises(ValueError, match="float64"):
        _backends.resolve("edge_points", "opencv", x, relative=False)
    with pytest.raises(ValueError, match="absolute thresholds"):
        _backends.resolve("edge_points", "opencv", x.float(), relative=True)
    with pytest.raises(ValueError, match="backend"):
        _backends.resolve("hysteresis", "gpu", x)


def test_kernels_register_once_and_are_looked_up_by_op_and_backend():
    with pytest.raises(ValueError, match="registered already"):
        _backends.register_kernel("hysteresis", "torch")(lambda c, s: c)
    with pytest.raises(ValueError, match="backend"):
        _backends.register_kernel("hysteresis", "auto")
    weak = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    weak[0, 0, 1, 1:3] = True
    strong = torch.zeros_like(weak)
    strong[0, 0, 1, 1] = True
    for backend in ("torch", "opencv"):
        kernel = _backends.get_kernel("hysteresis", backend, weak)
        assert torch.equal(kernel(weak, strong), weak)


def test_import_loads_neither_opencv_nor_dynamo():
    """OpenCV loads on the first OpenCV kernel call; the constant-result marks do not import torch._dynamo."""
    code = ("import sys, e2h_torch; "
            "print(sorted(m for m in ('cv2', 'torch._dynamo') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_eager_opencv_kernels_do_not_load_dynamo():
    """map_images keeps torch.compile out of its threads without importing torch._dynamo in eager use (about a
    second of start-up): the untraced wrapper is made on the first compiled call only."""
    code = ("import sys, torch, e2h_torch; from e2h_torch.filters import area_downsample; "
            "area_downsample(torch.zeros(2, 3, 9, 9, dtype=torch.uint8), 3); "
            "print(sorted(m for m in ('cv2', 'torch._dynamo') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['cv2']"


def test_the_hybrid_median_on_several_threads_does_not_load_opencv():
    code = ("import sys, torch, e2h_torch; torch.set_num_threads(2); "
            "x = torch.randint(0, 255, (2, 3, 200, 300), dtype=torch.uint8); "
            "y = e2h_torch.hybrid_median_blur(x, 5, tile_elements=20000); "
            "print(y.shape[0], 'cv2' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["2", "False"]


def test_map_images_calls_each_index_once_and_raises_the_error():
    seen = []
    _backends.map_images(seen.append, 7, threads=3)
    assert sorted(seen) == list(range(7))
    order = []
    _backends.map_images(order.append, 5, threads=1)  # one thread: in the calling thread, in order
    assert order == list(range(5))

    def fail(i):
        if i == 2:
            raise ValueError("image 2")

    with pytest.raises(ValueError, match="image 2"):
        _backends.map_images(fail, 4, threads=2)


def test_map_images_balances_the_images_and_keeps_the_callers_modes():
    import threading

    # every thread takes the next image left: one thread held up does not hold the others' images up
    slow = threading.Event()
    done = []

    def fn(i):
        if i == 0:
            slow.wait(5)  # the first image stays on its thread until every other image is done
        done.append(i)
        if len(done) == 5:
            slow.set()

    _backends.map_images(fn, 6, threads=2)
    assert sorted(done) == list(range(6)) and done[-1] == 0
    # each thread runs fn with one torch thread, under the caller's grad / inference mode; the caller's
    # thread count comes back
    before = torch.get_num_threads()
    seen = []
    try:
        torch.set_num_threads(2)
        with torch.inference_mode():
            _backends.map_images(lambda i: seen.append((torch.get_num_threads(), torch.is_inference_mode_enabled(),
                                                        torch.is_grad_enabled())), 4)
        assert seen == [(1, True, False)] * 4 and torch.get_num_threads() == 2
        seen.clear()
        with torch.no_grad():
            _backends.map_images(lambda i: seen.append((torch.is_inference_mode_enabled(), torch.is_grad_enabled())),
                                 4)
        assert seen == [(False, False)] * 4
        with pytest.raises(ValueError, match="boom"):
            _backends.map_images(lambda i: (_ for _ in ()).throw(ValueError("boom")), 4)
        assert torch.get_num_threads() == 2  # after an error too
    finally:
        torch.set_num_threads(before)


def test_one_torch_thread_scope_gives_the_count_back():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with _backends.one_torch_thread(torch.zeros(3)):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(ValueError, match="inside"):
            with _backends.one_torch_thread(torch.zeros(3)):
                raise ValueError("inside")
        assert torch.get_num_threads() == 2  # after an error too
        with _backends.one_torch_thread(torch.zeros(3, device="meta")):  # not a CPU tensor: unchanged
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_threads_for_pixels_gives_threads_by_size_and_the_count_back():
    import threading

    before = torch.get_num_threads()
    x = torch.zeros(3, 3, 10, 10)  # 300 pixels
    try:
        torch.set_num_threads(4)
        with _backends.threads_for_pixels(x, 200, 100):  # torch: 300 // 200, images: 300 // 100
            assert torch.get_num_threads() == 1 and _backends.user_threads() == 3
            names = set()
            _backends.map_images(lambda i: names.add(threading.current_thread().name), 12)
            assert 1 <= len(names) <= 3
            with _backends.threads_for_pixels(x, 1000, 1000):  # inside another scope: unchanged
                assert torch.get_num_threads() == 1 and _backends.user_threads() == 3
        assert torch.get_num_threads() == 4 and _backends.user_threads() == 4
        with _backends.threads_for_pixels(x, 1, 1):  # every thread has its share: unchanged
            assert torch.get_num_threads() == 4 and _backends.user_threads() == 4
            with _backends.threads_for_pixels(x, 1000, 1000):  # inside it: unchanged too
                assert torch.get_num_threads() == 4 and _backends.user_threads() == 4
        with pytest.raises(ValueError, match="inside"):
            with _backends.threads_for_pixels(x, 1000, 1000):
                assert torch.get_num_threads() == 1 and _backends.user_threads() == 1
                raise ValueError("inside")
        assert torch.get_num_threads() == 4 and _backends.user_threads() == 4  # after an error too
        with _backends.threads_for_pixels(torch.zeros(6, 3, 10, 10), 100, 100, torch_frames=2):
            # torch: the pixels of 2 of the 6 images, 200 // 100; images: all of them, 600 // 100, at most 4
            assert torch.get_num_threads() == 2 and _backends.user_threads() == 4
        with _backends.threads_for_pixels(torch.zeros(6, 3, 10, 10), 100, 100, torch_frames=9):  # all 6 held
            assert torch.get_num_threads() == 4 and _backends.user_threads() == 4
        with _backends.threads_for_pixels(torch.zeros(3, 3, 10, 10, device="meta"), 1000, 1000):  # not CPU
            assert torch.get_num_threads() == 4 and _backends.user_threads() == 4
    finally:
        torch.set_num_threads(before)


def test_map_images_follows_the_torch_thread_setting():
    import threading

    before = torch.get_num_threads()
    names = set()
    try:
        torch.set_num_threads(1)
        _backends.map_images(lambda i: names.add(threading.current_thread().name), 4)
        assert names == {threading.current_thread().name}
    finally:
        torch.set_num_threads(before)


def test_map_images_works_in_a_forked_child():
    import multiprocessing as mp

    _backends.map_images(lambda i: None, 4, threads=2)  # the pool exists in the parent
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child_map, args=(q,))
    p.start()
    p.join(60)
    assert p.exitcode == 0 and q.get(timeout=5) == list(range(6))


def _child_map(q):
    out = []
    _backends.map_images(out.append, 6, threads=2)
    q.put(sorted(out))


def test_map_images_caps_opencv_threads_and_gives_them_back():
    cv2 = _backends.cv2()
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        seen = []
        _backends.map_images(lambda i: seen.append(cv2.getNumThreads()), 4, threads=2)
        assert seen == [1, 1, 1, 1] and cv2.getNumThreads() == 2  # the user's setting comes back
        inner = []

        def nested(i):  # a map inside a worker runs in that worker; OpenCV stays single-threaded
            _backends.map_images(lambda j: inner.append(cv2.getNumThreads()), 2)

        _backends.map_images(nested, 3, threads=2)
        assert inner == [1] * 6 and cv2.getNumThreads() == 2
        with pytest.raises(ValueError, match="boom"):
            _backends.map_images(lambda i: (_ for _ in ()).throw(ValueError("boom")), 3, threads=2)
        assert cv2.getNumThreads() == 2  # restored after an error too
        one = []
        _backends.map_images(lambda i: one.append(cv2.getNumThreads()), 3, threads=1)
        assert one == [1, 1, 1] and cv2.getNumThreads() == 2  # in the calling thread: capped at ``threads``
        single = []
        _backends.map_images(lambda i: single.append(cv2.getNumThreads()), 1, threads=2)
        assert single == [2]  # one image: OpenCV's pool may use the threads torch may
        torch_threads = torch.get_num_threads()
        try:
            torch.set_num_threads(1)  # the user's torch setting caps OpenCV's pool (its default ignores it)
            capped = []
            _backends.map_images(lambda i: capped.append(cv2.getNumThreads()), 2)
            assert capped == [1, 1]
        finally:
            torch.set_num_threads(torch_threads)
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


def test_map_images_from_concurrent_callers_restores_opencv_threads():
    import threading

    cv2 = _backends.cv2()
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        barrier = threading.Barrier(3)

        def caller():
            barrier.wait()
            for _ in range(20):
                _backends.map_images(lambda i: None, 4, threads=2)

        callers = [threading.Thread(target=caller) for _ in range(3)]
        for c in callers:
            c.start()
        for c in callers:
            c.join(60)
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


def test_opencv_per_image_scope_changes_the_thread_count_once_each_way(monkeypatch):
    cv2 = _backends.cv2()
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        calls = []
        real = cv2.setNumThreads
        monkeypatch.setattr(cv2, "setNumThreads", lambda n: (calls.append(n), real(n)))
        seen = []
        with _backends.opencv_per_image():
            assert cv2.getNumThreads() == 1
            for _ in range(3):  # kernels of the scope: no change of OpenCV's count, which stays at one thread
                _backends.map_images(lambda i: seen.append(cv2.getNumThreads()), 4, threads=2)
                _backends.map_images(lambda i: seen.append(cv2.getNumThreads()), 2, threads=1)
        assert calls == [1, 2] and seen == [1] * 18 and cv2.getNumThreads() == 2
        calls.clear()
        _backends.map_images(lambda i: None, 4, threads=2)  # outside: to one thread and back
        assert calls == [1, 2]
        calls.clear()
        with pytest.raises(ValueError, match="boom"):
            with _backends.opencv_per_image():
                raise ValueError("boom")
        assert calls == [1, 2] and cv2.getNumThreads() == 2  # restored after an error too
    finally:
        cv2.setNumThreads(before)
