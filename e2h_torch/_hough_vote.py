"""Circle Hough, stage 1: sub-pixel edge points and bilinear centre votes.

Private helpers of :mod:`e2h_torch.hough`. Conventions: x = column, y = row,
pixel centres at integer coordinates; ``gx`` grows to the right, ``gy``
downwards, so the gradient points from dark to bright.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import List, NamedTuple, Tuple

import torch
import torch.nn.functional as F

#: Number of vote samples (edge points x radii) scattered per chunk; bounds the
#: temporary memory of the voting loop (about 100 bytes per sample) and keeps
#: it in cache.
VOTE_CHUNK = 1 << 16


class EdgePoints(NamedTuple):
    """Edge pixels of a batch, flattened (N = number of edge pixels).

    ``flat`` indexes the (B * H * W) grid; ``x``, ``y`` are sub-pixel
    positions; ``nx``, ``ny`` the unit gradient (dark -> bright); ``weight``
    edge strength times the edge length the pixel stands for, divided by the
    unit strength (so a full circle of unit strength sums to its perimeter).
    """

    batch: torch.Tensor
    flat: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor
    nx: torch.Tensor
    ny: torch.Tensor
    weight: torch.Tensor
    offset: torch.Tensor  # sub-pixel shift along x (|gx| >= |gy|) or y


def _safe_norm(gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    tiny = torch.finfo(gx.dtype).tiny ** 0.5
    return torch.sqrt(gx * gx + gy * gy + tiny)


def edge_points(
    magnitude: torch.Tensor,
    gx: torch.Tensor,
    gy: torch.Tensor,
    edges: torch.Tensor,
    *,
    unit: float = 1.0,
    subpixel: bool = True,
) -> EdgePoints:
    """Gather edge pixels sparsely and localise them to sub-pixel precision.

    The sub-pixel position follows Devernay (1995): when ``|gx| >= |gy|`` the
    edge pixel is moved along x by the vertex of a parabola through
    ``log |g|`` at x - 1, x, x + 1 (the row crossing of the edge curve), else
    along y. ``|g|`` is ``hypot(gx, gy)`` (not ``magnitude``, which may be
    masked by non-maximum suppression); ``magnitude`` gives the weights.
    The log-parabola is exact for a Gaussian edge profile. Differentiable
    with respect to ``magnitude``, ``gx`` and ``gy``.
    """
    b_, _, h, w = gx.shape
    gxf = gx.reshape(-1)
    gyf = gy.reshape(-1)
    flat = torch.nonzero(edges.reshape(-1)).squeeze(1)
    hw = h * w
    batch = torch.div(flat, hw, rounding_mode="floor")
    rem = flat - batch * hw
    yi = torch.div(rem, w, rounding_mode="floor")
    xi = rem - yi * w
    ax = gxf[flat]
    ay = gyf[flat]
    norm = _safe_norm(ax, ay)
    nx = ax / norm
    ny = ay / norm
    horiz = ax.abs() >= ay.abs()
    xf = xi.to(gx.dtype)
    yf = yi.to(gx.dtype)
    if subpixel and flat.numel() > 0:
        # neighbours along x (horizontal case) or y; none across the border
        pos = torch.where(horiz, xi, yi)
        size = torch.where(horiz, torch.full_like(xi, w), torch.full_like(xi, h))
        step = torch.where(horiz, torch.ones_like(xi), torch.full_like(xi, w))
        inside = (pos > 0) & (pos < size - 1)
        step = step * inside
        lo = flat - step
        hi = flat + step
        floor = torch.finfo(gx.dtype).tiny ** 0.25
        lm = torch.log(_safe_norm(gxf[lo], gyf[lo]).clamp_min(floor))
        l0 = torch.log(norm.clamp_min(floor))
        lp = torch.log(_safe_norm(gxf[hi], gyf[hi]).clamp_min(floor))
        den = lm - 2.0 * l0 + lp
        ok = inside & (den < -1e-6)
        den_safe = torch.where(ok, den, torch.full_like(den, -1.0))
        off = torch.where(ok, 0.5 * (lm - lp) / den_safe, torch.zeros_like(den))
        off = off.clamp(-0.5, 0.5)
        xs = xf + torch.where(horiz, off, torch.zeros_like(off))
        ys = yf + torch.where(horiz, torch.zeros_like(off), off)
    else:
        off = torch.zeros_like(xf)
        xs, ys = xf, yf
    length = 1.0 / torch.maximum(nx.abs(), ny.abs()).clamp_min(0.5)
    weight = magnitude.reshape(-1)[flat] * length / unit
    return EdgePoints(batch, flat, xs, ys, nx, ny, weight, off)


def radius_samples(r_lo: float, r_hi: float, step: float) -> List[float]:
    """Radii from ``r_lo`` to ``r_hi`` inclusive at spacing <= ``step``."""
    if r_hi <= r_lo:
        return [float(r_lo)]
    n = max(1, int(math.ceil((r_hi - r_lo) / step - 1e-9)))
    return [r_lo + (r_hi - r_lo) * i / n for i in range(n + 1)]


def vote_centres(
    pts: EdgePoints,
    batch_size: int,
    height: int,
    width: int,
    radii: List[float],
    signs: Tuple[float, ...],
    *,
    chunk: int = VOTE_CHUNK,
) -> torch.Tensor:
    """Accumulate bilinear centre votes; returns a (B, H, W) accumulator.

    Each edge point votes at ``p + s * r * n`` for every radius ``r`` and
    polarity sign ``s``, with weight ``weight * dr / (2 pi r)`` (``dr`` the
    radius spacing), split bilinearly over the four pixels around the vote.
    Corners outside the image are dropped. With this normalisation a full,
    sharp circle of unit strength puts a mass of about 1 per pixel of radius
    band into the pixels around its centre (about 3 in a 3x3 box).
    Differentiable with respect to the weights and the vote positions.
    """
    dtype = pts.x.dtype
    device = pts.x.device
    hp, wp = height + 3, width + 3  # pad 1 before, 2 after: clamped votes land in the pad
    n = pts.x.numel()
    if n == 0 or batch_size == 0:
        return torch.zeros(batch_size, height, width, dtype=dtype, device=device)
    acc = torch.zeros(batch_size * hp * wp, dtype=dtype, device=device)
    grad = torch.is_grad_enabled() and (pts.x.requires_grad or pts.y.requires_grad or pts.nx.requires_grad
                                        or pts.ny.requires_grad or pts.weight.requires_grad)
    dr = (radii[-1] - radii[0]) / (len(radii) - 1) if len(radii) > 1 else 1.0
    sr = torch.tensor([s * r for s in signs for r in radii], dtype=dtype, device=device)[:, None]
    wr = torch.tensor([dr / (2.0 * math.pi * r) for _ in signs for r in radii], dtype=dtype, device=device)[:, None]
    xp = pts.x + 1.0  # padded coordinates
    yp = pts.y + 1.0
    base = pts.batch * (hp * wp)
    # Chunks of consecutive edge points (row-major order) with all their radius
    # samples: the votes of a chunk land in a band of rows of one image, which
    # stays in cache (5-7x faster than looping over radii).
    per = max(1, chunk // sr.shape[0])
    float_index = hp * wp < 2 ** (24 if dtype == torch.float32 else 53) and dtype in (torch.float32, torch.float64)
    fwp = torch.tensor(float(wp), dtype=dtype, device=device)
    for p0 in range(0, n, per):
        sl = slice(p0, p0 + per)
        # clamping sends votes outside the image into the padding, where they are dropped
        cx = torch.addcmul(xp[sl], sr, pts.nx[sl]).clamp(0.0, float(width + 1))
        cy = torch.addcmul(yp[sl], sr, pts.ny[sl]).clamp(0.0, float(height + 1))
        x0 = torch.floor(cx.detach())
        y0 = torch.floor(cy.detach())
        if float_index:  # y0 * wp + x0 is exact in this float type: one int conversion
            idx = torch.addcmul(x0, y0, fwp).long().add_(base[sl]).reshape(-1)
        else:
            idx = (y0.long() * wp + x0.long() + base[sl]).reshape(-1)
        wv = pts.weight[sl] * wr
        if grad:
            fx = cx - x0
            fy = cy - y0
            w1 = wv * fy
            w0 = wv - w1
            w11 = w1 * fx
            w01 = w0 * fx
            # in place: the backward of index_add_ needs only the indices
            acc.index_add_(0, idx, (w0 - w01).reshape(-1))
            acc.index_add_(0, idx + 1, w01.reshape(-1))
            acc.index_add_(0, idx + wp, (w1 - w11).reshape(-1))
            acc.index_add_(0, idx + (wp + 1), w11.reshape(-1))
        else:
            fx = cx.sub_(x0)
            w1 = cy.sub_(y0).mul_(wv)  # fy * wv
            w0 = wv.sub_(w1)
            w11 = w1 * fx
            w10 = w1.sub_(w11)
            w01 = fx.mul_(w0)
            w00 = w0.sub_(w01)
            # the shifted views add at idx + 1, idx + wp, idx + wp + 1
            acc.index_add_(0, idx, w00.reshape(-1))
            acc[1:].index_add_(0, idx, w01.reshape(-1))
            acc[wp:].index_add_(0, idx, w10.reshape(-1))
            acc[wp + 1:].index_add_(0, idx, w11.reshape(-1))
    return acc.view(batch_size, hp, wp)[:, 1:height + 1, 1:width + 1]


@lru_cache(maxsize=64)
def unit_edge_strength(sigma: float) -> float:
    """Peak gradient magnitude of a unit-contrast straight step.

    For the edge pipeline ``gaussian_blur(sigma)`` then normalised Sobel, on
    an area-sampled step; averaged over sub-pixel step positions. Scores of
    :func:`e2h_torch.hough_circles` are divided by it, so that a full circle
    of unit contrast scores about 1.
    """
    n = 64
    vals = []
    for off in (0.0, 0.125, 0.25, 0.375, 0.5):
        x = torch.arange(n, dtype=torch.float64) - n / 2 + 0.5 - off
        step = (x + 0.5).clamp(0.0, 1.0)  # area coverage of a step at 0
        if sigma > 0:
            r = max(1, int(math.ceil(3.0 * sigma)))
            t = torch.arange(-r, r + 1, dtype=torch.float64)
            k = torch.exp(-0.5 * (t / sigma) ** 2)
            k = k / k.sum()
            step = F.conv1d(F.pad(step.view(1, 1, -1), (r, r), mode="replicate"), k.view(1, 1, -1)).view(-1)
        d = 0.5 * (step[2:] - step[:-2])
        vals.append(float(d.max()))
    return sum(vals) / len(vals)


def get_edge_features(
    grey: torch.Tensor,
    low_threshold: float,
    high_threshold: float,
    sigma: float,
    relative: bool,
    hysteresis: bool,
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(magnitude, edges, gx, gy)`` from :func:`e2h_torch.edges.edge_features`."""
    from .edges import edge_features

    f = edge_features(grey, low_threshold, high_threshold, sigma, relative=relative, hysteresis=hysteresis)
    return f.magnitude, f.edges, f.gx, f.gy
