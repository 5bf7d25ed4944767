"""The benchmark (e2h-torch bench): runs, prints ratios, writes JSON, counts host synchronisations."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
import torch

from e2h_torch._bench_timing import BUSY_CODE, alternating_orders, busy_processes, fair_times, interleaved_times
from e2h_torch._cli_common import BENCH_STAGES
from e2h_torch.bench import STAGES, count_syncs
from e2h_torch.cli import main

SMALL = ["--size", "200x120", "--batch", "1", "--repeat", "2", "--calls", "2"]


@pytest.fixture
def keep_threads():
    """--threads sets the process's torch and OpenCV threads: put them back after the test."""
    t, c = torch.get_num_threads(), cv2.getNumThreads()
    yield
    torch.set_num_threads(t)
    cv2.setNumThreads(c)


def busy_children():
    """PIDs of this process's children that run the busy loop."""
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                cmd = fh.read().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == os.getpid() and BUSY_CODE in cmd:
            pids.append(int(pid))
    return pids


def run_json(tmp_path, *args):
    out = tmp_path / "bench.json"
    assert main(["bench", *args, "--json", str(out)]) == 0
    return json.loads(out.read_text())


def check_rows(rows, mode, clock="wall"):
    """Every row: its mode, positive figures, thread counts; ours: a positive ratio to each peer of its table."""
    assert rows
    for r in rows:
        assert r["mode"] == mode and r["clock"] == clock
        assert 0 < r["ms_per_frame_min"] <= r["ms_per_frame"] and r["fps"] > 0
        assert r["torch_threads"] >= 1 and r["cv2_threads"] >= 1
        peers = {p["name"] for p in rows if not p["ours"] and (p["stage"], p["batch"], p["load"])
                 == (r["stage"], r["batch"], r["load"])}
        if r["ours"]:
            assert set(r["vs"]) == set(r["vs_min"]) == peers and peers
            assert all(v > 0 for v in (*r["vs"].values(), *r["vs_min"].values()))


def test_count_syncs_sees_host_reads():
    x = torch.arange(10.0)
    assert count_syncs(lambda: x * 2 + 1) == 0
    assert count_syncs(lambda: x.sum().item()) == 1
    assert count_syncs(lambda: x.nonzero()) == 1
    assert count_syncs(lambda: x[x > 3]) == 1  # boolean-mask indexing
    assert count_syncs(lambda: x.tolist()) == 1
    assert count_syncs(lambda: (float(x[0]), bool(x[1] > 0))) == 2
    assert count_syncs(lambda: torch.repeat_interleave(x, 2)) == 0  # a Python repeat count: no read
    assert count_syncs(lambda: torch.repeat_interleave(x, torch.full((10,), 2))) == 1


def test_bench_cli_runs_and_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--stages", "pose,median", "--batch", "1", "--repeat", "1", "--calls", "1",
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "## median, batch 1" in text and "cv2.medianBlur" in text and "host syncs 0/call" in text
    rows = json.loads(out.read_text())
    ours = [r for r in rows if r["ours"]]
    assert ours and all(r["ms_per_frame"] > 0 and r["fps"] > 0 and "syncs_per_call" in r for r in ours)
    assert any(not r["ours"] for r in rows)  # the peers ran in the same process


@pytest.mark.parametrize("args, match", [(["--stages", "nope"], "unknown stage"), (["--batch", "0"], "batch"),
                                         (["--batch", "x"], "batch"), (["--repeat", "0"], "repeat"),
                                         (["--calls", "0"], "calls"), (["--load", "-1"], "load"),
                                         (["--threads", "0"], "threads"), (["--mode", "nope"], "mode"),
                                         (["--mode", "interleaved", "--isolate"], "isolate"),
                                         (["--clock", "sun"], "clock"),
                                         (["--size", "720"], "size"), (["--size", "10x10"], "size")])
def test_bench_bad_options(args, match, capsys):
    with pytest.raises(SystemExit):
        main(["bench", *args])
    assert match in capsys.readouterr().err


def test_bench_compile_option_adds_a_compiled_case(capsys):
    assert main(["bench", "--stages", "median", "--batch", "1", "--repeat", "1", "--compile", "--no-syncs"]) == 0
    out = capsys.readouterr().out
    assert "e2h hybrid_median_blur k=5 float32 compiled" in out and "host syncs" not in out


def test_bench_track_stage_times_both_prefetch_settings(tmp_path):
    out = tmp_path / "track.json"
    assert main(["bench", "--stages", "track", "--batch", "1", "--repeat", "1", "--no-syncs", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert sorted(r["name"] for r in rows) == ["e2h track_video, prefetch 0", "e2h track_video, prefetch 2"]
    assert all(r["fps"] > 0 for r in rows)


def test_cli_stage_names_are_the_bench_stages():
    assert tuple(STAGES) == BENCH_STAGES


def test_fair_mode_is_the_default_and_reports_min_median_threads_ratios(tmp_path, capsys):
    rows = run_json(tmp_path, "--stages", "median,colour", *SMALL, "--no-syncs")
    check_rows(rows, "fair")
    assert {r["stage"] for r in rows} == {"median", "colour"}
    text = capsys.readouterr().out
    assert "## median, batch 1, 200x120, mode fair, wall clock" in text and "# mode fair: a warm loop" in text


def test_interleaved_mode_is_named_in_tables_and_json(tmp_path, capsys):
    rows = run_json(tmp_path, "--stages", "colour", *SMALL, "--mode", "interleaved", "--no-syncs")
    check_rows(rows, "interleaved")
    assert "## colour, batch 1, 200x120, mode interleaved" in capsys.readouterr().out


def test_threads_1_sets_torch_and_opencv_for_every_case(tmp_path, keep_threads):
    rows = run_json(tmp_path, "--stages", "colour", *SMALL, "--threads", "1", "--no-syncs", "--clock", "cpu")
    check_rows(rows, "fair", clock="cpu")
    assert all(r["torch_threads"] == 1 and r["cv2_threads"] == 1 for r in rows)


def test_isolate_runs_each_loop_in_a_subprocess(tmp_path, keep_threads):
    rows = run_json(tmp_path, "--stages", "colour", "--size", "200x120", "--batch", "1", "--repeat", "1",
                    "--calls", "1", "--isolate", "--threads", "1", "--no-syncs")
    check_rows(rows, "fair isolated")
    assert all(r["torch_threads"] == 1 and r["cv2_threads"] == 1 for r in rows)  # as the children report


def test_load_times_the_detector_and_its_peers_beside_busy_processes(tmp_path, capsys):
    rows = run_json(tmp_path, "--stages", "median", *SMALL, "--load", "1", "--no-syncs")
    check_rows(rows, "fair")
    idle = {r["name"] for r in rows if r["stage"] == "detector" and r["load"] == 0}
    loaded = [r for r in rows if r["load"] == 1]
    assert {"e2h FiducialDetector", "cv2 median+HSV+HoughCircles"} <= idle
    assert {r["name"] for r in loaded} == idle and all(r["kept_of_idle_fps"] > 0 for r in loaded)
    assert "## detector beside 1 busy process, batch 1" in capsys.readouterr().out
    assert busy_children() == []


def test_busy_processes_spin_inside_the_block_and_are_reaped_after_it():
    with pytest.raises(KeyboardInterrupt):
        with busy_processes(2) as procs:
            assert len(procs) == 2 and all(p.poll() is None for p in procs)
            assert sorted(busy_children()) == sorted(p.pid for p in procs)
            raise KeyboardInterrupt
    assert all(p.returncode is not None for p in procs)
    assert busy_children() == []


def test_fair_loops_alternate_the_case_order_and_interleaved_rounds_mix_it():
    assert alternating_orders(3, 3) == [[0, 1, 2], [2, 1, 0], [0, 1, 2]]
    log = []
    fns = [lambda i=i: log.append(i) for i in range(2)]
    times = fair_times(fns, repeat=2, calls=3, device=torch.device("cpu"))
    assert [len(t) for t in times] == [2, 2] and all(v >= 0 for t in times for v in t)
    assert log == [0] * 4 + [1] * 4 + [1] * 4 + [0] * 4  # warm-up + 3 calls, case after case
    log.clear()
    times = interleaved_times(fns, repeat=4, device=torch.device("cpu"))
    assert [len(t) for t in times] == [4, 4]
    assert log[:2] == [0, 1] and sorted(log[2:]) == [0] * 4 + [1] * 4
    rounds = [log[i:i + 2] for i in range(2, 10, 2)]
    assert all(sorted(r) == [0, 1] for r in rounds) and [0, 1] in rounds and [1, 0] in rounds


def test_peer_colour_masks_are_the_hsv_thresholds():
    """The peers' cv2.inRange masks: red H <= 10 or H >= 170, blue 100 <= H <= 130, both with S >= 90, V >= 40."""
    from e2h_torch.peers import hsv_masks

    rng = np.random.default_rng(5)
    bgr = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    h, s, v = (hsv[..., i].astype(int) for i in range(3))
    sat = (s >= 90) & (v >= 40)
    red, blue = hsv_masks(bgr)
    np.testing.assert_array_equal(red, np.where(((h <= 10) | (h >= 170)) & sat, 255, 0))
    np.testing.assert_array_equal(blue, np.where((h >= 100) & (h <= 130) & sat, 255, 0))
    assert red.any() and blue.any() and not (red & blue).any()
