"""Reference pose: time alignment against a reference run, the camera's change per frame, correction.

A camera transform is a tensor ``(..., 3)`` of ``(dtheta_deg, dx_px, dy_px)``
(:mod:`e2h_torch.geometry`): a point seen at ``p_ref`` by the reference
camera is seen at ``p_current = R(dtheta) (p_ref - c) + c + (dx, dy)`` by the
current one, ``c = ((W - 1) / 2, (H - 1) / 2)``. Corrections apply the inverse.

A rigid camera change and the target's own motion are confounded within one
frame, so the current run is compared with the reference *at the same moment
of the repeated motion program*: current frame ``f + offset`` with reference
frame ``f`` (:func:`estimate_offset` finds the offset). The per-frame rigid
transform between the two (:func:`~e2h_torch.geometry.rigid_from_pairs`, closed form from the red
and blue centres) is then the camera change. With a single-frame reference
(a reference pose), every current frame is compared with it; that is only
meaningful while the target stands still.

Correction modes (:data:`MODES`): ``first-frame`` (one transform, measured at
the first frame where the target is found in both runs, for all frames: the
paper's shortcut), ``segments`` (one robust estimate, the median, per stretch
between detected camera changes), ``per-frame`` (each frame's own transform;
frames without one take their segment's). Note that ``per-frame`` maps every
current frame exactly onto the reference's midpoint and angle, so it also
removes the machine's own positioning errors; ``segments`` is the mode that
measures them.

The angular and the position part of a correction can be switched separately
(:func:`correct_points`): the position part moves the target's midpoint to
where the full correction puts it, the angular part turns the target about
its midpoint by ``-dtheta``; both together are the exact inverse transform.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ._checks import check_choice, check_image, check_number
from .calibration import Calibration
from .alignment import choose_lag, lag_costs
from .camera_models import rigid_to_matrix
from .changes import CameraChange, detect_changes, robust_noise, segment_index
from .geometry import image_center, inverse_params, invert_rigid, rigid_from_pairs, rotate_about
from .segment_models import (CAMERA_MODELS, SegmentCameras, confirm_changes, correct_with_models,
                             fit_segment_cameras, frame_rigid)
from .track import Track, target_angle_deg

__all__ = [
    "MODES", "ERROR_NAMES", "correct_points", "pose_errors", "warp_frames", "align_indices", "OffsetEstimate",
    "estimate_offset", "estimate_camera", "PoseResult", "ReferencePose", "CAMERA_MODELS",
]

MODES = ("first-frame", "segments", "per-frame")
#: The error columns, in order: reference - current, px (and degrees for theta).
ERROR_NAMES = ("x_red", "y_red", "x_blue", "y_blue", "theta_deg")


# ----------------------------------------------------------------------------- correction and errors

def _pivot(red: torch.Tensor, blue: torch.Tensor) -> torch.Tensor:
    """Midpoint of the found (finite) disks; the origin where none is."""
    fr = torch.isfinite(red).all(-1, keepdim=True)
    fb = torch.isfinite(blue).all(-1, keepdim=True)
    r = torch.where(fr, red, torch.zeros_like(red))
    b = torch.where(fb, blue, torch.zeros_like(blue))
    n = (fr.to(red.dtype) + fb.to(red.dtype)).clamp_min(1.0)
    return (r + b) / n


def correct_points(
    red: torch.Tensor,
    blue: torch.Tensor,
    camera: torch.Tensor,
    center: torch.Tensor,
    *,
    angle: bool = True,
    position: bool = True,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Undo a camera transform on the current run's disk centres.

    Both parts: the exact inverse transform ``R(-dtheta)(p - c - d) + c``.
    Position only: the target is translated so that its midpoint ``m`` lands
    on ``T^-1(m)`` (its angle is kept). Angle only: the target is turned by
    ``-dtheta`` about its midpoint (its midpoint is kept). The midpoint is
    that of the found disks (one disk alone is its own pivot). Missing disks
    (NaN) stay NaN.

    Args:
        red, blue: (T, 2) current centres, px; camera: (T, 3) or (3,).

    Returns:
        Corrected ``(red, blue)``.
    """
    if not (angle or position):
        return red.clone(), blue.clone()
    cam = camera.expand(red.shape[:-1] + (3,)) if camera.dim() == 1 else camera
    if angle and position:
        return invert_rigid(red, cam, center), invert_rigid(blue, cam, center)
    m = _pivot(red, blue)
    if position:
        shift = invert_rigid(m, cam, center) - m
        return red + shift, blue + shift
    return rotate_about(red, m, -cam[..., 0]), rotate_about(blue, m, -cam[..., 0])


def pose_errors(ref_red: torch.Tensor, ref_blue: torch.Tensor, cur_red: torch.Tensor,
                cur_blue: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Errors as in the paper's tables: reference - current.

    Returns:
        ``(errors, valid)``: (T, 5) columns :data:`ERROR_NAMES` (px, px, px,
        px, degrees wrapped into [-180, 180)) with 0 where invalid, and (T, 5)
        bool: the disk found in both (theta: both disks in both).
    """
    fr = torch.isfinite(ref_red).all(-1) & torch.isfinite(cur_red).all(-1)
    fb = torch.isfinite(ref_blue).all(-1) & torch.isfinite(cur_blue).all(-1)
    z = torch.zeros_like(ref_red)
    dr = torch.where(fr[..., None], ref_red, z) - torch.where(fr[..., None], cur_red, z)
    db = torch.where(fb[..., None], ref_blue, z) - torch.where(fb[..., None], cur_blue, z)
    both = fr & fb
    one = torch.tensor([1.0, 0.0], dtype=ref_red.dtype, device=ref_red.device)
    safe = lambda p: torch.where(both[..., None], p, one)  # noqa: E731
    zero = torch.zeros_like(one)
    vr = safe(ref_red) - torch.where(both[..., None], ref_blue, zero)
    vc = safe(cur_red) - torch.where(both[..., None], cur_blue, zero)
    dth = torch.rad2deg(torch.atan2(vc[..., 0] * vr[..., 1] - vc[..., 1] * vr[..., 0], (vr * vc).sum(-1)))
    dth = torch.where(both, dth, torch.zeros_like(dth))
    err = torch.stack([dr[..., 0], dr[..., 1], db[..., 0], db[..., 1], dth], dim=-1)
    valid = torch.stack([fr, fr, fb, fb, both], dim=-1)
    return err, valid


def warp_frames(frames: torch.Tensor, camera: torch.Tensor, *, inverse: bool = True, mode: str = "bilinear",
                padding_mode: str = "zeros") -> torch.Tensor:
    """Warp whole frames by camera transforms or camera models, in one batch (kornia ``warp_perspective``).

    Args:
        frames: (B, C, H, W) uint8 or float images of the current camera.
        camera: (B, 3) or (3,) rigid transforms (dtheta_deg, dx_px, dy_px), or
            (B, 3, 3) or (3, 3) reference -> current maps in px (any model of
            :mod:`~e2h_torch.camera_models`, e.g. ``PoseResult.h``).
        inverse: True (default): undo the transform (current -> reference
            view); False: apply it (reference -> current view).

    Returns:
        (B, C, H, W) frames, same dtype (uint8 is rounded).
    """
    # kornia takes about 2 s to import and only frame warping needs it.
    from kornia.geometry.transform import warp_perspective

    check_image(frames, "frames")
    if not isinstance(camera, torch.Tensor):
        raise TypeError(f"camera must be a torch.Tensor, got {type(camera).__name__}")
    b, _, h, w = frames.shape
    cam = camera.to(frames.device, torch.float64)
    if cam.shape[-2:] == (3, 3):
        m = cam.expand(b, 3, 3) if cam.dim() == 2 else cam
        if m.shape != (b, 3, 3):
            raise ValueError(f"camera must have shape ({b}, 3, 3) or (3, 3), got {tuple(camera.shape)}")
        if not bool(torch.isfinite(m).all()):
            raise ValueError("camera holds NaN or infinite entries")
        if inverse:
            m = torch.linalg.inv(m)
    else:
        cam = cam.expand(b, 3) if cam.dim() == 1 else cam
        if cam.shape != (b, 3):
            raise ValueError(f"camera must have shape ({b}, 3), (3,), ({b}, 3, 3) or (3, 3), got "
                             f"{tuple(camera.shape)}")
        if inverse:
            cam = inverse_params(cam)
        m = rigid_to_matrix(cam[:, [1, 2, 0]], h, w)  # maps source (input) pixels to output pixels
    x = frames.float() if not frames.is_floating_point() else frames
    out = warp_perspective(x, m.to(x.dtype), (h, w), mode=mode, padding_mode=padding_mode, align_corners=True)
    if frames.dtype == torch.uint8:
        return out.round().clamp(0, 255).to(torch.uint8)
    return out.to(frames.dtype)


# ----------------------------------------------------------------------------- time alignment

def align_indices(ref_frame: torch.Tensor, cur_frame: torch.Tensor, offset: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Row pairs ``(i_ref, i_cur)`` with ``cur_frame[i_cur] == ref_frame[i_ref] + offset``, in current order."""
    rf = ref_frame.to(torch.int64).cpu()
    cf = cur_frame.to(torch.int64).cpu()
    order = torch.argsort(rf)
    rs = rf[order]
    want = cf - int(offset)
    pos = torch.searchsorted(rs, want).clamp(max=max(len(rs) - 1, 0))
    hit = (rs[pos] == want) if len(rs) else torch.zeros_like(want, dtype=torch.bool)
    i_cur = torch.nonzero(hit).flatten()
    return order[pos[i_cur]], i_cur


@dataclass
class OffsetEstimate:
    """The frame offset between two runs (current frame = reference frame + offset).

    Attributes:
        offset: the chosen offset.
        ambiguous: True when the motion does not pin the offset down (lags as
            good as the chosen one elsewhere, or a wide flat minimum):
            ``offset`` is then the good lag nearest 0; ``reason`` says why.
        lags, costs: the lags tried and their cost (px^2, see :mod:`~e2h_torch.alignment`).
        runner_up: the best other local minima ``(lag, cost)``, best first.
        tolerance: the costs' noise (px^2): lags within it of the best count as equally good.
        reason: why the offset is ambiguous ("" when it is not).
    """

    offset: int
    ambiguous: bool
    lags: np.ndarray
    costs: np.ndarray
    runner_up: Tuple[Tuple[int, float], ...] = ()
    tolerance: float = 0.0
    reason: str = ""


def _dense_points(track: Track) -> Tuple[int, np.ndarray]:
    """(first frame, (F, 2, 2) red and blue centres per frame, NaN where not both found)."""
    f = track.frame.cpu().numpy().astype(np.int64)
    f0 = int(f.min())
    out = np.full((int(f.max()) - f0 + 1, 2, 2), np.nan)
    red, blue = track.red.double().numpy(), track.blue.double().numpy()
    both = track.found.all(1).cpu().numpy() & np.isfinite(red).all(1) & np.isfinite(blue).all(1)
    both &= ~track.corrupt_mask().cpu().numpy()  # damaged frames take no part in the alignment
    rows = f[both] - f0
    out[rows, 0] = red[both]
    out[rows, 1] = blue[both]
    return f0, out


def estimate_offset(reference: Track, current: Track, *, max_lag: Optional[int] = None,
                    min_overlap: float = 0.5, model: str = "rigid", blocks: int = 4,
                    margin: float = 4.0) -> OffsetEstimate:
    """Estimate the frame offset of the current run against the reference run.

    Each lag's cost is the residual of camera models (``model``: rigid for
    the paper's correction; ``auto`` for any larger one, the largest each
    stretch supports) fitted to up to
    ``blocks`` stretches of the overlap (:func:`~e2h_torch.alignment.lag_costs`);
    the choice prefers the lag nearest 0 among those within ``margin`` noise
    units of the best (:func:`~e2h_torch.alignment.choose_lag`).

    A target that turns at a constant rate about a fixed point (the
    ``rotation`` program) cannot be aligned this way: a time shift of such a
    motion *is* a rigid transform. Such cases, a target at rest and several
    cycles of a repeating program come back ``ambiguous`` with the good lag
    nearest 0; pass the offset explicitly.

    Args:
        max_lag: largest |offset| tried (default: half the shorter run).
        min_overlap: fewest overlapping frames, as a fraction of the shorter run.

    Raises:
        ValueError: no lag leaves enough overlap with the target found.
    """
    check_number(min_overlap, "min_overlap", minimum=0.0, strict=True)
    check_choice(model, "model", CAMERA_MODELS)
    check_number(blocks, "blocks", minimum=1, integer=True)
    check_number(margin, "margin", minimum=0.0)
    r0, R = _dense_points(reference)
    c0, C = _dense_points(current)
    n = min(len(R), len(C))
    if max_lag is None:
        max_lag = max(n // 2, 0)
    check_number(max_lag, "max_lag", minimum=0, integer=True)
    ok_r = np.isfinite(R).all((1, 2))
    ok_c = np.isfinite(C).all((1, 2))
    if not ok_r.any() or not ok_c.any():
        raise ValueError("cannot align the runs in time: the target is never found (both disks) in "
                         f"{'the reference' if not ok_r.any() else 'the current run'}")
    need = max(2, int(math.ceil(min_overlap * n)))
    # A larger explicit model becomes auto: a stretch that cannot support it gets the largest one it supports.
    cost_model = "rigid" if model == "rigid" else "auto"
    lags, costs, terms = lag_costs(R, C, r0, c0, range(-max_lag, max_lag + 1), need, model=cost_model,
                                   blocks=blocks)
    if not lags:
        raise ValueError(
            f"reference (frames {int(reference.frame.min())}..{int(reference.frame.max())}) and current run "
            f"(frames {int(current.frame.min())}..{int(current.frame.max())}) do not overlap by at least {need} "
            f"frames with the target found at any offset within +-{max_lag}; pass the offset explicitly")
    lag, ambiguous, tol, runner, reason = choose_lag(lags, costs, terms, margin=margin)
    return OffsetEstimate(lag, ambiguous, np.asarray(lags), np.asarray(costs), tuple(runner), tol, reason)


# ----------------------------------------------------------------------------- camera estimate per mode

def _masked_median(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-column median of rows where mask is True (lower median)."""
    return x[mask].median(dim=0).values


def estimate_camera(raw: torch.Tensor, valid: torch.Tensor, mode: str,
                    changes: Sequence[CameraChange] = ()) -> Tuple[torch.Tensor, torch.Tensor]:
    """The transform to apply per frame, from the per-frame measurements.

    Args:
        raw: (N, 3) per-frame transforms; valid: (N,) bool.
        mode: one of :data:`MODES`.
        changes: detected changes (their ``index`` splits the segments).

    Returns:
        ``(camera (N, 3), segment (N,) int64)``.
    """
    check_choice(mode, "mode", MODES)
    n = raw.shape[0]
    if not bool(valid.any()):
        raise ValueError("the camera transform cannot be measured: no frame has both disks in both runs")
    if mode == "first-frame":
        first = int(torch.nonzero(valid)[0])
        return raw[first].expand(n, 3).clone(), torch.zeros(n, dtype=torch.int64)
    seg = segment_index(n, changes).to(raw.device)
    nseg = int(seg.max()) + 1 if n else 1
    est = []
    for s in range(nseg):
        m = (seg == s) & valid
        est.append(_masked_median(raw, m) if bool(m.any()) else None)
    # Segments without a measurement borrow the nearest earlier (else later) one.
    for s in range(nseg):
        if est[s] is None:
            near = [k for k in range(nseg) if est[k] is not None]
            k = max([k for k in near if k < s], default=min(near))
            est[s] = est[k]
    cam = torch.stack(est)[seg]
    if mode == "per-frame":
        cam = torch.where(valid[:, None], raw, cam)
    return cam, seg


# ----------------------------------------------------------------------------- the module

@dataclass
class PoseResult:
    """Everything :class:`ReferencePose` computes for one current run (CPU tensors).

    Rows are the current run's frames that have a reference frame (the
    overlap), in current order.

    Attributes:
        offset: current frame = reference frame + offset (None: single-frame reference).
        offset_ambiguous: the offset was estimated but the motion did not pin it down.
        ref_index, cur_index: (N,) rows of the reference and current tracks.
        frame, time_s: (N,) current frame numbers and times.
        raw, raw_valid: (N, 3) per-frame measured camera transforms and (N,) bool.
        camera: (N, 3) the transform applied (per mode); segment: (N,) int64.
        changes: detected sudden camera changes (``index`` into the N rows).
        errors_before, errors_after: (N, 5) reference - current (px, deg),
            columns :data:`ERROR_NAMES`, NaN where not available.
        corrected: the whole current track, corrected (frames outside the
            overlap take the nearest overlapping frame's transform).
        camera_all: (T_current, 3) the transform applied to every current frame.
        mode, angle, position, image_size (H, W), calibration, note.
        camera_model: ``rigid`` or the per-segment model choice (``auto`` ...).
        camera_se: (N, 3) standard errors of ``camera`` (deg, px, px).
        h: (N, 3, 3) the applied reference -> current map of each row, px.
        segment_cameras: the per-segment models (:class:`~e2h_torch.segment_models.SegmentCameras`).
        dropped_changes: changes of the rigid series that one model over both sides explains.
        offset_estimate: the time alignment's details (None when the offset was given).
    """

    offset: Optional[int]
    offset_ambiguous: bool
    ref_index: torch.Tensor
    cur_index: torch.Tensor
    frame: torch.Tensor
    time_s: torch.Tensor
    raw: torch.Tensor
    raw_valid: torch.Tensor
    camera: torch.Tensor
    segment: torch.Tensor
    changes: List[CameraChange]
    errors_before: torch.Tensor
    errors_after: torch.Tensor
    corrected: Track
    camera_all: torch.Tensor
    mode: str
    angle: bool
    position: bool
    image_size: Tuple[int, int]
    calibration: Calibration
    reference: Optional[Track] = None
    current: Optional[Track] = None
    note: str = ""
    camera_model: str = "rigid"
    camera_se: Optional[torch.Tensor] = None
    h: Optional[torch.Tensor] = None
    segment_cameras: Optional[SegmentCameras] = None
    dropped_changes: Tuple[str, ...] = ()
    offset_estimate: Optional["OffsetEstimate"] = None

    def mean_errors(self, after: bool = True, absolute: bool = False) -> Dict[str, float]:
        """Mean error per column (px, deg) over the frames where it exists."""
        e = self.errors_after if after else self.errors_before
        out = {}
        for j, k in enumerate(ERROR_NAMES):
            v = e[:, j][torch.isfinite(e[:, j])]
            v = v.abs() if absolute else v
            out[k] = float(v.mean()) if v.numel() else math.nan
        return out


class ReferencePose(nn.Module):
    """Compare current runs with a reference run (or a reference pose) and undo camera changes.

    The reference track's centres are buffers: ``.to(device)`` moves the
    per-frame work (errors, rigid fits, corrections) to that device; results
    come back to the CPU. Computation is in ``dtype`` (float64 by default).

    Args:
        reference: a :class:`~e2h_torch.track.Track` of the reference run;
            one row = a single reference pose compared with every frame.
        image_size: (H, W) of the video, for the rotation centre c.
        mode: one of :data:`MODES`.
        angle, position: which parts of the correction to apply.
        offset: current frame = reference frame + offset; None: estimated
            (:func:`estimate_offset`).
        max_lag, min_overlap: the offset search (see :func:`estimate_offset`).
        window, n_sigma, min_step_px, min_step_deg, min_segment: change
            detection (see :func:`~e2h_torch.changes.detect_changes`).
        camera_model: the camera model of each segment in ``segments`` mode:
            ``rigid`` (the paper's: the median of the per-frame rigid fits),
            or ``auto``, ``similarity``, ``affine``, ``homography``: one model
            per segment from all its correspondences, chained across the
            changes (:mod:`~e2h_torch.segment_models`). The other modes are
            rigid (``auto`` is then ``rigid``).
        chain: with a non-rigid ``camera_model``, set each later segment's
            level at its change (False: from the segment's own fit alone).
        focal_px: the camera's focal length in px, for the camera-turn steps
            of a homography (None: estimated from the data).
    """

    def __init__(self, reference: Track, image_size: Tuple[int, int] = (720, 1280), *, mode: str = "segments",
                 angle: bool = True, position: bool = True, offset: Optional[int] = None,
                 max_lag: Optional[int] = None, min_overlap: float = 0.5, window: int = 10, n_sigma: float = 5.0,
                 min_step_px: float = 0.5, min_step_deg: float = 0.05, min_segment: int = 3,
                 camera_model: str = "rigid", chain: bool = True, focal_px: Optional[float] = None,
                 dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        if not isinstance(reference, Track):
            raise TypeError(f"reference must be a Track, got {type(reference).__name__}")
        if len(reference) == 0:
            raise ValueError("reference track has no frames")
        if not bool(reference.found.all(1).any()):
            raise ValueError(f"the target is never found (both disks) in the reference {reference.source or 'track'}")
        h, w = (int(v) for v in image_size)
        self.image_size = (h, w)
        image_center(h, w)
        self.mode = check_choice(mode, "mode", MODES)
        self.angle, self.position = bool(angle), bool(position)
        self.camera_model = check_choice(camera_model, "camera_model", CAMERA_MODELS)
        if self.mode != "segments" and self.camera_model not in ("rigid", "auto"):
            raise ValueError(f"camera_model {camera_model!r} needs mode 'segments' (mode {mode!r} is rigid)")
        if self.mode != "segments":
            self.camera_model = "rigid"
        self.chain = bool(chain)
        if focal_px is not None:
            check_number(focal_px, "focal_px", minimum=0.0, strict=True)
        self.focal_px = focal_px
        if offset is not None:
            check_number(offset, "offset", integer=True)
        self.offset = offset
        self.max_lag, self.min_overlap = max_lag, min_overlap
        check_number(min_step_px, "min_step_px", minimum=0.0)
        check_number(min_step_deg, "min_step_deg", minimum=0.0)
        self.detector = dict(window=window, n_sigma=n_sigma, min_step=(min_step_deg, min_step_px, min_step_px),
                             min_segment=min_segment)
        self.reference = reference
        self.dtype = dtype
        self.register_buffer("ref_red", reference.red.to(dtype), persistent=False)
        self.register_buffer("ref_blue", reference.blue.to(dtype), persistent=False)

    @classmethod
    def from_config(cls, reference: Track, config: Mapping[str, Any], image_size: Optional[Tuple[int, int]] = None,
                    **overrides: Any) -> "ReferencePose":
        """Build from a config dict's ``pose`` section (:func:`~e2h_torch.config.load_config`)."""
        p = config["pose"]
        ch = p["changes"]
        kw: Dict[str, Any] = dict(mode=p["mode"], angle=p["angle"], position=p["position"], offset=p["offset"],
                                  max_lag=p["max_lag"], min_overlap=p["min_overlap"], window=ch["window"],
                                  n_sigma=ch["n_sigma"], min_step_px=ch["min_step_px"],
                                  min_step_deg=ch["min_step_deg"], min_segment=ch["min_segment"],
                                  camera_model=p["camera_model"], focal_px=p["focal_px"])
        kw.update(overrides)
        size = image_size if image_size is not None else (p["height"], p["width"])
        return cls(reference, size, **kw)

    @property
    def center(self) -> torch.Tensor:
        h, w = self.image_size
        return image_center(h, w, dtype=self.dtype, device=self.ref_red.device)

    def forward(self, current: Track, offset: Optional[int] = None) -> PoseResult:
        """Errors, camera transforms, changes and the corrected track of ``current``."""
        if not isinstance(current, Track):
            raise TypeError(f"current must be a Track, got {type(current).__name__}")
        if len(current) == 0:
            raise ValueError("current track has no frames")
        ref = self.reference
        dev, dt = self.ref_red.device, self.dtype
        offset = self.offset if offset is None else offset
        ambiguous = False
        offset_est: Optional[OffsetEstimate] = None
        if len(ref) == 1:
            off = None
            i_cur = torch.arange(len(current))
            i_ref = torch.zeros(len(current), dtype=torch.int64)
            note = f"single reference pose (frame {int(ref.frame[0])}) compared with all {len(current)} frames"
        else:
            if offset is None:
                est = estimate_offset(ref, current, max_lag=self.max_lag, min_overlap=self.min_overlap,
                                      model=self.camera_model)
                off, ambiguous, offset_est = est.offset, est.ambiguous, est
            else:
                off = int(offset)
            i_ref, i_cur = align_indices(ref.frame, current.frame, off)
            need = max(2, int(math.ceil(self.min_overlap * min(len(ref), len(current)))))
            if i_cur.numel() < need:
                raise ValueError(
                    f"reference (frames {int(ref.frame.min())}..{int(ref.frame.max())}) and current run "
                    f"(frames {int(current.frame.min())}..{int(current.frame.max())}) do not overlap at offset "
                    f"{off}: {i_cur.numel()} frame(s) in common, at least {need} needed (pose.min_overlap "
                    f"{self.min_overlap:g} of the shorter run); check the offset")
            note = (f"compared over {i_cur.numel()} overlapping frames (current frames {int(current.frame[i_cur].min())}"
                    f"..{int(current.frame[i_cur].max())}, reference frames {int(ref.frame[i_ref].min())}.."
                    f"{int(ref.frame[i_ref].max())}, offset {off}{'; AMBIGUOUS: ' + offset_est.reason if ambiguous and offset_est else ''})")
        rr, rb = self.ref_red[i_ref.to(dev)], self.ref_blue[i_ref.to(dev)]
        cr, cb = current.red.to(dev, dt)[i_cur.to(dev)], current.blue.to(dev, dt)[i_cur.to(dev)]
        c = self.center
        damaged = (current.corrupt_mask()[i_cur] | ref.corrupt_mask()[i_ref]).to(dev)
        raw, valid = rigid_from_pairs(rr, rb, cr, cb, c, mask=~damaged)
        if not bool(valid.any()):
            raise ValueError("the target is never found with both disks in both runs over the overlapping frames")
        frames = current.frame[i_cur]
        times = current.time_s[i_cur]
        changes = detect_changes(raw, valid, frame=frames, time_s=times, mm_per_px=current.calibration.mm_per_px,
                                 **self.detector)
        dropped: Tuple[str, ...] = ()
        cams: Optional[SegmentCameras] = None
        if self.camera_model == "rigid":
            cam, seg = estimate_camera(raw, valid, self.mode, changes)
            cam_se = _rigid_se(raw, valid, seg, self.mode)
            h_rows = rigid_to_matrix(cam[:, [1, 2, 0]].to(torch.float64).cpu(), *self.image_size)
            ar, ab = correct_points(cr, cb, cam, c, angle=self.angle, position=self.position)
        else:
            changes, dropped, cams, seg, cam, cam_se = self._segment_models(rr, rb, cr, cb, valid, changes, frames,
                                                                            times, current.calibration.mm_per_px)
            h_rows = cams.h[seg]
            ar, ab = self._correct(cr, cb, cam, h_rows)
        eb, vb = pose_errors(rr, rb, cr, cb)
        ea, va = pose_errors(rr, rb, ar, ab)
        nan = torch.tensor(math.nan, dtype=dt, device=dev)
        eb, ea = torch.where(vb, eb, nan), torch.where(va, ea, nan)
        eb, ea = (torch.where(damaged[:, None], nan, e) for e in (eb, ea))  # no damaged frame in the statistics
        # The whole current run: nearest overlapping frame's transform outside the overlap.
        t_all = len(current)
        pos = torch.searchsorted(i_cur.contiguous(), torch.arange(t_all)).clamp(max=len(i_cur) - 1)
        prev = (pos - 1).clamp(min=0)
        d_here = (i_cur[pos] - torch.arange(t_all)).abs()
        d_prev = (i_cur[prev] - torch.arange(t_all)).abs()
        near = torch.where(d_prev < d_here, prev, pos)
        cam_all = cam[near.to(dev)]
        if self.camera_model == "rigid":
            fr_all, fb_all = correct_points(current.red.to(dev, dt), current.blue.to(dev, dt), cam_all, c,
                                            angle=self.angle, position=self.position)
        else:
            fr_all, fb_all = self._correct(current.red.to(dev, dt), current.blue.to(dev, dt), cam_all, h_rows[near])
        cpu = lambda t: t.detach().to("cpu", torch.float64)  # noqa: E731
        fr_all, fb_all = cpu(fr_all), cpu(fb_all)
        found = current.found.clone()
        corrected = replace(current, red=fr_all, blue=fb_all,
                            theta_deg=torch.where(found.all(1), target_angle_deg(fr_all, fb_all), torch.tensor(math.nan,
                                                  dtype=torch.float64)),
                            found=found, source=f"{current.source} (corrected, {self.mode})")
        raw_out = torch.where(valid[:, None], raw, nan)
        return PoseResult(
            offset=off, offset_ambiguous=ambiguous, ref_index=i_ref, cur_index=i_cur, frame=frames, time_s=times,
            raw=cpu(raw_out), raw_valid=valid.cpu(), camera=cpu(cam), segment=seg.cpu(), changes=changes,
            errors_before=cpu(eb), errors_after=cpu(ea), corrected=corrected, camera_all=cpu(cam_all),
            mode=self.mode, angle=self.angle, position=self.position, image_size=self.image_size,
            calibration=current.calibration, reference=ref, current=current, note=note,
            camera_model=self.camera_model, camera_se=cpu(cam_se), h=h_rows.detach().to("cpu", torch.float64),
            segment_cameras=cams, dropped_changes=tuple(dropped), offset_estimate=offset_est)

    # ------------------------------------------------------------------------- per-segment camera models

    def _segment_models(self, rr: torch.Tensor, rb: torch.Tensor, cr: torch.Tensor, cb: torch.Tensor,
                        valid: torch.Tensor, changes: List[CameraChange], frames: torch.Tensor, times: torch.Tensor,
                        mm_per_px: float):
        """Confirmed changes, dropped ones, the segment models and each row's local rigid camera and SE."""
        kept, dropped = confirm_changes(rr, rb, cr, cb, valid, changes, self.image_size, model=self.camera_model,
                                        n_sigma=float(self.detector["n_sigma"]), min_step=self.detector["min_step"])
        seg = segment_index(rr.shape[0], kept)
        cams = fit_segment_cameras(rr, rb, cr, cb, valid, seg, frames, self.image_size, model=self.camera_model,
                                   chain=self.chain, focal_px=self.focal_px,
                                   min_rows=int(self.detector["min_segment"]))
        ok_ref = torch.isfinite(rr).all(-1).cpu() & torch.isfinite(rb).all(-1).cpu()
        cam, cam_se = frame_rigid(cams, seg, rr, rb, ok_ref, self.image_size)
        dev = rr.device
        return kept, dropped, cams, seg, cam.to(dev, self.dtype), cam_se.to(dev, self.dtype)

    def _correct(self, red: torch.Tensor, blue: torch.Tensor, cam: torch.Tensor, h: torch.Tensor
                 ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Both parts: the inverse of each row's model; one part: its local rigid equivalent (``cam``)."""
        if self.angle and self.position:
            r, b = correct_with_models(red.cpu(), blue.cpu(), h.cpu())
            return r.to(red.device, red.dtype), b.to(blue.device, blue.dtype)
        return correct_points(red, blue, cam, self.center, angle=self.angle, position=self.position)


def _rigid_se(raw: torch.Tensor, valid: torch.Tensor, segment: torch.Tensor, mode: str) -> torch.Tensor:
    """Standard errors (N, 3) of the rigid camera per row: a median's per segment, the noise per frame."""
    out = torch.full_like(raw, math.nan)
    seg = segment.to(raw.device)
    for s in range(int(seg.max()) + 1 if seg.numel() else 0):
        m = (seg == s) & valid
        n = int(m.sum())
        if n == 0:
            continue
        sig = torch.as_tensor(robust_noise(raw[m], None), dtype=raw.dtype, device=raw.device)
        k = 1.0 if mode != "segments" else 1.2533 / math.sqrt(n)
        out[seg == s] = sig * k
    return out
