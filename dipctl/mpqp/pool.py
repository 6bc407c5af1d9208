"""The worker processes of the walk: forked (so that they inherit the task's problem), or the
workers of a Dask cluster (:mod:`dipctl.executor`), which get the problem scattered once."""

from __future__ import annotations

import threading


def _apply(job):
    """``[fn(item) for item in chunk]`` for ``job = (fn, chunk, batched)``, in a worker;
    ``fn(chunk)`` if ``batched`` (see :meth:`_Pool.map`)."""
    fn, chunk, batched = job
    return fn(chunk) if batched else [fn(item) for item in chunk]


class _Pool:
    """Worker processes for the walk, started on first use (small problems never pay for
    them) by fork, so that they inherit ``_TASK``; ``workers`` 1 runs everything in-process.

    With a Dask ``executor`` the large rounds go to its workers instead (``workers`` is then
    not used): on first use the problem (``_TASK``) is scattered to every worker once, and each
    task, a chunk of a round's items, installs it in its worker's ``_TASK`` if that worker does
    not hold it yet (:func:`_dask_chunk`). Results come back in order, so the walk, and the
    partition, are the same as with the forked pool.
    """

    #: Rounds with fewer candidates than this run in-process while the workers are not started
    #: (so that small problems never start them)...
    MIN_BATCH = 256
    #: ... and once they are (forked pool), rounds of at least this many go to them: a kept
    #: region's task takes ~5-10 ms, against ~0.2 ms to send a chunk and get it back (a QP's,
    #: ~50 µs, loses a little in the few such small rounds). The refinement's seeds come a few
    #: at a time (a batch's misses and their neighbours: nearly every round below 256 near a
    #: 99.99 % target), and ran on one core.
    MIN_STARTED = 4
    #: Items per chunk sent to a forked worker at most (unless ``cheap``, see :meth:`map`): the
    #: round's last chunks must not keep one worker busy while the other waits.
    CHUNK_MAX = 32
    #: Items per Dask task at most (a task costs a few ms on the scheduler and the network:
    #: about a hundred candidates' work; fewer, larger tasks balance worse at a round's end).
    DASK_CHUNK = 512

    def __init__(self, workers, executor=None):
        from dipctl.executor import is_local

        self.workers = max(1, int(workers))
        self.pool = None
        self.executor = None if is_local(executor) else executor
        self.dask = None  # (ExitStack, session, scattered task, token) once started

    @property
    def used(self):
        """Processes the walk ran in: 1 until the workers were started (Dask: its threads)."""
        if self.dask is not None:
            return self.dask[1].threads
        return 1 if self.pool is None else self.workers

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()
        if self.dask is not None:
            stack, self.dask = self.dask[0], None
            stack.close()  # closes a cluster that was started for this build

    #: While waiting for a worker's result, ``on_wait`` is called this often (s).
    WAIT_TICK = 0.2

    #: Items per call of a ``batched`` function in-process (see :meth:`map`).
    BATCHED_BLOCK = 512

    def map(self, fn, items, on_wait=None, cheap=False, batched=False):
        """``map(fn, items)`` in order, in the workers when the batch is large enough.

        ``on_wait()`` is called every :attr:`WAIT_TICK` s while the next result is awaited: a
        chunk of large tasks can take seconds, and the caller's time limit (which raises out of
        ``on_wait``, and the pool is then terminated) must not wait for it.

        ``cheap``: the items are light (a QP each, ~20 µs), so the forked pool sends them in
        about 4 chunks per worker, not in chunks of at most 32 (:attr:`CHUNK_MAX`): a chunk's
        round trip costs ~0.3 ms. 2,460 of the refinement's QPs took 42-50 ms on 2 workers
        in chunks of 32 (49 ms in-process), 26-32 ms in 8 chunks.

        ``batched``: ``fn`` takes a list of items and returns the list of their results
        (called on each chunk, in-process on blocks of :attr:`BATCHED_BLOCK`): for items so
        light that a call of ``fn`` each costs as much as the work (the refinement's QPs).
        """
        if self.executor is not None:
            if len(items) < self.MIN_BATCH:
                return self._here(fn, items, batched)
            return self._dask_map(fn, items, on_wait, batched)
        if self.workers == 1 or len(items) < (self.MIN_BATCH if self.pool is None
                                              else self.MIN_STARTED):
            return self._here(fn, items, batched)
        import multiprocessing

        if self.pool is None:
            self.pool = multiprocessing.get_context("fork").Pool(self.workers)
        size = max(1, len(items) // (4 * self.workers))
        if not cheap:
            size = min(self.CHUNK_MAX, size)
        # Chunks are sent as single items: Pool.imap with chunksize > 1 returns a plain
        # generator, whose next() cannot time out.
        chunks = [(fn, items[i : i + size], batched) for i in range(0, len(items), size)]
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

    def _here(self, fn, items, batched):
        """``map(fn, items)`` in this process, lazily (a time limit checked between results
        stops it there)."""
        if not batched:
            return map(fn, items)
        step = self.BATCHED_BLOCK
        return (r for i in range(0, len(items), step) for r in fn(items[i : i + step]))

    def _dask_map(self, fn, items, on_wait=None, batched=False):
        if self.dask is None:
            import contextlib
            import uuid

            from dipctl.executor import dask_session
            from dipctl.mpqp.walk import _TASK

            stack = contextlib.ExitStack()
            try:
                session = stack.enter_context(dask_session(self.executor))
                token = uuid.uuid4().hex
                self.dask = (stack, session, session.scatter(dict(_TASK)), token)
            except BaseException:
                stack.close()
                raise
        _, session, task, token = self.dask
        from dipctl.executor import chunk_size, chunks

        bounds = chunks(len(items), chunk_size(len(items), session.threads, cap=self.DASK_CHUNK))
        args = [(task, token, fn, items[lo:hi], batched) for lo, hi in bounds]

        def describe(i):
            lo, hi = bounds[i]
            name = getattr(fn, "__name__", None) or getattr(fn, "func", fn).__name__
            return (f"region build: {name} on items {lo}..{hi - 1} of a round of "
                    f"{len(items)}")

        for chunk in session.imap(_dask_chunk, args, describe, on_wait=on_wait,
                                   tick=self.WAIT_TICK):
            yield from chunk


#: On a Dask worker: the token of the problem installed in ``_TASK``; the lock keeps a worker
#: with several threads from installing one problem while another thread runs on the last.
_INSTALLED = [None]
_LOCK = threading.Lock()
_BLAS = []


def _dask_chunk(task, token, fn, items, batched=False):
    """A Dask task: ``[fn(item) for item in items]`` (``fn(items)`` if ``batched``) with
    ``task`` installed as ``_TASK``.

    ``task`` is the scattered problem (the worker holds it: it is not sent with each task).
    BLAS is held to one thread, as in the build's own process (small matrices).
    """
    from threadpoolctl import ThreadpoolController

    from dipctl.mpqp.walk import _TASK

    if not _BLAS:
        _BLAS.append(ThreadpoolController())
    with _LOCK, _BLAS[0].limit(limits=1):
        if _INSTALLED[0] != token or not _TASK:
            _TASK.clear()
            _TASK.update(task)
            _INSTALLED[0] = token
        return fn(items) if batched else [fn(item) for item in items]
