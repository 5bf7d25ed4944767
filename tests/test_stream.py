"""Live sources on loopback: an HTTP MJPEG server and an MPEG-TS stream over TCP, both in threads."""
from __future__ import annotations

import http.server
import socket
import socketserver
import threading
import time
from fractions import Fraction

import cv2
import numpy as np
import pytest
import torch

from e2h_torch.io.stream import LiveFrame, LiveSource, StreamError, StreamGap
from e2h_torch.simulation import RunConfig, render_run

SMALL = dict(height=180, width=320, um_per_px=1125.0, fps=10.0)


def render(n: int = 20, bump_frame=None, bump=(0.0, 3.0, 0.0)) -> torch.Tensor:
    cfg = RunConfig(program="static", duration_s=n / SMALL["fps"], bump_frame=bump_frame, bump=bump, **SMALL)
    return torch.cat([f for f, _ in render_run(cfg, chunk_size=16)])


class MJPEGServer:
    """``multipart/x-mixed-replace`` JPEG frames on 127.0.0.1, as IP cameras serve them.

    Each connection gets ``per_connection`` frames (then the server hangs up:
    the stream is interrupted), continuing where the previous one stopped;
    for ``outage_s`` seconds after a hang-up, connections are refused with
    HTTP 503 (the camera is down). With ``loop`` the frames are served again
    from the first, without end (a camera that keeps sending, however slowly
    the reader gets through them).
    """

    def __init__(self, frames: torch.Tensor, per_connection: int = 10 ** 9, period_s: float = 0.01,
                 loop: bool = False, outage_s: float = 0.0) -> None:
        self.jpegs = [cv2.imencode(".jpg", cv2.cvtColor(f.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes() for f in frames]
        self.next, self.connections, self.refused = 0, 0, 0
        self.down_until = 0.0
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                if time.monotonic() < server.down_until:
                    server.refused += 1
                    self.send_error(503)
                    return
                server.connections += 1
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                try:
                    for _ in range(per_connection):
                        if server.next >= len(server.jpegs):
                            if not loop:
                                break
                            server.next = 0
                        b = server.jpegs[server.next]
                        server.next += 1
                        self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(b)
                                         + b + b"\r\n")
                        time.sleep(period_s)
                except (BrokenPipeError, ConnectionResetError):
                    pass
                server.down_until = time.monotonic() + outage_s

            def log_message(self, *args):
                pass

        self.httpd = socketserver.ThreadingTCPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/stream.mjpg"

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def serve_mpegts(frames: torch.Tensor, port_box: list, ready: threading.Event, fps: float = 10.0,
                 accept_timeout_s: float = 300.0) -> None:
    """Accept one TCP connection on 127.0.0.1 and write the frames to it as MPEG-TS (PyAV, mpeg2 video).

    The reader may take long to connect (a subprocess starting on a busy
    machine): the server waits ``accept_timeout_s`` for it.
    """
    import av

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port_box.append(srv.getsockname()[1])
    ready.set()
    srv.settimeout(accept_timeout_s)
    conn, _ = srv.accept()
    fh = conn.makefile("wb")
    try:
        out = av.open(fh, mode="w", format="mpegts")
        st = out.add_stream("mpeg2video", rate=Fraction(fps).limit_denominator(1000))
        st.width, st.height, st.pix_fmt = frames.shape[3], frames.shape[2], "yuv420p"
        st.options = {"qscale": "2"}
        for f in frames:
            for p in st.encode(av.VideoFrame.from_ndarray(f.permute(1, 2, 0).numpy(), format="rgb24")):
                out.mux(p)
        for p in st.encode():
            out.mux(p)
        out.close()
    finally:
        fh.close()
        conn.close()
        srv.close()


def drain(src: LiveSource, limit_s: float = 20.0):
    frames, gaps = [], []
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit_s:
        try:
            item = src.get(timeout=0.2)
        except StopIteration:
            break
        if isinstance(item, LiveFrame):
            frames.append(item)
        elif isinstance(item, StreamGap):
            gaps.append(item)
    return frames, gaps


def test_http_mjpeg_frames_and_reconnect():
    frames = render(12)
    with MJPEGServer(frames, per_connection=5) as srv:
        src = LiveSource(srv.url, open_timeout=3.0, queue_size=64, max_backoff=0.5)
        with src:
            assert (src.info.width, src.info.height) == (320, 180)
            got, gaps = [], []
            t0 = time.monotonic()
            while len(got) < 12 and time.monotonic() - t0 < 20:
                item = src.get(timeout=0.2)
                (got if isinstance(item, LiveFrame) else gaps).append(item) if item is not None else None
    assert len(got) == 12 and srv.connections >= 3
    assert len(gaps) >= 2 and gaps[0].after_frame == 4 and gaps[0].back_at >= gaps[0].lost_at
    assert [f.frame for f in got] == list(range(12))
    # JPEG at quality 95 keeps the frame within a few grey levels.
    err = np.abs(got[7].image.astype(int) - frames[7].permute(1, 2, 0).numpy().astype(int)).mean()
    assert err < 3.0


def test_mpegts_over_tcp_written_by_pyav():
    frames = render(15)
    port, ready = [], threading.Event()
    t = threading.Thread(target=serve_mpegts, args=(frames, port, ready), daemon=True)
    t.start()
    ready.wait(5)
    with LiveSource(f"tcp://127.0.0.1:{port[0]}", open_timeout=5.0, reconnect=False, queue_size=64) as src:
        got, gaps = drain(src)
    t.join(5)
    assert len(got) == 15 and not gaps
    assert got[0].image.shape == (180, 320, 3)
    assert np.abs(got[3].image.astype(int) - frames[3].permute(1, 2, 0).numpy().astype(int)).mean() < 4.0


def test_file_realtime_drops_when_the_consumer_is_slow(tmp_path):
    from e2h_torch.io import write_video

    video = tmp_path / "run.mp4"
    write_video(video, render(20), fps=40.0)
    with LiveSource(video, realtime=True, queue_size=2) as src:
        got = []
        for item in src:
            got.append(item)
            time.sleep(0.08)  # 12 fps consumer of a 40 fps source
    assert src.dropped > 0 and len(got) + src.dropped == 20
    assert [f.frame for f in got] == sorted(f.frame for f in got)
    with LiveSource(video, queue_size=2) as src:  # as fast as it decodes: the decoder waits, nothing lost
        got = []
        for item in src:
            got.append(item)
            time.sleep(0.01)
    assert len(got) == 20 and src.dropped == 0


@pytest.mark.parametrize("source, match", [
    ("ftp://127.0.0.1/x", "unsupported URL scheme"),
    ("/dev/video97", "does not exist"),
    ("97", "does not exist"),
    ("/nonexistent/run.mp4", "no such file"),
])
def test_bad_sources(source, match):
    with pytest.raises(StreamError, match=match):
        LiveSource(source)


def test_unreachable_url_is_a_stream_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(StreamError, match="cannot open"):
        LiveSource(f"http://127.0.0.1:{port}/x.mjpg", open_timeout=2.0).start()
    with pytest.raises(TypeError, match="source"):
        LiveSource(True)


def test_http_mjpeg_without_dropping_holds_the_stream_back():
    frames = render(12)
    with MJPEGServer(frames, period_s=0.0) as srv:
        with LiveSource(srv.url, open_timeout=3.0, queue_size=2, drop_frames=False) as src:
            got = []
            t0 = time.monotonic()
            while len(got) < 12 and time.monotonic() - t0 < 60:
                item = src.get(timeout=0.2)
                if isinstance(item, LiveFrame):
                    got.append(item)
                    time.sleep(0.05)  # a consumer far slower than the server
    assert [f.frame for f in got] == list(range(12)) and src.dropped == 0


def test_open_then_start_decodes_nothing_before_start(tmp_path):
    """``open`` gives the size and the first frame; a real-time file's clock starts at ``start``: nothing dropped."""
    from e2h_torch.io import write_video

    video = tmp_path / "run.mp4"
    frames = render(20)
    write_video(video, frames, fps=40.0)
    src = LiveSource(video, realtime=True, queue_size=2)
    info = src.open()
    assert (info.width, info.height) == (320, 180) and src.first_image.shape == (180, 320, 3)
    assert np.abs(src.first_image.astype(int) - frames[0].permute(1, 2, 0).numpy().astype(int)).mean() < 4.0
    time.sleep(0.5)  # 20 frames of the file's time: all would be gone past a queue of 2 had decoding started
    assert src.decoded == 0
    with src:
        got = [item for item in src]
    assert [f.frame for f in got] == list(range(20)) and src.dropped == 0
    assert np.array_equal(got[0].image, src.first_image)
    with pytest.raises(StreamError, match="closed"):
        src.start()
    with pytest.raises(ValueError, match="decode_threads"):
        LiveSource(video, decode_threads=-1)
