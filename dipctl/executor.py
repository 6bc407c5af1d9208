"""Where the parallel work of a sweep, a comparison or a region build runs: in this process (and
the region build's forked pool), the default, or on a Dask cluster (``dask.distributed``).

The local path never imports dask: it is an optional extra (``pip install 'dipctl[dask]'``).
With ``executor="dask"`` (or a :class:`DaskExecutor`), :func:`dask_session` connects to a running
scheduler, or starts a ``LocalCluster`` of worker processes listening on 127.0.0.1 only, and
closes what it started (also on Ctrl-C). A live :class:`distributed.Client` (or an open
:class:`DaskSession`) may be passed instead; it is used as it is and left open.

Three ways to use a session: :meth:`DaskSession.scatter` sends data to every worker once;
:meth:`DaskSession.stream` runs independent tasks with a bounded number in flight and hands each
result back as it completes (a sweep's chunks, a comparison's scenarios);
:meth:`DaskSession.imap` yields results in the order given (the region walk's rounds). A task
lost with a killed worker is re-run by the scheduler (its functions are pure); a task that
raises becomes :class:`TaskFailed`, one line that names what it was computing.
"""

from __future__ import annotations

import importlib.util
import math
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

from dipctl.errors import InputError, Stopped

__all__ = ["DaskExecutor", "DaskSession", "TaskFailed", "EXECUTORS", "CONNECT_TIMEOUT",
           "executor_from_options", "dask_session", "is_local"]

EXECUTORS = ("local", "dask")
#: Seconds to wait for a scheduler given by address before giving up (exit 1).
CONNECT_TIMEOUT = 10.0
#: Environment of the worker processes dipctl starts: one thread each for numba and BLAS
#: (a worker is one core's worth; threads on top of processes only compete for the cores).
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "MKL_NUM_THREADS": "1"}
_ADDRESS = re.compile(r"(tcp|tls|ws|wss|ucx)://[^\s/:]+:\d+")


class TaskFailed(RuntimeError):
    """A task raised on a worker: ``what`` names the scenario and states it was computing."""


@dataclass(frozen=True)
class DaskExecutor:
    """Where to run on Dask.

    Attributes
    ----------
    scheduler : str or None
        ``tcp://HOST:PORT`` of a running scheduler; None starts a ``LocalCluster``.
    workers : int or None
        Worker processes of the ``LocalCluster`` (one thread each); default: the CPUs this
        process may use. Ignored with ``scheduler``.
    connect_timeout : float
        Seconds to wait for ``scheduler`` (and for the workers of a started cluster).
    """

    scheduler: str | None = None
    workers: int | None = None
    connect_timeout: float = CONNECT_TIMEOUT


def is_local(executor) -> bool:
    """True for the default executor (None or ``"local"``)."""
    return executor is None or (isinstance(executor, str) and executor == "local")


def executor_from_options(kind: str, scheduler: str | None = None, workers: int | None = None,
                          connect_timeout: float | None = None) -> DaskExecutor | None:
    """The executor of the command line's ``--executor/--scheduler/--workers``: None for local.

    Raises
    ------
    InputError
        An unknown executor, ``--scheduler``/``--workers`` without ``--executor dask``, a
        malformed address, ``--workers`` below 1, or dask not installed.
    """
    if kind not in EXECUTORS:
        raise InputError(f"--executor: must be local or dask, got {kind!r}")
    if kind == "local":
        given = [o for o, v in (("--scheduler", scheduler), ("--workers", workers)) if v]
        if given:
            raise InputError(f"{' and '.join(given)}: only with --executor dask")
        return None
    if scheduler is not None and not _ADDRESS.fullmatch(scheduler):
        raise InputError(f"--scheduler: expected tcp://HOST:PORT, got {scheduler!r}")
    if workers is not None and workers < 1:
        raise InputError(f"--workers: must be >= 1, got {workers}")
    if scheduler is not None and workers is not None:
        raise InputError("--workers: not with --scheduler (the cluster has its own workers)")
    _require_dask()
    return DaskExecutor(scheduler=scheduler, workers=workers,
                        connect_timeout=CONNECT_TIMEOUT if connect_timeout is None
                        else connect_timeout)


def _require_dask() -> None:
    if importlib.util.find_spec("distributed") is None:
        raise InputError("--executor dask needs dask.distributed: pip install 'dipctl[dask]'")


def _default_workers() -> int:
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class DaskSession:
    """An open client (and the cluster dipctl started for it, if any).

    Attributes
    ----------
    client : distributed.Client
    cluster : distributed.LocalCluster or None
        Started by dipctl (closed with the session), else None.
    dashboard : str or None
        The scheduler's dashboard address of a started cluster (None when it is off).
    note : str or None
        One line about the started cluster for the user (its dashboard, or why there is none).
    """

    def __init__(self, client, cluster=None, note=None, dashboard=None):
        self.client = client
        self.cluster = cluster
        self.note = note
        self.dashboard = dashboard

    @property
    def threads(self) -> int:
        """Worker threads in the cluster now (at least 1: the scheduler queues tasks)."""
        return max(1, sum(self.client.nthreads().values()))

    def scatter(self, data):
        """Send ``data`` to every worker once; a future to pass to tasks instead of the data.

        (A worker that joins later fetches it from a peer, which is also what happens to the
        tasks of a killed worker re-run elsewhere.)
        """
        return self.client.scatter([data], broadcast=True, hash=False)[0]

    def stream(self, fn: Callable, arguments: Sequence[tuple], on_result: Callable,
               describe: Callable[[int], str], window: int | None = None) -> None:
        """Run ``fn(*arguments[i])`` for every i on the workers; ``on_result(i, result)`` here
        as each completes (in any order), with at most ``window`` tasks in flight (default
        four per worker thread), so that memory stays bounded however many tasks there are.

        Raises
        ------
        TaskFailed
            The first task that raised: ``describe(i)`` and the exception, on one line.
        KeyboardInterrupt
            After cancelling every task in flight.
        """
        from distributed import as_completed

        window = window or 4 * self.threads
        todo = iter(range(len(arguments)))
        index = {}

        def submit():
            i = next(todo, None)
            if i is None:
                return None
            fut = self.client.submit(fn, *arguments[i], pure=False, retries=0)
            index[fut.key] = i
            return fut

        first = [f for f in (submit() for _ in range(window)) if f is not None]
        pending = as_completed(first, loop=self.client.loop)
        try:
            for fut in pending:
                i = index.pop(fut.key)
                on_result(i, self._result(fut, describe(i)))
                nxt = submit()
                if nxt is not None:
                    pending.add(nxt)
        except BaseException:
            self._cancel(pending)
            raise

    def imap(self, fn: Callable, arguments: Sequence[tuple], describe: Callable[[int], str],
             window: int | None = None, on_wait: Callable | None = None,
             tick: float = 0.2) -> Iterator:
        """``fn(*arguments[i])`` on the workers, yielded in the order of ``arguments``; at
        most ``window`` tasks ahead of the one yielded (default four per worker thread).
        ``on_wait()`` is called every ``tick`` s while a result is awaited (a time limit
        raises out of it; the tasks in flight are then cancelled)."""
        window = window or 4 * self.threads
        futures = []
        try:
            for i, args in enumerate(arguments):
                futures.append(self.client.submit(fn, *args, pure=False, retries=0))
                if len(futures) > window:
                    j = i - len(futures) + 1
                    yield self._result(futures.pop(0), describe(j), on_wait, tick)
            j = len(arguments) - len(futures)
            while futures:
                yield self._result(futures.pop(0), describe(j), on_wait, tick)
                j += 1
        finally:  # also on GeneratorExit or Ctrl-C: nothing is left running
            if futures:
                self.client.cancel(futures)

    @staticmethod
    def _result(fut, what: str, on_wait=None, tick: float = 0.2):
        while on_wait is not None and not fut.done():
            try:
                fut.result(timeout=tick)
            except TimeoutError:
                on_wait()  # (out here: what it raises, a time limit, is not the task's)
            except Exception:  # noqa: BLE001 (the task's own failure: reported below)
                break
        try:
            return fut.result()
        except Exception as exc:  # the worker's exception (or KilledWorker), re-raised here
            detail = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise TaskFailed(f"{what} failed on a dask worker: {detail}") from exc

    def _cancel(self, pending) -> None:
        try:
            futures = list(pending.futures)
            pending.clear()
            if futures:
                self.client.cancel(futures)
        except Exception:  # noqa: BLE001 (best effort: the client may be gone already)
            pass

    def close(self) -> None:
        """Close the client; and the cluster if dipctl started it."""
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def chunks(n: int, size: int) -> list[tuple[int, int]]:
    """``[(lo, hi), ...]`` covering ``range(n)`` in pieces of at most ``size``."""
    size = max(1, int(size))
    return [(lo, min(n, lo + size)) for lo in range(0, n, size)]


def chunk_size(n: int, threads: int, per_thread: int = 4, cap: int | None = None) -> int:
    """About ``per_thread`` pieces per worker thread (load balance against per-task cost)."""
    size = max(1, math.ceil(n / (per_thread * max(1, threads))))
    return min(size, cap) if cap else size


@contextmanager
def dask_session(executor, on_start: Callable[[str], None] | None = None):
    """Open the Dask executor: yields a :class:`DaskSession`, or None for the local one.

    Parameters
    ----------
    executor : None, "local", "dask", DaskExecutor, DaskSession or distributed.Client
        A session or a client is used as it is and left open.
    on_start : callable, optional
        ``on_start(line)`` once a cluster has been started: its dashboard address, or that
        there is none (bokeh is not installed).

    Raises
    ------
    Stopped
        The scheduler did not answer within ``connect_timeout`` (one line, exit 1).
    """
    if is_local(executor):
        yield None
        return
    if isinstance(executor, DaskSession):
        yield executor
        return
    if executor == "dask":
        executor = DaskExecutor()
    if not isinstance(executor, DaskExecutor):
        if type(executor).__name__ == "Client" and hasattr(executor, "submit"):
            yield DaskSession(executor)
            return
        raise ValueError(f"executor: expected 'local', 'dask', a DaskExecutor or a "
                         f"distributed.Client, got {executor!r}")
    _require_dask()
    session = _open(executor)
    try:
        if session.note and on_start is not None:
            on_start(session.note)
        yield session
    finally:
        session.close()


@contextmanager
def _workers_ignore_ctrl_c():
    """SIGINT ignored while the workers are started, so that they inherit that (an ignored
    signal stays ignored across exec): Ctrl-C at a terminal reaches the whole process group,
    and each worker would print its own KeyboardInterrupt traceback. dipctl's process gets it,
    cancels the tasks and closes the cluster. (Ctrl-C is held off for the seconds the start
    takes.)"""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _open(spec: DaskExecutor) -> DaskSession:
    import logging

    from distributed import Client, LocalCluster

    if spec.scheduler is not None:
        try:
            client = Client(spec.scheduler, timeout=spec.connect_timeout,
                            set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise Stopped(f"dask scheduler {spec.scheduler} not reachable within "
                          f"{spec.connect_timeout:g} s ({type(exc).__name__})") from None
        return DaskSession(client)
    bokeh = importlib.util.find_spec("bokeh") is not None
    with _workers_ignore_ctrl_c():
        cluster = LocalCluster(n_workers=spec.workers or _default_workers(), threads_per_worker=1,
                               processes=True, host="127.0.0.1",
                               # (the scheduler's HTTP server runs with or without bokeh: on a
                               # free loopback port, never the default :8787 on all interfaces)
                               dashboard_address="127.0.0.1:0",
                               silence_logs=logging.ERROR, env=dict(WORKER_ENV))
    try:
        client = Client(cluster, timeout=spec.connect_timeout, set_as_default=False)
    except BaseException:
        cluster.close()
        raise
    workers = len(cluster.workers)
    dashboard = cluster.dashboard_link if bokeh else None
    note = (f"dask: started {workers} local workers on 127.0.0.1; dashboard {dashboard}"
            if bokeh else f"dask: started {workers} local workers on 127.0.0.1; no dashboard "
            "(bokeh is not installed)")
    return DaskSession(client, cluster, note, dashboard)
