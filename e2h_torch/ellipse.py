"""Batched direct least-squares ellipse fit on 2-D edge points.

The fit is Fitzgibbon, Pilu & Fisher's direct ellipse fit (1999) in the
numerically stable form of Halir & Flusser (1998), weighted and masked, for a
batch of point sets at once, followed by optional Gauss-Newton rounds on the
Sampson distance (a first-order geometric distance), optionally Tukey-weighted.

Conic: ``A x^2 + B x y + C y^2 + D x + E y + F = 0`` in pixel coordinates
(x = column, y = row), coefficients ``(A, B, C, D, E, F)`` of unit norm with
``A + C > 0``. Geometric parameters ``(cx, cy, a, b, angle_deg)``: the centre
in px, the semi-axes in px with ``a >= b``, and the angle of the major axis
from +x towards +y (image axes, y down: clockwise on screen) in degrees, in
(-90, 90]. A circle is the case ``a == b`` (its angle is reported as 0).

Steps of :func:`fit_ellipse`:

1. Points are centred on their weighted centroid and scaled to unit RMS
   distance / sqrt(2) (Hartley-style normalisation); all maths runs in
   float64 (float32 on devices without float64) and results come back in the
   input's dtype.
2. Halir-Flusser: with ``D1 = [x^2, xy, y^2]`` and ``D2 = [x, y, 1]`` the
   linear part is eliminated, ``M = S1 - S2 S3^-1 S2^T``, and the quadratic
   part solves ``M a1 = lambda C1 a1`` with the ellipse constraint
   ``4AC - B^2 = 1``. The generalised problem is made symmetric through the
   Cholesky factor of ``M`` (``L^-1 C1 L^-T``, ``eigh``); its only positive
   eigenvalue is the ellipse (Sylvester's law of inertia), so the choice is
   a fixed index, batched, and differentiable.
3. ``refine_iters`` Gauss-Newton rounds minimise the weighted squared
   Sampson distances over the six coefficients (the scale gauge fixed by
   penalising steps along the coefficient vector); a step is kept only where
   it lowers the cost. ``robust_px`` adds a Tukey biweight of that width.
4. Validity (``valid``): enough points, a finite solution, a real ellipse
   (``4AC - B^2 > 0`` and ``F`` of the right sign), the axis ratio ``b / a``
   at least ``min_axis_ratio``, the weighted RMS Sampson distance at most
   ``max_rms_px``, and, when given, the centre's standard error at most
   ``max_centre_se_px``. Invalid rows keep finite numbers (never NaN) and
   must not be used.

Measured precision on rendered tilted disks: see ``docs/camera_models.md``
(``tools/accuracy_ellipse.py``).
"""
from __future__ import annotations

import math
from typing import NamedTuple, Optional, Tuple

import torch
from torch import nn

from ._checks import check_number, check_point_weights, check_same_device, check_tensor

__all__ = [
    "EllipseFit",
    "EllipseFitter",
    "conic_to_params",
    "ellipse_points",
    "fit_ellipse",
    "params_to_conic",
    "sampson_distance",
]

_FIT_DTYPES = (torch.float32, torch.float64)
# 4AC - B^2 relative to A^2 + B^2 / 2 + C^2 (4 q^2 / (1 + q^4) for an ellipse of axis ratio q; invariant to
# scale and translation) below which the conic is taken for a parabola / line pair.
_MIN_DISCRIMINANT = 1e-9


class EllipseFit(NamedTuple):
    """Result of :func:`fit_ellipse` for a batch of B point sets of N points.

    Attributes:
        params: (B, 5) ``(cx, cy, a, b, angle_deg)``: centre px, semi-axes px
            (``a >= b``), major-axis angle in degrees from +x towards +y, in
            (-90, 90].
        conic: (B, 6) ``(A, B, C, D, E, F)`` in pixel coordinates, unit norm,
            ``A + C > 0``.
        valid: (B,) bool; False rows hold finite placeholder numbers.
        rms_px: (B,) weighted RMS Sampson distance of the used points, px.
        residuals: (B, N) signed Sampson distance of every point, px
            (0 where masked out or non-finite); negative inside the ellipse.
        centre_se_px: (B, 2) standard errors of ``cx``, ``cy`` from the
            residual scatter (first-order propagation), px.
        n_points: (B,) number of points used (mask True, finite, weight > 0).
    """

    params: torch.Tensor
    conic: torch.Tensor
    valid: torch.Tensor
    rms_px: torch.Tensor
    residuals: torch.Tensor
    centre_se_px: torch.Tensor
    n_points: torch.Tensor


def _work_dtype(device: torch.device) -> torch.dtype:
    return torch.float32 if device.type == "mps" else torch.float64


def _check_points(points: object, weights: object, mask: object) -> Tuple[torch.Tensor, torch.Tensor]:
    """Validate ``points`` (B, N, 2) and the optional ``weights`` / ``mask`` (B, N); return (weights, usable)."""
    points = check_tensor(points, "points")
    if points.dim() != 3 or points.shape[-1] != 2:
        raise ValueError(f"points must have shape (B, N, 2), got {tuple(points.shape)}")
    if points.dtype not in _FIT_DTYPES:
        raise TypeError(f"points must be float32 or float64, got {str(points.dtype).replace('torch.', '')}")
    b, n, _ = points.shape
    weights, mask = check_point_weights(weights, mask, b, n)
    w = torch.ones(b, n, dtype=points.dtype, device=points.device) if weights is None else weights
    check_same_device(points=points, weights=w, mask=mask)
    usable = torch.isfinite(points).all(-1) & torch.isfinite(w) & (w > 0)
    if mask is not None:
        usable = usable & mask
    return w, usable


def _design(u: torch.Tensor) -> torch.Tensor:
    """(B, 6, 3, N): at each point (B, N, 2) the monomials ``z = (x^2, xy, y^2, x, y, 1)`` (index 0 of the third
    axis) and their derivatives ``dz/dx``, ``dz/dy`` (1, 2). A conic's value and gradient at the points are one
    product with its coefficients (:func:`_design_times`); the points stay fixed over a fit, so this is built once
    per fit. Points last: every product over the points is one matrix product per point set."""
    x, y = u[..., 0], u[..., 1]
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    return torch.stack([x * x, 2 * x, zero,
                        x * y, y, x,
                        y * y, zero, 2 * y,
                        x, one, zero,
                        y, zero, one,
                        one, zero, zero], dim=1).view(x.shape[0], 6, 3, x.shape[1])


def _ridge(m: torch.Tensor, rel: float) -> torch.Tensor:
    """``m`` plus ``rel * trace / k`` (and a floor) on its diagonal: keeps Cholesky / solves finite."""
    k = m.shape[-1]
    tr = m.diagonal(dim1=-2, dim2=-1).sum(-1).abs() / k
    eye = torch.eye(k, dtype=m.dtype, device=m.device)
    return m + (rel * tr + torch.finfo(m.dtype).tiny ** 0.5)[..., None, None] * eye


def _halir_flusser(zs: torch.Tensor, w: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Direct ellipse fit on normalised points (their :func:`_design` ``zs``, (B, 6, 3, N)) with weights ``w``
    (B, N) summing to 1.

    Returns the unit-norm conic (B, 6) and a bool ``ok`` (B,) (factorisations succeeded, S3 well conditioned).
    """
    eps = torch.finfo(zs.dtype).eps
    z = zs[:, :, 0, :]  # (B, 6, N)
    s = (z * w[:, None, :]) @ z.transpose(-1, -2)  # (B, 6, 6) weighted scatter
    s1, s2, s3 = s[..., :3, :3], s[..., :3, 3:], s[..., 3:, 3:]
    # S3 = [[xx, xy, x], [xy, yy, y], [x, y, 1]]: singular for collinear points; its conditioning is checked
    ev3 = torch.linalg.eigvalsh(s3.detach())
    ok = ev3[..., 0] > 1e-8 * ev3[..., -1].clamp_min(eps)
    s3r = _ridge(s3, 64 * eps)
    t = -torch.linalg.solve_ex(s3r, s2.transpose(-1, -2))[0]  # (B, 3, 3): a2 = T a1
    m = s1 + s2 @ t
    m = 0.5 * (m + m.transpose(-1, -2))
    l, info = torch.linalg.cholesky_ex(_ridge(m, 1e3 * eps))
    ok = ok & (info == 0)
    eye = torch.eye(3, dtype=zs.dtype, device=zs.device)
    l = torch.where(ok[..., None, None], l, eye)
    c1 = torch.tensor([[0.0, 0.0, 2.0], [0.0, -1.0, 0.0], [2.0, 0.0, 0.0]], dtype=zs.dtype, device=zs.device)
    linv = torch.linalg.solve_triangular(l, eye.expand_as(l), upper=False)
    k = linv @ c1 @ linv.transpose(-1, -2)
    k = 0.5 * (k + k.transpose(-1, -2))
    _, vec = torch.linalg.eigh(k)
    a1 = (linv.transpose(-1, -2) @ vec[..., :, 2:3])[..., 0]  # the one positive eigenvalue: the ellipse
    a2 = (t @ a1[..., None])[..., 0]
    theta = torch.cat([a1, a2], dim=-1)
    return _unit_conic(theta), ok & torch.isfinite(theta).all(-1)


def _unit_conic(theta: torch.Tensor) -> torch.Tensor:
    """Scale a conic (B, 6) to unit norm with ``A + C >= 0``."""
    sign = torch.where(theta[..., 0] + theta[..., 2] < 0, -1.0, 1.0).to(theta.dtype)
    return theta * (sign / theta.norm(dim=-1).clamp_min(torch.finfo(theta.dtype).tiny))[..., None]


def _design_times(zs: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """(B, 3, N): the value and gradient (f, fx, fy) of the conics ``theta`` (B, 6) at the points of design ``zs``
    (B, 6, 3, N, :func:`_design`): one vector-matrix product per point set."""
    b, _, _, n = zs.shape
    return (theta[:, None, :] @ zs.view(b, 6, 3 * n)).view(b, 3, n)


def _sampson_parts(theta: torch.Tensor, zs: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Algebraic value f (B, N) and gradient (gx, gy) (B, N) of the conics (B, 6) at the points of design ``zs``
    (B, 6, 3, N, :func:`_design`)."""
    v = _design_times(zs, theta)
    return v[:, 0], v[:, 1], v[:, 2]


def _sampson(theta: torch.Tensor, zs: torch.Tensor) -> torch.Tensor:
    val, gx, gy = _sampson_parts(theta, zs)
    g2 = (gx * gx + gy * gy).clamp_min(torch.finfo(zs.dtype).tiny ** 0.5)
    return val / torch.sqrt(g2)


def _sampson_jacobian(theta: torch.Tensor, zs: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Sampson distance r (B, N) and its derivative with respect to the conic (B, 6, N: points last, as ``zs``)."""
    v = _design_times(zs, theta)  # (B, 3, N) value, gx, gy
    val, gx, gy = v[:, 0:1], v[:, 1:2], v[:, 2:3]
    g2 = (gx * gx + gy * gy).clamp_min(torch.finfo(zs.dtype).tiny ** 0.5)
    g = torch.sqrt(g2)
    # d(val / g) = dz / g - val / g^3 (gx dzx + gy dzy)
    tangent = gx * zs[:, :, 1, :] + gy * zs[:, :, 2, :]  # (B, 6, N)
    jac = zs[:, :, 0, :] / g - (val / (g2 * g)) * tangent
    return (val / g)[:, 0], jac


def _gauss_newton(theta: torch.Tensor, zs: torch.Tensor, w: torch.Tensor, iters: int,
                  robust: Optional[torch.Tensor]) -> torch.Tensor:
    """Gauss-Newton rounds on the weighted (optionally Tukey-weighted) squared Sampson distances at the points of
    design ``zs`` (:func:`_design`)."""
    def cost(th: torch.Tensor, wt: torch.Tensor) -> torch.Tensor:
        return (wt * _sampson(th, zs).square()).sum(-1)

    for _ in range(iters):
        r, jac = _sampson_jacobian(theta, zs)  # r: the values of _sampson(theta, zs)
        wt = w
        if robust is not None:
            wt = w * (1.0 - (r.detach() / robust).square()).clamp_min(0.0).square()
        cost_now = (wt * r.square()).sum(-1)
        jw = jac * wt[:, None, :]
        h = jw @ jac.transpose(-1, -2)  # (B, 6, 6)
        gvec = (jw @ r[..., None])[..., 0]
        scale = h.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] / 6
        h = _ridge(h + scale * theta[..., :, None] * theta[..., None, :], 64 * torch.finfo(zs.dtype).eps)
        step, info = torch.linalg.solve_ex(h, -gvec[..., None])
        cand = _unit_conic(theta + step[..., 0])
        better = (info == 0) & torch.isfinite(cand).all(-1) & (cost(cand, wt) <= cost_now)
        theta = torch.where(better[..., None], cand, theta)
    return theta


def _centre_and_axes(theta: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Geometric parameters of conics (B, 6): (params (B, 5), discriminant (B,), real (B,) bool)."""
    a, b, c, d, e, f = theta.unbind(-1)
    disc = 4 * a * c - b * b
    tiny = torch.finfo(theta.dtype).tiny ** 0.5
    ok_disc = disc > _MIN_DISCRIMINANT * (a * a + 0.5 * b * b + c * c)
    den = torch.where(ok_disc, disc, torch.ones_like(disc))
    x0 = (b * e - 2 * c * d) / den
    y0 = (b * d - 2 * a * e) / den
    f0 = f + 0.5 * (d * x0 + e * y0)  # the conic's value at its centre
    half_sum = 0.5 * (a + c)
    diff = torch.sqrt((0.5 * (a - c)).square() + (0.5 * b).square() + tiny)
    lam_small = half_sum - diff  # smallest eigenvalue of [[A, B/2], [B/2, C]]: the major axis
    lam_big = half_sum + diff
    real = ok_disc & (f0 < 0) & (lam_small > 0)
    neg_f0 = torch.where(real, -f0, torch.ones_like(f0))
    ax = torch.sqrt(neg_f0 / torch.where(real, lam_small, torch.ones_like(lam_small)))
    bx = torch.sqrt(neg_f0 / torch.where(real, lam_big, torch.ones_like(lam_big)))
    sy, sx = -b, c - a
    round_ = sx * sx + sy * sy <= (1e-12 * theta.norm(dim=-1)) ** 2
    ang = 0.5 * torch.atan2(torch.where(round_, torch.zeros_like(sy), sy), torch.where(round_, torch.ones_like(sx), sx))
    ang = torch.rad2deg(ang)
    ang = torch.where(ang <= -90.0, ang + 180.0, ang)
    return torch.stack([x0, y0, ax, bx, ang], dim=-1), disc, real


def _centre_gradient(theta: torch.Tensor) -> torch.Tensor:
    """(B, 2, 6) derivative of the conic centre with respect to the coefficients."""
    a, b, c, d, e, _ = theta.unbind(-1)
    disc = 4 * a * c - b * b
    den = torch.where(disc.abs() > 0, disc, torch.ones_like(disc))
    x0 = (b * e - 2 * c * d) / den
    y0 = (b * d - 2 * a * e) / den
    z = torch.zeros_like(a)
    dden = torch.stack([4 * c, -2 * b, 4 * a, z, z, z], -1)
    dn1 = torch.stack([z, e, -2 * d, -2 * c, b, z], -1)
    dn2 = torch.stack([-2 * e, d, z, b, -2 * a, z], -1)
    gx = (dn1 - x0[..., None] * dden) / den[..., None]
    gy = (dn2 - y0[..., None] * dden) / den[..., None]
    return torch.stack([gx, gy], dim=-2)


def _denormalise_conic(theta: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Conic of normalised coordinates ``u = (p - mean) / scale`` as a unit-norm conic of ``p``."""
    a, b, c, d, e, f = theta.unbind(-1)
    mx, my, s = mean[..., 0], mean[..., 1], scale
    s2 = s * s
    ap, bp, cp = a / s2, b / s2, c / s2
    dp = (-2 * a * mx - b * my) / s2 + d / s
    ep = (-b * mx - 2 * c * my) / s2 + e / s
    fp = (a * mx * mx + b * mx * my + c * my * my) / s2 - (d * mx + e * my) / s + f
    return _unit_conic(torch.stack([ap, bp, cp, dp, ep, fp], dim=-1))


def _normalise(points: torch.Tensor, w: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centre on the weighted centroid and scale to RMS distance sqrt(2): (u, mean (B, 2), scale (B,))."""
    mean = (w[:, None, :] @ points)[:, 0]
    q = points - mean[:, None, :]
    ms = (w * (q[..., 0].square() + q[..., 1].square())).sum(-1)
    scale = torch.sqrt(0.5 * ms).clamp_min(torch.finfo(points.dtype).eps)
    return q / scale[:, None, None], mean, scale


def _fit_normalised(points: torch.Tensor, w_in: torch.Tensor, usable: torch.Tensor, n_used: torch.Tensor,
                    refine_iters: int, robust_px: Optional[float], min_points: int):
    """The fit of :func:`fit_ellipse` in normalised coordinates (B >= 1, arguments checked): ``(theta (B, 6), the
    points' design (B, 6, 3, N, :func:`_design`), mean (B, 2), scale (B,), normalised weights (B, N), enough (B,),
    ok (B,))``."""
    wd = _work_dtype(points.device)
    n = points.shape[1]
    p = torch.where(usable[..., None], points, torch.zeros_like(points)).to(wd)
    w = torch.where(usable, w_in, torch.zeros_like(w_in)).to(wd)
    wsum = w.sum(-1)
    enough = (n_used >= min_points) & (wsum > 0)
    wn = w / torch.where(enough, wsum, torch.ones_like(wsum))[:, None]
    wn = torch.where(enough[:, None], wn, torch.full_like(wn, 1.0 / max(1, n)))
    u, mean, scale = _normalise(p, wn)
    zs = _design(u)
    theta, ok = _halir_flusser(zs, wn)
    theta = _gauss_newton(theta, zs, wn, refine_iters, None if robust_px is None else float(robust_px) / scale[:, None])
    return theta, zs, mean, scale, wn, enough, ok


def fit_conic(points: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor, *, refine_iters: int = 3,
              robust_px: Optional[float] = None, min_points: int = 6) -> torch.Tensor:
    """The conic (B, 6) of :func:`fit_ellipse` alone, unchecked (B >= 1): its fit without the parameters,
    residuals, standard errors and validity (for a fit that only selects points for the next one).
    ``points`` (B, N, 2) float, ``weights`` (B, N) float, ``mask`` (B, N) bool, as :func:`fit_ellipse`."""
    usable = torch.isfinite(points).all(-1) & torch.isfinite(weights) & (weights > 0) & mask
    theta, _, mean, scale, _, _, _ = _fit_normalised(points, weights, usable, usable.sum(-1), refine_iters,
                                                     robust_px, min_points)
    conic = _denormalise_conic(theta, mean, scale)
    return torch.where(torch.isfinite(conic).all(-1, keepdim=True), conic, torch.zeros_like(conic)).to(points.dtype)


def fit_ellipse(
    points: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    mask: Optional[torch.Tensor] = None,
    *,
    refine_iters: int = 3,
    robust_px: Optional[float] = None,
    min_axis_ratio: float = 0.5,
    max_rms_px: float = 1.0,
    max_centre_se_px: Optional[float] = None,
    min_points: int = 6,
) -> EllipseFit:
    """Fit one ellipse to each of B weighted, masked sets of 2-D points.

    Args:
        points: (B, N, 2) float32 / float64 points ``(x, y)`` in px. Rows
            with NaN or infinity are ignored (as if masked out).
        weights: (B, N) float weights >= 0 (e.g. edge strengths); default 1.
            Points with weight 0 are not used.
        mask: (B, N) bool, True for the points to use; default all.
        refine_iters: Gauss-Newton rounds on the Sampson distance after the
            algebraic fit (0: the algebraic Halir-Flusser fit only).
        robust_px: width of a Tukey biweight on the Sampson distance in the
            refinement rounds, px (None: plain least squares).
        min_axis_ratio: smallest accepted ``b / a`` in (0, 1].
        max_rms_px: largest accepted weighted RMS Sampson distance, px.
        max_centre_se_px: largest accepted standard error of the centre
            (the larger of the two coordinates), px; None: not checked.
        min_points: fewest usable points for a valid fit (>= 5).

    Returns:
        :class:`EllipseFit`, in the dtype and on the device of ``points``.
        Differentiable with respect to ``points`` and ``weights`` (the
        validity tests and the step acceptance are piecewise constant).

    Raises:
        TypeError: ``points`` not a float32 / float64 tensor, ``weights`` not
            float, ``mask`` not bool, non-int ``refine_iters`` / ``min_points``.
        ValueError: wrong shapes, tensors on different devices, parameters
            out of range.

    Example:
        >>> t = torch.linspace(0, 2 * math.pi, 50)[None]
        >>> pts = torch.stack([10 + 5 * torch.cos(t), 20 + 3 * torch.sin(t)], -1)
        >>> fit = fit_ellipse(pts)
        >>> [round(v, 3) for v in fit.params[0].tolist()], bool(fit.valid[0])
        ([10.0, 20.0, 5.0, 3.0, 0.0], True)
    """
    w_in, usable = _check_points(points, weights, mask)
    check_number(refine_iters, "refine_iters", minimum=0, integer=True)
    check_number(min_points, "min_points", minimum=5, integer=True)
    check_number(min_axis_ratio, "min_axis_ratio", minimum=0.0, strict=True, maximum=1)
    check_number(max_rms_px, "max_rms_px", minimum=0.0, strict=True)
    if robust_px is not None:
        check_number(robust_px, "robust_px", minimum=0.0, strict=True)
    if max_centre_se_px is not None:
        check_number(max_centre_se_px, "max_centre_se_px", minimum=0.0, strict=True)
    out_dtype, dev = points.dtype, points.device
    b, n, _ = points.shape
    if b == 0:
        z = points.new_zeros
        return EllipseFit(z(0, 5), z(0, 6), torch.zeros(0, dtype=torch.bool, device=dev), z(0), z(0, n), z(0, 2),
                          torch.zeros(0, dtype=torch.long, device=dev))
    wd = _work_dtype(dev)
    n_used = usable.sum(-1)
    theta, zs, mean, scale, wn, enough, ok = _fit_normalised(points, w_in, usable, n_used, int(refine_iters),
                                                            robust_px, min_points)
    params_u, _, real = _centre_and_axes(theta)
    # residuals and the centre's standard error, in normalised units, then px
    r, jac = _sampson_jacobian(theta, zs)
    r = torch.where(usable, r, torch.zeros_like(r))
    rms = torch.sqrt((wn * r.square()).sum(-1))
    n_eff = 1.0 / wn.square().sum(-1).clamp_min(torch.finfo(wd).tiny)
    sigma2 = rms.square() * n_eff / (n_eff - 5.0).clamp_min(1.0)
    jw = jac * wn[:, None, :]
    h = jw @ jac.transpose(-1, -2)
    h = h + h.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] / 6 * theta[..., :, None] * theta[..., None, :]
    hinv = torch.linalg.solve_ex(_ridge(h, 64 * torch.finfo(wd).eps), torch.eye(6, dtype=wd, device=dev).expand_as(h))[0]
    meat = jw @ jw.transpose(-1, -2)  # sum w^2 J^T J (unit-variance residuals)
    cov_theta = sigma2[..., None, None] * (hinv @ meat @ hinv)
    gc = _centre_gradient(theta)
    cov_c = gc @ cov_theta @ gc.transpose(-1, -2)
    se = torch.sqrt(cov_c.diagonal(dim1=-2, dim2=-1).clamp_min(0.0) + torch.finfo(wd).tiny) * scale[:, None]
    params = torch.cat([mean + scale[:, None] * params_u[:, :2], scale[:, None] * params_u[:, 2:4], params_u[:, 4:]], -1)
    conic = _denormalise_conic(theta, mean, scale)
    resid_px = r * scale[:, None]
    rms_px = rms * scale
    finite = torch.isfinite(params).all(-1) & torch.isfinite(rms_px) & torch.isfinite(se).all(-1)
    ratio = params[:, 3] / params[:, 2].clamp_min(torch.finfo(wd).tiny)
    valid = enough & ok & real & finite & (ratio >= min_axis_ratio) & (rms_px <= max_rms_px)
    if max_centre_se_px is not None:
        valid = valid & (se.amax(-1) <= max_centre_se_px)
    fallback = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0], dtype=wd, device=dev)
    params = torch.where(finite[:, None], params, fallback)
    conic = torch.where(torch.isfinite(conic).all(-1, keepdim=True), conic, torch.zeros_like(conic))
    clean = (lambda t: torch.where(torch.isfinite(t), t, torch.zeros_like(t)))
    return EllipseFit(params.to(out_dtype), conic.to(out_dtype), valid, clean(rms_px).to(out_dtype),
                      clean(resid_px).to(out_dtype), clean(se).to(out_dtype), n_used)


def conic_to_params(conic: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Geometric parameters of conics.

    Args:
        conic: (B, 6) ``(A, B, C, D, E, F)`` in px (any scale and sign).

    Returns:
        ``(params (B, 5), real (B,))``: ``(cx, cy, a, b, angle_deg)`` as in
        :class:`EllipseFit`, and whether the conic is a real, non-degenerate
        ellipse (rows where it is not hold finite placeholders).
    """
    conic = check_tensor(conic, "conic")
    if conic.dim() != 2 or conic.shape[-1] != 6:
        raise ValueError(f"conic must have shape (B, 6), got {tuple(conic.shape)}")
    if conic.dtype not in _FIT_DTYPES:
        raise TypeError(f"conic must be float32 or float64, got {str(conic.dtype).replace('torch.', '')}")
    params, _, real = _centre_and_axes(_unit_conic(conic.to(_work_dtype(conic.device))))
    real = real & torch.isfinite(params).all(-1)
    return torch.where(real[:, None], params, torch.zeros_like(params)).to(conic.dtype), real


def _check_params(params: object) -> torch.Tensor:
    params = check_tensor(params, "params")
    if params.dim() != 2 or params.shape[-1] != 5:
        raise ValueError(f"params must have shape (B, 5), got {tuple(params.shape)}")
    if params.dtype not in _FIT_DTYPES:
        raise TypeError(f"params must be float32 or float64, got {str(params.dtype).replace('torch.', '')}")
    return params


def params_to_conic(params: torch.Tensor) -> torch.Tensor:
    """Unit-norm conic (B, 6) ``(A, ..., F)`` in px of ellipses ``(cx, cy, a, b, angle_deg)`` (B, 5)."""
    params = _check_params(params)
    cx, cy, a, b, ang = params.unbind(-1)
    t = torch.deg2rad(ang)
    c, s = torch.cos(t), torch.sin(t)
    ia, ib = 1.0 / (a * a), 1.0 / (b * b)
    qa = c * c * ia + s * s * ib
    qb = 2 * c * s * (ia - ib)
    qc = s * s * ia + c * c * ib
    qd = -2 * qa * cx - qb * cy
    qe = -qb * cx - 2 * qc * cy
    qf = qa * cx * cx + qb * cx * cy + qc * cy * cy - 1.0
    return _unit_conic(torch.stack([qa, qb, qc, qd, qe, qf], dim=-1))


def ellipse_points(params: torch.Tensor, angles_rad: torch.Tensor) -> torch.Tensor:
    """Points on ellipses at parametric angles.

    Args:
        params: (B, 5) ``(cx, cy, a, b, angle_deg)``.
        angles_rad: (N,) or (B, N) parametric angles in radians (0: the end
            of the major axis in the direction ``angle_deg``).

    Returns:
        (B, N, 2) points ``(x, y)`` in px.
    """
    params = _check_params(params)
    angles_rad = check_tensor(angles_rad, "angles_rad")
    if angles_rad.dim() == 1:
        angles_rad = angles_rad[None].expand(params.shape[0], -1)
    if angles_rad.dim() != 2 or angles_rad.shape[0] != params.shape[0]:
        raise ValueError(f"angles_rad must have shape (N,) or (B, N) with B = {params.shape[0]}, "
                         f"got {tuple(angles_rad.shape)}")
    cx, cy, a, b, ang = (v[:, None] for v in params.unbind(-1))
    t = torch.deg2rad(ang)
    u, v = a * torch.cos(angles_rad), b * torch.sin(angles_rad)
    return torch.stack([cx + u * torch.cos(t) - v * torch.sin(t), cy + u * torch.sin(t) + v * torch.cos(t)], -1)


def sampson_distance(conic: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Signed Sampson distance (first-order geometric distance), px, of points to conics.

    Args:
        conic: (B, 6) ``(A, ..., F)`` in px, with ``A + C > 0`` (as returned
            by :func:`fit_ellipse`; then negative inside the ellipse).
        points: (B, N, 2) px.

    Returns:
        (B, N) ``f(p) / |grad f(p)|``.
    """
    conic = check_tensor(conic, "conic")
    points = check_tensor(points, "points")
    if conic.dim() != 2 or conic.shape[-1] != 6:
        raise ValueError(f"conic must have shape (B, 6), got {tuple(conic.shape)}")
    if points.dim() != 3 or points.shape[-1] != 2 or points.shape[0] != conic.shape[0]:
        raise ValueError(f"points must have shape (B, N, 2) with B = {conic.shape[0]}, got {tuple(points.shape)}")
    check_same_device(conic=conic, points=points)
    return _sampson(conic, _design(points))


class EllipseFitter(nn.Module):
    """``nn.Module`` form of :func:`fit_ellipse` (the keyword options are fixed at construction)."""

    def __init__(self, **options: object) -> None:
        super().__init__()
        # validate the options once, on a tiny exact ellipse
        t = torch.linspace(0, 2 * math.pi, 12, dtype=torch.float64)[None]
        fit_ellipse(torch.stack([torch.cos(t) * 2, torch.sin(t)], -1), **options)  # type: ignore[arg-type]
        self.options = dict(options)

    def forward(self, points: torch.Tensor, weights: Optional[torch.Tensor] = None,
                mask: Optional[torch.Tensor] = None) -> EllipseFit:
        return fit_ellipse(points, weights, mask, **self.options)  # type: ignore[arg-type]

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options.items())
