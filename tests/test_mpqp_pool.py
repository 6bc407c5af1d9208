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


def _pid_of(_item):
    return os.getpid(), _item


def test_cheap_items_go_in_a_few_large_chunks_in_order():
    # A round of 2,000 cheap items on 2 workers: about 4 chunks a worker, so the results come
    # from both workers in runs of 250 (a run can only break at a chunk's edge), in order;
    # not cheap, in chunks of at most CHUNK_MAX.
    with _Pool(2) as pool:
        for cheap, size in ((True, 2000 // 8), (False, _Pool.CHUNK_MAX)):
            out = list(pool.map(_pid_of, list(range(2000)), cheap=cheap))
            assert [i for _, i in out] == list(range(2000))
            pids = [p for p, _ in out]
            breaks = [i for i in range(1, 2000) if pids[i] != pids[i - 1]]
            # (the workers take chunks as they come free, so which one takes which is not fixed,
            # but a change of worker can only fall on a chunk's edge)
            assert all(b % size == 0 for b in breaks), (cheap, breaks[:5])
