"""Monitor and ``e2h-torch watch`` on real parts: loopback MJPEG servers, files, subprocesses, signals."""
from __future__ import annotations

import contextlib
import http.server
import json
import os
import signal
import socketserver
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from e2h_torch.changes import OnlineChangeDetector
from e2h_torch.config import load_config
from e2h_torch.io import write_video
from e2h_torch.monitor import OUT_COLUMNS, Event, FrameResult, Monitor
from e2h_torch.cli import main as cli_main
from e2h_torch.io.stream import LiveSource
from test_stream import MJPEGServer, render, serve_mpegts

CFG_TEXT = "fiducial:\n  radius_range: [4.0, 10.0]\ncalibration:\n  um_per_px: 1125.0\n"
CFG = load_config(overrides={"fiducial": {"radius_range": [4.0, 10.0]}, "calibration": {"um_per_px": 1125.0}})
BUMP_FRAME, BUMP = 55, (0.0, 2.0, -1.0)


@pytest.fixture(scope="module")
def bumped():
    return render(75, bump_frame=BUMP_FRAME, bump=BUMP)


@pytest.fixture()
def cfg_file(tmp_path):
    p = tmp_path / "small.yaml"
    p.write_text(CFG_TEXT)
    return p


def watch(*args, timeout=120, **kw):
    return subprocess.run([sys.executable, "-m", "e2h_torch.cli", "watch", *map(str, args), "--quiet"],
                          capture_output=True, text=True, timeout=timeout, **kw)


def lines(path: Path):
    return path.read_text().splitlines()


def events(path: Path):
    return [json.loads(line) for line in lines(path)]


@contextlib.contextmanager
def serve(kind: str, frames: torch.Tensor):
    """Serve ``frames`` from this process as an HTTP MJPEG or a TCP MPEG-TS stream; yields its URL."""
    if kind == "mjpeg":
        with MJPEGServer(frames, period_s=0.02) as srv:
            yield srv.url
        return
    port, ready = [], threading.Event()
    t = threading.Thread(target=serve_mpegts, args=(frames, port, ready), daemon=True)
    t.start()
    ready.wait(10)
    try:
        yield f"tcp://127.0.0.1:{port[0]}"
    finally:
        t.join(10)


@pytest.mark.parametrize("kind", ["mjpeg", "mpegts"])
def test_watch_stream_bump_gives_one_event_within_the_window(tmp_path, cfg_file, bumped, kind):
    """``watch`` in a subprocess on an HTTP MJPEG / a TCP MPEG-TS stream; ``--no-drop`` makes every frame count."""
    with serve(kind, bumped) as url:
        res = watch(url, "--reference", "self", "--out", tmp_path / "out", "--config", cfg_file,
                    "--max-frames", len(bumped), "--no-drop", timeout=300)
    assert res.returncode == 0, res.stderr
    ev = events(tmp_path / "out" / "events.jsonl")
    changes = [e for e in ev if e["event"] == "camera_change"]
    assert len(changes) == 1, ev
    c = changes[0]
    window = OnlineChangeDetector().window
    assert abs(c["frame"] - BUMP_FRAME) <= 1 and 0 <= c["latency_frames"] <= window - 1
    assert BUMP_FRAME <= c["reported_at_frame"] <= BUMP_FRAME + window - 1  # counted from the bump itself
    assert c["dx_px"] == pytest.approx(BUMP[1], abs=0.15) and c["dy_px"] == pytest.approx(BUMP[2], abs=0.15)
    assert c["dx_mm"] == pytest.approx(c["dx_px"] * 1.125) and c["se_dx_px"] > 0 and c["latency_s"] >= 0
    assert [e["event"] for e in ev][0] == "reference" and ev[-1]["event"] == "stopped"
    assert ev[-1]["frames"] == len(bumped) and ev[-1]["dropped"] == 0
    # The same events on stdout, one JSON line each.
    out = [json.loads(line) for line in res.stdout.splitlines()]
    assert [e["event"] for e in out] == [e["event"] for e in ev]
    rows = lines(tmp_path / "out" / "tracks.csv")
    assert rows[0] == ",".join(OUT_COLUMNS) and len(rows) == 1 + len(bumped)
    # The corrected track undoes the bump once the new stretch is measured.
    cols = np.array([[float(v) for v in r.split(",")] for r in rows[1:]])
    assert list(cols[:, 0]) == list(range(len(bumped)))
    x_red, raw_x = cols[:, 2], cols[:, 11]
    assert abs((raw_x[-1] - raw_x[0]) - BUMP[1]) < 0.2 and abs(x_red[-1] - x_red[0]) < 0.2


def test_interrupted_stream_reconnects(tmp_path, cfg_file, bumped):
    """``watch`` on a camera that hangs up after 30 frames and refuses connections for 1 s: one gap, no crash."""
    with MJPEGServer(bumped[:50], per_connection=30, period_s=0.02, outage_s=1.0) as srv:
        res = watch(srv.url, "--reference", "self", "--out", tmp_path, "--config", cfg_file, "--max-frames", 50,
                    "--no-drop", timeout=300)
        refused, connections = srv.refused, srv.connections
    assert res.returncode == 0, res.stderr
    assert refused >= 1 and connections == 2  # tried during the outage, back on the second connection
    ev = events(tmp_path / "events.jsonl")
    gaps = [e for e in ev if e["event"] == "stream_gap"]
    assert len(gaps) == 1 and gaps[0]["after_frame"] == 29
    assert gaps[0]["attempts"] >= 2 and gaps[0]["gap_s"] >= 0.5  # a refused try, then 0.5 s of backoff at least
    stop = ev[-1]
    assert stop["event"] == "stopped" and stop["frames"] == 50 and stop["reason"] == "limit reached"
    assert stop["gaps"] == 1 and stop["dropped"] == 0
    rows = lines(tmp_path / "tracks.csv")
    assert len(rows) == 1 + 50 and [int(r.split(",")[0]) for r in rows[1:]] == list(range(50))


def test_kill_9_leaves_whole_lines_and_appending_keeps_them(tmp_path, cfg_file):
    frames = render(20)
    with MJPEGServer(frames, period_s=0.01, loop=True) as srv:  # serves until the test is done
        proc = subprocess.Popen([sys.executable, "-m", "e2h_torch.cli", "watch", srv.url, "--reference", "self",
                                 "--out", str(tmp_path), "--config", str(cfg_file), "--quiet", "--batch", "3"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        csv = tmp_path / "tracks.csv"
        while proc.poll() is None and (not csv.exists() or len(csv.read_bytes().splitlines()) < 60):
            time.sleep(0.05)
        assert proc.poll() is None, "watch ended by itself"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    for path, check in ((csv, lambda r: len([float(v) for v in r.split(",")]) == len(OUT_COLUMNS)),
                        (tmp_path / "events.jsonl", lambda r: isinstance(json.loads(r), dict))):
        data = path.read_bytes()
        assert data.endswith(b"\n"), path
        body = data.decode().splitlines()[1 if path == csv else 0:]
        assert body and all(check(r) for r in body), path
    assert json.loads(lines(tmp_path / "events.jsonl")[0])["event"] == "reference"
    before = csv.read_bytes()
    assert len(before.splitlines()) >= 60
    video = tmp_path / "run.mp4"
    write_video(video, frames.repeat(2, 1, 1, 1), fps=10.0)
    assert Monitor(video, "self", tmp_path, config=CFG, max_frames=35).run()["frames"] == 35
    after = csv.read_bytes()
    assert after.startswith(before) and len(after.splitlines()) == len(before.splitlines()) + 35


def test_sigterm_stops_cleanly(tmp_path, cfg_file):
    with MJPEGServer(render(20), period_s=0.02, loop=True) as srv:
        proc = subprocess.Popen([sys.executable, "-m", "e2h_torch.cli", "watch", srv.url, "--reference", "self",
                                 "--out", str(tmp_path), "--config", str(cfg_file), "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ev = tmp_path / "events.jsonl"
        while proc.poll() is None and not (ev.exists() and ev.stat().st_size > 0):
            time.sleep(0.05)
        assert proc.poll() is None, "watch ended by itself"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    last = events(ev)[-1]
    assert last["event"] == "stopped" and last["reason"] == "stopped"
    assert len(lines(tmp_path / "tracks.csv")) == 1 + last["frames"]


class Hook(http.server.BaseHTTPRequestHandler):
    got: list = []
    fail_first = 1

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        if Hook.fail_first > 0:  # the first try fails: the event is retried
            Hook.fail_first -= 1
            self.send_response(503)
            self.end_headers()
            return
        Hook.got.append(json.loads(body))
        self.send_response(200)
        self.end_headers()

    def log_message(self, *args):
        pass


def test_monitor_python_api_file_source_and_webhook(tmp_path, bumped):
    video = tmp_path / "bumped.mp4"
    write_video(video, bumped, fps=10.0, crf=12)
    srv = socketserver.ThreadingTCPServer(("127.0.0.1", 0), Hook)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        mon = Monitor(video, "self", tmp_path / "out", config=CFG, batch=4,
                      webhook=f"http://127.0.0.1:{srv.server_address[1]}/hook")
        items = list(mon)
    finally:
        srv.shutdown()
        srv.server_close()
    results = [i for i in items if isinstance(i, FrameResult)]
    evs = [i for i in items if isinstance(i, Event)]
    assert len(results) == len(bumped) and [r.frame for r in results] == list(range(len(bumped)))
    assert [e.kind for e in evs] == ["reference", "camera_change", "stopped"]
    assert abs(evs[1].data["frame"] - BUMP_FRAME) <= 1
    assert [e["event"] for e in Hook.got] == ["reference", "camera_change", "stopped"]
    r = results[-1]
    assert r.found.all() and r.correction[1] == pytest.approx(BUMP[1], abs=0.15)


def test_max_frames_counts_the_frames_held_for_the_reference(tmp_path, bumped):
    video = tmp_path / "bumped.mp4"
    write_video(video, bumped, fps=10.0, crf=12)
    # Batches of up to 7 reach the 30 frames of the "self" reference past 33 unless the held ones count.
    results = [i for i in Monitor(video, "self", None, config=CFG, batch=7, max_frames=33) if isinstance(i, FrameResult)]
    assert [r.frame for r in results] == list(range(33))


def test_reference_run_with_offset(tmp_path, bumped):
    """A reference tracks.csv of the same scene; frame f compared with reference frame f - offset."""
    from e2h_torch.tracking import track_video

    video = tmp_path / "bumped.mp4"
    write_video(video, bumped, fps=10.0, crf=12)
    ref_video = tmp_path / "ref.mp4"
    write_video(ref_video, render(75), fps=10.0, crf=12)
    track_video(ref_video, config=CFG).to_csv(tmp_path / "ref.csv")
    mon = Monitor(video, tmp_path / "ref.csv", offset=0, config=CFG)
    ch = [i for i in mon if isinstance(i, Event) and i.kind == "camera_change"]
    assert len(ch) == 1 and abs(ch[0].data["frame"] - BUMP_FRAME) <= 1


def watch_here(capsys, *args):
    """``e2h-torch watch`` in this process: (exit code, stderr)."""
    capsys.readouterr()
    code = cli_main(["watch", *map(str, args), "--quiet"])
    return code, capsys.readouterr().err


def test_reference_run_offset_estimated_online(tmp_path):
    """Without ``offset`` the offset of a reference tracks.csv is estimated from the first ``align_s`` seconds."""
    from e2h_torch.simulation import RunConfig, render_run
    from e2h_torch.tracking import track_video

    cfg = RunConfig(program="sweep", duration_s=8.0, height=180, width=320, um_per_px=1125.0, fps=10.0, seed=4)
    ref_video, video = tmp_path / "ref.mp4", tmp_path / "cur.mp4"
    write_video(ref_video, torch.cat([f for f, _ in render_run(cfg, chunk_size=16)]), fps=10.0, crf=12)
    late = 7  # the current run starts 7 frames into the reference's motion, and its camera is bumped
    bumped = torch.cat([f for f, _ in render_run(replace(cfg, bump_frame=late + 45, bump=BUMP), chunk_size=16)])
    write_video(video, bumped[late:], fps=10.0, crf=12)
    track_video(ref_video, config=CFG).to_csv(tmp_path / "ref.csv")
    items = list(Monitor(video, tmp_path / "ref.csv", tmp_path / "out", config=CFG, align_s=3.0))
    evs = [i for i in items if isinstance(i, Event)]
    assert [e.kind for e in evs] == ["reference", "camera_change", "stopped"], evs
    ref = evs[0].data
    assert ref["offset_from"] == "estimated" and ref["offset"] == -late and not ref["ambiguous"]
    assert abs(evs[1].data["frame"] - 45) <= 1 and evs[1].data["dx_px"] == pytest.approx(BUMP[1], abs=0.2)
    # Before the bump, the frames matched with the reference at that offset give no camera offset.
    cam = np.array([r.camera for r in items if isinstance(r, FrameResult) and r.frame < 45])
    assert np.isfinite(cam).all() and np.abs(np.median(cam, axis=0)).max() < 0.1
    assert events(tmp_path / "out" / "events.jsonl")[0]["offset"] == -late


@pytest.mark.parametrize("case", ["url", "device", "no_target", "resolution"])
def test_bad_input_one_line_error(tmp_path, cfg_file, case, capsys):
    ref = "self"
    if case == "url":
        source = "gopher://127.0.0.1/cam"
    elif case == "device":
        source = "/dev/video93"
    elif case == "no_target":
        source = None
    else:
        video = tmp_path / "small.mp4"
        write_video(video, render(12), fps=10.0)
        big = render(3)
        ref_video = tmp_path / "big.mp4"
        write_video(ref_video, torch.nn.functional.interpolate(big.float(), scale_factor=2).to(torch.uint8), fps=10.0)
        source, ref = video, ref_video
    t0 = time.monotonic()
    if source is None:
        grey = torch.full((200, 3, 180, 320), 120, dtype=torch.uint8)
        with MJPEGServer(grey, period_s=0.02) as srv:
            code, stderr = watch_here(capsys, srv.url, "--reference", ref, "--out", tmp_path / "o", "--config",
                                      cfg_file, "--target-timeout", 1.5)
    else:
        code, stderr = watch_here(capsys, source, "--reference", ref, "--out", tmp_path / "o", "--config", cfg_file)
    assert code != 0
    err = stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("e2h-torch watch: error:"), stderr
    expect = {"url": "unsupported URL scheme", "device": "does not exist", "no_target": "not seen",
              "resolution": "another resolution"}[case]
    assert expect in err[0]
    if case == "no_target":
        assert time.monotonic() - t0 < 60


def test_monitor_warms_up_before_decoding_starts(tmp_path, bumped):
    """Construction opens the source and warms the detector up; decoding starts with the iteration."""
    video = tmp_path / "bumped.mp4"
    write_video(video, bumped, fps=10.0, crf=12)
    mon = Monitor(video, "self", None, config=CFG, realtime=True, batch=3, self_frames=5)
    assert mon.source.queue_size == 6 and mon.source.first_image.shape == (180, 320, 3)
    time.sleep(0.3)
    assert mon.source.decoded == 0  # the file's clock has not started
    first = next(i for i in mon if isinstance(i, FrameResult))
    assert first.frame == 0 and mon.source.decoded >= 1
    mon.close()
    src = LiveSource(video, queue_size=5)
    mon = Monitor(src, "self", None, config=CFG, warm_up=False, max_frames=40)
    assert mon.source is src and src.queue_size == 5
    assert mon.run()["frames"] == 40


def test_watch_queue_option(tmp_path, cfg_file, capsys):
    video = tmp_path / "run.mp4"
    write_video(video, render(12), fps=10.0)
    code, err = watch_here(capsys, video, "--reference", "self", "--out", tmp_path / "o", "--config", cfg_file,
                           "--queue", 0)
    assert code != 0 and "queue_size must be >= 1" in err and len(err.strip().splitlines()) == 1
    mon = Monitor(video, "self", None, config=CFG, queue_size=7, warm_up=False)
    assert mon.source.queue_size == 7
    mon.close()
