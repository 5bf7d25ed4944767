"""A turn of a pinhole camera about its centre, as a map between its images.

A camera that turns about its own centre maps its image by ``K R K^-1``
(``K``: the intrinsics, ``R``: the turn), whatever the scene. With the
principal point at the image centre ``c``, square pixels and focal length
``f``, and the turn's rotation vector ``w``, ``K R K^-1 = exp(K [w]x K^-1)``:
in pixels about ``c`` its generator is::

    [[0, -theta, tx], [theta, 0, ty], [-q tx, -q ty, 0]],    q = 1 / f^2

with ``t = f (w_y, -w_x)`` (pan and tilt: to first order the image shift,
px) and ``theta = w_z`` (roll). ``q = 0`` is a rigid change.
:func:`turn_matrix` builds the 3 x 3 pixel map from ``(tx, ty, theta, Q)``
with ``Q = L^2 q`` (``L`` = 1000 px keeps the parameters of order 1);
:func:`fit_turn` fits it (Huber IRLS, any of its parameters held; on the
red - blue vectors, which a machine error does not change, or on the
positions); :func:`first_as_turn` tries it for a whole segment.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch

from .camera_models import apply_model

__all__ = ["L_PX", "turn_matrix", "robust_var", "fit_turn", "first_as_turn"]

#: Length unit of the turn parameters, px.
L_PX = 1000.0


def turn_matrix(params: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """3 x 3 pixel map of a camera turn about its centre: ``K R K^-1`` (see the module doc).

    ``params = (tx, ty, theta, Q)`` with ``t`` in px, ``theta`` in rad and
    ``Q = L^2 / f^2`` (``f`` the focal length in px); ``c`` (2,) the
    principal point, px. To first order in the turn ``u' = (R(theta) u + t) /
    (1 - q t.u)``, ``u = p - c``; ``Q = 0`` is the rigid change. The map is
    the matrix exponential of the generator, exact for any turn and smooth in
    ``Q`` down to 0.
    """
    tx, ty, th, qq = params[0], params[1], params[2], params[3]
    q = qq / (L_PX * L_PX)
    one, zero = torch.ones((), dtype=params.dtype), torch.zeros((), dtype=params.dtype)
    gen = torch.stack([torch.stack([zero, -th, tx]), torch.stack([th, zero, ty]),
                       torch.stack([-q * tx, -q * ty, zero])])
    s = torch.linalg.matrix_exp(gen)
    cm = torch.stack([torch.stack([one, zero, c[0]]), torch.stack([zero, one, c[1]]),
                      torch.stack([zero, zero, one])])
    cinv = torch.stack([torch.stack([one, zero, -c[0]]), torch.stack([zero, one, -c[1]]),
                        torch.stack([zero, zero, one])])
    return cm @ s @ cinv


def robust_var(res: torch.Tensor) -> torch.Tensor:
    """(2,) robust variance per coordinate of (M, 2) residuals (1.4826 MAD, floored)."""
    med = res.median(0).values
    return ((res - med).abs().median(0).values * 1.4826).clamp_min(1e-4) ** 2


def fit_turn(src: torch.Tensor, dst: torch.Tensor, c: torch.Tensor, *, q: Optional[float] = None,
              theta: Optional[float] = None, shift: Optional[torch.Tensor] = None, differences: bool = False,
              iterations: int = 8) -> Tuple[torch.Tensor, torch.Tensor, float]:
    """Fit a camera-turn step (:func:`turn_matrix`) mapping src (M, 2) to dst (M, 2), Huber IRLS.

    ``q`` (as ``Q``), ``theta`` and ``shift`` (tx, ty) are held fixed where
    given. With ``differences``, src and dst are (M, 2, 2) [frame, disk, xy]
    and the residual is that of each frame's red - blue vector: a machine
    error (both disks moved alike) cancels in it, so the turn and the focal
    term fitted this way do not absorb one (the shift is then barely
    measurable: hold it). Returns ``(params (4,), covariance of the free ones
    padded to (4, 4), sigma px)``.
    """
    free = ([0, 1] if shift is None else []) + ([2] if theta is None else []) + ([3] if q is None else [])
    t0 = (0.0, 0.0) if shift is None else (float(shift[0]), float(shift[1]))
    p = torch.tensor([t0[0], t0[1], 0.0 if theta is None else theta, 0.0 if q is None else q], dtype=torch.float64)
    if differences:
        ok = torch.isfinite(src).all(-1).all(-1) & torch.isfinite(dst).all(-1).all(-1)
    else:
        ok = torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1)
    src, dst = src[ok], dst[ok]
    cov = torch.zeros(4, 4, dtype=torch.float64)
    if src.shape[0] < 2:
        return p, cov + 1.0, math.nan
    target = dst[:, 0] - dst[:, 1] if differences else dst

    def resid(v: torch.Tensor) -> torch.Tensor:
        full = p.clone()
        full[free] = v
        moved = apply_model(turn_matrix(full, c)[None], src.reshape(1, -1, 2))[0].reshape(src.shape)
        if differences:
            moved = moved[:, 0] - moved[:, 1]
        return (moved - target).reshape(-1)

    w = torch.ones(target.numel(), dtype=torch.float64)
    v = p[free].clone()
    sigma = 1.0
    for _ in range(iterations):
        r = resid(v)
        sigma = max(float(1.4826 * r.abs().median()), 1e-3)
        w = torch.clamp(1.345 * sigma / r.abs().clamp_min(1e-12), max=1.0)
        j = torch.func.jacrev(resid)(v)
        g = (j * w[:, None]).T @ j + 1e-12 * torch.eye(len(free), dtype=torch.float64)
        step = torch.linalg.solve(g, -(j * w[:, None]).T @ r)
        if not bool(torch.isfinite(step).all()):
            break
        v = v + step
    r = resid(v)
    j = torch.func.jacrev(resid)(v)
    g = (j * w[:, None]).T @ j + 1e-12 * torch.eye(len(free), dtype=torch.float64)
    s2 = float((w * r.square()).sum() / max(float(w.sum()) - len(free), 1.0))
    cf = s2 * torch.linalg.inv(g)
    p[free] = v
    idx = torch.tensor(free)
    cov[idx[:, None], idx[None, :]] = cf
    return p, cov, math.sqrt(s2)


def _pair_residual(h: torch.Tensor, ref: torch.Tensor, cur: torch.Tensor) -> float:
    """Median norm of the red - blue residual of (M, 2, 2) pairs mapped by h (3, 3), px."""
    moved = apply_model(h[None], ref.reshape(1, -1, 2))[0].reshape(ref.shape)
    return float(((moved[:, 0] - moved[:, 1]) - (cur[:, 0] - cur[:, 1])).norm(dim=-1).median())


def first_as_turn(h_own: torch.Tensor, ref: torch.Tensor, cur: torch.Tensor, c: torch.Tensor, q: Optional[float],
                   ratio: float) -> Tuple[torch.Tensor, torch.Tensor, bool, str]:
    """The first segment as a camera turn: (h, cov (9, 9), accepted, sentence).

    ``ref``, ``cur``: (M, 2, 2) [frame, disk, xy]. The turn and the focal term
    (where ``q`` is None) come from the red - blue vectors, the shift from the
    positions with them held, so a machine error inside the segment only moves
    the shift (the segment's level). The turn is accepted where its median
    red - blue residual is at most ``ratio`` times that of the segment's own
    model ``h_own`` (+ 0.005 px); both are immune to machine errors.
    """
    src, dst = ref.reshape(-1, 2), cur.reshape(-1, 2)
    par, cov_pos, _ = fit_turn(src, dst, c, q=q)
    shape, cov_shape = par, cov_pos
    for _ in range(2):
        shape, cov_shape, _ = fit_turn(ref, cur, c, q=q, shift=par[:2], differences=True)
        par, cov_pos, _ = fit_turn(src, dst, c, q=float(shape[3]), theta=float(shape[2]))
    par = torch.cat([par[:2], shape[2:]])
    cov_p = torch.zeros(4, 4, dtype=torch.float64)
    cov_p[:2, :2], cov_p[2:, 2:] = cov_pos[:2, :2], cov_shape[2:, 2:]
    h = turn_matrix(par, c)
    med_t = _pair_residual(h, ref, cur)
    med_h = _pair_residual(h_own, ref, cur)
    ok = med_t <= ratio * med_h + 0.005
    why = (f"median red - blue residual {med_t:.4f} px against {med_h:.4f} px for its own model"
           + (f", focal term Q = {float(par[3]):.3f}" if q is None else ""))
    # Covariance of h's entries from the turn's parameters.
    jac = torch.func.jacrev(lambda v: turn_matrix(v, c).reshape(-1))(par)  # (9, 4)
    cov = jac @ cov_p @ jac.T
    return h / h[2, 2], cov, ok, why
