"""Backends: generators of :class:`~flexjoint_drake.study.worker.BatchResult` in
completion order.

``serial`` (in-process), ``processes`` (a forkserver
``ProcessPoolExecutor``; the fork server preloads this module and :mod:`.preload`, so
workers start with Drake imported and the one-link kernels compiled) and ``dask`` (``dask.distributed``: a scheduler
address, or a ``LocalCluster`` of one-thread worker processes; Dask is
optional and imported only when used). Results come back in any order; the
parent (:func:`~flexjoint_drake.study.run.run_study`) writes them in index
order as soon as they are contiguous. At most two batches per worker are in
flight, so memory stays flat however many samples. A batch lost with its
worker process is re-run alone and recorded as ``error`` if it is lost again.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from ..config import ConfigError
from .worker import _failed_batch, _reason, run_batch

__all__ = ["BACKENDS"]

BACKENDS = ("serial", "processes", "dask")

#: Most threads a serial study's compiled steps use (past a few, a batch of a few thousand
#: samples is split too thinly for the threads' hand-off to pay).
MAX_THREADS = 4


def _ignore_sigint():
    # Workers ignore Ctrl-C: the parent stops them and keeps the files consistent.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _serial_batches(spec, ranges, workers):
    # In this process: the compiled steps use every core (a pool's workers use one each).
    threads = min(os.cpu_count() or 1, MAX_THREADS)
    for a, b in ranges:
        yield run_batch(spec, a, b, threads)


def _process_batches(spec, ranges, workers):
    """Forkserver pool (no fork of a process that may run Drake/Meshcat threads).

    A batch lost with a dead worker (BrokenProcessPool: the pool dies with
    every batch in flight) is re-run alone in a fresh pool; lost again, it is
    recorded as ``error``.
    """
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__, f"{__package__}.preload"])

    def new_pool():
        return ProcessPoolExecutor(workers, mp_context=ctx, initializer=_ignore_sigint)

    pending, suspects = deque(ranges), deque()
    running: dict = {}
    pool = new_pool()
    try:
        while pending or suspects or running:
            if suspects and not running:
                r = suspects.popleft()
                running[pool.submit(run_batch, spec, *r)] = (r, True)
            while pending and not suspects and len(running) < 2 * workers:
                r = pending.popleft()
                running[pool.submit(run_batch, spec, *r)] = (r, False)
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                r, alone = running.pop(fut)
                exc = fut.exception()
                if exc is None:
                    yield fut.result()
                elif isinstance(exc, BrokenProcessPool):
                    broken = True
                    if alone:
                        yield _failed_batch(spec, *r, f"worker process died running this "
                                                      f"batch twice ({_reason(exc)})")
                    else:
                        suspects.append(r)
                else:
                    yield _failed_batch(spec, *r, _reason(exc))
            if broken:
                suspects.extend(r for r, _ in running.values())
                running.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool = new_pool()
    finally:
        _stop_pool(pool)


def _stop_pool(pool):
    """Shut the pool down now: cancel queued batches, end the workers we started."""
    procs = list(getattr(pool, "_processes", {}).values())  # no public handle in 3.10-3.13
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=5)


def _dask_batches(spec, ranges, workers, scheduler=None):
    """dask.distributed: ``scheduler`` address, or a LocalCluster of ``workers`` processes."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise ConfigError("the dask backend needs dask.distributed: "
                          "pip install 'flexjoint_drake[montecarlo]'") from exc
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        # Spawned with SIGINT ignored (inherited through exec): Ctrl-C reaches only this
        # process, which cancels the batches and closes the cluster.
        main = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.WARNING)
        finally:
            if main:
                signal.signal(signal.SIGINT, old)
        client = Client(cluster)
    futures: dict = {}
    try:
        window = 2 * max(1, workers or sum(client.nthreads().values()))
        pending = deque(ranges)
        ac = as_completed()

        def submit():
            a, b = pending.popleft()
            f = client.submit(run_batch, spec, a, b, pure=False)
            futures[f.key] = (f, (a, b))
            ac.add(f)

        for _ in range(min(window, len(pending))):
            submit()
        for f in ac:
            _, r = futures.pop(f.key)
            try:
                res = f.result()
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: recorded
                res = _failed_batch(spec, *r, _reason(exc))
            f.release()
            if pending:
                submit()
            yield res
    finally:
        quiet = logging.getLogger("distributed")
        level = quiet.level
        if futures:  # interrupted: batches cancelled mid-run are expected, not news
            quiet.setLevel(logging.ERROR)
            client.cancel([f for f, _ in futures.values()])
        try:
            client.close()
            if cluster is not None:
                cluster.close()
        finally:
            quiet.setLevel(level)
