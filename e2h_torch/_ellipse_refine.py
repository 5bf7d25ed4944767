"""The fine stage of the fiducial detector for disks seen at a slant: an ellipse fit in each crop (private).

A disk on a bed seen by a tilted camera images as an ellipse (axis ratio
about the cosine of the tilt). The coarse circle of a narrow ellipse may lie
against one side of it, so the fit starts from the moments of the ink
evidence around it instead (:func:`blob_circles`: the centroid and
``sqrt(area / pi)``). The sub-pixel edge points of each full-resolution crop
are then fitted by :func:`e2h_torch.ellipse.fit_ellipse` in rounds of
narrowing point selection:

1. the start recentred on the centroid of the edge points in the annulus a
   narrow ellipse can occupy (:data:`CENTROID_ROUNDS` rounds); then the points
   in the annulus the ellipse can occupy around it (the radius +- the half
   difference of the axes at ``min_axis_ratio``, plus ``margin``) whose
   gradient is within :data:`COS_TOL` of the radial direction, Tukey width 3 px;
2. points within 1.5 px (Sampson distance) of that ellipse whose gradient is
   within :data:`COS_TOL` of the ellipse's normal, Tukey 1 px: the fit
   reported (:data:`ROUNDS`).

With either polarity allowed (luma), the disk's own polarity is the sign of
the edge-weighted radial gradient around the start, so that a nearby edge of
the other polarity (the border of the sheet under the disk) stays out.

A circle is the special case ``a == b``. The result is accepted only if the
fit is valid (enough points, a real ellipse, ``b / a >= min_axis_ratio``,
RMS Sampson residual <= ``max_rms_px``, centre standard error <=
``max_centre_se_px``), its points cover at least ``min_arc`` of the
perimeter (sectors of the eccentric anomaly), and its centre and mean radius
lie within ``margin`` plus the larger of the axes' difference and half the
start's radius of the start. Where the circle fit on the same edge
points explains them as well within noise (an F test of the ellipse's two
extra parameters), the circle is the result: a round disk keeps the circle
fit's values (and its lower variance on partly hidden disks).
Conventions: x = column, y = row, pixel centres at integer coordinates,
ellipse parameters as :mod:`e2h_torch.ellipse`.
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional, Tuple

import torch
from torch.profiler import record_function

from . import _backends
from ._hough_refine import crop_edge_points, crops, fit_in_crops, to_full_resolution
from ._hough_search import SIGNS
from ._hough_vote import EdgePoints, norm_xy
from .ellipse import fit_conic, fit_ellipse

#: Cosine of the largest angle between an edge point's gradient and the expected normal (radial in round 1,
#: the ellipse's normal after): an ellipse of axis ratio 0.6 turns its normal up to 28 degrees off radial.
COS_TOL = math.cos(math.radians(35.0))
#: Sectors of the eccentric anomaly for the perimeter coverage.
SECTORS = 36
#: (Sampson band, Tukey width) of the rounds after the first, px.
ROUNDS = ((1.5, 1.0),)
#: Largest F statistic of the ellipse's two extra parameters (see :func:`prefer_circle`) at which the circle fit
#: is kept: the 0.001 tail of F(2, n) for large n is 6.9; systematic residuals of a disk seen 5 degrees off the
#: normal already give F of about 40 on a disk of radius 25 px.
CIRCLE_F = 10.0
#: Rounds of recentring on the edge points' centroid before the first fit.
CENTROID_ROUNDS = 3


class EllipseLocation(NamedTuple):
    """Ellipses located in N crops (image coordinates).

    Attributes:
        params: (N, 5) ``(cx, cy, a, b, angle_deg)``, px and degrees; the
            ``a`` and ``b`` corrected for the gradient ridge's inward shift.
        ok: (N,) bool, the fit is accepted (see the module docstring).
        rms_px: (N,) RMS Sampson residual of the final round, px.
        coverage: (N,) fraction of the perimeter's sectors holding points.
        is_circle: (N,) bool, the circle fit is the result (round within noise).
    """

    params: torch.Tensor
    ok: torch.Tensor
    rms_px: torch.Tensor
    coverage: torch.Tensor
    is_circle: torch.Tensor


def padded_points(pts: EdgePoints, n: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The edge points of ``n`` crops as padded rows: ``(xy (n, P, 2), normal (n, P, 2), weight (n, P), used (n, P))``.

    One host synchronisation (P, the largest count)."""
    dev, dt = pts.x.device, pts.x.dtype
    cnt = torch.bincount(pts.batch, minlength=n)
    p = max(1, int(cnt.max())) if cnt.numel() else 1
    slot = torch.arange(pts.batch.numel(), device=dev) - (torch.cumsum(cnt, 0) - cnt)[pts.batch]
    dest = pts.batch * p + slot

    def pad(v: torch.Tensor) -> torch.Tensor:
        return torch.zeros(n * p, dtype=dt, device=dev).index_copy(0, dest, v).view(n, p)

    used = torch.zeros(n * p, dtype=torch.bool, device=dev)
    used[dest] = True
    xy = torch.stack([pad(pts.x), pad(pts.y)], -1)
    return xy, torch.stack([pad(pts.nx), pad(pts.ny)], -1), pad(pts.weight), used.view(n, p)


def _inward_cos(normal: torch.Tensor, towards: torch.Tensor, length: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(n, P) cosine between the unit gradients ``normal`` (n, P, 2) and ``-towards`` (outward directions);
    ``length``: ``norm_xy(towards)`` where the caller has it."""
    dot = normal[..., 0] * towards[..., 0] + normal[..., 1] * towards[..., 1]
    return -dot / (norm_xy(towards) if length is None else length).clamp_min(1e-9)


def _direction_ok(normal: torch.Tensor, towards: torch.Tensor, sign: torch.Tensor,
                  length: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Whether the unit gradients ``normal`` (n, P, 2) lie within COS_TOL of ``-towards`` (bright side inside,
    ``sign`` > 0), of ``+towards`` (``sign`` < 0) or of either (0); ``sign``: (n, 1); ``length`` as
    :func:`_inward_cos`."""
    cos = _inward_cos(normal, towards, length)
    return torch.where(sign == 0, cos.abs(), cos * sign) >= COS_TOL


def _annulus(xy: torch.Tensor, normal: torch.Tensor, used: torch.Tensor, centre: torch.Tensor, radius: torch.Tensor,
             min_axis_ratio: float, margin: float, sign: torch.Tensor, wide: bool = False) -> torch.Tensor:
    """(n, P) the points that an ellipse of mean radius ``radius`` (n, 1) about ``centre`` (n, 1, 2) with an axis
    ratio of at least ``min_axis_ratio`` can hold (+- ``margin``), with a radial gradient. ``wide``: ``radius``
    and ``centre`` are a circle that may touch the ellipse inside, at the ends of its minor axis (radii
    ``radius (2 q - 1)`` to ``radius / q``, q the ratio)."""
    q = min_axis_ratio
    if wide:
        lo, hi = radius * (2.0 * q - 1.0) - margin, radius / q + margin
    else:
        spread = radius * (1.0 - q) / (1.0 + q)  # half difference of the axes, at most
        lo, hi = radius - spread - margin, radius + spread + margin
    rel = xy - centre
    d = norm_xy(rel)
    return used & (d >= lo) & (d <= hi) & _direction_ok(normal, rel, sign, d)


def _conic_values(conic: torch.Tensor, xy: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sampson distance (n, P), the conic's gradient (n, P, 2) and its length (n, P) at points (n, P, 2)."""
    a, b, c, d, e, f = (v[:, None] for v in conic.unbind(-1))
    x, y = xy[..., 0], xy[..., 1]
    val = a * x * x + b * x * y + c * y * y + d * x + e * y + f
    g = torch.stack([2 * a * x + b * y + d, b * x + 2 * c * y + e], -1)
    length = norm_xy(g)
    return val / length.clamp_min(1e-12), g, length


def perimeter_coverage(params: torch.Tensor, xy: torch.Tensor, mask: torch.Tensor, sectors: int = SECTORS) -> torch.Tensor:
    """Fraction (n,) of ``sectors`` equal sectors of the eccentric anomaly of ellipses ``params`` (n, 5) that hold
    at least one of the points ``xy`` (n, P, 2) where ``mask`` (n, P)."""
    cx, cy, a, b, ang = (v[:, None] for v in params.detach().unbind(-1))
    t = torch.deg2rad(ang)
    dx, dy = xy[..., 0].detach() - cx, xy[..., 1].detach() - cy
    u = (dx * torch.cos(t) + dy * torch.sin(t)) / a.clamp_min(1e-6)
    v = (-dx * torch.sin(t) + dy * torch.cos(t)) / b.clamp_min(1e-6)
    sec = ((torch.atan2(v, u) + math.pi) * (sectors / (2 * math.pi))).long().clamp(0, sectors - 1)
    n = params.shape[0]
    rows = torch.arange(n, device=xy.device)[:, None] * sectors
    hit = torch.zeros(n * sectors, dtype=xy.dtype, device=xy.device)
    hit = hit.index_put_(((rows + sec)[mask],), torch.ones((), dtype=xy.dtype, device=xy.device), accumulate=False)
    return hit.view(n, sectors).mean(-1)


def fit_ellipses(pts: EdgePoints, origin: torch.Tensor, coarse: torch.Tensor, *, sign: float, margin: float,
                 sigma: float, min_axis_ratio: float, max_rms_px: float, max_centre_se_px: float,
                 min_arc: float, circles: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> EllipseLocation:
    """Ellipses fitted to the edge points ``pts`` of N crops whose top-left pixels are ``origin`` (N, 2).

    Args:
        coarse: (N, 3) the start circles (x, y, r) in image pixels (coarse detections or :func:`blob_circles`).
        sign: the disk's radial gradient sign (+1: bright inside, -1: dark inside, 0: either).
        margin: accepted distance of the fit's centre and mean radius from the start, px (plus the larger of the
            axes' difference and half the start's radius).
        sigma: the edge detector's smoothing, px (the gradient ridge's inward shift is corrected for it).
        min_axis_ratio, max_rms_px, max_centre_se_px: as :func:`e2h_torch.ellipse.fit_ellipse`.
        min_arc: fewest fraction of the perimeter's sectors holding points.
        circles: ``(circles (N, 3), ok (N,))``, circle fits (x, y, r) of the same crops in image pixels (the
            radius corrected as the ellipse's axes are): where ``ok`` and the ellipse does not explain the
            final round's points significantly better (:func:`prefer_circle`), the circle is the result.

    Returns:
        :class:`EllipseLocation` in image coordinates. Differentiable with respect to the point positions
        and weights (the selections are piecewise constant).
    """
    n = coarse.shape[0]
    xy, normal, weight, used = padded_points(pts, n)
    local = (coarse[:, :2] - origin).to(xy.dtype)[:, None]  # (N, 1, 2) the coarse centre in crop coordinates
    r0 = coarse[:, 2:3].to(xy.dtype)
    centre, radius = local, r0
    polarity = torch.full_like(r0, float(sign))
    if sign == 0:
        # either polarity: the disk's own, the sign of the edge-weighted radial gradient around it, so that nearby
        # straight edges of the other polarity (a sheet's border) do not join the fit
        mask = _annulus(xy, normal, used, centre, radius, min_axis_ratio, margin, polarity, wide=True)
        vote = (torch.where(mask, weight, torch.zeros_like(weight)) * _inward_cos(normal, xy - centre)).sum(-1)
        polarity = torch.sign(vote)[:, None]
    for _ in range(CENTROID_ROUNDS):
        # the length-weighted mean of an ellipse's edge points is its centre (symmetry): it recentres a coarse
        # circle that lies against one side of a narrow ellipse
        mask = _annulus(xy, normal, used, centre, radius, min_axis_ratio, margin, polarity, wide=True)
        wm = torch.where(mask, weight, torch.zeros_like(weight))
        sw = wm.sum(-1, keepdim=True)
        has = sw > 1e-9
        mean = (wm[:, None, :] @ xy) / sw.clamp_min(1e-9)[..., None]
        dist = (norm_xy(xy - mean) * wm).sum(-1, keepdim=True) / sw.clamp_min(1e-9)
        centre = torch.where(has[..., None], mean, centre)
        radius = torch.where(has, dist, radius)
    # only the points the rounds can use are fitted (one host synchronisation): the crops hold other edges too
    keep = _annulus(xy, normal, used, centre, radius, min_axis_ratio, margin + ROUNDS[0][0], polarity)
    order = torch.argsort((~keep).to(torch.uint8), dim=1, stable=True)[:, : max(1, int(keep.sum(1).max()))]
    xy, normal = (torch.gather(v, 1, order[..., None].expand(-1, -1, 2)) for v in (xy, normal))
    weight, used = torch.gather(weight, 1, order), torch.gather(keep, 1, order)
    mask = _annulus(xy, normal, used, centre, radius, min_axis_ratio, margin, polarity)
    conic = fit_conic(xy, weight, mask, refine_iters=1, robust_px=3.0)  # selects the points of the next round only
    for i, (band, tukey) in enumerate(ROUNDS):
        dist, grad, length = _conic_values(conic, xy)
        mask = used & (dist.abs() <= band) & _direction_ok(normal, grad, polarity, length)
        if i + 1 < len(ROUNDS):
            conic = fit_conic(xy, weight, mask, robust_px=tukey)
    fit = fit_ellipse(xy, weight, mask, robust_px=ROUNDS[-1][1], min_axis_ratio=min_axis_ratio,
                      max_rms_px=max_rms_px, max_centre_se_px=max_centre_se_px)
    cx, cy, a, b, ang = fit.params.unbind(-1)
    # the gradient-magnitude ridge of a blurred disk lies inside its edge by about (sigma^2 + 0.5) / (2 r)
    # (0.5: the Sobel's own blur), as for the circle fit
    shift = (sigma ** 2 + 0.5) / (2.0 * torch.sqrt(a * b).clamp_min(1.0))
    params = torch.stack([cx + origin[:, 0], cy + origin[:, 1], a + shift, b + shift, ang], -1)
    coverage = perimeter_coverage(fit.params, xy, mask)
    # a coarse circle may lie against one end of a narrow ellipse's minor axis, or reach past it to other edges:
    # the fit stays within half the coarse radius (or the axes' difference) of it
    reach = margin + torch.maximum(a - b, 0.5 * r0[:, 0])
    near = torch.linalg.vector_norm(fit.params[:, :2] - local[:, 0], dim=-1) <= reach
    near = near & ((torch.sqrt(a * b) - r0[:, 0]).abs() <= reach)
    ok = fit.valid & near & (coverage >= min_arc) & torch.isfinite(params).all(-1)
    is_circle = torch.zeros_like(ok)
    if circles is not None:
        circ, circ_ok = circles
        circ = circ.to(params.dtype)
        is_circle = circ_ok & prefer_circle(circ, origin, fit.rms_px, xy, weight, mask, sigma)
        as_params = torch.cat([circ, circ[:, 2:], torch.zeros_like(circ[:, :1])], 1)
        params = torch.where(is_circle[:, None], as_params, params)
    return EllipseLocation(params, ok, fit.rms_px, coverage, is_circle)


def prefer_circle(circles: torch.Tensor, origin: torch.Tensor, rms_px: torch.Tensor, xy: torch.Tensor,
                  weight: torch.Tensor, mask: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N,) whether the circles (N, 3) (image pixels, ridge-corrected radii) explain the edge points ``xy`` (N, P, 2)
    (crop pixels, weights ``weight`` where ``mask``) as well as the ellipses of RMS residual ``rms_px`` (N,), within
    noise: the F statistic of the ellipse's two extra parameters, ``((RSS_c - RSS_e) / 2) / (RSS_e / (n - 5))``
    (``n`` the points' effective number), below :data:`CIRCLE_F`. A circle keeps the lower variance of three
    parameters where the disk is round (partly hidden disks above all)."""
    w = torch.where(mask, weight, torch.zeros_like(weight)).detach()
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    r = circles[:, 2:3].detach()
    r = r - (sigma ** 2 + 0.5) / (2.0 * r.clamp_min(1.0))  # the ridge's radius, as the ellipse was fitted
    d = norm_xy(xy.detach() - (circles[:, :2].detach() - origin)[:, None])
    rss_c = (w * (d - r).square()).sum(-1)  # per unit weight, like rms_px ** 2
    rss_e = rms_px.detach().square().clamp_min(1e-12)
    n_eff = 1.0 / w.square().sum(-1).clamp_min(1e-12)
    f = 0.5 * (rss_c - rss_e) / (rss_e / (n_eff - 5.0).clamp_min(1.0))
    return f < CIRCLE_F


def blob_circles(evidence: torch.Tensor, owner: torch.Tensor, circles: torch.Tensor, factor: int,
                 min_axis_ratio: float) -> torch.Tensor:
    """Circles (N, 3) (x, y, r) in full-resolution pixels from the moments of the ink evidence around circles.

    The evidence-weighted centroid of a filled ellipse is its centre, and its area ``pi a b`` gives the mean
    radius ``sqrt(a b)``, wherever a circle fit of its edges lies: the start of the ellipse fit.

    Args:
        evidence: (B, 1, h, w) ink evidence in [0, 1] of an image area-averaged by ``factor``.
        owner: (N,) the evidence map of each circle.
        circles: (N, 3) circles (x, y, r) in that map's pixels (the coarse detections).
        factor: the downsampling factor (1: full resolution).
        min_axis_ratio: the narrowest ellipse expected; the window reaches ``r / min_axis_ratio + 2`` px.

    Returns:
        (N, 3) in full-resolution pixels; the input circle where the window holds no evidence.
    """
    reach = float(circles[:, 2].detach().max()) / min_axis_ratio + 2.0
    size = 2 * int(math.ceil(reach)) + 1
    win, origin = crops(evidence, owner, circles[:, :2], size)
    win = win[:, 0].to(circles.dtype)
    ar = torch.arange(size, dtype=circles.dtype, device=circles.device)
    xs = origin[:, 0, None, None] + ar[None, None, :]
    ys = origin[:, 1, None, None] + ar[None, :, None]
    inside = ((xs - circles[:, 0, None, None]).square() + (ys - circles[:, 1, None, None]).square()
              <= (circles[:, 2, None, None] / min_axis_ratio + 1.0).square())
    w = torch.where(inside, win, torch.zeros_like(win))
    mass = w.sum((-2, -1))
    has = mass > 1.0
    m = mass.clamp_min(1e-9)
    start = torch.stack([(w * xs).sum((-2, -1)) / m, (w * ys).sum((-2, -1)) / m, torch.sqrt(m / math.pi)], -1)
    start = torch.where(has[:, None], start, circles)
    return to_full_resolution(start, factor)


def locate_ellipses_in_crops(images: torch.Tensor, owner: torch.Tensor, coarse: torch.Tensor, *, margin: float,
                             sigma: float, low: float, high: float, polarity: str, min_axis_ratio: float,
                             max_rms_px: float, max_centre_se_px: float, min_arc: float, backend: str = "torch",
                             pad: int = 0, prepare: Callable[[torch.Tensor], torch.Tensor] = lambda crop: crop,
                             start: Optional[torch.Tensor] = None) -> EllipseLocation:
    """Each coarse circle located again as an ellipse in a full-resolution crop around it.

    Args:
        images: (T, C, H, W) full-resolution images.
        owner: (N,) the image of each circle.
        coarse: (N, 3) the coarse circles (x, y, r) in full-resolution pixels.
        margin, sigma, min_axis_ratio, max_rms_px, max_centre_se_px, min_arc: as :func:`fit_ellipses`.
        polarity: as :func:`~e2h_torch.hough.hough_circles`; the circle fit of
            :func:`e2h_torch._hough_refine.refine_in_crops` runs on the same edge points (see ``circles`` of
            :func:`fit_ellipses`).
        low, high, backend: the edge detector's thresholds and backend, as
            :func:`e2h_torch._hough_refine.refine_in_crops`.
        pad, prepare: as :func:`e2h_torch._hough_refine.locate_in_crops`.
        start: (N, 3) the ellipse fit's start circles (e.g. :func:`blob_circles`); default ``coarse``. The
            crops and the circle fit use ``coarse``.

    Returns:
        :class:`EllipseLocation`. One host synchronisation for the crop size, one for the point count.
    """
    r_hi = float(coarse[:, 2].detach().max())
    reach = r_hi * 2.0 / (1.0 + min_axis_ratio) + margin  # the largest major axis the fit may end in
    size = 2 * int(math.ceil(reach + 3 * sigma + 4)) + 1
    with record_function("e2h.fine.crops"):
        crop, origin = crops(images, owner, coarse[:, :2], size, pad)
        image = prepare(crop)
    with record_function("e2h.fine.edge_points"):
        pts = crop_edge_points(image, low, high, sigma, backend)
    window = (max(0.5, float(coarse[:, 2].detach().min()) - margin), r_hi + margin)
    start = coarse if start is None else start
    with _backends.one_torch_thread(coarse):  # the fits: many operations on a few thousand points
        with record_function("e2h.fine.circle_fit"):
            circ, _, circ_ok = fit_in_crops(pts, size, origin, coarse, window, margin, sigma, polarity)
        with record_function("e2h.fine.ellipse_fit"):
            return fit_ellipses(pts, origin, start, sign=SIGNS[polarity][1], margin=margin, sigma=sigma,
                                min_axis_ratio=min_axis_ratio, max_rms_px=max_rms_px,
                                max_centre_se_px=max_centre_se_px, min_arc=min_arc, circles=(circ, circ_ok))
