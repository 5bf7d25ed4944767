"""Circle Hough, stage 1: sub-pixel edge points and bilinear centre votes.

Private helpers of :mod:`e2h_torch.hough`. Conventions: x = column, y = row,
pixel centres at integer coordinates; ``gx`` grows to the right, ``gy``
downwards, so the gradient points from dark to bright.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import List, NamedTuple, Optional, Tuple

import torch
import torch.nn.functional as F

from .edges import edge_features

#: Number of vote samples (edge points x radii) scattered per chunk; bounds the
#: temporary memory of the voting loop (about 40 bytes per sample: 5 MB). Read
#: at each call, so it can be varied from outside; at 720p, batch 8, r 15-35,
#: 1 << 17 took 11.3 ms/frame against 13.6 for 1 << 15 at full resolution
#: (fewer operations), the same at ``downsample`` 2 and 3: ``python -c "import
#: e2h_torch._hough_vote as v; v.VOTE_CHUNK = 1 << 15; import e2h_torch.bench as
#: b; b.main(['--stages', 'hough', '--batch', '8'])"`` against the default.
VOTE_CHUNK = 1 << 17
#: Downsampling factor of the vote accumulator for bands with
#: ``r_lo >= ACC_FACTOR_MIN_RADIUS`` (see :func:`accumulator_factor`). From 5 px
#: (6 before): tools/accuracy_hough.py gives the same RMSE to 4 digits, the tests
#: of r 5.2-7.8 locate within 0.1 px, and ``downsample=3`` at r 15-35 (coarse
#: r_lo = 5) runs about 9 % faster (read at each call: set it to 6 and run
#: ``e2h-torch bench --stages hough`` as above to compare).
ACC_FACTOR = 2
ACC_FACTOR_MIN_RADIUS = 5.0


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


def norm_xy(v: torch.Tensor) -> torch.Tensor:
    """:func:`_safe_norm` of 2-vectors ``v`` (..., 2): two products and a sum (a torch reduction over a
    2-element axis costs several times that on CPU); a zero vector has gradient 0."""
    return _safe_norm(v[..., 0], v[..., 1])


def flat_nonzero(mask: torch.Tensor) -> torch.Tensor:
    """Indices of the True elements of a bool tensor, flattened, increasing.

    ``torch.nonzero`` tests every element; most bytes of an edge mask are
    False, so the 8-byte words are tested first and only the non-zero words
    are expanded (about 4x faster on edge maps).
    """
    m = mask.reshape(-1)
    n = m.numel()
    if n < 4096 or n % 8 or m.storage_offset() % 8 or mask.device.type != "cpu":
        return torch.nonzero(m).squeeze(1)
    words = m.view(torch.int64)
    nzw = torch.nonzero(words).squeeze(1)
    sub = torch.nonzero(m.view(torch.uint8).view(-1, 8).index_select(0, nzw).view(-1)).squeeze(1)
    return nzw.index_select(0, sub >> 3).mul_(8).add_(sub & 7)


def mask_pixels(mask: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The True pixels of a (B, 1, H, W) mask: ``(flat, image, row, column)`` index tensors, in flat order."""
    h, w = mask.shape[-2:]
    flat = flat_nonzero(mask)
    batch = torch.div(flat, h * w, rounding_mode="floor")
    rem = flat - batch * (h * w)
    yi = torch.div(rem, w, rounding_mode="floor")
    return flat, batch, yi, rem - yi * w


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
    flat, batch, yi, xi = mask_pixels(edges)
    return points_at(magnitude.reshape(-1), gx.reshape(-1), gy.reshape(-1), flat, w, batch, flat, xi, yi, h, w,
                     unit=unit, subpixel=subpixel)


def points_at(mag: Optional[torch.Tensor], gxf: torch.Tensor, gyf: torch.Tensor, store: torch.Tensor,
              row_stride: int, batch: torch.Tensor, flat: torch.Tensor, xi: torch.Tensor, yi: torch.Tensor, h: int,
              w: int, *, unit: float = 1.0, subpixel: bool = True, grad_scale: float = 1.0) -> EdgePoints:
    """:func:`edge_points` of given edge pixels, from flattened gradient storage.

    ``mag``, ``gxf``, ``gyf`` are 1-D; edge pixel ``i`` (image ``batch[i]``,
    column ``xi[i]``, row ``yi[i]`` of an (h, w) image, grid index
    ``flat[i]``) is at ``store[i]`` in them, its neighbours along x at
    ``store[i] -+ 1`` and along y at ``store[i] -+ row_stride`` (a dense map:
    ``store = flat``, ``row_stride = w``; tiles with a halo work as well).
    The gradients are ``grad_scale`` times the stored values (e.g. Sobel
    sums, 8 x the derivative). ``mag`` None: the weights use the gradient's
    norm (an edge pixel's magnitude, as NMS keeps it).
    """
    dtype = gxf.dtype

    def take(t: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
        v = t.index_select(0, i)
        return v.mul_(grad_scale) if grad_scale != 1.0 else v  # a new tensor: scaled in place

    ax = take(gxf, store)
    ay = take(gyf, store)
    norm = _safe_norm(ax, ay)
    nx = ax / norm
    ny = ay / norm
    xf = xi.to(dtype)
    yf = yi.to(dtype)
    if subpixel and store.numel() > 0:
        horiz = ax.abs() >= ay.abs()
        # neighbours along x (horizontal case) or y; none across the border
        pos = torch.where(horiz, xi, yi)
        size = torch.where(horiz, torch.full_like(xi, w), torch.full_like(xi, h))
        step = torch.where(horiz, torch.ones_like(xi), torch.full_like(xi, row_stride))
        inside = (pos > 0) & (pos < size - 1)
        step = step * inside
        lo = store - step
        hi = store + step
        floor = torch.finfo(dtype).tiny ** 0.25
        lm = torch.log(_safe_norm(take(gxf, lo), take(gyf, lo)).clamp_min(floor))
        l0 = torch.log(norm.clamp_min(floor))
        lp = torch.log(_safe_norm(take(gxf, hi), take(gyf, hi)).clamp_min(floor))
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
    strength = norm if mag is None else mag.index_select(0, store)
    weight = strength * length / unit
    return EdgePoints(batch, flat, xs, ys, nx, ny, weight, off)


def radius_samples(r_lo: float, r_hi: float, step: float) -> List[float]:
    """Radii from ``r_lo`` to ``r_hi`` inclusive at spacing <= ``step``."""
    if r_hi <= r_lo:
        return [float(r_lo)]
    n = max(1, int(math.ceil((r_hi - r_lo) / step - 1e-9)))
    return [r_lo + (r_hi - r_lo) * i / n for i in range(n + 1)]


def accumulator_factor(r_lo: float) -> int:
    """Downsampling factor of the vote accumulator of a radius band.

    ``ACC_FACTOR`` (2) for bands with ``r_lo >= ACC_FACTOR_MIN_RADIUS``, else
    1 (full resolution: a small circle's votes concentrate in a few pixels).
    Accumulator pixel ``(i, j)`` is centred on image position
    ``(f * j + (f - 1) / 2, f * i + (f - 1) / 2)`` (x, y).
    """
    return ACC_FACTOR if r_lo >= ACC_FACTOR_MIN_RADIUS else 1


def acc_to_image(u: torch.Tensor, factor: int) -> torch.Tensor:
    """Accumulator coordinates -> image coordinates (pixel centres at integers)."""
    return u * factor + 0.5 * (factor - 1) if factor != 1 else u


def vote_centres(
    pts: EdgePoints,
    batch_size: int,
    height: int,
    width: int,
    radii: List[float],
    signs: Tuple[float, ...],
    *,
    factor: int = 1,
    chunk: Optional[int] = None,
) -> torch.Tensor:
    """Accumulate bilinear centre votes; returns a (B, ceil(H / f), ceil(W / f))
    accumulator, ``f = factor`` (see :func:`accumulator_factor`).

    Each edge point votes at ``p + s * r * n`` for every radius ``r`` and
    polarity sign ``s``, with weight ``weight * dr / (2 pi r)`` (``dr`` the
    radius spacing). The vote position, in accumulator coordinates
    ``(p + s r n - (f - 1) / 2) / f``, is split bilinearly over the four
    accumulator pixels around it; pixels outside the accumulator are dropped.
    With this normalisation a full, sharp circle of unit strength puts a mass
    of about 1 per pixel of radius band into the pixels around its centre
    (about ``min(3 f, band width + f)`` in a 3x3 box). Differentiable with
    respect to the weights and the vote positions.

    """
    dtype = pts.x.dtype
    device = pts.x.device
    f = int(factor)
    ha = -(-height // f)
    wa = -(-width // f)
    n = pts.x.numel()
    if n == 0 or batch_size == 0:
        return torch.zeros(batch_size, ha, wa, dtype=dtype, device=device)
    dr = (radii[-1] - radii[0]) / (len(radii) - 1) if len(radii) > 1 else 1.0
    sr = torch.tensor([s * r / f for s in signs for r in radii], dtype=dtype, device=device)[:, None]
    wr = torch.tensor([dr / (2.0 * math.pi * r) for _ in signs for r in radii], dtype=dtype, device=device)[:, None]
    reach = max(abs(float(v)) for v in sr[:, 0].tolist())
    # padding: votes outside the accumulator land in it and are cropped. It
    # covers every vote (no clamping) unless that would more than double the area.
    pad = int(math.ceil(reach)) + 2
    clamp = (ha + 2 * pad) * (wa + 2 * pad) > 2 * ha * wa + 4096
    if clamp:
        pad = 2
    hp, wp = ha + 2 * pad, wa + 2 * pad
    off = 0.5 * (f - 1)
    ux = (pts.x - off) / f + pad if f != 1 else pts.x + pad
    uy = (pts.y - off) / f + pad if f != 1 else pts.y + pad
    grad = torch.is_grad_enabled() and (pts.x.requires_grad or pts.y.requires_grad or pts.nx.requires_grad
                                        or pts.ny.requires_grad or pts.weight.requires_grad)
    ns = sr.shape[0]
    per = max(1, (VOTE_CHUNK if chunk is None else chunk) // ns)
    if grad:
        return _vote_autograd(pts, ux, uy, sr, wr, batch_size, hp, wp, pad, ha, wa, clamp, per)
    return _vote_fast(pts, ux, uy, sr, wr, batch_size, hp, wp, pad, ha, wa, clamp, per)


def _image_ranges(batch: torch.Tensor, batch_size: int) -> List[Tuple[int, int]]:
    """[start, stop) of each image's points (points are sorted by image)."""
    counts = torch.bincount(batch, minlength=batch_size)
    ends = torch.cumsum(counts, 0).tolist()
    starts = [0] + ends[:-1]
    return list(zip(starts, ends))


def _vote_fast(pts: EdgePoints, ux: torch.Tensor, uy: torch.Tensor, sr: torch.Tensor, wr: torch.Tensor,
               batch_size: int, hp: int, wp: int, pad: int, ha: int, wa: int, clamp: bool, per: int) -> torch.Tensor:
    """No-autograd voting, computed in place in preallocated buffers; the
    four taps are scattered with ``scatter_add_`` at shifted views of the
    accumulator.

    The padded accumulators of a group of images are stacked vertically in
    one buffer (image ``b``'s rows start at ``(b - first) * hp``; the padding
    keeps every vote inside its own image), so the chunks of consecutive
    points (sorted by image, then row: their votes land in a band of rows,
    which stays in cache) run over the whole group, not image by image. A
    group holds as many images as keep the flat index exact in the float
    dtype (one conversion per tap set); with clamping (votes brought back
    to each image's border) every image is its own group.
    """
    dtype, device = ux.dtype, ux.device
    ns = sr.shape[0]
    m = ns * min(per, ux.numel())
    exact_limit = 2 ** (24 if dtype == torch.float32 else 53)
    floating = dtype in (torch.float32, torch.float64)
    group = 1 if clamp or not floating else max(1, min(batch_size, (exact_limit - 1) // (hp * wp)))
    exact = floating and group * hp * wp < exact_limit
    bx, by, x0, y0, wv, w1, w11, t = (torch.empty(m, dtype=dtype, device=device) for _ in range(8))
    idx = torch.empty(m, dtype=torch.long, device=device)
    acc = torch.empty(group * hp * wp, dtype=dtype, device=device)
    fwp = torch.tensor(float(wp), dtype=dtype, device=device)
    out = torch.zeros(batch_size, ha, wa, dtype=dtype, device=device)
    ranges = _image_ranges(pts.batch, batch_size)
    for g0 in range(0, batch_size, group):
        g1 = min(batch_size, g0 + group)
        s0, s1 = ranges[g0][0], ranges[g1 - 1][1]
        if s1 <= s0:
            continue
        a = acc[: (g1 - g0) * hp * wp]
        a.zero_()
        # rows of the stacked accumulator: the image's offset added once per point
        vy = uy[s0:s1] if g1 - g0 == 1 else uy[s0:s1] + (pts.batch[s0:s1] - g0).to(dtype) * float(hp)
        for p0 in range(s0, s1, per):
            p1 = min(p0 + per, s1)
            k = ns * (p1 - p0)
            cx = torch.addcmul(ux[p0:p1], sr, pts.nx[p0:p1], out=bx[:k].view(ns, -1))
            cy = torch.addcmul(vy[p0 - s0:p1 - s0], sr, pts.ny[p0:p1], out=by[:k].view(ns, -1))
            if clamp:  # votes outside the padded accumulator go to its border, outside the crop
                cx.clamp_(0.0, float(wp - 2))
                cy.clamp_(0.0, float(hp - 2))
            fx0 = torch.floor(cx, out=x0[:k].view(ns, -1))
            fy0 = torch.floor(cy, out=y0[:k].view(ns, -1))
            ik = idx[:k]
            if exact:  # y0 * wp + x0 is exact in this float type: one conversion
                ik.copy_(torch.addcmul(fx0, fy0, fwp, out=t[:k].view(ns, -1)).view(-1))
            else:
                ik.copy_(fy0.view(-1)).mul_(wp).add_(fx0.view(-1).long())
            fx = cx.sub_(fx0).view(-1)
            fy = cy.sub_(fy0).view(-1)
            w = torch.mul(pts.weight[p0:p1], wr, out=wv[:k].view(ns, -1)).view(-1)
            a10 = torch.mul(w, fy, out=w1[:k])  # w fy
            w.sub_(a10)  # w (1 - fy)
            a11 = torch.mul(a10, fx, out=w11[:k])  # w fx fy
            a10.sub_(a11)  # w (1 - fx) fy
            a01 = fx.mul_(w)  # w fx (1 - fy)
            w.sub_(a01)  # w (1 - fx) (1 - fy)
            a.scatter_add_(0, ik, w)
            a[1:].scatter_add_(0, ik, a01)
            a[wp:].scatter_add_(0, ik, a10)
            a[wp + 1:].scatter_add_(0, ik, a11)
        out[g0:g1] = a.view(g1 - g0, hp, wp)[:, pad:pad + ha, pad:pad + wa]
    return out


def _vote_autograd(pts: EdgePoints, ux: torch.Tensor, uy: torch.Tensor, sr: torch.Tensor, wr: torch.Tensor,
                   batch_size: int, hp: int, wp: int, pad: int, ha: int, wa: int, clamp: bool,
                   per: int) -> torch.Tensor:
    """Differentiable voting: the four bilinear taps scattered by ``index_add``
    (its backward needs only the indices)."""
    dtype, device = ux.dtype, ux.device
    n = ux.numel()
    acc = torch.zeros(batch_size * hp * wp, dtype=dtype, device=device)
    base = pts.batch * (hp * wp)
    for p0 in range(0, n, per):
        sl = slice(p0, p0 + per)
        cx = torch.addcmul(ux[sl], sr, pts.nx[sl])
        cy = torch.addcmul(uy[sl], sr, pts.ny[sl])
        if clamp:
            cx = cx.clamp(0.0, float(wp - 2))
            cy = cy.clamp(0.0, float(hp - 2))
        x0 = torch.floor(cx.detach())
        y0 = torch.floor(cy.detach())
        idx = (y0.long() * wp + x0.long() + base[sl]).reshape(-1)
        wv = pts.weight[sl] * wr
        fx = cx - x0
        fy = cy - y0
        w1 = wv * fy
        w0 = wv - w1
        w11 = w1 * fx
        w01 = w0 * fx
        # in place: the backward of index_add_ needs only the indices
        acc.index_add_(0, torch.cat([idx, idx + 1, idx + wp, idx + (wp + 1)]),
                       torch.cat([(w0 - w01).reshape(-1), w01.reshape(-1), (w1 - w11).reshape(-1), w11.reshape(-1)]))
    return acc.view(batch_size, hp, wp)[:, pad:pad + ha, pad:pad + wa]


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
    """``(magnitude, edges, gx, gy)`` from :func:`e2h_torch.edges.edge_features`'s torch kernel (the ridge
    magnitude; the Hough transform's OpenCV path is ``_edges_opencv``)."""
    f = edge_features(grey, low_threshold, high_threshold, sigma, relative=relative, hysteresis=hysteresis,
                      backend="torch")
    return f.magnitude, f.edges, f.gx, f.gy
