"""Archive jobs: every video processed once, resumable, crash safe, broken inputs recorded."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from e2h_torch.archive import ArchiveError, find_videos, run_archive
from e2h_torch.config import load_config
from e2h_torch.io import read_csv, write_video
from e2h_torch.simulation import RunConfig, render_run

SMALL = dict(height=360, width=640, um_per_px=562.5, fps=10.0)
CFG_TEXT = "fiducial:\n  radius_range: [8.0, 20.0]\ncalibration:\n  um_per_px: 562.5\nvideo:\n  batch_size: 4\n"


def small_config():
    return load_config(overrides={"fiducial": {"radius_range": [8.0, 20.0]}, "calibration": {"um_per_px": 562.5},
                                  "video": {"batch_size": 4}})


def make_video(path: Path, seed: int, frames: int = 5, target: bool = True) -> Path:
    cfg = RunConfig(duration_s=frames / 10, seed=seed, **SMALL)
    f = torch.cat([c for c, _ in render_run(cfg)])
    if not target:
        f[:] = 110
    write_video(path, f, fps=10, crf=15)
    return path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("archive_in")
    for i in range(3):
        make_video(d / f"run{i}.mp4", seed=i)
    (d / "sub").mkdir()
    make_video(d / "sub" / "empty_bed.mp4", seed=9, target=False)
    (d / "broken.mp4").write_bytes(b"\x00" * 2000)
    (d / "notes.txt").write_text("not a video, and not picked up: wrong extension")
    (d / "small.yaml").write_text(CFG_TEXT)
    return d


def test_find_videos(inputs):
    found = find_videos([str(inputs)])
    assert [p.name for p in found] == ["broken.mp4", "run0.mp4", "run1.mp4", "run2.mp4", "empty_bed.mp4"]
    assert [p.name for p in find_videos([str(inputs / "run*.mp4")])] == ["run0.mp4", "run1.mp4", "run2.mp4"]
    with pytest.raises(ArchiveError, match="nothing.mp4"):
        find_videos([str(inputs / "nothing.mp4")])


def test_archive_records_every_video_and_resumes(inputs, tmp_path):
    out = tmp_path / "out"
    rows = run_archive([str(inputs)], out, config=small_config())
    status = {Path(r["video"]).name: r for r in rows}
    assert [status[f"run{i}.mp4"]["status"] for i in range(3)] == ["done"] * 3
    assert status["broken.mp4"]["status"] == "failed" and "broken.mp4" in status["broken.mp4"]["reason"]
    assert status["empty_bed.mp4"]["status"] == "failed" and "never found" in status["empty_bed.mp4"]["reason"]
    assert status["run0.mp4"]["frames"] == 5 and status["run0.mp4"]["detection_rate"] == 1.0
    for i in range(3):
        key = status[f"run{i}.mp4"]["key"]
        t = read_csv(out / "videos" / key / "tracks.csv")
        assert len(t["frame"]) == 5
    summary = (out / "summary.csv").read_text().splitlines()
    assert len(summary) == 6 and summary[0].startswith("video,status,frames")
    assert "3 of 5 videos done" in (out / "summary.md").read_text()
    manifest = json.loads((out / "manifest.json").read_text())["entries"]
    finished = {Path(k).name: v["finished"] for k, v in manifest.items()}

    # Rerun: nothing done is done again; failures are retried.
    rows2 = run_archive([str(inputs)], out, config=small_config())
    manifest2 = json.loads((out / "manifest.json").read_text())["entries"]
    for i in range(3):
        assert manifest2[str(inputs / f"run{i}.mp4")]["finished"] == finished[f"run{i}.mp4"]
    assert manifest2[str(inputs / "broken.mp4")]["finished"] > finished["broken.mp4"]
    assert [r["status"] for r in rows2] == [r["status"] for r in rows]

    # A changed input is redone; a changed config redoes everything.
    changed = tmp_path / "in2"
    changed.mkdir()
    v = make_video(changed / "a.mp4", seed=3)
    run_archive([str(changed)], out, config=small_config())
    first = json.loads((out / "manifest.json").read_text())["entries"][str(v)]["finished"]
    make_video(v, seed=4)
    run_archive([str(changed)], out, config=small_config())
    assert json.loads((out / "manifest.json").read_text())["entries"][str(v)]["finished"] > first
    again = json.loads((out / "manifest.json").read_text())["entries"][str(v)]["finished"]
    cfg = small_config()
    cfg["fiducial"]["min_score"] = 0.5
    run_archive([str(changed)], out, config=cfg)
    assert json.loads((out / "manifest.json").read_text())["entries"][str(v)]["finished"] > again


def test_two_workers_give_the_same_tracks(inputs, tmp_path):
    a = run_archive([str(inputs / "run*.mp4")], tmp_path / "a", config=small_config(), workers=1)
    b = run_archive([str(inputs / "run*.mp4")], tmp_path / "b", config=small_config(), workers=2)
    for ra, rb in zip(a, b):
        ta = (tmp_path / "a" / "videos" / ra["key"] / "tracks.csv").read_text()
        tb = (tmp_path / "b" / "videos" / rb["key"] / "tracks.csv").read_text()
        assert ta == tb


def test_kill_9_mid_run_then_resume(inputs, tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    for i in range(4):
        os.link(inputs / f"run{i % 3}.mp4", src / f"v{i}.mp4") if i < 3 else make_video(src / "v3.mp4", seed=7)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "e2h_torch.cli", "archive", str(src), "--out", str(out),
           "--config", str(inputs / "small.yaml")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    manifest = out / "manifest.json"
    deadline = time.time() + 240
    done = {}
    while time.time() < deadline and proc.poll() is None:
        if manifest.exists():
            try:
                done = {k: v for k, v in json.loads(manifest.read_text())["entries"].items() if v["status"] == "done"}
            except ValueError:  # never: the manifest is replaced atomically
                pytest.fail("manifest.json was read half-written")
            if done:
                break
        time.sleep(0.02)
    assert done, "the first video never finished"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(done) < 4, "killed too late to test anything"
    # Rerun: completes, nothing lost, nothing done twice, nothing half-written left.
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    entries = json.loads(manifest.read_text())["entries"]
    assert len(entries) == 4 and all(e["status"] == "done" for e in entries.values())
    for k, e in done.items():
        assert entries[k]["finished"] == e["finished"], "a video done before the kill was done again"
    assert not list((out / "videos").glob(".*"))
    assert "4 of 4 videos done" in (out / "summary.md").read_text()


def test_ray_engine_matches_local(inputs, tmp_path):
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.skip("Ray is not installed (pip install 'e2h_torch[ray]'); the Ray engine is untested here")
    a = run_archive([str(inputs / "run*.mp4")], tmp_path / "local", config=small_config())
    b = run_archive([str(inputs / "run*.mp4")], tmp_path / "ray", config=small_config(), engine="ray", workers=2)
    assert [r["status"] for r in b] == ["done"] * 3
    for ra, rb in zip(a, b):
        assert (tmp_path / "local" / "videos" / ra["key"] / "tracks.csv").read_text() == \
               (tmp_path / "ray" / "videos" / rb["key"] / "tracks.csv").read_text()


def test_bad_arguments(inputs, tmp_path):
    with pytest.raises(ArchiveError, match="workers"):
        run_archive([str(inputs)], tmp_path, workers=0)
    with pytest.raises(ArchiveError, match="engine"):
        run_archive([str(inputs)], tmp_path, engine="spark")
    with pytest.raises(ArchiveError, match="reference"):
        run_archive([str(inputs)], tmp_path, reference=str(tmp_path / "nope.mp4"))


def test_archive_with_reference_reports_corrections(tmp_path):
    from e2h_torch.simulation import iteration_configs

    base = RunConfig(program="shift_rotate", duration_s=1.6, seed=1, **SMALL)
    runs = iteration_configs(base, 2, offset_deg=0.3, offset_px=3.0)
    paths = []
    for k, cfg in enumerate(runs):
        f = torch.cat([c for c, _ in render_run(cfg)])
        paths.append(write_video(tmp_path / f"it{k}.mp4", f, fps=10, crf=15) and tmp_path / f"it{k}.mp4")
    (tmp_path / "cur").mkdir()
    os.replace(paths[1], tmp_path / "cur" / "it1.mp4")
    rows = run_archive([str(tmp_path / "cur")], tmp_path / "out", reference=str(paths[0]), config=small_config())
    r = rows[0]
    assert r["status"] == "done", r["reason"]
    assert r["ac_mean_error_mm"] < 0.05 < r["bc_mean_error_mm"]
    assert (tmp_path / "out" / "videos" / r["key"] / "correction" / "errors.md").is_file()
