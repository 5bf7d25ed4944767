"""Live monitoring: frames from a live source to camera change events and corrected tracks.

:class:`Monitor` reads a :class:`~e2h_torch.io.stream.LiveSource` (decoded in
its own thread), runs the :class:`~e2h_torch.fiducial.FiducialDetector` on
small batches (whatever has arrived, at most ``batch`` frames), compares each
frame with the reference, and feeds the per-frame camera transforms to an
:class:`~e2h_torch.changes.OnlineChangeDetector`. Iterating over a monitor
yields a :class:`FrameResult` per processed frame and an :class:`Event` per
camera change, stream gap, reference choice or stop; :meth:`Monitor.run`
consumes it all (what ``e2h-torch watch`` does). Constructing a monitor
opens the source and warms the detector up on its first frame; decoding
starts with the iteration, so frames do not pile up before the loop runs.

References:

* ``"self"``: the target does not move; the median pose of the first
  ``self_frames`` frames with both disks is the reference, and every later
  step is a camera change.
* a reference run (a ``tracks.csv`` or a video, which is tracked first):
  current frame ``f`` is compared with reference frame ``f - offset``;
  ``offset=None`` estimates it from the first ``align_s`` seconds
  (:func:`~e2h_torch.pose.estimate_offset`).

Outputs in ``out`` (appended, never truncated): ``events.jsonl`` (one JSON
object a line, flushed and fsynced per event) and ``tracks.csv`` (the
corrected tracks: the track columns with the corrected centres, plus the raw
centres and the camera transform in use; each batch is one ``write`` of whole
rows). With ``webhook`` each event is POSTed as JSON from a background
thread, retried with backoff; the frame loop never waits for it.
"""
from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
import urllib.request
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Deque, Dict, Iterator, List, Mapping, Optional, TextIO, Tuple, Union

import numpy as np
import torch

from ._checks import check_number
from .calibration import Calibration
from .changes import OnlineChangeDetector
from .config import load_config
from .fiducial import FiducialDetector
from .geometry import image_center, rigid_from_pairs
from .io.stream import LiveFrame, LiveSource, StreamGap
from .io.tables import format_cell
from .io.video import probe_video
from .pose import correct_points, estimate_offset
from .track import Track, read_tracks_csv
from .tracking import track_video

__all__ = ["Monitor", "FrameResult", "Event", "EventLog", "TrackLog", "Webhook", "OUT_COLUMNS"]

#: Columns of the live tracks.csv: corrected centres under the track names, raw ones, the camera in use.
OUT_COLUMNS = ("frame", "time_s", "x_red", "y_red", "x_blue", "y_blue", "r_red", "r_blue", "theta_deg",
               "found_red", "found_blue", "raw_x_red", "raw_y_red", "raw_x_blue", "raw_y_blue",
               "cam_dtheta_deg", "cam_dx_px", "cam_dy_px", "latency_s")


@dataclass(frozen=True)
class FrameResult:
    """One processed frame.

    Attributes:
        frame, time_s: the source's frame number and time (s).
        latency_s: from the frame's arrival (decoded) to the end of its processing, s.
        red, blue: (2,) raw centres (x, y), px, NaN if not found; found: (2,) bool.
        camera: (3,) the frame's measured transform (dtheta_deg, dx_px, dy_px), NaN if not measured.
        correction: (3,) the transform undone in the corrected track (the current stretch's median).
        corrected_red, corrected_blue: (2,) corrected centres, px.
    """

    frame: int
    time_s: float
    latency_s: float
    red: np.ndarray
    blue: np.ndarray
    found: np.ndarray
    camera: np.ndarray
    correction: np.ndarray
    corrected_red: np.ndarray
    corrected_blue: np.ndarray


@dataclass(frozen=True)
class Event:
    """A monitoring event: ``kind`` is ``camera_change``, ``stream_gap``, ``reference`` or ``stopped``."""

    kind: str
    data: Dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> str:
        return json.dumps({"event": self.kind, **self.data}, allow_nan=True, sort_keys=False)


def _append_fd(path: Path) -> int:
    return os.open(str(path), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)


def _ends_with_newline(path: Path) -> bool:
    if not path.exists() or path.stat().st_size == 0:
        return True
    with open(path, "rb") as fh:
        fh.seek(-1, os.SEEK_END)
        return fh.read(1) == b"\n"


class EventLog:
    """``events.jsonl``, appended: each line written whole, flushed and fsynced."""

    def __init__(self, path: Union[str, os.PathLike]) -> None:
        self.path = Path(path)
        newline = not _ends_with_newline(self.path)
        self._fd = _append_fd(self.path)
        if newline:  # an earlier writer was cut mid-line: start on a line of our own
            os.write(self._fd, b"\n")

    def write(self, event: Event) -> None:
        os.write(self._fd, (event.as_json() + "\n").encode())
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1


class TrackLog:
    """``tracks.csv``, appended a batch at a time (one ``write`` of whole rows).

    The header is written when the file is new; an existing file must have
    the same header. A background thread fsyncs the file every
    ``fsync_every_s`` seconds after writes (the frame loop never waits for
    the disk), and :meth:`close` once more.
    """

    def __init__(self, path: Union[str, os.PathLike], columns: Tuple[str, ...] = OUT_COLUMNS,
                 fsync_every_s: float = 1.0) -> None:
        self.path = Path(path)
        self.columns = columns
        header = ",".join(columns)
        if self.path.exists() and self.path.stat().st_size > 0:
            with open(self.path, newline="") as fh:
                first = fh.readline().rstrip("\r\n")
            if first != header:
                raise ValueError(f"{self.path} exists with other columns; choose another --out")
        newline = not _ends_with_newline(self.path)
        self._fd = _append_fd(self.path)
        if self.path.stat().st_size == 0:
            os.write(self._fd, (header + "\n").encode())
        elif newline:
            os.write(self._fd, b"\n")
        self._every = float(check_number(fsync_every_s, "fsync_every_s", minimum=0.0, strict=True))
        self._dirty = threading.Event()
        self._closing = threading.Event()
        self._syncer = threading.Thread(target=self._sync, name="e2h-tracks-fsync", daemon=True)
        self._syncer.start()

    def write(self, rows: List[Tuple[Any, ...]]) -> None:
        if not rows:
            return
        text = "".join(",".join(format_cell(v) for v in r) + "\n" for r in rows)
        os.write(self._fd, text.encode())
        self._dirty.set()

    def _sync(self) -> None:
        while not self._closing.wait(self._every):
            if self._dirty.is_set():
                self._dirty.clear()
                try:
                    os.fsync(self._fd)
                except OSError:
                    return

    def close(self) -> None:
        self._closing.set()
        self._syncer.join()
        if self._fd >= 0:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1


class Webhook:
    """POST events as JSON to a URL from a background thread, retried with backoff.

    :meth:`send` never blocks: events wait in a bounded queue (the oldest is
    dropped and counted when it is full). Each event is tried up to
    ``retries`` times, waiting 0.5 s, 1 s, 2 s ... between tries.
    """

    def __init__(self, url: str, *, timeout_s: float = 5.0, retries: int = 5, queue_size: int = 100) -> None:
        if not url.lower().startswith(("http://", "https://")):
            raise ValueError(f"--webhook must be an http:// or https:// URL, got {url!r}")
        self.url, self.timeout_s, self.retries = url, float(timeout_s), int(retries)
        self.sent = self.failed = self.dropped = 0
        self.last_error: Optional[str] = None
        self._q: "queue.Queue[Optional[Event]]" = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="e2h-webhook", daemon=True)
        self._thread.start()

    def send(self, event: Event) -> None:
        while True:
            try:
                self._q.put_nowait(event)
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def _post(self, event: Event) -> None:
        req = urllib.request.Request(self.url, data=event.as_json().encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
            resp.read()

    def _run(self) -> None:
        while True:
            event = self._q.get()
            if event is None:
                return
            wait = 0.5
            for attempt in range(self.retries):
                try:
                    self._post(event)
                    self.sent += 1
                    break
                except Exception as exc:  # network errors of any kind
                    self.last_error = str(exc)
                    if attempt + 1 == self.retries or self._stop.wait(wait):
                        self.failed += 1
                        break
                    wait *= 2

    def close(self, timeout_s: float = 2.0) -> None:
        """Deliver what is queued within ``timeout_s``, then stop."""
        try:
            self._q.put(None, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout_s)
        self._stop.set()
        self._thread.join(0.5)


class _Status:
    """The one-line live status on a stream (rewritten in place on a terminal, every 5 s otherwise)."""

    def __init__(self, stream: Optional[TextIO]) -> None:
        self.stream = stream
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self.last = 0.0

    def show(self, text: str, final: bool = False) -> None:
        if self.stream is None:
            return
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r" + text[:160].ljust(100) + ("\n" if final else ""))
            self.stream.flush()
        elif final or now - self.last >= 5.0:
            self.stream.write(text + "\n")
            self.stream.flush()
            self.last = now


class Monitor:
    """Watch a live source for camera changes against a reference.

    Args:
        source: a :class:`~e2h_torch.io.stream.LiveSource`, or what it opens
            (device path or index, URL, video file).
        reference: ``"self"``, a reference run (tracks.csv or video path), or a
            :class:`~e2h_torch.tracking.Track`.
        out: folder for events.jsonl and tracks.csv (created; files appended), or None.
        offset: current frame = reference frame + offset (reference runs);
            None: estimated from the first ``align_s`` seconds.
        config: a config dict (:func:`~e2h_torch.config.load_config`) for the
            detector and calibration; default the defaults.
        device: where the detector runs.
        realtime: play a file source at its own rate (see LiveSource).
        drop_frames: see :class:`~e2h_torch.io.stream.LiveSource` (default:
            drop frames when behind a live source or a real-time file).
        batch: most frames per detector batch.
        queue_size: frames the decoding thread holds for the loop (default
            ``2 * batch``: a batch being processed and as many arriving
            meanwhile).
        warm_up: run the detector on the source's first frame (a batch of
            1 and one of ``batch``) before decoding starts, so the first
            calls' one-off costs do not hold up the first frames.
        self_frames: frames (with both disks) of the ``"self"`` reference.
        align_s: seconds of frames for the offset estimate.
        target_timeout_s: stop with an error when the target (both disks) has
            not been seen for this long since the start.
        max_frames, duration_s: stop after this many processed frames / seconds.
        webhook: URL to POST events to.
        status: stream for the one-line live status (None: none).
        echo: stream for the events as JSON lines (None: none).
        detector: keyword arguments for :class:`~e2h_torch.changes.OnlineChangeDetector`.
    """

    def __init__(self, source: Union[LiveSource, str, int, os.PathLike], reference: Union[str, os.PathLike, Track],
                 out: Union[str, os.PathLike, None] = None, *, offset: Optional[int] = None,
                 config: Optional[Mapping[str, Any]] = None, device: Union[str, torch.device] = "cpu",
                 realtime: bool = False, drop_frames: Optional[bool] = None, batch: int = 8,
                 queue_size: Optional[int] = None, warm_up: bool = True, self_frames: int = 30, align_s: float = 5.0,
                 target_timeout_s: float = 10.0, max_frames: Optional[int] = None,
                 duration_s: Optional[float] = None, webhook: Optional[str] = None, status: Optional[TextIO] = None,
                 echo: Optional[TextIO] = None, detector: Optional[Mapping[str, Any]] = None) -> None:
        self.cfg = dict(config) if config is not None else load_config()
        self.device = torch.device(device)
        self.batch = int(check_number(batch, "batch", minimum=1, integer=True))
        if queue_size is not None:
            check_number(queue_size, "queue_size", minimum=1, integer=True)
        self.self_frames = int(check_number(self_frames, "self_frames", minimum=1, integer=True))
        self.align_s = float(check_number(align_s, "align_s", minimum=0.0, strict=True))
        self.target_timeout_s = float(check_number(target_timeout_s, "target_timeout_s", minimum=0.0, strict=True))
        if max_frames is not None:
            check_number(max_frames, "max_frames", minimum=1, integer=True)
        if duration_s is not None:
            check_number(duration_s, "duration_s", minimum=0.0, strict=True)
        if offset is not None:
            check_number(offset, "offset", integer=True)
        self.max_frames, self.duration_s, self.offset = max_frames, duration_s, offset
        self.calibration = Calibration(self.cfg["calibration"]["um_per_px"])
        ref_track = None
        self.reference_size: Optional[Tuple[int, int]] = None
        if isinstance(reference, Track):
            ref_track, self.reference_name = reference, reference.source or "track"
        elif str(reference) == "self":
            self.reference_name = "self"
        else:
            ref_track, self.reference_name = self._load_reference(Path(reference)), str(reference)
        self.reference_track = ref_track
        self.source = source if isinstance(source, LiveSource) else LiveSource(
            source, realtime=realtime, drop_frames=drop_frames,
            queue_size=2 * self.batch if queue_size is None else int(queue_size))
        info = self.source.open()
        self.image_size = (info.height, info.width)
        self._check_reference_size()
        self.center = image_center(info.height, info.width)
        kw = dict(detector or {})
        kw.setdefault("mm_per_px", self.calibration.mm_per_px)
        self.changes = OnlineChangeDetector(**kw)
        self.detector = FiducialDetector.from_config(self.cfg).to(self.device).eval()
        if warm_up and self.source.first_image is not None:
            self._warm_up(self.source.first_image)
        self.out = None if out is None else Path(out)
        self.events: Optional[EventLog] = None
        self.tracks: Optional[TrackLog] = None
        if self.out is not None:
            self.out.mkdir(parents=True, exist_ok=True)
            self.tracks = TrackLog(self.out / "tracks.csv")
            self.events = EventLog(self.out / "events.jsonl")
        self.webhook = Webhook(webhook) if webhook else None
        self._status = _Status(status)
        self.echo = echo
        self._stop = threading.Event()
        self.processed = 0
        self._held = 0  # frames read but held until the reference is fixed
        self.last_event = "none"
        self._ref_pose: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
        self._stretch: Deque[np.ndarray] = deque(maxlen=100)
        self._arrival: Dict[int, float] = {}
        self._lat: Deque[float] = deque(maxlen=64)
        self._t_start = time.monotonic()
        self._fps_clock: Deque[float] = deque(maxlen=64)

    def _warm_up(self, image: np.ndarray) -> None:
        """Run a batch's path on 1 and ``batch`` copies of ``image`` (H, W, 3) uint8; results unused.

        The detector, the pose maths and the stretch median (whose first
        calls load code and allocate), not the change detector, whose state
        stays untouched.
        """
        x = torch.from_numpy(image).permute(2, 0, 1)[None].to(self.device)
        with torch.inference_mode():
            for n in sorted({1, self.batch}):
                res = self.detector(x.expand(n, -1, -1, -1).contiguous())
                red, blue = res.red.detach().to("cpu", torch.float64), res.blue.detach().to("cpu", torch.float64)
                cam, _ = rigid_from_pairs(red, blue, red, blue, self.center, mask=res.found.cpu().all(1))
                correct_points(red, blue, torch.from_numpy(np.median(cam.numpy(), axis=0)), self.center)

    # ------------------------------------------------------------------ reference
    def _load_reference(self, path: Path) -> Track:
        if not path.exists():
            raise FileNotFoundError(f"reference not found: {path}")
        if path.suffix.lower() == ".csv":
            return read_tracks_csv(path, self.calibration)
        info = probe_video(path, backend=self.cfg["video"]["backend"])
        self.reference_size = (info.height, info.width)
        return track_video(path, config=self.cfg, device=self.device)

    def _check_reference_size(self) -> None:
        h, w = self.image_size
        if self.reference_size is not None and self.reference_size != (h, w):
            rh, rw = self.reference_size
            raise ValueError(f"the reference video is {rw}x{rh}, the source is {w}x{h}: another resolution")
        ref = self.reference_track
        if ref is not None:
            pts = torch.cat([ref.red, ref.blue])
            pts = pts[torch.isfinite(pts).all(1)]
            if pts.numel() == 0:
                raise ValueError(f"the target is never found in the reference {self.reference_name}")
            if bool((pts[:, 0] > w - 0.5).any()) or bool((pts[:, 1] > h - 0.5).any()) or bool((pts < -0.5).any()):
                raise ValueError(f"the reference {self.reference_name} has target positions outside the source's "
                                 f"{w}x{h} frame: a reference of another resolution?")

    # ------------------------------------------------------------------ control
    def stop(self) -> None:
        """Ask the monitor to stop after the current batch (safe from a signal handler)."""
        self._stop.set()

    def _emit(self, event: Event) -> Event:
        if self.events is not None:
            self.events.write(event)
        if self.echo is not None:
            self.echo.write(event.as_json() + "\n")
            self.echo.flush()
        if self.webhook is not None:
            self.webhook.send(event)
        if event.kind != "stopped":
            self.last_event = f"{event.kind} at frame {event.data.get('frame', event.data.get('after_frame', '?'))}"
        return event

    def _status_line(self, final: bool = False) -> None:
        clock = self._fps_clock
        fps = (len(clock) - 1) / (clock[-1] - clock[0]) if len(clock) > 1 and clock[-1] > clock[0] else 0.0
        lat = 1000 * float(np.median(self._lat)) if self._lat else math.nan
        self._status.show(f"{self.processed} frames, {fps:.1f} fps, latency {lat:.0f} ms, dropped "
                          f"{self.source.dropped}, gaps {self.source.gaps}, last event: {self.last_event}", final)

    def _should_stop(self) -> bool:
        if self._stop.is_set():
            return True
        if self.max_frames is not None and self.processed >= self.max_frames:
            return True
        return self.duration_s is not None and time.monotonic() - self._t_start >= self.duration_s

    # ------------------------------------------------------------------ the loop
    def _next_batch(self) -> Tuple[List[LiveFrame], List[StreamGap], bool]:
        """Wait for a frame (0.2 s at a time), then take what else has arrived, up to ``batch``."""
        frames: List[LiveFrame] = []
        gaps: List[StreamGap] = []
        try:
            item = self.source.get(timeout=0.2)
            while item is not None:
                (frames if isinstance(item, LiveFrame) else gaps).append(item)
                if len(frames) >= self.batch or (self.max_frames is not None and
                                                 self.processed + self._held + len(frames) >= self.max_frames):
                    break
                item = self.source.get_nowait()
        except StopIteration:
            return frames, gaps, True
        return frames, gaps, False

    def _detect(self, frames: List[LiveFrame]):
        x = torch.from_numpy(np.stack([f.image for f in frames])).permute(0, 3, 1, 2).contiguous()
        with torch.inference_mode():
            res = self.detector(x.to(self.device))
        cpu = lambda t: t.detach().to("cpu", torch.float64)  # noqa: E731
        return cpu(res.red), cpu(res.blue), cpu(res.radius), res.found.cpu()

    def _reference_for(self, frames: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(T, 2) reference red and blue for current frames (NaN where the reference has none)."""
        if self._ref_pose is not None:
            r, b = self._ref_pose
            return r.expand(len(frames), 2), b.expand(len(frames), 2)
        ref = self.reference_track
        want = frames - int(self.offset)
        rf = ref.frame
        pos = torch.searchsorted(rf, want).clamp(max=len(rf) - 1)
        hit = rf[pos] == want
        nan = torch.tensor(math.nan, dtype=torch.float64)
        return (torch.where(hit[:, None], ref.red[pos], nan), torch.where(hit[:, None], ref.blue[pos], nan))

    def _choose_reference(self, pending: List[Tuple[LiveFrame, tuple]]) -> Optional[Event]:
        """Fix the reference from the frames held so far, if there are enough of them."""
        red = torch.cat([p[1][0] for p in pending])
        blue = torch.cat([p[1][1] for p in pending])
        found = torch.cat([p[1][3] for p in pending])
        both = found.all(1)
        if self.reference_track is None:
            if int(both.sum()) < self.self_frames:
                return None
            use = torch.nonzero(both).flatten()[: self.self_frames]
            self._ref_pose = (red[use].median(0).values, blue[use].median(0).values)
            return Event("reference", {"reference": "self", "frames": int(use.numel()),
                                       "red": self._ref_pose[0].tolist(), "blue": self._ref_pose[1].tolist()})
        if self.offset is not None:
            return Event("reference", {"reference": self.reference_name, "offset": int(self.offset),
                                       "offset_from": "given"})
        frames = torch.tensor([lf.frame for p in pending for lf in p[0]], dtype=torch.int64)
        times = torch.tensor([lf.time_s for p in pending for lf in p[0]], dtype=torch.float64)
        fps = self.source.info.fps or 25.0
        if len(frames) < 2 or frames[-1] - frames[0] < self.align_s * fps or int(both.sum()) < 10:
            return None
        n = len(frames)
        cur = Track(frames, times, red, blue, torch.full((n, 2), math.nan, dtype=torch.float64),
                    torch.full((n,), math.nan, dtype=torch.float64), found, torch.ones(n, 2, dtype=torch.float64))
        ref = self.reference_track
        span = int(ref.frame.max() - ref.frame.min()) + int(frames.max() - frames.min()) + 1
        est = estimate_offset(ref, cur, max_lag=max(span, 1), min_overlap=0.9)
        self.offset = est.offset
        return Event("reference", {"reference": self.reference_name, "offset": int(est.offset),
                                   "offset_from": "estimated", "ambiguous": bool(est.ambiguous)})

    def _process(self, lfs: List[LiveFrame], det: tuple) -> Iterator[Any]:
        red, blue, radius, found = det
        frames = torch.tensor([f.frame for f in lfs], dtype=torch.int64)
        times = torch.tensor([f.time_s for f in lfs], dtype=torch.float64)
        rr, rb = self._reference_for(frames)
        cam, valid = rigid_from_pairs(rr, rb, red, blue, self.center, mask=found.all(1))
        cam_np = cam.numpy()
        for f in lfs:
            self._arrival[f.frame] = f.arrival
        changes = self.changes.update(cam_np, valid.numpy(), frame=frames.numpy(), time_s=times.numpy())
        vnp = valid.numpy()
        # Per frame: the median of the stretch's last (up to 100) measured transforms so far.
        stretch = np.concatenate([np.asarray(self._stretch).reshape(-1, 3), cam_np[vnp]])
        ends = len(self._stretch) + np.cumsum(vnp)
        corr = np.zeros((len(lfs), 3))
        for i, e in enumerate(ends):
            if e:
                corr[i] = np.median(stretch[max(0, e - self._stretch.maxlen):e], axis=0)
        self._stretch.extend(cam_np[vnp])
        cr_t, cb_t = correct_points(red, blue, torch.from_numpy(corr), self.center)
        d = cr_t - cb_t
        theta = torch.where(found.all(1), torch.rad2deg(torch.atan2(d[:, 1], d[:, 0])), math.nan).numpy()
        cr, cb = cr_t.numpy(), cb_t.numpy()
        raw_r, raw_b, rad, fnd = red.numpy(), blue.numpy(), radius.numpy(), found.numpy()
        cam_out = np.where(vnp[:, None], cam_np, np.nan)
        now = time.monotonic()
        lat = [now - f.arrival for f in lfs]
        self._lat.extend(lat)
        self._fps_clock.extend([now] * len(lfs))
        if self.tracks is not None:
            self.tracks.write([(f.frame, f.time_s, *cr[i], *cb[i], *rad[i], theta[i], *fnd[i], *raw_r[i], *raw_b[i],
                                *corr[i], lat[i]) for i, f in enumerate(lfs)])
        self.processed += len(lfs)
        for i, f in enumerate(lfs):
            yield FrameResult(f.frame, f.time_s, lat[i], raw_r[i], raw_b[i], fnd[i], cam_out[i], corr[i], cr[i], cb[i])
        for ch in changes:
            # The new pose starts at the change: the correction follows from there.
            self._stretch.clear()
            arrived = self._arrival.get(ch.frame, math.nan)
            mm = self.calibration.mm_per_px
            yield self._emit(Event("camera_change", {
                "frame": ch.frame, "time_s": ch.time_s, "wall_time": time.time(),
                "wall_time_iso": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "dx_px": ch.dx_px, "dy_px": ch.dy_px, "dtheta_deg": ch.dtheta_deg,
                "dx_mm": ch.dx_px * mm, "dy_mm": ch.dy_px * mm,
                "se_dx_px": ch.se_dx_px, "se_dy_px": ch.se_dy_px, "se_dtheta_deg": ch.se_dtheta_deg,
                "se_dx_mm": ch.se_dx_px * mm, "se_dy_mm": ch.se_dy_px * mm,
                "reported_at_frame": ch.reported_at, "latency_frames": ch.latency,
                "latency_s": now - arrived if arrived == arrived else None}))
        if len(self._arrival) > 4096:
            keep = sorted(self._arrival)[-1024:]
            self._arrival = {k: self._arrival[k] for k in keep}

    def __iter__(self) -> Iterator[Union[FrameResult, Event]]:
        """Process the source until it ends or a stop condition holds; yield results and events."""
        pending: List[Tuple[List[LiveFrame], tuple]] = []  # frames held until the reference is fixed
        ready = False
        seen_target = False
        reason = "source ended"
        try:
            self.source.start()
            self._t_start = time.monotonic()
            while True:
                if self._should_stop():
                    reason = "stopped" if self._stop.is_set() else "limit reached"
                    break
                lfs, gaps, ended = self._next_batch()
                for g in gaps:
                    yield self._emit(Event("stream_gap", {**asdict(g), "gap_s": g.back_at - g.lost_at}))
                if lfs:
                    det = self._detect(lfs)
                    seen_target = seen_target or bool(det[3].all(1).any())
                    if not ready:
                        pending.append((lfs, det))
                        self._held += len(lfs)
                        ev = self._choose_reference(pending)
                        if ev is not None:
                            ready = True
                            yield self._emit(ev)
                            for p_lfs, p_det in pending:
                                yield from self._process(p_lfs, p_det)
                            pending = []
                            self._held = 0
                    else:
                        yield from self._process(lfs, det)
                    self._status_line()
                if not seen_target and time.monotonic() - self._t_start > self.target_timeout_s:
                    raise ValueError(f"the target (red and blue disk) was not seen in {self.source.source} within "
                                     f"{self.target_timeout_s:g} s ({self.source.decoded} frames)")
                if ended:
                    if self.source.error:
                        raise ValueError(self.source.error)
                    break
            if not ready and pending:
                raise ValueError(f"not enough frames with the target to fix the reference "
                                 f"({self.reference_name}) before the source ended")
            yield self._emit(Event("stopped", {"reason": reason, "frames": self.processed,
                                               "dropped": self.source.dropped, "gaps": self.source.gaps,
                                               "changes": len(self.changes.changes)}))
        finally:
            self.close()

    def run(self) -> Dict[str, Any]:
        """Process until the end; returns a summary (frames, dropped, gaps, changes, fps)."""
        t0 = time.monotonic()
        for _ in self:
            pass
        dt = time.monotonic() - t0
        return {"frames": self.processed, "dropped": self.source.dropped, "gaps": self.source.gaps,
                "changes": len(self.changes.changes), "seconds": dt, "fps": self.processed / max(dt, 1e-9),
                "latency_ms_median": 1000 * float(np.median(self._lat)) if self._lat else math.nan}

    def close(self) -> None:
        """Stop the source, flush and close the outputs (idempotent)."""
        self.source.close()
        if self._status.stream is not None and self.processed:
            self._status_line(final=True)
        for log in (self.tracks, self.events):
            if log is not None:
                log.close()
        if self.webhook is not None:
            self.webhook.close()
            self.webhook = None
