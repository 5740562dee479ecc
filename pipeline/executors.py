"""Where partition tasks run: one ``concurrent.futures`` executor, either the local process pool
(``--jobs``) or a Dask ``distributed`` cluster (``--scheduler tcp://HOST:8786 | local:N``, through
``Client.get_executor()``), so every command has one code path for both.  See docs/cluster.md.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Any, Callable, Sequence

from . import interrupts
from .errors import HandpipeError

SCHEDULER_ENV = "HANDPIPE_SCHEDULER"
LOG_ENV = "DASK_LOGGING__DISTRIBUTED"   # the log level of distributed in the workers of --scheduler local:N
SCHEDULER_TIMEOUT_S = 10   # connecting to a --scheduler address
TASK_RETRIES = 2   # tasks are idempotent (each part is temp + rename), so a lost worker's task may re-run
# pure=False in the executors below: every task is submitted once, so Dask need not tokenize its arguments to find
# duplicates (a chunk's frame table and paths: ~3 ms per task in the command's process, 0.56 s of 188 RGB-D tasks)


def resolve_scheduler(flag: str | None) -> str | None:
    """The scheduler to use: ``--scheduler`` > ``$HANDPIPE_SCHEDULER`` > ``[runner] scheduler``; None = local pool."""
    from .config import RUNNER  # ``[runner] scheduler`` of the study config (handpipe.toml)

    for v, where in ((flag, "--scheduler"), (os.environ.get(SCHEDULER_ENV), f"${SCHEDULER_ENV}"),
                     (RUNNER.get("scheduler"), "the study config's [runner] scheduler")):
        if v is not None and str(v).strip() != "":
            return _check_scheduler(str(v).strip(), where)
    return None


def _check_scheduler(s: str, where: str = "--scheduler") -> str:
    if s.startswith("local:"):
        n = s.partition(":")[2]
        if not n.isdigit() or int(n) < 1:
            raise HandpipeError(f"{where} {s}: expected local:N with N >= 1 worker processes, found {n!r}")
        return s
    if "://" in s or (":" in s and s.rpartition(":")[2].isdigit()):
        return s
    raise HandpipeError(f"{where} {s}: expected a Dask scheduler address tcp://HOST:PORT, or local:N "
                        f"for N local worker processes")


class _Inline:
    """The executor of ``--jobs 1``: tasks run here, in submission order."""

    def submit(self, fn, *args):
        from concurrent.futures import Future
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
            f.set_exception(e)
        return f


@contextmanager
def partition_executor(jobs: int = 1, scheduler: str | None = None, n_tasks: int | None = None):
    """Context: an executor for partition tasks.  ``scheduler`` (already resolved): None = ``jobs`` local
    processes (1: in this process); ``local:N`` = a LocalCluster of N worker processes on 127.0.0.1;
    otherwise the address of a running Dask scheduler."""
    if scheduler is None:
        n = max(1, min(jobs, n_tasks if n_tasks is not None else jobs))
        if n == 1:
            yield _Inline()
            return
        from concurrent.futures import ProcessPoolExecutor  # multiprocessing: not at start-up

        from threadpoolctl import threadpool_limits

        # one BLAS thread in the workers: the processes fill the cores already.  Set here, before they fork: a worker
        # then starts none, where setting it in the worker starts an OpenBLAS thread that spins ~0.1 s CPU (measured)
        blas = threadpool_limits(limits=1, user_api="blas")
        ex = ProcessPoolExecutor(max_workers=n, initializer=_worker_init)
        try:
            yield ex
        except BaseException:
            # Ctrl-C / SIGTERM / a failed task: stop the workers now instead of waiting for their tasks
            procs = list((getattr(ex, "_processes", None) or {}).values())
            _LINGERING.append(getattr(ex, "_executor_manager_thread", None))
            ex.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.terminate()
            raise
        finally:
            blas.restore_original_limits()
        # every task has finished: the workers exit on their own while the command commits (waiting for their
        # interpreters to shut down took 10-16 ms of the commit's path); the CLI joins them at the end
        _LINGERING.append(getattr(ex, "_executor_manager_thread", None))
        ex.shutdown(wait=False)
        return
    # the Dask cluster starts, runs and closes with Ctrl-C deferred to the latch (interrupts.deferred): the loop
    # over the tasks stops after the task in flight, and nothing raises inside distributed's callbacks
    import logging
    import warnings

    with interrupts.deferred():
        try:
            from distributed import Client, LocalCluster
        except ImportError as e:  # pragma: no cover - distributed is a declared dependency
            raise HandpipeError(f"--scheduler {scheduler}: needs the 'distributed' package (pip install 'handpipe[cluster]')") from e
        if scheduler.startswith("local:"):
            n = int(scheduler.partition(":")[2])
            with warnings.catch_warnings():   # "port 8787 in use": the dashboard moves to a free port, fine here
                warnings.simplefilter("ignore")
                import dask

                # no statistical profiler in the workers: it takes the GIL every 10 ms, for a dashboard nobody opens here.
                # The workers come from a fork server (a fresh single-threaded process that imports distributed and the
                # task modules once, then forks each worker): not forked from this process, where another thread may hold
                # a lock (a stream's, logging's) and deadlock the child (seen in the test suite), and not spawned, where
                # every worker imports all of it again (~0.9 s CPU per worker for ingest rgbd).
                # Read when a worker (re)starts, so it stays set while the cluster runs.
                cfg = dask.config.set({"distributed.worker.multiprocessing-method": "forkserver",
                                       "distributed.worker.profile.enabled": False,
                                       # the workers' event loops poll for a dashboard and loop-lag warnings (every 20 ms,
                                       # 100 ms, 500 ms): 1.7 s CPU beside 16 glove tasks of 0.5 s, measured; a local cluster
                                       # of chunk tasks needs none of it that often
                                       "distributed.admin.tick.interval": "1s",
                                       "distributed.admin.system-monitor.interval": "5s",
                                       "distributed.worker.memory.monitor-interval": "1s"})
                cfg.__enter__()
                from distributed.deploy.spec import SpecCluster

                before = set(SpecCluster._instances)
                try:
                    _forkserver_preload()
                    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", protocol="tcp",
                                           dashboard_address=":0", silence_logs=logging.ERROR)
                except BaseException:
                    # Ctrl-C while the cluster starts: close the half-started cluster here, so distributed's atexit hook
                    # (close_clusters) finds nothing to close (it failed on workers still starting: "AssertionError:
                    # Status.init", printed at exit after the one-line message)
                    _close_unfinished(set(SpecCluster._instances) - before)
                    cfg.__exit__(None, None, None)
                    raise
            try:
                with cluster, Client(cluster) as client:
                    try:
                        yield client.get_executor(retries=TASK_RETRIES, pure=False)
                    except BaseException:
                        _quiet_cancelled_futures()
                        raise
            finally:
                cfg.__exit__(None, None, None)
            return
        try:
            client = Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT_S}s")
        except (OSError, TimeoutError, ValueError) as e:
            raise HandpipeError(f"--scheduler {scheduler}: could not reach a Dask scheduler at that address "
                                f"({type(e).__name__}: {' '.join(str(e).split())[:160]}); start one with 'dask scheduler' "
                                f"and workers with 'dask worker {scheduler}'") from None
        with client:
            try:
                yield client.get_executor(retries=TASK_RETRIES, pure=False)
            except BaseException:
                _quiet_cancelled_futures()
                raise


def _quiet_cancelled_futures() -> None:
    """A run stopped (Ctrl-C, a failed task): the client closes with its executor's futures cancelled, and
    distributed's cfexecutor can still set a result on one from its event loop, which tornado logs as an ERROR with
    a traceback (InvalidStateError: CANCELLED), and the scheduler logs the keys it can no longer gather, after the
    command's one-line message: 4-7 Ctrl-Cs in 16 of tests/test_faults.py's Dask test.  The command reports the stop
    itself (a failed task: its own error)."""
    import logging

    for name in ("tornado.application", "distributed"):   # (distributed.scheduler: "Couldn't gather keys …")
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)


# the manager threads of process pools shut down without waiting: joined at the end of the command (join_pools).
# Left to the interpreter's exit, concurrent.futures' atexit hook can write to a pool's wake-up pipe while the
# manager thread closes it (CPython 3.11: "Exception ignored … OSError: [Errno 9] Bad file descriptor" after a
# Ctrl-C, ~1 run in 100 of tests/test_faults.py's Ctrl-C test on a loaded host)
_LINGERING: list[Any] = []


def join_pools(timeout: float = 10.0) -> None:
    """Wait for the process pools this command shut down without waiting (their workers are exiting)."""
    while _LINGERING:
        t = _LINGERING.pop()
        if t is not None:
            t.join(timeout)


def _close_unfinished(clusters: set) -> None:
    """Close clusters whose start was interrupted; any that will not close is left out of distributed's atexit
    clean-up (its worker processes are daemonic children of this process, stopped when it exits)."""
    import time

    from distributed.core import Status
    from distributed.deploy.spec import SpecCluster

    for c in clusters:
        # the workers still starting finish first (a second or so): closed half-started, they fail the close
        # ("AssertionError: Status.init") and their processes, forked after this one exits, print tracebacks
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(w.status == Status.init for w in list(getattr(c, "_created", ()))):
            time.sleep(0.05)
        try:
            c.close(timeout=5)
        except BaseException:  # noqa: BLE001 - a cluster interrupted while starting may fail to close; we are exiting
            pass
        c.shutdown_on_close = False
        SpecCluster._instances.discard(c)


def _start_forkserver() -> None:
    """Start the fork server now, with SIGINT blocked: it and every worker it forks inherit the blocked signal, so a
    Ctrl-C to the process group stops only the command (which then closes the cluster), never a worker or the fork
    server itself while it imports its preload list (a KeyboardInterrupt traceback from inside distributed's or
    pyarrow's import on stderr).  Blocked, not ignored, here: a Ctrl-C that lands meanwhile is delivered to the command
    when the mask is restored, not lost."""
    import signal
    import threading
    from multiprocessing import forkserver, resource_tracker

    if threading.current_thread() is not threading.main_thread():
        forkserver.ensure_running()
        return
    # the resource tracker first: starting it unblocks SIGINT and SIGTERM again (bpo-33613), the fork server's start
    # below then finds it running
    resource_tracker.ensure_running()
    # the workers log errors only, as silence_logs makes this process do: a worker still closing when the command
    # exits after a Ctrl-C printed "distributed.core - INFO - Received 'close-stream' …" after the one-line message
    # (distributed sets its logging up when the fork server imports it, from the environment)
    env = {k: os.environ.get(k) for k in (LOG_ENV,)}
    os.environ.setdefault(LOG_ENV, "error")
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        forkserver.ensure_running()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)


def _forkserver_preload() -> None:
    """What the fork server imports before it forks the workers: distributed, and what the command already
    imported for its tasks (handpipe's stages, schemas and partition modules, numpy, pyarrow, OpenCV), as a
    forked pool would have had it. Set before Dask asks for its multiprocessing context; Dask's own list would
    import its optional packages (pandas & co.) in this process first."""
    import multiprocessing
    import sys

    from distributed import utils as dutils

    mods = ["distributed"] + [m for m in ("numpy", "pandas", "pyarrow", "pyarrow.parquet", "xxhash", "cv2", "isal", "pyspng",
                                          "scipy.linalg", "scipy.spatial") if m in sys.modules]
    mods += sorted(m for m in sys.modules if m.startswith(("handpipe.stages.", "handpipe.schemas"))
                   or (m.startswith("handpipe.pipeline.") and m.endswith(("_partitions", "_pieces"))))
    multiprocessing.get_context("forkserver").set_forkserver_preload(mods)
    if hasattr(dutils, "_forkserver_preload_set"):
        dutils._forkserver_preload_set = True
    _start_forkserver()


def _call_pickled(fn: Callable[[Any], Any], blob: bytes) -> Any:
    import pickle

    return fn(pickle.loads(blob))


def run_partitions(ex, fn: Callable[[Any], Any], items: Sequence[Any],
                   progress: Callable[[int], None] | None = None) -> list[Any]:
    """``[fn(it) for it in items]`` on executor ``ex`` (order kept); the first task error is raised."""
    from concurrent.futures import as_completed

    if isinstance(ex, _Inline):   # in this process: one task after the other, progress after each
        out = []
        for it in items:
            out.append(fn(it))
            interrupts.check()   # a Ctrl-C that library code swallowed (pipeline/interrupts.py) stops between tasks
            if progress:
                progress(1)
        return out
    if type(ex).__module__.startswith("distributed"):
        # a Dask task's arguments go to the worker as one pickled blob: Dask would otherwise unpickle and pickle them
        # again in its scheduler (in this process for local:N), a chunk's pandas frame table and paths each time
        # (0.6 s of this process's CPU for 188 RGB-D tasks, measured)
        import pickle

        futs = {ex.submit(_call_pickled, fn, pickle.dumps(it, protocol=pickle.HIGHEST_PROTOCOL)): i for i, it in enumerate(items)}
    else:
        futs = {ex.submit(fn, it): i for i, it in enumerate(items)}
    results: list[Any] = [None] * len(items)
    try:
        for f in as_completed(futs):
            results[futs[f]] = f.result()
            interrupts.check()
            if progress:
                progress(1)
    except BaseException:
        if type(ex).__module__.startswith("distributed"):
            _quiet_cancelled_futures()   # before the cancels: their callbacks log from the client's event loop
        for f in futs:
            f.cancel()
        raise
    return results


_MALLOC_TUNED = False


def keep_freed_memory() -> None:
    """In a process that runs partition tasks: glibc keeps freed blocks up to 256 MB for reuse instead of
    returning them to the OS (and faulting them in again for the next chunk): half the page faults of an
    ingest (measured: 237k -> 118k minor faults, -0.6 s system time per 1 M glove frames). Peak RSS is
    unchanged (one chunk's working set). No-op without glibc."""
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return
    _MALLOC_TUNED = True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3
        libc.mallopt(m_mmap_threshold, 256 << 20)
        libc.mallopt(m_trim_threshold, 512 << 20)
        libc.mallopt(m_top_pad, 64 << 20)
    except (OSError, AttributeError):
        pass


def _worker_init() -> None:
    # Ctrl-C reaches the whole process group: only the parent handles it (one message, no worker tracebacks)
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
