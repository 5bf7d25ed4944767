"""The synthetic runs' ground truth matches what is rendered and the camera model."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from e2h_torch.io import VideoReader, read_csv
from e2h_torch.simulation import (RunConfig, apply_camera, camera_trajectory, ground_truth, iteration_configs,
                                  render_run, target_trajectory)

SMALL = dict(height=180, width=320, um_per_px=281.25 * 4, fps=10.0)


def test_programs():
    rot = target_trajectory(RunConfig(program="rotation", duration_s=2.0, **SMALL))
    np.testing.assert_allclose(np.diff(rot[:, 2].numpy()), 1.0)  # 10 deg/s at 10 fps
    sr = target_trajectory(RunConfig(program="shift_rotate", duration_s=6.0, **SMALL))
    steps = {round(v, 6) for v in np.abs(np.diff(sr[:, 0].numpy())).tolist() + np.abs(np.diff(sr[:, 1].numpy())).tolist()}
    assert max(sr[:, 0].max() - sr[:, 0].min(), sr[:, 1].max() - sr[:, 1].min()) == pytest.approx(0.5)
    assert float(sr[-1, 2] - sr[0, 2]) >= 20.0 - 1e-9 and steps
    fine = target_trajectory(RunConfig(program="fine_shift", duration_s=3.0, **SMALL))
    assert float(fine[:, 0].max() - fine[:, 0].min()) == pytest.approx(0.05)
    assert torch.all(fine[:, 2] == fine[0, 2])


def test_truth_geometry_and_camera_model():
    cfg = RunConfig(program="rotation", duration_s=1.0, camera=(1.5, 4.0, -3.0), bump_frame=5, bump=(2.0, 10.0, 0.0),
                    **SMALL)
    t = ground_truth(cfg)
    d = torch.hypot(t["x_red"] - t["x_blue"], t["y_red"] - t["y_blue"])
    np.testing.assert_allclose(d.numpy(), cfg.distance_mm / cfg.mm_per_px, rtol=1e-12)
    theta = torch.rad2deg(torch.atan2(t["y_red"] - t["y_blue"], t["x_red"] - t["x_blue"]))
    np.testing.assert_allclose(theta.numpy(), (t["target_theta_deg"] + t["cam_dtheta_deg"]).numpy(), atol=1e-9)
    assert float(t["cam_dx_px"][4]) == 4.0 and float(t["cam_dx_px"][5]) == 14.0
    # The camera model of DESIGN.md, written out for one point.
    p = torch.tensor([[[10.0, 20.0]]], dtype=torch.float64)
    cam = torch.tensor([[90.0, 1.0, 2.0]], dtype=torch.float64)
    c = ((320 - 1) / 2, (180 - 1) / 2)
    expected = (-(20.0 - c[1]) + c[0] + 1.0, (10.0 - c[0]) + c[1] + 2.0)
    np.testing.assert_allclose(apply_camera(p, cam, 180, 320)[0, 0].numpy(), expected, atol=1e-9)


def test_vibration_is_bounded_and_zero_mean():
    cam = camera_trajectory(RunConfig(duration_s=20.0, vibration_px=0.7, **SMALL))
    assert float(cam[:, 1].abs().max()) <= 0.7 + 1e-9 and abs(float(cam[:, 1].mean())) < 0.1


def test_rendered_disks_are_where_the_truth_says():
    cfg = RunConfig(program="rotation", duration_s=0.3, noise_sigma=0.0, uneven_light=0.0, camera=(0.7, 2.3, -1.1),
                    **SMALL)
    frames, rows = next(render_run(cfg, chunk_size=3))
    for i in range(3):
        img = frames[i].double()
        red = ((img[0] - img[1]) / 255).clamp(min=0)  # red ink minus green: a red-evidence map
        ys, xs = torch.meshgrid(torch.arange(180.0, dtype=torch.float64), torch.arange(320.0, dtype=torch.float64),
                                indexing="ij")
        near = (xs - rows["x_red"][i]) ** 2 + (ys - rows["y_red"][i]) ** 2 < (1.6 * rows["r_red"][i]) ** 2
        w = red * near
        cx, cy = float((w * xs).sum() / w.sum()), float((w * ys).sum() / w.sum())
        assert cx == pytest.approx(float(rows["x_red"][i]), abs=0.1)
        assert cy == pytest.approx(float(rows["y_red"][i]), abs=0.1)


def test_tool_occludes_and_visibility_is_reported():
    cfg = RunConfig(program="static", duration_s=3.0, tool=True, **SMALL)
    vis = torch.cat([rows["visible_red"] for _, rows in render_run(cfg)])
    n = cfg.n_frames
    assert torch.allclose(vis[: n // 3], torch.ones(n // 3, dtype=torch.float64), atol=2e-3)
    assert float(vis.min()) < 0.3  # fully or mostly covered at some point
    assert torch.allclose(vis[2 * n // 3 :], torch.ones(n - 2 * n // 3, dtype=torch.float64), atol=2e-3)


def test_iterations_have_distinct_offsets():
    cfgs = iteration_configs(RunConfig(**SMALL), 3)
    assert cfgs[0].camera == (0.0, 0.0, 0.0)
    assert len({c.camera for c in cfgs}) == 3 and len({c.seed for c in cfgs}) == 3


def test_bad_config():
    with pytest.raises(ValueError, match="program"):
        RunConfig(program="zigzag")
    with pytest.raises(ValueError, match="fps"):
        RunConfig(fps=0)


def test_synth_tool_writes_video_truth_and_config(tmp_path):
    root = Path(__file__).resolve().parents[1]
    res = subprocess.run([sys.executable, str(root / "tools" / "synth.py"), "--out", str(tmp_path), "--size", "320x180",
                          "--duration", "0.5", "--fps", "10", "--codec", "ffv1", "--bump-frame", "2"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    truth = read_csv(tmp_path / "rotation.truth.csv")
    assert len(truth["frame"]) == 5 and truth["cam_dx_px"][2] == 6.0
    with VideoReader(tmp_path / "rotation.mkv") as r:
        n = sum(c.frames.shape[0] for c in r)
    assert n == 5 and (tmp_path / "rotation.yaml").is_file()
    assert not math.isnan(float(truth["x_red"][0]))
