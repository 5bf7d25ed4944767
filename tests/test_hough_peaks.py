"""Tests of the peak helpers of the circle Hough transform against slow reference loops."""
from __future__ import annotations

import pytest
import torch

from e2h_torch._hough_peaks import greedy_min_distance


def greedy_reference(xy, score, alive, min_distance):
    """The obvious loop: visit candidates by decreasing score, keep one unless a kept one is too close."""
    b, c = score.shape
    out = torch.zeros(b, c, dtype=torch.bool)
    for i in range(b):
        order = sorted((j for j in range(c) if alive[i, j]), key=lambda j: -float(score[i, j]))
        kept = []
        for j in order:
            if all(float(((xy[i, j] - xy[i, k]) ** 2).sum()) >= min_distance ** 2 for k in kept):
                kept.append(j)
        out[i, kept] = True
    return out


@pytest.mark.parametrize("seed", range(6))
def test_greedy_min_distance_matches_the_loop(seed):
    g = torch.Generator().manual_seed(seed)
    b, c = 5, 40
    # clustered candidates: long chains of suppressions (each within min_distance of the next)
    xy = torch.rand(b, c, 2, generator=g) * (10.0 + 20.0 * seed)
    score = torch.rand(b, c, generator=g)
    alive = torch.rand(b, c, generator=g) > 0.2
    got = greedy_min_distance(xy, score, alive, 4.0)
    assert got.equal(greedy_reference(xy, score, alive, 4.0))
    assert not (got & ~alive).any()


def test_greedy_min_distance_chain():
    # a chain 0 - 1 - 2 - 3 at spacing 3 < 4, scores decreasing: 0 and 2 are kept (1 and 3 dropped)
    xy = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [6.0, 0.0], [9.0, 0.0]]])
    score = torch.tensor([[4.0, 3.0, 2.0, 1.0]])
    alive = torch.ones(1, 4, dtype=torch.bool)
    assert greedy_min_distance(xy, score, alive, 4.0).tolist() == [[True, False, True, False]]
    # a dead candidate suppresses nothing
    alive[0, 0] = False
    assert greedy_min_distance(xy, score, alive, 4.0).tolist() == [[False, True, False, True]]
    # min_distance 0 keeps every live candidate
    assert greedy_min_distance(xy, score, alive, 0.0).equal(alive)
