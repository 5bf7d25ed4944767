"""2-D rigid camera transforms about the image centre: apply, invert, compose, fit.

A camera transform is a tensor ``(..., 3)`` of ``(dtheta_deg, dx_px, dy_px)``:
a point seen at ``p_ref`` by the reference camera is seen at
``p_current = R(dtheta) (p_ref - c) + c + (dx, dy)`` by the current one, with
``c = ((W - 1) / 2, (H - 1) / 2)`` (:func:`image_center`). Corrections apply
the inverse. x = column, y = row, pixels; angles in degrees, positive from
+x towards +y (clockwise on screen, y points down).

Every function is batched over leading dimensions, runs on any device and is
differentiable (invalid inputs are masked before any arithmetic).
"""
from __future__ import annotations

from typing import Optional, Tuple, Union

import torch

from ._checks import check_number, check_tensor

__all__ = ["image_center", "wrap_deg", "rotate_about", "apply_rigid", "invert_rigid", "compose_rigid",
           "inverse_params", "rigid_from_pairs"]


def image_center(height: int, width: int, *, dtype: torch.dtype = torch.float64,
                 device: Union[str, torch.device, None] = None) -> torch.Tensor:
    """``c = ((W - 1) / 2, (H - 1) / 2)`` as a (2,) tensor."""
    check_number(height, "height", minimum=0, strict=True, integer=True)
    check_number(width, "width", minimum=0, strict=True, integer=True)
    return torch.tensor([(width - 1) / 2.0, (height - 1) / 2.0], dtype=dtype, device=device)


def wrap_deg(angle: torch.Tensor) -> torch.Tensor:
    """Angles wrapped into [-180, 180) degrees."""
    return torch.remainder(angle + 180.0, 360.0) - 180.0


def _rot(points: torch.Tensor, theta_rad: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 2) points by (...) angles (broadcast over the point's leading dims)."""
    cos, sin = torch.cos(theta_rad)[..., None], torch.sin(theta_rad)[..., None]
    x, y = points[..., :1], points[..., 1:]
    return torch.cat([cos * x - sin * y, sin * x + cos * y], dim=-1)


def _bcast(camera: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """View a (T, 3) camera so that it broadcasts against (T, ..., 2) points."""
    return camera.reshape(camera.shape[:-1] + (1,) * (points.dim() - camera.dim()) + (3,))


def rotate_about(points: torch.Tensor, pivot: torch.Tensor, angle_deg: torch.Tensor) -> torch.Tensor:
    """``R(angle) (p - pivot) + pivot``.

    Args:
        points: (..., 2) positions (x, y), px.
        pivot: (..., 2) (or broadcastable) centres of rotation, px.
        angle_deg: (...) angles, degrees.
    """
    return _rot(points - pivot, torch.deg2rad(angle_deg)) + pivot


def apply_rigid(points: torch.Tensor, camera: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """Reference-camera points to current-camera points: ``R(dtheta)(p - c) + c + d``.

    Args:
        points: (T, ..., 2) positions (x, y), px.
        camera: (T, 3) or (3,) transforms (dtheta_deg, dx_px, dy_px).
        center: (2,) rotation centre c.
    """
    cam = _bcast(camera, points)
    return _rot(points - center, torch.deg2rad(cam[..., 0])) + center + cam[..., 1:]


def invert_rigid(points: torch.Tensor, camera: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """Current-camera points back to the reference camera: ``R(-dtheta)(p - c - d) + c``."""
    cam = _bcast(camera, points)
    return _rot(points - center - cam[..., 1:], -torch.deg2rad(cam[..., 0])) + center


def compose_rigid(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Parameters of ``T_a o T_b`` (first b, then a), both about the same centre."""
    th = a[..., 0] + b[..., 0]
    d = _rot(b[..., 1:], torch.deg2rad(a[..., 0])) + a[..., 1:]
    return torch.cat([th[..., None], d], dim=-1)


def inverse_params(camera: torch.Tensor) -> torch.Tensor:
    """Parameters of ``T^-1`` about the same centre: (-dtheta, -R(-dtheta) d)."""
    th = -camera[..., 0]
    d = -_rot(camera[..., 1:], torch.deg2rad(th))
    return torch.cat([th[..., None], d], dim=-1)


def rigid_from_pairs(
    ref_red: torch.Tensor,
    ref_blue: torch.Tensor,
    cur_red: torch.Tensor,
    cur_blue: torch.Tensor,
    center: torch.Tensor,
    mask: Optional[torch.Tensor] = None,
    weight: Optional[torch.Tensor] = None,
    eps: float = 1e-6,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """The rigid transform mapping each reference pair of centres onto the current pair.

    Closed form, batched: ``dtheta = atan2(v_ref x v_cur, v_ref . v_cur)`` with
    ``v = red - blue``, and the translation that maps the (weighted) midpoint:
    ``d = m_cur - c - R(dtheta)(m_ref - c)``. For two points this is the
    least-squares rigid fit for any positive weights.

    Frames where an input is not finite, ``mask`` is False, a red-blue
    distance is below ``eps`` or the weights sum to zero are invalid: their
    output is 0 and ``valid`` False. Inputs are replaced by safe values
    *before* any arithmetic, so neither NaN values nor NaN gradients leak.

    Args:
        ref_red, ref_blue, cur_red, cur_blue: (..., 2) centres, px.
        center: (2,) rotation centre c (:func:`image_center`).
        mask: (...) bool, frames to use.
        weight: (..., 2) non-negative weights of (red, blue) for the midpoint.

    Returns:
        ``(camera, valid)``: (..., 3) (dtheta_deg, dx_px, dy_px) and (...) bool.
    """
    for name, t in (("ref_red", ref_red), ("ref_blue", ref_blue), ("cur_red", cur_red), ("cur_blue", cur_blue)):
        check_tensor(t, name)
        if t.shape[-1:] != (2,):
            raise ValueError(f"{name} must have shape (..., 2), got {tuple(t.shape)}")
    # (torch.broadcast_shapes imports sympy on its first call: most of a second of start-up)
    parts = torch.broadcast_tensors(ref_red, ref_blue, cur_red, cur_blue)
    shape = parts[0].shape
    pts = torch.stack(parts, dim=-2)  # (..., 4, 2)
    valid = torch.isfinite(pts).all(dim=-1).all(dim=-1)
    if mask is not None:
        valid = valid & mask.to(torch.bool)
    safe = torch.tensor([[1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0]], dtype=pts.dtype, device=pts.device)
    pts = torch.where(valid[..., None, None], pts, safe)
    v_ref, v_cur = pts[..., 0, :] - pts[..., 1, :], pts[..., 2, :] - pts[..., 3, :]
    long_enough = ((v_ref * v_ref).sum(-1) > eps * eps) & ((v_cur * v_cur).sum(-1) > eps * eps)
    if weight is not None:
        w = weight.to(pts.dtype).expand(shape)
        valid = valid & torch.isfinite(w).all(-1) & (w >= 0).all(-1) & (w.sum(-1) > 0)
        w = torch.where(valid[..., None], w, torch.ones_like(w))
    else:
        w = torch.ones(shape, dtype=pts.dtype, device=pts.device)
    valid = valid & long_enough
    unit = torch.tensor([1.0, 0.0], dtype=pts.dtype, device=pts.device)
    v_ref = torch.where(valid[..., None], v_ref, unit)
    v_cur = torch.where(valid[..., None], v_cur, unit)
    cross = v_ref[..., 0] * v_cur[..., 1] - v_ref[..., 1] * v_cur[..., 0]
    dot = (v_ref * v_cur).sum(-1)
    ang = torch.atan2(cross, dot)
    wr, wb = w[..., :1], w[..., 1:]
    m_ref = (wr * pts[..., 0, :] + wb * pts[..., 1, :]) / (wr + wb)
    m_cur = (wr * pts[..., 2, :] + wb * pts[..., 3, :]) / (wr + wb)
    d = m_cur - center - _rot(m_ref - center, ang)
    cam = torch.cat([torch.rad2deg(ang)[..., None], d], dim=-1)
    return torch.where(valid[..., None], cam, torch.zeros_like(cam)), valid
