"""Running a study: :func:`run_study` sends the batches to a backend, writes the
results in index order as soon as they are contiguous (so ``samples.csv`` is
the same byte for byte for the same spec, whatever the backend, worker count
or batch size) and summarises the study when it completes.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from pathlib import Path

from ..config import ConfigError
from .backends import BACKENDS, _dask_batches, _process_batches, _serial_batches
from .files import _StudyFiles
from .plots import summarize_study
from .worker import _peak_rss_mb

__all__ = ["run_study", "MAX_AUTO_BATCH"]

#: Largest batch chosen automatically. With the numpy stepper one process's throughput
#: still grows past N = 1000 (measured on one core: ~1.25x from N = 1000 to 2000, ~1.05x
#: more to 4000; benchmarks/montecarlo.py), while a batch's memory grows as N (~40 KB per
#: sample: a serial study peaked at 154 MB with batches of 250, 297 MB with 4000).
MAX_AUTO_BATCH = 4000


def _auto_batch(remaining: int, workers: int) -> int:
    """The fewest equal batches, a multiple of ``workers`` of them, of at most MAX_AUTO_BATCH
    (so that no worker is left with a short last batch while the others idle)."""
    workers = max(1, workers)
    count = workers * math.ceil(remaining / (workers * MAX_AUTO_BATCH))
    return max(1, math.ceil(remaining / max(1, count)))


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tqdm.auto's notebook-mode notice
        from tqdm.auto import tqdm
        kw = dict(total=total, initial=initial, unit="sample", desc="montecarlo",
                  dynamic_ncols=True, smoothing=0.1)
        try:
            return tqdm(**kw)
        except ImportError:  # Jupyter without ipywidgets: the text bar
            from tqdm.std import tqdm as text_tqdm
            return text_tqdm(**kw)


def run_study(spec, out, *, backend: str = "serial", workers: int | None = None,
              batch_size: int | None = None, scheduler: str | None = None, resume: bool = False,
              overwrite: bool = False, progress: bool = True, plot: bool = True,
              startup: dict | None = None) -> dict:
    """Run (or resume) the study ``spec`` (a one-link :class:`~.spec.StudySpec` or an n-link
    :class:`~.arms.ArmStudySpec`) into directory ``out``; returns the summary.

    Parameters
    ----------
    backend : {"serial", "processes", "dask"}
        In this process; a forkserver process pool of ``workers``; or Dask
        (``scheduler`` address, else a LocalCluster of ``workers`` processes).
    workers : int, optional
        Parallel workers (default: all cores; serial: 1).
    batch_size : int, optional
        Samples per batch (one diagram). Default: the remaining samples spread
        evenly over a multiple of ``workers`` batches of at most
        :data:`MAX_AUTO_BATCH`. Results do not depend on it.
    resume : bool
        Continue the study already in ``out`` (same spec), skipping finished samples.
    overwrite : bool
        Start again even if ``out`` holds a study.
    progress : bool
        Show a tqdm bar (terminal or Jupyter) with samples/s.
    startup : dict, optional
        Seconds spent preparing before this call, by part (building the diagrams, compiling
        laws: :func:`~.worker.prepare`, :func:`~.arms.prepare`): recorded in the timing as
        ``startup_parts_s`` and their sum ``startup_s``, not counted in ``samples_per_s``
        (over ``sampling_s``, this call's wall time); ``wall_time_s`` is their sum.
    plot : bool
        Write the figures when the study completes.

    Raises
    ------
    ConfigError
        Bad options, or ``out`` holds another (or any, without ``resume``) study.
    KeyboardInterrupt
        On Ctrl-C, after the files have been left consistent (every finished
        batch written, whole rows only); rerun with ``resume=True``.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"workers must be an integer >= 1, got {workers!r}")
    if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
        raise ConfigError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    if scheduler and backend != "dask":
        raise ConfigError("a scheduler address needs backend='dask'")
    workers = 1 if backend == "serial" else (workers or os.cpu_count() or 1)
    out = Path(out)
    start_wall = time.perf_counter()
    files = _StudyFiles(out, spec, resume, overwrite)
    done0 = files.done
    remaining = spec.samples - done0
    B = batch_size or _auto_batch(remaining, workers)
    ranges = [(a, min(a + B, spec.samples)) for a in range(done0, spec.samples, B)]
    bar = _progress(spec.samples, done0, progress)
    if resume and done0:
        print(f"resuming {out}: {done0} of {spec.samples} samples already done", flush=True)
    runner = {"serial": _serial_batches, "processes": _process_batches,
              "dask": lambda s, r, w: _dask_batches(s, r, w, scheduler)}[backend]
    waiting: dict = {}
    sim_time, worker_rss = 0.0, 0.0
    interrupted = False
    batches = runner(spec, ranges, workers) if ranges else (b for b in ())
    try:
        for batch in batches:
            waiting[batch.start] = batch
            sim_time += batch.wall_time
            worker_rss = max(worker_rss, batch.peak_rss_mb)
            while files.done in waiting:  # write in index order, as soon as contiguous
                b = waiting.pop(files.done)
                files.write(b)
                if bar is not None:
                    bar.update(b.stop - b.start)
                    bar.set_postfix(_postfix(files.counts), refresh=False)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        batches.close()  # stops the pool / cluster now (cancels queued batches)
        if bar is not None:
            bar.close()
        files.close()
        if interrupted:
            print(f"interrupted after {files.done} of {spec.samples} samples; rerun with "
                  f"--resume (resume=True) to finish", flush=True)
    wall = time.perf_counter() - start_wall
    run_now = files.done - done0
    startup_s = sum(startup.values()) if startup else None
    timing = {"wall_time_s": round(wall + (startup_s or 0.0), 3),
              "startup_s": None if startup_s is None else round(startup_s, 3),
              "startup_parts_s": {k: round(v, 3) for k, v in startup.items()} if startup else None,
              # to the microsecond: samples_per_s is samples_this_run / sampling_s, and a
              # fast study samples in ~20 ms (a millisecond would be 5 % of it)
              "sampling_s": round(wall, 6), "samples_this_run": run_now,
              "samples_per_s": round(run_now / wall, 3) if wall > 0 and run_now else None,
              "worker_busy_s": round(sim_time, 3), "backend": backend, "workers": workers,
              "batch_size": B, "batches": len(ranges), "resumed_from": done0,
              "peak_rss_mb": {"this_process": round(_peak_rss_mb(), 1),
                              "largest_worker": round(worker_rss, 1) if ranges else None}}
    return summarize_study(out, spec, timing, plot=plot)


def _postfix(counts: dict) -> dict:
    return {("" if len(counts) == 1 else f"{c if c.startswith('case') else c[:2]} ") + s: n[s]
            for c, n in counts.items() for s in ("diverged", "error")}
