"""Video reading: exact sequential frames, chunks, timestamps, clear errors."""
from __future__ import annotations

import av
import numpy as np
import pytest
import torch

from e2h_torch.io import VideoError, VideoReader, probe_video, write_video


def frames_with_ids(t=11, h=40, w=56):
    """Frames whose content encodes their index (robust to lossy codecs)."""
    g = torch.Generator().manual_seed(0)
    base = torch.randint(0, 256, (t, 3, h, w), generator=g, dtype=torch.uint8)
    for i in range(t):
        base[i, :, :8, :8] = (i * 20) % 256
    return base


@pytest.fixture(scope="module")
def lossless(tmp_path_factory):
    p = tmp_path_factory.mktemp("v") / "lossless.mkv"
    fr = frames_with_ids()
    assert write_video(p, fr, fps=25, codec="ffv1") == fr.shape[0]
    return p, fr


@pytest.fixture(scope="module")
def h264(tmp_path_factory):
    p = tmp_path_factory.mktemp("v") / "run.mp4"
    fr = frames_with_ids(t=30)
    write_video(p, fr, fps=30, crf=10)
    return p, fr


@pytest.mark.parametrize("chunk_size", [1, 4, 11, 100])
def test_lossless_roundtrip_exact_in_chunks(lossless, chunk_size):
    path, fr = lossless
    with VideoReader(path, chunk_size=chunk_size) as r:
        chunks = list(r)
    assert all(c.frames.shape[0] <= chunk_size for c in chunks)
    assert all(c.frames.dtype == torch.uint8 and c.frames.shape[1:] == (3, 40, 56) for c in chunks)
    assert torch.equal(torch.cat([c.frames for c in chunks]), fr)
    assert torch.equal(torch.cat([c.indices for c in chunks]), torch.arange(11))
    np.testing.assert_allclose(torch.cat([c.timestamps for c in chunks]).numpy(), np.arange(11) / 25, atol=1e-9)


def test_rgb_order(tmp_path):
    fr = torch.zeros(2, 3, 16, 16, dtype=torch.uint8)
    fr[:, 0] = 250  # pure red
    p = tmp_path / "red.mkv"
    write_video(p, fr, codec="ffv1")
    for backend in ("pyav", "opencv"):
        with VideoReader(p, backend=backend) as r:
            got = next(iter(r)).frames
        assert got[:, 0].min() > 240 and got[:, 1:].max() < 10, backend


def test_backends_agree_on_h264(h264):
    path, fr = h264
    out = {}
    for backend in ("pyav", "opencv"):
        with VideoReader(path, chunk_size=7, backend=backend) as r:
            chunks = list(r)
            assert r.info.width == 56 and r.info.height == 40 and r.info.fps == pytest.approx(30)
        out[backend] = torch.cat([c.frames for c in chunks])
        ts = torch.cat([c.timestamps for c in chunks])
        np.testing.assert_allclose(ts.numpy(), np.arange(30) / 30, atol=2e-3)
        assert out[backend].shape[0] == 30
        # Index markers survive the codec: frames come in order, none skipped.
        marks = out[backend][:, :, 2:6, 2:6].float().mean(dim=(1, 2, 3))
        np.testing.assert_allclose(marks.numpy(), [(i * 20) % 256 for i in range(30)], atol=12)
    assert (out["pyav"].float() - out["opencv"].float()).abs().mean() < 3


def test_probe(lossless):
    info = probe_video(lossless[0])
    assert (info.width, info.height, info.codec, info.backend) == (56, 40, "ffv1", "pyav")


def test_missing_directory_empty_and_non_video(tmp_path):
    with pytest.raises(VideoError, match="not found"):
        VideoReader(tmp_path / "nope.mp4")
    with pytest.raises(VideoError, match="directory"):
        VideoReader(tmp_path)
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(VideoError, match="empty"):
        VideoReader(empty)
    text = tmp_path / "notes.mp4"
    text.write_text("these are not the frames you are looking for\n" * 50)
    for backend in ("pyav", "opencv"):
        with pytest.raises(VideoError, match="notes.mp4"):
            r = VideoReader(text, backend=backend)
            list(r)


@pytest.mark.parametrize("backend", ["pyav", "opencv"])
def test_video_without_frames(tmp_path, backend):
    import cv2

    p = tmp_path / "noframes.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 25, (16, 16))
    w.release()  # a valid container header, zero frames
    assert p.stat().st_size > 0
    with pytest.raises(VideoError, match="no frames"):
        list(VideoReader(p, backend=backend))


def test_greyscale_video_refused_unless_allowed(tmp_path):
    p = tmp_path / "grey.mkv"
    container = av.open(str(p), mode="w")
    s = container.add_stream("ffv1", rate=25)
    s.width, s.height, s.pix_fmt = 16, 12, "gray"
    for i in range(3):
        f = av.VideoFrame.from_ndarray(np.full((12, 16), 40 * i, np.uint8), format="gray")
        for pkt in s.encode(f):
            container.mux(pkt)
    for pkt in s.encode():
        container.mux(pkt)
    container.close()
    with pytest.raises(VideoError, match="greyscale"):
        list(VideoReader(p))
    with VideoReader(p, allow_grey=True) as r:
        fr = torch.cat([c.frames for c in r])
    assert fr.shape == (3, 3, 12, 16) and torch.equal(fr[:, 0], fr[:, 1])


def test_truncated_file_keeps_frames_before_the_break(tmp_path):
    # mp4 keeps its index at the end and cannot be opened once cut; mkv is streamable.
    mkv = tmp_path / "full.mkv"
    write_video(mkv, frames_with_ids(t=40), fps=25, crf=10)
    raw = mkv.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(raw[: len(raw) * 6 // 10])
    got = []
    r = VideoReader(cut, chunk_size=8, on_error="stop")
    for c in r:
        got.append(c)
    n = sum(c.frames.shape[0] for c in got)
    assert 5 < n < 40
    assert torch.equal(torch.cat([c.indices for c in got]), torch.arange(n))
    if r.error is not None:
        assert "cut.mkv" in r.error
    # With on_error="raise" the same frames arrive before any error.
    got2 = []
    try:
        for c in VideoReader(cut, chunk_size=8):
            got2.append(c)
    except VideoError as exc:
        assert "cut.mkv" in str(exc)
    assert sum(c.frames.shape[0] for c in got2) == n


def test_bad_arguments(lossless):
    with pytest.raises(ValueError, match="chunk_size"):
        VideoReader(lossless[0], chunk_size=0)
    with pytest.raises(ValueError, match="backend"):
        VideoReader(lossless[0], backend="gstreamer")
    with pytest.raises(ValueError, match="on_error"):
        VideoReader(lossless[0], on_error="ignore")


def test_write_is_atomic(tmp_path):
    p = tmp_path / "out.mkv"

    def chunks():
        yield torch.zeros(2, 3, 16, 16, dtype=torch.uint8)
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        write_video(p, chunks(), codec="ffv1")
    assert list(tmp_path.iterdir()) == []


def test_truncated_mp4_with_announced_count_is_reported(tmp_path):
    full = tmp_path / "full.mp4"
    fr = frames_with_ids(t=40)
    container = av.open(str(full), mode="w", options={"movflags": "faststart"})  # index first
    s = container.add_stream("libx264", rate=25)
    s.width, s.height, s.pix_fmt = 56, 40, "yuv420p"
    for a in fr.permute(0, 2, 3, 1).numpy():
        for pkt in s.encode(av.VideoFrame.from_ndarray(a, format="rgb24")):
            container.mux(pkt)
    for pkt in s.encode():
        container.mux(pkt)
    container.close()
    raw = full.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(raw[: len(raw) * 6 // 10])
    got = []
    with pytest.raises(VideoError, match="cut.mp4 is truncated"):
        for c in VideoReader(cut, chunk_size=8):
            got.append(c)
    n = sum(c.frames.shape[0] for c in got)
    assert 5 < n < 40
    r = VideoReader(cut, chunk_size=8, on_error="stop")
    assert sum(c.frames.shape[0] for c in r) == n and "truncated" in r.error


def _ts(path, h, w, n):
    c = av.open(str(path), "w", format="mpegts")
    s = c.add_stream("libx264", rate=10)
    s.width, s.height, s.pix_fmt = w, h, "yuv420p"
    for _ in range(n):
        for pkt in s.encode(av.VideoFrame.from_ndarray(np.full((h, w, 3), 100, np.uint8), format="rgb24")):
            c.mux(pkt)
    for pkt in s.encode():
        c.mux(pkt)
    c.close()


def size_change_video(tmp_path):
    """Two MPEG-TS streams of different frame sizes, concatenated (TS allows it)."""
    _ts(tmp_path / "a.ts", 48, 64, 5)
    _ts(tmp_path / "b.ts", 64, 80, 5)
    p = tmp_path / "ab.ts"
    p.write_bytes((tmp_path / "a.ts").read_bytes() + (tmp_path / "b.ts").read_bytes())
    return p


def test_frame_size_change_mid_stream(tmp_path):
    p = size_change_video(tmp_path)
    got = []
    with pytest.raises(VideoError, match="frame size changed mid-stream"):
        for c in VideoReader(p, chunk_size=3, backend="pyav"):
            got.append(c)
    assert sum(c.frames.shape[0] for c in got) == 5  # every frame before the change
