"""Live video sources: cameras, network streams and video files played as if live.

:class:`LiveSource` opens one source through PyAV (FFmpeg) and decodes it in
its own thread into a bounded queue:

* a camera device: ``/dev/video0`` or its index ``0`` (V4L2);
* a network stream: ``rtsp://``, ``http(s)://`` (MJPEG as IP cameras serve
  it, or anything FFmpeg reads over HTTP), ``udp://`` and ``tcp://`` (MPEG-TS);
* a video file, at its own frame rate (``realtime=True``) or as fast as it
  decodes.

A live source (and a file played in real time) never waits for the consumer:
when the queue is full the oldest frame is dropped and counted
(:attr:`LiveSource.dropped`), so latency stays bounded by the queue's length.
A file played as fast as it decodes loses nothing: the decoder waits.
``drop_frames=False`` makes any source wait that way (a network stream is
then held back by its socket: nothing is lost, latency grows while the
consumer is behind), for recordings served as streams and for tests.

Opening and decoding are two steps: :meth:`LiveSource.open` opens the source
and decodes its first frame (:attr:`LiveSource.info`, :attr:`LiveSource.first_image`),
:meth:`LiveSource.start` starts the decoding thread (opening first if needed),
so a consumer can get ready (e.g. warm a detector up on the first frame)
before frames start to arrive. Decoding uses one FFmpeg thread by default
(``decode_threads``), which leaves the other cores to the consumer's own
threads.

A live stream that breaks or ends is reopened with exponential backoff
(0.5 s doubling up to ``max_backoff``); the consumer receives a
:class:`StreamGap` saying when it was lost, when it came back, and why.

Frames are (H, W, 3) uint8 RGB numpy arrays in :class:`LiveFrame`, numbered
in decoding order across reconnects (dropped frames keep their numbers).
"""
from __future__ import annotations

import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, Optional, Tuple, Union

import numpy as np

from .._checks import check_number

__all__ = ["StreamError", "LiveFrame", "StreamGap", "StreamInfo", "LiveSource", "NETWORK_SCHEMES"]

#: URL schemes opened as network streams.
NETWORK_SCHEMES = ("rtsp", "rtsps", "http", "https", "udp", "tcp", "rtmp")


class StreamError(ValueError):
    """A live source cannot be opened (unreachable, unsupported, missing device, not a video)."""


@dataclass(frozen=True)
class LiveFrame:
    """One decoded frame.

    Attributes:
        frame: index in decoding order since the source was started.
        time_s: presentation time, s: the file's timestamps for a file,
            seconds since the start (at arrival) for a live source.
        arrival: ``time.monotonic()`` when the frame was decoded.
        image: (H, W, 3) uint8 RGB.
    """

    frame: int
    time_s: float
    arrival: float
    image: np.ndarray


@dataclass(frozen=True)
class StreamGap:
    """A live stream was lost and reopened.

    Attributes:
        lost_at, back_at: ``time.time()`` of the loss and of the first frame after it.
        after_frame: the last frame before the loss.
        reason: what broke (one line).
        attempts: opening attempts until it came back.
    """

    lost_at: float
    back_at: float
    after_frame: int
    reason: str
    attempts: int


@dataclass(frozen=True)
class StreamInfo:
    """What the opened source says about itself: its name, kind, frame size and rate (0 if unknown)."""

    source: str
    kind: str
    width: int
    height: int
    fps: float


_END = object()


def _describe(source: Union[str, int, os.PathLike]) -> Tuple[str, str, Dict[str, Any]]:
    """(url or path to open, kind: device / network / file, av.open keyword arguments)."""
    if isinstance(source, bool):
        raise TypeError(f"source must be a path, URL or device index, got {source!r}")
    text = str(source)
    if isinstance(source, int) or text.isdigit():
        text = f"/dev/video{int(text)}"
    if text.startswith("/dev/"):
        if not Path(text).exists():
            raise StreamError(f"camera device {text} does not exist")
        return text, "device", {"format": "v4l2"}
    if "://" in text:
        scheme = text.split("://", 1)[0].lower()
        if scheme not in NETWORK_SCHEMES:
            raise StreamError(f"unsupported URL scheme {scheme!r} in {text} (supported: {', '.join(NETWORK_SCHEMES)})")
        opts: Dict[str, Any] = {}
        if scheme in ("rtsp", "rtsps"):
            opts["options"] = {"rtsp_transport": "tcp"}
        return text, "network", opts
    p = Path(text)
    if not p.is_file():
        raise StreamError(f"{text} is not a video file, a camera device or a URL (no such file)")
    if p.stat().st_size == 0:
        raise StreamError(f"{text} is empty (0 bytes)")
    return str(p), "file", {}


class LiveSource:
    """Decode a live source in a background thread; iterate over frames and gaps.

    Args:
        source: device path or index, URL, or video file.
        realtime: play a file at its own frame rate (frames dropped when the
            consumer falls behind, as for a live source).
        queue_size: frames held between the decoder and the consumer.
        reconnect: reopen a live stream that breaks or ends.
        open_timeout: seconds to wait for a source to open (and for data).
        max_backoff: longest wait between reopening attempts, s.
        drop_frames: drop the oldest frame when the queue is full (True), or
            make the decoder wait for the consumer (False); default True for
            a live source and a file played in real time, False for a file
            played as fast as it decodes.
        decode_threads: FFmpeg decoding threads (0: FFmpeg's choice, one per
            core and more, which adds frames of delay and competes with the
            consumer's threads).

    Raises:
        StreamError: on :meth:`open` or :meth:`start` (or ``with``): the
            source cannot be opened, it has no video stream, or gives no
            frame within ``open_timeout``; TypeError for a source of the
            wrong type.

    Example:
        >>> with LiveSource("rtsp://127.0.0.1:8554/cam") as src:   # doctest: +SKIP
        ...     for item in src:
        ...         if isinstance(item, LiveFrame):
        ...             process(item.image)
    """

    def __init__(self, source: Union[str, int, os.PathLike], *, realtime: bool = False, queue_size: int = 8,
                 reconnect: bool = True, open_timeout: float = 5.0, max_backoff: float = 10.0,
                 drop_frames: Optional[bool] = None, decode_threads: int = 1) -> None:
        self.url, self.kind, self._open_kw = _describe(source)
        self.source = str(source)
        self.realtime = bool(realtime)
        self.queue_size = int(check_number(queue_size, "queue_size", minimum=1, integer=True))
        self.reconnect = bool(reconnect) and self.kind != "file"
        self.open_timeout = float(check_number(open_timeout, "open_timeout", minimum=0.0, strict=True))
        self.max_backoff = float(check_number(max_backoff, "max_backoff", minimum=0.0, strict=True))
        self.drops = (self.kind != "file" or self.realtime) if drop_frames is None else bool(drop_frames)
        self.decode_threads = int(check_number(decode_threads, "decode_threads", minimum=0, integer=True))
        self.dropped = 0
        self.decoded = 0
        self.gaps = 0
        self.error: Optional[str] = None
        self.info: Optional[StreamInfo] = None
        self._q: "queue.Queue[Any]" = queue.Queue(maxsize=self.queue_size)
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._container = None
        self._pending: Optional[Tuple[Any, Any]] = None  # (first frame, decoder) opened, not yet decoding
        self.first_image: Optional[np.ndarray] = None
        self._t0 = 0.0

    # ------------------------------------------------------------------ opening
    def _open(self):
        import av

        try:
            c = av.open(self.url, timeout=(self.open_timeout, self.open_timeout), **self._open_kw)
        except Exception as exc:  # av raises many error types
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise StreamError(f"cannot open {self.source}: {msg}") from None
        if not c.streams.video:
            c.close()
            raise StreamError(f"{self.source} has no video stream")
        s = c.streams.video[0]
        if self.decode_threads == 1:
            s.codec_context.thread_count = 1
        else:
            s.thread_type = "AUTO"
            s.codec_context.thread_count = self.decode_threads
        return c

    def open(self) -> StreamInfo:
        """Open the source and decode its first frame (errors are raised here); decoding waits for :meth:`start`.

        Sets :attr:`info` and :attr:`first_image` ((H, W, 3) uint8 RGB, the
        frame that :meth:`start` delivers first). Idempotent.
        """
        if self.info is not None:
            return self.info
        self._container = self._open()
        frames = self._container.decode(video=0)
        try:
            first = next(frames)
        except StopIteration:
            self.close()
            raise StreamError(f"{self.source} gives no frames") from None
        except Exception as exc:
            self.close()
            raise StreamError(f"{self.source}: no frame decoded: {str(exc).splitlines()[0] if str(exc) else exc!r}") from None
        s = self._container.streams.video[0]
        fps = float(s.average_rate) if s.average_rate else 0.0
        self.first_image = first.to_ndarray(format="rgb24")
        self.info = StreamInfo(self.source, self.kind, int(first.width), int(first.height), fps)
        self._pending = (first, frames)
        return self.info

    def start(self) -> "LiveSource":
        """Open the source if :meth:`open` was not called (errors are raised here) and start decoding."""
        if self._thread is not None:
            return self
        self.open()
        if self._pending is None:
            raise StreamError(f"{self.source}: the source was closed")
        (first, frames), self._pending = self._pending, None
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, args=(first, frames), name="e2h-live-decode", daemon=True)
        self._thread.start()
        return self

    # ------------------------------------------------------------------ decoding thread
    def _put(self, item: Any) -> None:
        if not self.drops:
            while not self._stop.is_set():
                try:
                    self._q.put(item, timeout=0.1)
                    return
                except queue.Full:
                    continue
            return
        while True:
            try:
                self._q.put_nowait(item)
                return
            except queue.Full:
                try:
                    old = self._q.get_nowait()
                    if isinstance(old, LiveFrame):
                        self.dropped += 1
                    elif old is not None:  # keep gaps and the end marker
                        self._q.put_nowait(old)
                        time.sleep(0.001)
                except (queue.Empty, queue.Full):
                    pass

    def _emit_frames(self, first, frames) -> None:
        """Decode until the stream ends or breaks (exceptions propagate)."""
        pts0 = None
        wall0 = time.monotonic()
        for fr in _chain(first, frames):
            if self._stop.is_set():
                return
            t = fr.time if fr.time is not None else float("nan")
            if self.kind == "file" and self.realtime and t == t:
                pts0 = t if pts0 is None else pts0
                wait = wall0 + (t - pts0) - time.monotonic()
                if wait > 0 and self._stop.wait(wait):
                    return
            now = time.monotonic()
            if self.kind != "file":
                t = now - self._t0
            self._put(LiveFrame(self.decoded, float(t), now, fr.to_ndarray(format="rgb24")))
            self.decoded += 1

    def _run(self, first, frames) -> None:
        try:
            while not self._stop.is_set():
                reason = "the stream ended"
                try:
                    self._emit_frames(first, frames)
                except Exception as exc:  # decoder / network errors
                    reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                if self._stop.is_set():
                    break
                self._close_container()
                if not self.reconnect:
                    if reason != "the stream ended":
                        self.error = f"{self.source}: {reason}"
                    break
                got = self._reopen(reason)
                if got is None:
                    break
                first, frames = got
        finally:
            self._close_container()
            self._put(_END)

    def _reopen(self, reason: str):
        lost, last = time.time(), self.decoded - 1
        wait, attempts = 0.5, 0
        while not self._stop.is_set():
            attempts += 1
            try:
                self._container = self._open()
                frames = self._container.decode(video=0)
                first = next(frames)
                self.gaps += 1
                self._put(StreamGap(lost, time.time(), last, reason, attempts))
                return first, frames
            except (StreamError, StopIteration, Exception):
                self._close_container()
            if self._stop.wait(wait):
                return None
            wait = min(2 * wait, self.max_backoff)
        return None

    def _close_container(self) -> None:
        c, self._container = self._container, None
        if c is not None:
            try:
                c.close()
            except Exception:
                pass

    # ------------------------------------------------------------------ consumer
    def get(self, timeout: float = 0.2) -> Any:
        """The next :class:`LiveFrame` or :class:`StreamGap`; None if nothing came within ``timeout``.

        Raises StopIteration when the source has ended (a file's end, a
        stream that cannot be reopened, :meth:`close`).
        """
        if self._thread is None:
            raise StreamError(f"{self.source}: the source is not started")
        try:
            item = self._q.get(timeout=timeout)
        except queue.Empty:
            return None
        if item is _END:
            self._q.put(_END)
            raise StopIteration
        return item

    def get_nowait(self) -> Any:
        """Like :meth:`get` without waiting."""
        return self.get(timeout=0.0) if not self._q.empty() else None

    def __iter__(self) -> Iterator[Any]:
        while True:
            try:
                item = self.get()
            except StopIteration:
                return
            if item is not None:
                yield item

    def close(self) -> None:
        """Stop decoding and release the source (idempotent)."""
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None:
            t.join(timeout=5.0)
        self._pending = None
        self._close_container()
        self._thread = None

    def __enter__(self) -> "LiveSource":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        i = self.info
        size = f", {i.width}x{i.height}, {i.fps:.3g} fps" if i else ""
        return f"LiveSource({self.source!r}, {self.kind}{size})"


def _chain(first, rest):
    yield first
    yield from rest
