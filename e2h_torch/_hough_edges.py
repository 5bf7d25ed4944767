"""Circle Hough on images: the grey image, its sparse edge points, and the transform at one resolution (private).

The edge points (stage 1 of the transform) come from OpenCV's kernels where
they apply, else from the torch ops (``_edges_opencv.dense_edge_points``); with
``skip_flat``, only where a mostly flat image is not flat (the torch ops on its
active tiles, OpenCV's in the window of its active rows and columns). They are
computed on sub-batches of at most :data:`EDGE_CHUNK_PIXELS` pixels: only the
sparse points are kept.
"""
from __future__ import annotations

from typing import List

import torch

from ._edges_opencv import dense_edge_points
from ._hough_search import HoughParams, HoughResult, search
from ._hough_vote import EdgePoints, unit_edge_strength
from .colour import rgb_to_grey

#: hough_circles computes edge features on sub-batches of at most this many
#: pixels (at least one image), bounding their temporary memory.
EDGE_CHUNK_PIXELS = 1 << 22


def grey(input: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) float grey of a grey or RGB, uint8 or float image (16-bit floats as float32)."""
    g = rgb_to_grey(input)
    return g.float() if g.dtype in (torch.float16, torch.bfloat16) else g


def edge_grey(input: torch.Tensor, backend: str, skip_flat: bool) -> torch.Tensor:
    """The (B, 1, H, W) grey the edge points are computed from: uint8 grey as it is where only OpenCV's kernels
    read it (they scale it by 1 / 255 themselves: no float copy), else :func:`grey`."""
    if backend == "opencv" and not skip_flat and input.dtype == torch.uint8 and input.shape[1] == 1:
        return input
    return grey(input)


def detect(image: torch.Tensor, params: HoughParams) -> HoughResult:
    """The transform at one resolution on (B >= 1, 1, H, W) ``image``, the :func:`edge_grey` of the input
    (unchecked; ``params.backend`` resolved). The coarse stage (``params.coarse``) keeps its edge points at
    their pixel centres: the fine stage localises the edges again at full resolution."""
    unit = unit_edge_strength(params.sigma)
    b, _, h, w = image.shape
    # edge features in sub-batches of <= EDGE_CHUNK_PIXELS pixels: their
    # temporaries dominate the peak memory; only the sparse edge points are kept
    step = max(1, EDGE_CHUNK_PIXELS // (h * w))
    parts, sizes = [], []
    for i in range(0, b, step):
        part = image[i:i + step]
        parts.append(_edge_points(part, params, unit))
        sizes.append(part.shape[0])
    del image
    pts = merge_points(parts, h, w, sizes)
    del parts
    return search(pts, b, h, w, params)


def _edge_points(part: torch.Tensor, params: HoughParams, unit: float) -> EdgePoints:
    return dense_edge_points(part, params.low_threshold, params.high_threshold, params.sigma, params.relative, unit,
                             params.backend, not params.coarse, skip_flat=params.skip_flat)


def merge_points(parts: List[EdgePoints], h: int, w: int, sizes: List[int]) -> EdgePoints:
    """Concatenate the edge points of sub-batches (image indices shifted; still sorted by flat pixel index)."""
    if len(parts) == 1:
        return parts[0]
    fields: List[List[torch.Tensor]] = [[] for _ in EdgePoints._fields]
    b0 = 0
    for p, nb in zip(parts, sizes):
        for i, name in enumerate(EdgePoints._fields):
            t = getattr(p, name)
            if name == "batch":
                t = t + b0
            elif name == "flat":
                t = t + b0 * h * w
            fields[i].append(t)
        b0 += nb
    return EdgePoints(*(torch.cat(f) for f in fields))
