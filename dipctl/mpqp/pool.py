"""The worker processes of the walk (forked, so that they inherit the task's problem)."""

from __future__ import annotations


def _apply(job):
    """``[fn(item) for item in chunk]`` for ``job = (fn, chunk)``, in a worker."""
    fn, chunk = job
    return [fn(item) for item in chunk]


class _Pool:
    """Worker processes for the walk, started on first use (small problems never pay for
    them) by fork, so that they inherit ``_TASK``; ``workers`` 1 runs everything in-process.
    """

    #: Rounds with fewer candidates than this run in-process.
    MIN_BATCH = 256

    def __init__(self, workers):
        self.workers = max(1, int(workers))
        self.pool = None

    @property
    def used(self):
        """Processes the walk ran in: 1 until the workers were started."""
        return 1 if self.pool is None else self.workers

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()

    #: While waiting for a worker's result, ``on_wait`` is called this often (s).
    WAIT_TICK = 0.2

    def map(self, fn, items, on_wait=None):
        """``map(fn, items)`` in order, in the workers when the batch is large enough.

        ``on_wait()`` is called every :attr:`WAIT_TICK` s while the next result is awaited: a
        chunk of large tasks can take seconds, and the caller's time limit (which raises out of
        ``on_wait``, and the pool is then terminated) must not wait for it.
        """
        if self.workers == 1 or len(items) < self.MIN_BATCH:
            return map(fn, items)
        import multiprocessing

        if self.pool is None:
            self.pool = multiprocessing.get_context("fork").Pool(self.workers)
        size = max(1, min(32, len(items) // (4 * self.workers)))
        # Chunks are sent as single items: Pool.imap with chunksize > 1 returns a plain
        # generator, whose next() cannot time out.
        chunks = [(fn, items[i : i + size]) for i in range(0, len(items), size)]
        results = self.pool.imap(_apply, chunks, chunksize=1)

        def ordered():
            for _ in chunks:
                while True:
                    try:
                        done = results.next(timeout=self.WAIT_TICK)
                        break
                    except multiprocessing.TimeoutError:
                        if on_wait is not None:
                            on_wait()
                yield from done

        return ordered()
