"""Circle Hough: accumulator peaks and minimum-distance suppression (private)."""
from __future__ import annotations

from typing import Tuple

import torch


def accumulator_peaks(
    acc: torch.Tensor, n_candidates: int, threshold: float, *, scale: float = 1.0, box: int = 3, radius: int = 2
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Top local maxima of the box-smoothed accumulator, per image.

    The peak score of a pixel is ``scale`` times the sum of the accumulator
    over its ``box`` x ``box`` window (``box`` 3 or 1, zero padding). A pixel
    is a peak if its score is >= ``threshold`` and >= every score of its
    ``(2 radius + 1)``-square neighbourhood (replicate border). The test runs
    sparsely, on the pixels above the threshold only, and the top
    ``n_candidates`` per image are kept.

    Args:
        acc: (B, H, W) accumulator (detached internally for the choice).
        n_candidates: how many maxima to keep per image (fixed, padded).
        threshold: minimum peak score, > 0.
        scale: factor applied to the box sums (1 / the box sum of an ideal circle).
        box: 3 (3x3 box sum) or 1 (the accumulator itself).
        radius: half-size of the local-maximum neighbourhood.

    Returns:
        ``(xi, yi, score, alive)``, each (B, C): integer peak position,
        peak score and whether the slot holds a real peak.
    """
    b, h, w = acc.shape
    dev = acc.device
    c = max(1, min(n_candidates, h * w))
    a = acc.detach()
    a3 = (box3(a) if box == 3 else a * 1.0).mul_(scale).reshape(-1)
    thr = max(float(threshold), 1e-12)
    f = torch.nonzero(a3 >= thr).squeeze(1)
    xi = torch.zeros(b, c, dtype=torch.long, device=dev)
    yi = torch.zeros(b, c, dtype=torch.long, device=dev)
    score = torch.zeros(b, c, dtype=acc.dtype, device=dev)
    alive = torch.zeros(b, c, dtype=torch.bool, device=dev)
    if f.numel() == 0:
        return xi, yi, score, alive
    v = a3[f]
    hw = h * w
    bb = torch.div(f, hw, rounding_mode="floor")
    rem = f - bb * hw
    y = torch.div(rem, w, rounding_mode="floor")
    x = rem - y * w
    d = torch.arange(-radius, radius + 1, device=dev)
    ny = (y[:, None] + d[None, :]).clamp(0, h - 1)  # (M, 2 radius + 1)
    nx = (x[:, None] + d[None, :]).clamp(0, w - 1)
    nb = (bb * hw)[:, None, None] + ny[:, :, None] * w + nx[:, None, :]
    is_max = v >= a3[nb.reshape(len(f), -1)].amax(1)
    f, v, bb, x, y = f[is_max], v[is_max], bb[is_max], x[is_max], y[is_max]
    # per image, by decreasing score: stable sort by score, then by image
    o = torch.argsort(-v, stable=True)
    o = o[torch.argsort(bb[o], stable=True)]
    bs = bb[o]
    counts = torch.bincount(bs, minlength=b)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(len(o), device=dev) - starts[bs]
    k = rank < c
    o, bs, rank = o[k], bs[k], rank[k]
    xi[bs, rank] = x[o]
    yi[bs, rank] = y[o]
    score[bs, rank] = v[o]
    alive[bs, rank] = True
    return xi, yi, score, alive


def box3(acc: torch.Tensor) -> torch.Tensor:
    """3x3 box sum of (B, H, W) with zero padding (separable: four adds)."""
    b, h, w = acc.shape
    p = torch.zeros(b, h + 2, w + 2, dtype=acc.dtype, device=acc.device)
    p[:, 1:-1, 1:-1] = acc
    r = p[:, :, :-2] + p[:, :, 1:-1]
    r += p[:, :, 2:]
    out = r[:, :-2] + r[:, 1:-1]
    out += r[:, 2:]
    return out


def centroid3(acc: torch.Tensor, xi: torch.Tensor, yi: torch.Tensor) -> torch.Tensor:
    """Weighted centroid of the 3x3 accumulator window at each peak.

    Returns (B, C, 2) sub-pixel (x, y); differentiable w.r.t. ``acc``.
    """
    b, h, w = acc.shape
    c = xi.shape[1]
    d = torch.arange(-1, 2, device=acc.device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    dx = dx.reshape(-1)
    dy = dy.reshape(-1)
    xx = xi[..., None] + dx  # (B, C, 9)
    yy = yi[..., None] + dy
    inside = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
    idx = yy.clamp(0, h - 1) * w + xx.clamp(0, w - 1)
    v = torch.gather(acc.reshape(b, -1), 1, idx.reshape(b, -1)).reshape(b, c, 9).clamp_min(0.0) * inside
    s = v.sum(-1)
    ok = s > 0
    s_safe = torch.where(ok, s, torch.ones_like(s))
    ox = torch.where(ok, (v * dx.to(v.dtype)).sum(-1) / s_safe, torch.zeros_like(s))
    oy = torch.where(ok, (v * dy.to(v.dtype)).sum(-1) / s_safe, torch.zeros_like(s))
    return torch.stack([xi.to(v.dtype) + ox, yi.to(v.dtype) + oy], dim=-1)


def greedy_min_distance(xy: torch.Tensor, score: torch.Tensor, alive: torch.Tensor,
                        min_distance: float) -> torch.Tensor:
    """Keep candidates greedily by decreasing score, dropping any closer than
    ``min_distance`` to a kept one. Batched over B.

    The greedy result is the fixed point of ``keep = alive & ~(some
    better-scored kept candidate is close)``; iterating that map from
    ``keep = alive`` settles the i-th best candidate after at most i
    rounds, and in practice (suppression chains are short) after two or
    three, each a few whole-batch operations and one host synchronisation,
    instead of a loop over the candidates.

    Returns a (B, C) bool mask of kept candidates.
    """
    b, c = score.shape
    if c == 0 or min_distance <= 0:
        return alive.clone()
    s = torch.where(alive, score.detach(), torch.full_like(score, -float("inf")))
    order = torch.argsort(s, dim=1, descending=True)
    p = torch.gather(xy.detach(), 1, order[..., None].expand(-1, -1, 2))
    al = torch.gather(alive, 1, order)
    d2 = ((p[:, :, None, :] - p[:, None, :, :]) ** 2).sum(-1)
    # close[b, i, j]: candidate i ranks before j and is within min_distance of it
    close = (d2 < float(min_distance) ** 2) & torch.ones(c, c, dtype=torch.bool, device=xy.device).triu(1)
    close = close & al[:, :, None]
    keep = al
    if bool(close.any()):  # else nothing is suppressed
        for _ in range(c):
            new = al & ~(close & keep[:, :, None]).any(1)
            if torch.equal(new, keep):
                break
            keep = new
    out = torch.zeros_like(keep)
    out.scatter_(1, order, keep)
    return out
