"""tracking: the prefetching iterator behind track_video."""
from __future__ import annotations

import threading
import time

import pytest

from e2h_torch.tracking import prefetched


def slow(n, fail_at=None, delay=0.001):
    for i in range(n):
        if i == fail_at:
            raise RuntimeError(f"broken at {i}")
        time.sleep(delay)
        yield i


@pytest.mark.parametrize("depth", [0, 1, 3])
def test_order_kept(depth):
    assert list(prefetched(slow(20), depth)) == list(range(20))


def test_producer_error_is_raised_in_order():
    got = []
    with pytest.raises(RuntimeError, match="broken at 5"):
        for item in prefetched(slow(10, fail_at=5), 2):
            got.append(item)
    assert got == [0, 1, 2, 3, 4]


def test_early_stop_joins_the_producer():
    before = {t.name for t in threading.enumerate()}
    it = prefetched(slow(1000), 2)
    assert next(it) == 0
    it.close()  # the consumer stops: the producer must not stay blocked on the full queue
    time.sleep(0.2)
    assert not any(t.name == "e2h-prefetch" and t.is_alive() for t in threading.enumerate()
                   if t.name not in before)


def test_producer_runs_ahead_while_the_consumer_works():
    """While the consumer holds an item, the producer fills the queue: depth items ahead (plus one in hand)."""
    produced = []

    def produce():
        for i in range(10):
            produced.append(i)
            yield i

    it = prefetched(produce(), 2)
    assert next(it) == 0
    deadline = time.monotonic() + 5.0
    while len(produced) < 4 and time.monotonic() < deadline:  # item 0 consumed, 1-2 queued, 3 waiting to be put
        time.sleep(0.01)
    assert len(produced) == 4
    assert list(it) == list(range(1, 10))
