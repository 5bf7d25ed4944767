"""One camera model per segment between camera changes, chained across the changes.

The camera of a segment (the stretch of frames between two detected changes)
is a 3 x 3 map from reference-camera to current-camera image points
(:mod:`e2h_torch.camera_models`): ``rigid`` (the paper's), ``similarity``,
``affine`` or ``homography``, or ``auto``. Every segment's model is fitted to *all* its
correspondences: reference frame ``f`` against current frame ``f + offset``,
the red and the blue disk of every frame with both disks found in both runs
(:func:`~e2h_torch.camera_models.fit_camera_model`, Tukey IRLS).

``auto`` takes the smallest model that fits as well as the largest supported
one (:func:`select_models`, an F test).

A machine error (the stage off its programmed position) looks like a camera
change to a single segment's fit when it lasts for most of the segment. The
camera only changes at the detected changes, so each later segment is
*chained* to the one before (:func:`fit_segment_cameras`): the previous
segment's map followed by a camera step measured at the change. The step of
a homography segment is a turn of a pinhole camera about its centre
(:func:`~e2h_torch._camera_turn.turn_matrix`: shift, roll and the focal
term), other models take a rigid step. A machine error moves both disks
alike, so it leaves each frame's red - blue vector as it is: the step's
turn and the focal term come from the red - blue vectors of the whole
segment (with the positions where both agree). The step's shift comes from
the frames on each side of the change, where the residual after the change
must go on from the one before it along a line (a slow drift goes on across
the change), each side up to the first step in its residuals. A machine
error that goes on across the change is then kept, however long it is. One
that starts or ends exactly at the change is indistinguishable from a camera
change; where the chained shift and the segment's own frames disagree the
segment's note says so. The first segment is taken for the reference
camera turned where that fits its red - blue vectors about as well as its
own model (fewer parameters absorb less of a machine error); a machine
error that lasts for the whole first segment is indistinguishable from the
current camera's own offset.

:func:`confirm_changes` drops changes that only the rigid per-frame series
shows: under a homography the per-frame rigid fits drift smoothly as the
target sweeps the field, and a change is kept only where the segment models
on its two sides differ there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Mapping, Optional, Sequence, Tuple

import torch

from ._checks import check_choice, check_number
from .camera_models import (CHOICES, MODELS, N_PARAMS, apply_model, fit_camera_model, invert_model, local_rigid,
                            rigid_to_matrix, transfer_se)
from ._camera_turn import L_PX, first_as_turn, fit_turn, robust_var, turn_matrix
from .changes import CameraChange
from .geometry import image_center, rigid_from_pairs

__all__ = ["CAMERA_MODELS", "SegmentCameras", "segment_labels", "select_models", "fit_segment_cameras",
           "confirm_changes", "frame_rigid", "correct_with_models"]

#: The choices of ``camera_model`` (``translation`` is a fallback only).
CAMERA_MODELS = tuple(m for m in CHOICES if m != "translation")


@dataclass
class SegmentCameras:
    """The camera model of every segment.

    Attributes:
        labels: ``"s (frames a-b)"`` per segment.
        h: (S, 3, 3) reference -> current image map of each segment, px, float64.
        cov_h: (S, 9, 9) covariance of the entries of ``h``.
        model: the model used per segment.
        reason: per segment, why a larger model was refused ("" if none was).
        note: per segment, how its level was set and what the data cannot tell.
        sigma_px, rms_px: (S,) residual scale per coordinate and RMS residual of the segment's own fit.
        n_frames: (S,) frames with both disks in both runs.
        step_se_px: (S, 2) standard error of the chained level step at the change that starts the
            segment (NaN for the first segment and unchained segments).
    """

    labels: Tuple[str, ...]
    h: torch.Tensor
    cov_h: torch.Tensor
    step_se_px: torch.Tensor
    model: Tuple[str, ...]
    reason: Tuple[str, ...]
    note: Tuple[str, ...]
    n_frames: torch.Tensor
    sigma_px: torch.Tensor
    rms_px: torch.Tensor


def segment_labels(segment: torch.Tensor, frame: torch.Tensor, n_segments: int) -> List[str]:
    """``"s (frames a-b)"`` for each segment index (``"s (no frames)"`` where empty)."""
    out = []
    for s in range(n_segments):
        f = frame[segment == s]
        out.append(f"{s} (frames {int(f.min())}-{int(f.max())})" if f.numel() else f"{s} (no frames)")
    return out


def _points(red: torch.Tensor, blue: torch.Tensor) -> torch.Tensor:
    """(N, 2) red and (N, 2) blue -> (N, 2, 2) [frame, disk, xy]."""
    return torch.stack([red, blue], 1)


def _batched(ref: torch.Tensor, cur: torch.Tensor, groups: Sequence[torch.Tensor]
             ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows of each group (index tensors into the N frames) -> padded (G, 2L, 2) points and mask."""
    length = max([int(g.numel()) for g in groups] + [1])
    g_n = len(groups)
    r = torch.zeros(g_n, length, 2, 2, dtype=torch.float64)
    c = torch.zeros_like(r)
    m = torch.zeros(g_n, length, 2, dtype=torch.bool)
    for i, g in enumerate(groups):
        k = int(g.numel())
        if k:
            r[i, :k], c[i, :k], m[i, :k] = ref[g], cur[g], True
    return r.reshape(g_n, -1, 2), c.reshape(g_n, -1, 2), m.reshape(g_n, -1)


def _fit_groups(ref: torch.Tensor, cur: torch.Tensor, groups: Sequence[torch.Tensor], model: str,
                labels: Sequence[str], **fit_options):
    r, c, m = _batched(ref, cur, groups)
    return fit_camera_model(r, c, mask=m, model=model, segments=list(labels), **fit_options)


def _tukey(e: torch.Tensor) -> torch.Tensor:
    """Tukey biweights (N,) of (N, 2) residuals (the part both disks share, as a machine error moves them)."""
    sig = (1.4826 * (e - e.median(0).values).abs().median(0).values).clamp_min(1e-4)
    u = (e / (4.685 * sig)).square().sum(-1).clamp(max=1.0)
    return ((1.0 - u).square()).clamp_min(1e-6)


def _jump(r_b: torch.Tensor, r_a: torch.Tensor, t_b: torch.Tensor, t_a: torch.Tensor, iterations: int = 5
          ) -> Tuple[torch.Tensor, ...]:
    """The jump (2,) at a change of residuals that go on along a line, and its variance (2,).

    ``r_b``, ``r_a``: (N, 2, 2) residuals [frame, disk, xy] before and after
    the change at times ``t_b``, ``t_a`` (N,). A level per side and disk, one
    slope per coordinate shared by both sides, fitted with Tukey weights per
    frame on the part both disks share (a machine error moves them alike; a
    short one inside a side is an outlier there). The jump is the difference
    of the two sides' lines at one time.
    """
    r = torch.cat([r_b, r_a])
    t = torch.cat([t_b, t_a]).to(torch.float64)
    side = torch.cat([torch.zeros(len(t_b), dtype=torch.bool), torch.ones(len(t_a), dtype=torch.bool)])
    # Start from the sides' medians (no slope), so that the first weights already drop a machine error that
    # covers a minority of a side.
    med = torch.where(side[:, None, None], r_a.median(0).values, r_b.median(0).values)
    w = _tukey((r - med).mean(1))
    for it in range(iterations + 1):
        stats = []
        for m in (~side, side):
            ws = w[m] / w[m].sum()
            tm = (ws * t[m]).sum()
            rm = (ws[:, None, None] * r[m]).sum(0)
            stats.append((tm, rm))
        d = torch.where(side, t - stats[1][0], t - stats[0][0])
        centred = r - torch.where(side[:, None, None], stats[1][1], stats[0][1])
        sxx = 2.0 * float((w * d * d).sum())
        slope = ((w * d)[:, None, None] * centred).sum((0, 1)) / sxx if sxx > 0 else torch.zeros(2, dtype=torch.float64)
        fitted = centred - slope * d[:, None, None]
        if it == iterations:
            break
        w = _tukey(fitted.mean(1))
    v = robust_var(fitted.reshape(-1, 2))
    (tb, lb), (ta, la) = stats
    gap = float(ta - tb)
    n_b, n_a = float(w[~side].sum()), float(w[side].sum())
    var_b = v / sxx * gap * gap if sxx > 0 else torch.zeros(2, dtype=torch.float64)
    jump = (la - lb).mean(0) - slope * gap
    var_jump = v * (0.5 / n_b + 0.5 / n_a) + var_b
    return jump, var_jump


def _clean_length(e: torch.Tensor, min_rows: int = 3, z_max: float = 5.0) -> int:
    """Rows from the start of (N, 2) residuals before the first step in them.

    ``e`` runs from a change outwards (one row per frame: the residual both
    disks share). Each split is tested by a line + step fit (the step's
    ``|t| > z_max`` against that fit's residual scatter); the series
    is cut at the most significant step and tested again, so a drift (a line)
    is no step, and a machine error that starts or ends inside the stretch
    ends it.
    """
    n = int(e.shape[0])
    while n >= 2 * min_rows:
        x = e[:n]
        t = torch.arange(n, dtype=torch.float64)
        ks = torch.arange(min_rows, n - min_rows + 1)
        step = (t[None, :] >= ks[:, None]).to(torch.float64)  # (K, n)
        design = torch.stack([torch.ones_like(step), t.expand_as(step), step], -1)  # (K, n, 3)
        gram_inv = torch.linalg.inv(design.transpose(1, 2) @ design)
        coef = gram_inv @ design.transpose(1, 2) @ x  # (K, 3, 2)
        sig = ((x - design @ coef).square().sum(1) / (n - 3)).sqrt().clamp_min(1e-6)  # (K, 2)
        z = (coef[:, 2].abs() / (sig * gram_inv[:, 2, 2, None].sqrt())).amax(-1)
        k = int(torch.argmax(z))
        if float(z[k]) <= z_max:
            break
        n = int(ks[k])
    return n


def _step_jump(h_prev: torch.Tensor, h_next: torch.Tensor, ref: torch.Tensor, cur: torch.Tensor,
               before: torch.Tensor, after: torch.Tensor, min_rows: int = 3
               ) -> Tuple[int, int, torch.Tensor, torch.Tensor]:
    """How far the estimate of a camera step is off, the machine error carried across the change.

    ``before`` and ``after`` are the rows (index tensors, in order; the row
    number stands for time) of the segments before and after the change. The
    residuals of the previous map ``h_prev`` (3 x 3) before the change and of
    the estimate ``h_next`` of the map after it are taken for a machine error
    that goes on smoothly across the change (:func:`_jump`: a line on each
    side with one shared slope, so a slow drift is carried on instead of being
    taken for the camera step); what jumps at the change is the estimate's
    error. Each side's line runs from the change to the first step in its
    residuals (:func:`_clean_length`): a machine error that starts or ends
    there is not carried across.

    Returns:
        ``(rows used before, rows used after, jump (2,) px, its variance (2,))``:
        ``h_next``'s shift must grow by ``jump``.
    """
    def resid(m: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return cur[r] - apply_model(m[None], ref[r].reshape(1, -1, 2))[0].reshape(-1, 2, 2)

    r_b, r_a = resid(h_prev, before), resid(h_next, after)
    n_b = max(_clean_length(r_b.mean(1).flip(0), min_rows), min(min_rows, len(before)))
    n_a = max(_clean_length(r_a.mean(1), min_rows), min(min_rows, len(after)))
    t_b, t_a = before.to(torch.float64), after.to(torch.float64)
    jump, var = _jump(r_b[-n_b:], r_a[:n_a], t_b[-n_b:], t_a[:n_a])
    return n_b, n_a, jump, var


def _focal_term(h: torch.Tensor, ref: torch.Tensor, cur: torch.Tensor, rows: Sequence[torch.Tensor],
                have: Sequence[int], c: torch.Tensor, min_rows: int, proj: Sequence[bool]) -> Tuple[float, str]:
    """The camera's ``Q = L^2 / f^2`` from the camera steps into the homography segments.

    Each step's turn and focal term are fitted to the red - blue vectors of
    its segment with the shift held at the change's (:func:`_step_jump`), so
    a machine error inside the segment cannot pass for the focal term; the
    result is their inverse-variance mean, at least 0.
    """
    vals, ws = [], []
    for j in range(1, len(have)):
        if not proj[j]:
            continue
        s, p = have[j], have[j - 1]
        src = apply_model(h[p][None], ref[rows[s]].reshape(1, -1, 2))[0]
        dst = cur[rows[s]].reshape(-1, 2)
        par, cov, _ = fit_turn(src, dst, c)
        # Hold the shift at the change's (continuity of the machine error) and take the turn and the focal term
        # from the red - blue vectors, so a long machine error inside the segment cannot pass for the focal term.
        pairs = src.reshape(-1, 2, 2)
        for _ in range(3):
            jump = _step_jump(h[p], turn_matrix(par, c) @ h[p], ref, cur, rows[p], rows[s], min_rows)[2]
            par, cov, _ = fit_turn(pairs, cur[rows[s]], c, shift=par[:2] + jump, differences=True)
        var = float(cov[3, 3])
        if math.isfinite(float(par[3])) and var > 0:
            vals.append(float(par[3]))
            ws.append(1.0 / var)
    if not vals:
        return 0.0, "rigid steps (the focal length is not measurable)"
    qq = max(sum(v * w for v, w in zip(vals, ws)) / sum(ws), 0.0)
    se = math.sqrt(1.0 / sum(ws))
    f = L_PX / math.sqrt(qq) if qq > 0 else math.inf
    return qq, f"steps as camera turns with a focal length of {f:.0f} px (Q = {qq:.3f} +- {se:.3f})"


def select_models(ref: torch.Tensor, cur: torch.Tensor, groups: Sequence[torch.Tensor], model: str,
                  labels: Sequence[str], *, f_crit: float = 10.0, **fit_options) -> List[tuple]:
    """The model of each group of frames: an explicit one, or for ``auto`` the smallest that fits as well.

    ``auto`` fits every model the group's point spread supports (rigid ...
    the largest, :func:`~e2h_torch.camera_models.model_support`) and takes the
    smallest model ``m`` whose residual sum ``RSS = sigma^2 (2n - k)`` is not
    decisively above the largest model's ``L``: ``F = ((RSS_m - RSS_L) / (k_L -
    k_m)) / sigma_L^2 <= f_crit``. A model that only fits the noise better
    is refused, with the figures in the reason.

    Returns:
        Per group ``(h (3, 3), cov_h (9, 9), model, reason, sigma_px, rms_px)``.
    """
    top = _fit_groups(ref, cur, groups, model, labels, **fit_options)
    out = [(top.h[j].cpu(), top.cov_h[j].cpu(), top.model[j], top.reason[j], float(top.sigma_px[j]),
            float(top.rms_px[j])) for j in range(len(groups))]
    if model != "auto":
        return out
    fits = {}
    for m in ("rigid", "similarity", "affine"):
        idx = [j for j in range(len(groups)) if MODELS.index(top.model[j]) > MODELS.index(m)]
        if idx:
            fits[m] = (idx, _fit_groups(ref, cur, [groups[j] for j in idx], m, [labels[j] for j in idx],
                                        **fit_options))
    for j in range(len(groups)):
        big = top.model[j]
        n = int(top.n_points[j])
        sig_l = float(top.sigma_px[j])
        rss_l = sig_l ** 2 * max(2 * n - N_PARAMS[big], 1)
        for m in ("rigid", "similarity", "affine"):
            if m not in fits or j not in fits[m][0]:
                continue
            f = fits[m][1]
            i = fits[m][0].index(j)
            sig_m = float(f.sigma_px[i])
            rss_m = sig_m ** 2 * max(2 * n - N_PARAMS[m], 1)
            stat = (rss_m - rss_l) / (N_PARAMS[big] - N_PARAMS[m]) / max(sig_l ** 2, 1e-12)
            if stat <= f_crit:
                refused = ", ".join(x for x in MODELS[MODELS.index(m) + 1:MODELS.index(big) + 1])
                why = (f"{refused} refused: residual scale {sig_l:.4f} px against {sig_m:.4f} px for {m} "
                       f"(F = {stat:.1f} <= {f_crit:g})")
                reason = "; ".join(r for r in (top.reason[j], why) if r)
                out[j] = (f.h[i].cpu(), f.cov_h[i].cpu(), m, reason, sig_m, float(f.rms_px[i]))
                break
    return out


def _turn_by_positions(seg_src: torch.Tensor, seg_cur: torch.Tensor, c: torch.Tensor, par: torch.Tensor,
                       t: torch.Tensor) -> Tuple[float, float]:
    """The turn of a step from the positions, a line in time taken out: ``(theta rad, variance)``.

    One Gauss-Newton step in ``theta`` from ``par`` (4,) on the residuals of
    the (M, 2, 2) points ``seg_cur`` against the step applied to ``seg_src``
    (2M, 2), with a line in time ``t`` (M,) per coordinate, shared by both
    disks, removed from the residuals and from their derivative: a machine
    error that drifts along a line does not pull the turn.
    """
    m = seg_cur.shape[0]

    def mapped(th: torch.Tensor) -> torch.Tensor:
        full = torch.cat([par[:2], th.reshape(1), par[3:]])
        return apply_model(turn_matrix(full, c)[None], seg_src[None])[0].reshape(m, 2, 2)

    th0 = par[2].clone()
    r = seg_cur - mapped(th0)
    g = torch.func.jacrev(mapped)(th0)  # (M, 2, 2)
    x = torch.stack([torch.ones_like(t), t - t.mean()], 1)  # (M, 2)
    proj = x @ torch.linalg.pinv(x)  # (M, M)

    def detrend(v: torch.Tensor) -> torch.Tensor:
        return v - torch.einsum("ij,jk->ik", proj, v.mean(1))[:, None, :]

    r_t, g_t = detrend(r), detrend(g)
    gg = float((g_t * g_t).sum())
    if not gg > 0:
        return float(th0), math.inf
    d = float((g_t * r_t).sum()) / gg
    v = robust_var((r_t - g_t * d).reshape(-1, 2))
    return float(th0) + d, float(v.mean()) / gg


def _step_turn(seg_src: torch.Tensor, seg_cur: torch.Tensor, c: torch.Tensor, q: float, shift: torch.Tensor,
               t: torch.Tensor, agree: float = 2.0) -> Tuple[torch.Tensor, str]:
    """The turn of a camera step over a whole segment, with its shift held: (params (4,), how it was set).

    ``seg_src`` (2M, 2): the previous map of the segment's reference points;
    ``seg_cur`` (M, 2, 2) the current ones; ``t`` (M,) their times. The turn
    from the red - blue vectors is immune to machine errors (both disks moved
    alike); the one from the positions (:func:`_turn_by_positions`, immune
    to a drift along a line) has the field as its lever and is several times
    less noisy, but a machine error that jumps inside the segment pulls it.
    Where the two agree within ``agree`` standard errors of their
    difference, their inverse-variance mean is taken, otherwise the red -
    blue one.
    """
    by_diff, cov_d, _ = fit_turn(seg_src.reshape(-1, 2, 2), seg_cur, c, q=q, shift=shift, differences=True)
    th_p, v_p = _turn_by_positions(seg_src, seg_cur, c, by_diff, t)
    v_d = float(cov_d[2, 2])
    gap = th_p - float(by_diff[2])
    if not (v_d > 0 and 0 < v_p < math.inf) or abs(gap) > agree * math.sqrt(v_d + v_p):
        return by_diff, "from the red - blue vectors of the whole segment"
    out = by_diff.clone()
    out[2] = (by_diff[2] / v_d + th_p / v_p) / (1.0 / v_d + 1.0 / v_p)
    return out, "from the whole segment (its red - blue vectors and positions agree)"


def _chain(h: torch.Tensor, cov: torch.Tensor, ref: torch.Tensor, cur: torch.Tensor, rows: Sequence[torch.Tensor],
           have: Sequence[int], c: torch.Tensor, qs: Sequence[float], min_rows: int, n_sigma: float
           ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, List[str]]:
    """Each later segment = the camera step at its change applied to the previous segment's model.

    The step's turn comes from the whole segment (:func:`_step_turn`), its
    shift from the frames on each side of the change (:func:`_step_jump`),
    where the residual after the change must go on from the one before it
    (the machine error goes on across it, a slow drift included).

    Returns:
        ``(h, cov, step_se (S, 2), one note per later segment)``.
    """
    h, cov = h.clone(), cov.clone()
    step_se = torch.full((h.shape[0], 2), math.nan, dtype=torch.float64)
    lines = []
    for j in range(1, len(have)):
        s, p = have[j], have[j - 1]
        q = float(qs[j])
        seg_src = apply_model(h[p][None], ref[rows[s]].reshape(1, -1, 2))[0]
        full, _, _ = fit_turn(seg_src, cur[rows[s]].reshape(-1, 2), c, q=q)
        # The shift from the frames at the change (the machine error carried across it), the turn from the
        # red - blue vectors of the whole segment (a machine error moves both disks alike and cancels there).
        turn, how = full, ""
        for _ in range(4):
            n_b, n_a, jump, var = _step_jump(h[p], turn_matrix(turn, c) @ h[p], ref, cur, rows[p], rows[s],
                                             min_rows)
            turn, how = _step_turn(seg_src, cur[rows[s]], c, q, turn[:2] + jump, rows[s].to(torch.float64))
        win = turn
        h[s] = turn_matrix(win, c) @ h[p]
        h[s] = h[s] / h[s][2, 2]
        at = ref[rows[p][-n_b:]].reshape(1, -1, 2).mean(1, keepdim=True)
        prev_var = transfer_se(h[p][None], cov[p][None], at)[0, 0].square()
        cov[s] = cov[p].clone()
        cov[s][2, 2] += float(var[0] + prev_var[0])
        cov[s][5, 5] += float(var[1] + prev_var[1])
        step_se[s] = var.sqrt()
        shift = win[:2] - full[:2]
        z = float((shift.abs() / var.sqrt()).max())
        note = (f"chained: camera step at the change (turn {math.degrees(float(turn[2])):+.4f} deg {how}, shift "
                f"({float(win[0]):+.3f}, {float(win[1]):+.3f}) px from {n_b} + {n_a} frames at the change, {{q}}); "
                "the segment's own frames would put the shift "
                f"({float(shift[0]):+.3f}, {float(shift[1]):+.3f}) px away")
        if z > n_sigma:
            note += (f" ({z:.1f} standard errors): a machine error that goes on across the change is kept; one "
                     "that starts or ends exactly at the change would be taken for camera, and the data cannot "
                     "tell these apart")
        lines.append(note)
    return h, cov, step_se, lines


def fit_segment_cameras(
    ref_red: torch.Tensor, ref_blue: torch.Tensor, cur_red: torch.Tensor, cur_blue: torch.Tensor,
    valid: torch.Tensor, segment: torch.Tensor, frame: torch.Tensor, image_size: Tuple[int, int], *,
    model: str = "auto", chain: bool = True, focal_px: Optional[float] = None, turn_ratio: float = 1.25,
    f_crit: float = 10.0,
    min_rows: int = 3, n_sigma: float = 3.0, fit_options: Optional[Mapping[str, object]] = None,
) -> SegmentCameras:
    """Fit one camera model per segment and chain each to the one before.

    Args:
        ref_red, ref_blue, cur_red, cur_blue: (N, 2) centres of the aligned
            frames, px (reference frame f, current frame f + offset).
        valid: (N,) bool: both disks found in both runs.
        segment: (N,) int64 segment of each row (0, 1, ... in order).
        frame: (N,) current frame numbers (for the labels).
        image_size: (H, W), px (the centre of the camera-turn steps).
        model: ``auto`` or one of ``rigid, similarity, affine, homography``.
            An explicit model that a segment cannot support raises a
            ``ValueError`` naming the segment and its frames.
        chain: set each later segment's level at its change (see the module
            doc); False: every segment from its own fit alone.
        focal_px: the camera's focal length, px, for the camera-turn steps
            (None: estimated from the steps between the segments' own fits;
            a long machine error after a change then biases it a little).
        f_crit: ``auto`` takes a larger model only where it lowers the
            residual decisively (:func:`select_models`).
        turn_ratio: with a homography, the first segment's camera is taken
            for the reference camera turned (:func:`turn_matrix`, 3
            parameters and the focal term of the steps) when that leaves a
            median residual at most ``turn_ratio`` times the homography's
            (+ 0.005 px): fewer parameters absorb less of a machine error.
        min_rows: fewest frames on each side of a change that set the chained
            level; more are used up to the first step in the residuals
            (a machine error that starts or ends there).
        n_sigma: a chained level that differs from the segment's own fit by
            more than this many standard errors gets a note.
        fit_options: extra keyword arguments of :func:`fit_camera_model`.

    Returns:
        :class:`SegmentCameras`. Segments without a valid frame borrow the
        nearest earlier (else later) segment's model.
    """
    check_choice(model, "model", CAMERA_MODELS)
    check_number(min_rows, "min_rows", minimum=1, integer=True)
    check_number(n_sigma, "n_sigma", minimum=0.0, strict=True)
    if focal_px is not None:
        check_number(focal_px, "focal_px", minimum=0.0, strict=True)
    ref = _points(ref_red, ref_blue).detach().to("cpu", torch.float64)
    cur = _points(cur_red, cur_blue).detach().to("cpu", torch.float64)
    valid = valid.detach().cpu().bool()
    segment = segment.detach().cpu()
    n_seg = int(segment.max()) + 1 if segment.numel() else 1
    labels = segment_labels(segment, frame.cpu(), n_seg)
    rows = [torch.nonzero((segment == s) & valid).flatten() for s in range(n_seg)]
    have = [s for s in range(n_seg) if rows[s].numel()]
    if not have:
        raise ValueError("the camera cannot be measured: no frame has both disks in both runs")
    fits = select_models(ref, cur, [rows[s] for s in have], model, [labels[s] for s in have], f_crit=f_crit,
                         **dict(fit_options or {}))
    h = torch.zeros(n_seg, 3, 3, dtype=torch.float64)
    cov = torch.zeros(n_seg, 9, 9, dtype=torch.float64)
    models, reasons, notes = [""] * n_seg, [""] * n_seg, [""] * n_seg
    sigma, rms = torch.full((n_seg,), math.nan, dtype=torch.float64), torch.full((n_seg,), math.nan,
                                                                                  dtype=torch.float64)
    step_se = torch.full((n_seg, 2), math.nan, dtype=torch.float64)
    c_img = image_center(*image_size, dtype=torch.float64)
    for j, s in enumerate(have):
        h[s], cov[s], models[s], reasons[s], sigma[s], rms[s] = fits[j]
        notes[s] = f"own fit to {rows[s].numel()} frames"
        if models[s] == "rigid":
            # The paper's estimate: the median of the per-frame rigid fits (robust to a long minority stretch).
            raw, _ = rigid_from_pairs(ref[rows[s], 0], ref[rows[s], 1], cur[rows[s], 0], cur[rows[s], 1], c_img)
            med = raw.median(0).values
            h[s] = rigid_to_matrix(med[[1, 2, 0]][None], *image_size)[0]
            notes[s] = f"median of the per-frame rigid fits of {rows[s].numel()} frames"
    for s in range(n_seg):
        if s not in have:
            k = max([k for k in have if k < s], default=min(have))
            h[s], cov[s], models[s] = h[k], cov[k], models[k]
            reasons[s] = f"no frame with both disks in both runs; segment {labels[k]}'s model is used"
            notes[s] = "borrowed"
    c = image_center(*image_size, dtype=torch.float64)
    # Steps into a segment whose own model is a homography are camera turns with the camera's focal term.
    proj = [model in ("auto", "homography") and models[k] == "homography" for k in have]
    q, q_note = 0.0, "rigid steps"
    steps_turn = chain and any(proj[1:] + [proj[0] and focal_px is not None])
    first_turn = chain and model in ("auto", "homography") and (proj[0] or any(proj[1:]))
    first = have[0]
    h_own, cov_own, note_own = h[first].clone(), cov[first].clone(), notes[first]
    # The focal term is measured through the first segment's map and the first segment is tried as a camera
    # turn with that focal term: two rounds, so a machine error that its own fit absorbed does not bias it.
    for _ in range(2 if (steps_turn and first_turn and focal_px is None) else 1):
        if steps_turn:
            if focal_px is not None:
                q = (L_PX / float(focal_px)) ** 2
                q_note = f"steps as camera turns with the given focal length {focal_px:g} px"
            else:
                q, q_note = _focal_term(h, ref, cur, rows, have, c, min_rows, proj)
        if first_turn:
            # Whatever its own fit chose (a long machine error can make a larger model fit better), the first
            # segment is taken for the reference camera turned where that fits about as well.
            turn, turn_cov, ok, why = first_as_turn(h_own, ref[rows[first]], cur[rows[first]], c,
                                                     q if (any(proj[1:]) or focal_px is not None) else None,
                                                     turn_ratio)
            if ok:
                h[first] = turn
                cov[first] = turn_cov
                models[first] = "homography" if float(turn[2, 0].abs() + turn[2, 1].abs()) > 0 else "rigid"
                notes[first] = f"the reference camera turned (3 parameters and the focal term): {why}"
            else:
                h[first], cov[first] = h_own, cov_own
                notes[first] = note_own + f" (not a camera turn: {why})"
    if chain and len(have) > 1:
        qs = [q if proj[k] else 0.0 for k in range(len(have))]
        h, cov, step_se, lines = _chain(h, cov, ref, cur, rows, have, c, qs, min_rows, n_sigma)
        for k in range(1, len(have)):
            s_, p_ = have[k], have[k - 1]
            models[s_] = "homography" if (qs[k] > 0 or models[p_] == "homography") else models[p_]
            notes[s_] = lines[k - 1].replace("{q}", q_note if proj[k] else "a rigid step")
    return SegmentCameras(labels=tuple(labels), h=h, cov_h=cov, step_se_px=step_se, model=tuple(models),
                          reason=tuple(reasons), note=tuple(notes), n_frames=torch.tensor([int(r.numel()) for r in rows]),
                          sigma_px=sigma, rms_px=rms)


def frame_rigid(cams: SegmentCameras, segment: torch.Tensor, ref_red: torch.Tensor, ref_blue: torch.Tensor,
                valid_ref: torch.Tensor, image_size: Tuple[int, int]) -> Tuple[torch.Tensor, torch.Tensor]:
    """Local rigid equivalent of each frame's segment model at the target's reference position.

    The point is the reference midpoint of the frame (the segment's mean
    midpoint where the reference has no target), the direction its red - blue
    axis, so ``dtheta`` is the change of the measured theta.

    Returns:
        ``(camera (N, 3), se (N, 3))``: ``(dtheta_deg, dx_px, dy_px)`` and standard errors.
    """
    h_img, w_img = image_size
    segment = segment.cpu()
    rr = ref_red.detach().to("cpu", torch.float64)
    rb = ref_blue.detach().to("cpu", torch.float64)
    ok = valid_ref.cpu() & torch.isfinite(rr).all(-1) & torch.isfinite(rb).all(-1)
    mid = 0.5 * (rr + rb)
    fallback = image_center(h_img, w_img)
    for s in range(cams.h.shape[0]):
        sel = (segment == s) & ok
        fill = mid[sel].mean(0) if bool(sel.any()) else fallback
        mid = torch.where(((segment == s) & ~ok)[:, None], fill, mid)
    d = rr - rb
    ang = torch.where(ok, torch.rad2deg(torch.atan2(d[:, 1], d[:, 0])), torch.zeros(()))
    h = cams.h[segment]
    val, se = local_rigid(h, mid, h_img, w_img, cov_h=cams.cov_h[segment], direction_deg=ang)
    order = [2, 0, 1]
    return val[:, order], se[:, order]


def correct_with_models(cur_red: torch.Tensor, cur_blue: torch.Tensor, h: torch.Tensor
                        ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Undo per-frame camera models on the current centres: ``H^-1 p`` (NaN stays NaN).

    Args:
        cur_red, cur_blue: (T, 2) px; h: (T, 3, 3) reference -> current.
    """
    inv = invert_model(h.to(torch.float64))
    out = []
    for p in (cur_red, cur_blue):
        q = apply_model(inv, torch.nan_to_num(p.to(torch.float64))[:, None])[:, 0]
        out.append(torch.where(torch.isfinite(p), q.to(p.dtype), p))
    return out[0], out[1]


def _step_at_changes(ref: torch.Tensor, cur: torch.Tensor, valid: torch.Tensor, cuts: Sequence[int],
                     image_size: Tuple[int, int], model: str
                     ) -> Tuple[torch.Tensor, torch.Tensor, List[str], torch.Tensor]:
    """Local rigid step (dtheta_deg, dx_px, dy_px), its SE, the models and Chow's F at each cut."""
    n = ref.shape[0]
    edges = [0] + list(cuts) + [n]
    groups = [torch.arange(a, b)[valid[a:b]] for a, b in zip(edges[:-1], edges[1:])]
    fit = _fit_groups(ref, cur, groups, model, [str(k) for k in range(len(groups))])
    pts, ang = [], []
    for k, cut in enumerate(cuts):
        near = torch.arange(max(0, cut - 3), min(n, cut + 3))
        near = near[valid[near]] if bool(valid[near].any()) else groups[k][-1:]
        mid = 0.5 * (ref[near, 0] + ref[near, 1]).mean(0)
        d = (ref[near, 0] - ref[near, 1]).mean(0)
        pts.append(mid)
        ang.append(torch.rad2deg(torch.atan2(d[1], d[0])))
    pt, an = torch.stack(pts), torch.stack(ang)
    h_img, w_img = image_size
    va, sa = local_rigid(fit.h[:-1].cpu(), pt, h_img, w_img, cov_h=fit.cov_h[:-1].cpu(), direction_deg=an)
    vb, sb = local_rigid(fit.h[1:].cpu(), pt, h_img, w_img, cov_h=fit.cov_h[1:].cpu(), direction_deg=an)
    order = [2, 0, 1]
    chow = torch.tensor([_chow(ref, cur, groups[k], groups[k + 1], fit.model[k], fit.model[k + 1])
                         for k in range(len(cuts))], dtype=torch.float64)
    return (vb - va)[:, order], (sa.square() + sb.square()).sqrt()[:, order], list(fit.model), chow


def _chow(ref: torch.Tensor, cur: torch.Tensor, left: torch.Tensor, right: torch.Tensor, model_l: str,
          model_r: str) -> float:
    """Chow's F: do two maps (one per side of a change) fit decisively better than one over both?

    The smaller of the two sides' models is fitted to each side and to both
    together; ``F = ((RSS_joint - RSS_l - RSS_r) / k) / ((RSS_l + RSS_r) /
    (2 n - 2 k))`` with the plain residual sums (``n`` correspondences, ``k``
    parameters). A smooth drift of the per-frame rigid fits under one
    homography gives ``F`` near 1; a camera change, however noisy the frames
    (vibration), a large one.
    """
    m = MODELS[min(MODELS.index(model_l), MODELS.index(model_r))]
    if m not in CAMERA_MODELS:  # a side with points in one spot (or a single frame): no evidence either way
        return 0.0
    sides = _fit_groups(ref, cur, [left, right], m, ["left", "right"])
    joint = _fit_groups(ref, cur, [torch.cat([left, right])], m, ["both"])
    k = N_PARAMS[m]
    rss_s = float(sides.residuals.square().sum())
    rss_j = float(joint.residuals.square().sum())
    dof = 2 * int(sides.n_points.sum()) - 2 * k
    if dof <= 0 or rss_s <= 0:
        return math.inf if rss_j > rss_s else 0.0
    return ((rss_j - rss_s) / k) / (rss_s / dof)


def confirm_changes(
    ref_red: torch.Tensor, ref_blue: torch.Tensor, cur_red: torch.Tensor, cur_blue: torch.Tensor,
    valid: torch.Tensor, changes: Sequence[CameraChange], image_size: Tuple[int, int], *, model: str = "auto",
    n_sigma: float = 5.0, min_step: Sequence[float] = (0.05, 0.5, 0.5), f_crit: float = 25.0,
) -> Tuple[List[CameraChange], List[str]]:
    """Keep the changes at which the neighbouring segments' camera models differ.

    The segments on both sides of each change get their own model (``model``;
    ``auto`` where an explicit one is not supported by a short stretch); the
    step is the difference of their local rigid equivalents at the target's
    position at the change, ``(dtheta_deg, dx_px, dy_px)``. A change stays
    when, in some channel, ``|step| > min_step``, and the step is
    significant: ``|step| > n_sigma * SE`` in some channel, or two maps fit
    the two sides decisively better than one over both (Chow's ``F >
    f_crit``, :func:`_chow`: the test that holds up when vibration makes the
    segment models' standard errors large). Otherwise the least significant
    such change is dropped and the rest are tested again. Under a homography
    the per-frame rigid fits drift as the target sweeps the field; the two
    segment models then agree at the change.

    Returns:
        ``(kept changes, one line per dropped change)``.
    """
    kept = list(changes)
    dropped: List[str] = []
    if not kept:
        return kept, dropped
    ref = _points(ref_red, ref_blue).detach().to("cpu", torch.float64)
    cur = _points(cur_red, cur_blue).detach().to("cpu", torch.float64)
    valid = valid.detach().cpu().bool()
    ms = torch.as_tensor(list(min_step), dtype=torch.float64)
    fit_model = "auto" if model != "rigid" else "rigid"
    while kept:
        step, se, models, chow = _step_at_changes(ref, cur, valid, [c.index for c in kept], image_size, fit_model)
        size = (step.abs() / ms.clamp_min(1e-12)).amax(1)
        signif = torch.maximum((step.abs() / (n_sigma * se).clamp_min(1e-12)).amax(1), chow / f_crit)
        z = torch.minimum(size, signif)
        k = int(torch.argmin(z))
        if float(z[k]) > 1.0:
            break
        c = kept.pop(k)
        dropped.append(f"frame {c.frame}: the {models[k]} and {models[k + 1]} models on its two sides agree there "
                       f"(step {float(step[k, 1]):+.3f}, {float(step[k, 2]):+.3f} px, {float(step[k, 0]):+.4f} deg; "
                       f"Chow F = {float(chow[k]):.1f})")
    return kept, dropped
