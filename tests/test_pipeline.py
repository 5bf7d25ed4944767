"""The composed, differentiable module: frames to camera change, features, corrected frames."""
from __future__ import annotations

import pytest
import torch

from e2h_torch.fiducial import FiducialDetector
from e2h_torch.pipeline import CameraCorrection
from e2h_torch.simulation import RunConfig, render_run

SMALL = dict(height=360, width=640, um_per_px=562.5, fps=10.0)
RADII = (8.0, 20.0)


@pytest.fixture(scope="module")
def runs():
    ref_cfg = RunConfig(program="static", duration_s=0.1, noise_sigma=0.5, **SMALL)
    cur_cfg = RunConfig(program="static", duration_s=0.2, noise_sigma=0.5, camera=(0.8, 2.5, -1.5), **SMALL)
    ref_frames, ref_truth = next(render_run(ref_cfg))
    cur_frames, cur_truth = next(render_run(cur_cfg))
    return ref_truth, cur_frames, cur_truth


def test_recovers_the_camera_change(runs):
    ref, frames, truth = runs
    m = CameraCorrection((float(ref["x_red"][0]), float(ref["y_red"][0])),
                         (float(ref["x_blue"][0]), float(ref["y_blue"][0])), (360, 640),
                         detector=FiducialDetector(RADII), return_frames=True)
    with torch.no_grad():
        out = m(frames)
    assert out.valid.all()
    cam = out.camera
    assert torch.allclose(cam[:, 0], torch.full_like(cam[:, 0], 0.8), atol=0.03)
    assert torch.allclose(cam[:, 1], torch.full_like(cam[:, 1], 2.5), atol=0.1)
    assert torch.allclose(cam[:, 2], torch.full_like(cam[:, 2], -1.5), atol=0.1)
    assert out.corrected.shape == frames.shape and out.corrected.dtype == torch.uint8
    assert out.features.shape == (2, 7) and (out.features[:, 5:] == 1).all()


def test_gradients_reach_frames_and_are_finite_with_a_missing_disk(runs):
    ref, frames, truth = runs
    x = (frames.double() / 255).clone()
    # Paint paper over the blue disk of frame 1: that frame is invalid, its gradient must be 0, not NaN.
    xb, yb, r = (float(truth[k][1]) for k in ("x_blue", "y_blue", "r_blue"))
    x[1, :, int(yb - r - 3): int(yb + r + 4), int(xb - r - 3): int(xb + r + 4)] = 0.93
    x.requires_grad_()
    m = CameraCorrection((float(ref["x_red"][0]), float(ref["y_red"][0])),
                         (float(ref["x_blue"][0]), float(ref["y_blue"][0])), (360, 640),
                         detector=FiducialDetector(RADII, kernel_size=0), return_frames=True).double()
    out = m(x)
    assert out.valid.tolist() == [True, False]
    assert torch.isfinite(out.camera).all() and (out.camera[1] == 0).all()
    loss = out.camera.pow(2).sum() + out.features.sum() + out.corrected.mean()
    loss.backward()
    g = x.grad
    assert torch.isfinite(g).all()
    assert g[0].abs().sum() > 0
    seg = m.detector.segmenter.threshold.grad
    assert seg is not None and torch.isfinite(seg).all()


def test_module_moves_and_validates(runs):
    ref, frames, _ = runs
    m = CameraCorrection((1.0, 2.0), (3.0, 4.0), (360, 640), detector=FiducialDetector(RADII))
    assert {n for n, _ in m.named_buffers()} >= {"reference_red", "reference_blue", "center"}
    assert m.double().reference_red.dtype == torch.float64
    m.train()
    m.eval()
    with pytest.raises(ValueError, match="frames must be 360x640"):
        m(frames[:, :, :100])
    with pytest.raises(ValueError, match="reference_red"):
        CameraCorrection((float("nan"), 1.0), (3.0, 4.0), (360, 640))
