"""Selection networks: the median of n values as a chain of min/max ops.

A sorting network is simulated symbolically and pruned backwards from the
median wire, so only the min/max operations that the median depends on are
kept (a comparator whose max output is never used costs one ``minimum``).
The result is a straight-line program that runs on whole tensors: no sort,
no gather, no data-dependent control flow (so it is batched, differentiable
through ``torch.minimum``/``torch.maximum``, and ``torch.compile``-friendly).
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch

# One instruction: (op, a, b) with op in {"min", "max"}; a and b index into the
# value list, which starts with the n inputs and grows by one per instruction.
Program = Tuple[Tuple[str, int, int], ...]


def _batcher_pairs(n: int) -> List[Tuple[int, int]]:
    """Comparators of Batcher's odd-even merge sort on ``n`` wires (any n)."""
    pairs: List[Tuple[int, int]] = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            j = k % p
            while j + k < n:
                for i in range(min(k, n - j - k)):
                    a, b = i + j, i + j + k
                    if a // (2 * p) == b // (2 * p):
                        pairs.append((a, b))
                j += 2 * k
            k //= 2
        p *= 2
    return pairs


def _prune(n: int, pairs: Sequence[Tuple[int, int]], rank: int) -> Tuple[Program, int]:
    """Straight-line program for the element of sorted ``rank`` (0 = smallest)."""
    nodes: List[Tuple[str, int, int]] = []  # symbolic nodes beyond the inputs
    memo: Dict[Tuple[str, int, int], int] = {}

    def node(op: str, a: int, b: int) -> int:
        key = (op, min(a, b), max(a, b))
        if key not in memo:
            memo[key] = n + len(nodes)
            nodes.append(key)
        return memo[key]

    wires = list(range(n))
    for a, b in pairs:
        wa, wb = wires[a], wires[b]
        wires[a], wires[b] = node("min", wa, wb), node("max", wa, wb)
    out = wires[rank]
    needed = set()
    stack = [out]
    while stack:
        v = stack.pop()
        if v < n or v in needed:
            continue
        needed.add(v)
        _, a, b = nodes[v - n]
        stack.extend((a, b))
    # Renumber the needed nodes in creation (topological) order.
    order = sorted(needed)
    remap = {i: i for i in range(n)}
    program = []
    for new_index, v in enumerate(order):
        op, a, b = nodes[v - n]
        program.append((op, remap[a], remap[b]))
        remap[v] = n + new_index
    return tuple(program), remap[out]


# Median-selection networks shorter than a pruned Batcher network: the
# classic 7-comparator median of 5 and Paeth's 19-comparator median of 9
# (3 sorted triples, then the median of their max-of-mins, median-of-medians
# and min-of-maxes). Each is a list of comparators (i, j): min to i, max to j.
_MEDIAN_NETWORKS: Dict[int, Tuple[Tuple[int, int], ...]] = {
    5: ((0, 1), (3, 4), (0, 3), (1, 4), (1, 2), (2, 3), (1, 2)),
    9: ((1, 2), (4, 5), (7, 8), (0, 1), (3, 4), (6, 7), (1, 2), (4, 5), (7, 8),
        (0, 3), (5, 8), (4, 7), (3, 6), (1, 4), (2, 5), (4, 7), (4, 2), (6, 4), (4, 2)),
}


_PROGRAM_CACHE: Dict[int, Tuple[Program, int]] = {}


def median_program(n: int) -> Tuple[Program, int]:
    """Shortest min/max program we know for the median of ``n`` (odd) values.

    Uses the dedicated networks for 5 and 9 values and a pruned Batcher
    odd-even merge sort otherwise (40 / 66 / 124 ops for 9 / 13 / 17 values,
    against 30 for the dedicated median of 9).

    Returns:
        ``(program, output_index)``.
    """
    # A plain dict cache (not functools.lru_cache) so torch.compile can trace callers.
    if n not in _PROGRAM_CACHE:
        if n < 1 or n % 2 == 0:
            raise ValueError(f"n must be an odd positive integer, got {n}")
        candidates = [_prune(n, _batcher_pairs(n), n // 2)]
        if n in _MEDIAN_NETWORKS:
            candidates.append(_prune(n, _MEDIAN_NETWORKS[n], n // 2))
        _PROGRAM_CACHE[n] = min(candidates, key=lambda c: len(c[0]))
    return _PROGRAM_CACHE[n]


# Programs of the arms of kernel sizes 3, 5, 7 and 9, built at import: under
# torch.compile, a lookup that misses (and then fills the cache) would install a
# guard that fails on the next call, i.e. one needless recompilation.
for _n in (5, 9, 13, 17):
    median_program(_n)
del _n

_ALLOC_CACHE: Dict[Tuple[Program, int, int], Tuple[Tuple[Tuple[bool, int, int, int], ...], int, int]] = {}


def _allocate(program: Program, output: int, n: int) -> Tuple[Tuple[Tuple[bool, int, int, int], ...], int, int]:
    """Register allocation of a program onto reusable buffers.

    Returns ``(steps, n_slots, output_slot)``: each step is
    ``(is_min, a, b, dst)`` where ``a``/``b`` < n name inputs and
    ``n + s`` names buffer slot ``s``; ``dst`` is a slot.
    """
    key = (program, output, n)
    if key not in _ALLOC_CACHE:
        _ALLOC_CACHE[key] = _allocate_uncached(program, output, n)
    return _ALLOC_CACHE[key]


def _allocate_uncached(program: Program, output: int, n: int) -> Tuple[Tuple[Tuple[bool, int, int, int], ...], int, int]:
    last_use: Dict[int, int] = {}
    for step, (_, a, b) in enumerate(program):
        last_use[a] = step
        last_use[b] = step
    free: List[int] = []
    slot_of: Dict[int, int] = {}
    n_slots = 0
    steps = []
    for step, (op, a, b) in enumerate(program):
        srcs = tuple(v if v < n else n + slot_of[v] for v in (a, b))
        for v in (a, b):
            if v >= n and last_use[v] == step and v != output and v in slot_of:
                free.append(slot_of.pop(v))
        if free:
            dst = free.pop()
        else:
            dst, n_slots = n_slots, n_slots + 1
        slot_of[n + step] = dst
        steps.append((op == "min", srcs[0], srcs[1], dst))
    return tuple(steps), n_slots, slot_of[output]


def run_program(program: Program, output: int, inputs: Sequence[torch.Tensor],
                buffers: Optional[List[torch.Tensor]] = None) -> torch.Tensor:
    """Evaluate a min/max program on tensors of one shape.

    Args:
        program, output: from :func:`median_program`.
        inputs: the n input tensors (views are fine).
        buffers: optional preallocated tensors of the inputs' shape and dtype
            to hold intermediate values (``out=``), at least
            :func:`program_slots` of them; no autograd through them. Without
            buffers every op allocates (and autograd works).

    Returns:
        The output tensor (one of ``buffers`` when they are given).
    """
    n = len(inputs)
    if not program:
        return inputs[output]
    if buffers is None and torch.compiler.is_compiling():
        # Traced: no register allocation (the compiler plans memory; looking up
        # _ALLOC_CACHE would also install a dict guard that the first call's
        # insertion invalidates, i.e. a recompile). Same ops in the same order.
        values = list(inputs)
        for op, a, b in program:
            values.append(torch.minimum(values[a], values[b]) if op == "min" else torch.maximum(values[a], values[b]))
        return values[output]
    steps, n_slots, out_slot = _allocate(program, output, n)
    if buffers is None:
        regs: List[Optional[torch.Tensor]] = [None] * n_slots
        values = list(inputs)
        for is_min, a, b, dst in steps:
            va = values[a] if a < n else regs[a - n]
            vb = values[b] if b < n else regs[b - n]
            regs[dst] = torch.minimum(va, vb) if is_min else torch.maximum(va, vb)
        return regs[out_slot]  # type: ignore[return-value]
    if len(buffers) < n_slots:
        raise ValueError(f"need {n_slots} buffers, got {len(buffers)}")
    srcs = list(inputs) + list(buffers)
    for is_min, a, b, dst in steps:
        if is_min:
            torch.minimum(srcs[a], srcs[b], out=buffers[dst])
        else:
            torch.maximum(srcs[a], srcs[b], out=buffers[dst])
    return buffers[out_slot]


def program_slots(program: Program, output: int, n: int) -> int:
    """Number of intermediate buffers :func:`run_program` needs."""
    return _allocate(program, output, n)[1] if program else 0


def median3(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, *, out: Optional[torch.Tensor] = None,
            scratch: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Element-wise median of three tensors (4 min/max ops).

    With ``out`` and ``scratch`` (tensors of the result's shape; ``b`` is
    overwritten), no memory is allocated.
    """
    if out is None:
        return torch.maximum(torch.minimum(a, b), torch.minimum(torch.maximum(a, b), c))
    if scratch is None:
        raise ValueError("scratch is required with out")
    lo = torch.minimum(a, b, out=scratch)
    hi = torch.maximum(a, b, out=b)
    torch.minimum(hi, c, out=hi)
    return torch.maximum(lo, hi, out=out)
