"""The walk's worker pool (dipctl.mpqp.pool): which rounds run in the workers."""

from __future__ import annotations

import os

from dipctl.mpqp.pool import _Pool


def _pid(_item):
    return os.getpid()


def test_small_rounds_go_to_the_workers_once_they_run():
    # Before the workers are started a small round runs in-process (small problems never
    # start them); once a large round has started them, a round of MIN_STARTED items goes to
    # them too (the refinement's seeds come a few at a time), a smaller one does not.
    me = os.getpid()
    with _Pool(2) as pool:
        assert set(pool.map(_pid, list(range(10)))) == {me}
        assert pool.pool is None
        assert me not in set(pool.map(_pid, list(range(_Pool.MIN_BATCH))))
        assert me not in set(pool.map(_pid, list(range(_Pool.MIN_STARTED))))
        assert set(pool.map(_pid, list(range(_Pool.MIN_STARTED - 1)))) == {me}
        assert list(pool.map(str, list(range(7)))) == [str(i) for i in range(7)]  # (in order)
