"""One batch of a study, run in whatever process runs it: :func:`run_batch`
(plain data in: the spec and an index range; plain data out: a :class:`BatchResult`).

Batches. Work goes out as contiguous index ranges; each range is simulated
by :func:`run_batch` in whatever process runs it: all its samples in one
diagram (:func:`~flexjoint_drake.ensemble.simulate_ensemble`, fixed-step RK3,
whose samples evolve bitwise as they would alone; stepped by the ensemble's
numpy RK3 loop, which gives bitwise what Drake's Simulator gives, see
:mod:`~flexjoint_drake.ensemble`). Workers receive only the
spec and the range (plain data) and build their own diagrams; no Drake object
crosses a process boundary. A worker builds one diagram per batch size and
reuses it (a fresh context per batch carries the plants): pydrake never frees
a Diagram of Python LeafSystems, so a new one per batch would leak. Spong's controller runs the
same way (:func:`~flexjoint_drake.spong.simulate_spong_ensemble`: one diagram
per batch, the same fixed step, per-sample freeze and metrics; no sliding
surface: its reaching time and V rise after reaching are NaN).

Integrator. Fixed-step RK3, h = 2e-3, chosen over error control on the batch
(one stiff sample would set every sample's steps, and results would depend
on the batch): tests/test_montecarlo.py checks the metrics against
error-controlled single runs at accuracy 1e-8, and benchmarks/montecarlo.py
the e1 trajectories against a 1e-12 scipy reference (max error ~3e-7 rad).

Failures. A sample whose parameters are invalid (e.g. I <= 0 drawn from a
wide distribution with ``allow_outside_box``) is an ``error`` row; a batch
whose simulation raises is re-run sample by sample, so only the samples that
raise alone are ``error`` rows; a diverged sample is a ``diverged`` row (time
and reason from the divergence guard). The study goes on in every case (a
batch lost with its worker process: :mod:`~flexjoint_drake.study.backends`).
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass

import numpy as np

from ..config import NAMES, ConfigError, PlantParameters
from ..ensemble import METRIC_NAMES, build_ensemble_system, default_stepper, simulate_ensemble
from ..spong import SpongConfig, build_spong_ensemble_system, simulate_spong_ensemble
from .spec import STATUSES, StudySpec, _parameters_from_seed

__all__ = ["run_batch", "BatchResult", "sample_rows", "prepare"]

_REASON_MAX = 300


@dataclass
class _Outcome:
    status: str
    reason: str
    divergence_time: float
    metrics: dict
    e1: np.ndarray  # on spec.grid, float32


@dataclass
class BatchResult:
    """What a worker sends back for samples ``start`` .. ``stop - 1`` (plain data).

    ``csv_text``: the rows, in index order (controllers in spec order);
    ``e1``: controller -> (len(grid), stop - start) float32; ``counts``:
    controller -> {status: n}.
    """

    start: int
    stop: int
    csv_text: str
    e1: dict
    counts: dict
    wall_time: float = 0.0
    peak_rss_mb: float = 0.0  # of the process that ran it (high-water mark so far)


def _reason(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".replace("\r", " ").replace("\n", " ")
    return text[:_REASON_MAX]


def _error_outcome(spec: StudySpec, reason: str) -> _Outcome:
    return _Outcome("error", reason, math.nan, {m: math.nan for m in METRIC_NAMES},
                    np.full(len(spec.grid), np.nan, np.float32))


def _on_grid(t, x, grid) -> np.ndarray:
    return np.interp(grid, t, x, left=np.nan, right=np.nan).astype(np.float32)


#: Diagrams built in this process, reused by later batches of the same size: pydrake
#: never frees a Diagram of Python LeafSystems (nor its log sinks' preallocated logs,
#: ~0.15 MB per sample), so building one per batch would grow a worker without bound.
#: Bounded: one per (configuration, batch size) seen, typically B, the last batch's
#: size and 1 (per-sample re-runs).
_SYSTEMS: dict = {}


def _cached_system(key, build):
    if key not in _SYSTEMS:
        _SYSTEMS[key] = build()
    return _SYSTEMS[key]


def _kwan_yeung_outcomes(spec: StudySpec, plants: list, threads: int = 1) -> list[_Outcome]:
    """Simulate ``plants`` in one ensemble (its compiled steps in ``threads`` threads); if it
    raises, each sample alone."""
    try:
        stepper = default_stepper(spec.integrator)
        system = _cached_system(("kwan_yeung", spec.base, len(plants), stepper),
                                lambda: build_ensemble_system(spec.base, plants, stepper))
        res = simulate_ensemble(spec.base, plants, fixed_step=spec.fixed_step,
                                integrator=spec.integrator, system=system, stepper=stepper,
                                threads=threads)
    except Exception as exc:  # noqa: BLE001 - recorded, the study goes on
        if len(plants) == 1:
            return [_error_outcome(spec, _reason(exc))]
        return [o for p in plants for o in _kwan_yeung_outcomes(spec, [p])]
    return _ensemble_outcomes(spec, res)


def _ensemble_outcomes(spec: StudySpec, res) -> list[_Outcome]:
    """One :class:`_Outcome` per sample of an :class:`~flexjoint_drake.ensemble.EnsembleResult`."""
    grid, out = spec.grid, []
    for i in range(res.batch_size):
        div = bool(res.diverged[i])
        out.append(_Outcome(
            "diverged" if div else "ok", (res.divergence_reason[i] or "") if div else "",
            float(res.divergence_time[i]), {m: float(res.metrics[m][i]) for m in METRIC_NAMES},
            _on_grid(res.t, res.e1[i], grid)))
    return out


def _spong_config(spec: StudySpec):
    """The Spong configuration of a study (its true plant is set per sample)."""
    base = spec.base
    return SpongConfig(box=base.box, gains=spec.spong_gains,
                       initial=base.initial.replace(theta_hat=None, on_surface=False),
                       disturbance=base.disturbance, trajectory=base.trajectory,
                       simulation=base.simulation.replace(fixed_step=spec.fixed_step,
                                                          integrator=spec.integrator),
                       allow_outside_box=True)


def _spong_outcomes(spec: StudySpec, plants: list) -> list[_Outcome]:
    """Spong on ``plants`` in one ensemble (same fixed step, freeze and metrics as
    Kwan-Yeung; no sliding surface: reaching time and V rise NaN); if it raises,
    each sample alone."""
    try:
        cfg = _spong_config(spec)
        system = _cached_system(("spong", cfg, len(plants)),
                                lambda: build_spong_ensemble_system(cfg, plants))
        res = simulate_spong_ensemble(cfg, plants, fixed_step=spec.fixed_step,
                                      integrator=spec.integrator, system=system)
    except Exception as exc:  # noqa: BLE001 - recorded, the study goes on
        if len(plants) == 1:
            return [_error_outcome(spec, _reason(exc))]
        return [o for p in plants for o in _spong_outcomes(spec, [p])]
    return _ensemble_outcomes(spec, res)


def prepare(spec: StudySpec) -> dict:
    """The one-link study's start-up, once, before its samples: each controller's ensemble
    diagram built for the base plant and stepped for one log period (Drake's systems, the
    stepper and the controller's modules loaded), so the study's samples/s counts the
    sampling only. Workers of a process pool still build their own diagrams (counted in the
    sampling). Returns {controller: seconds}; the n-link counterpart is
    :func:`~.arms.prepare`."""
    times = {}
    plant = [spec.base.plant]
    for ctrl in spec.controllers:
        t0 = time.perf_counter()
        if ctrl == "kwan_yeung":
            sim = spec.base.simulation
            config = spec.base.replace(simulation=sim.replace(t_final=sim.log_period))
            simulate_ensemble(config, plant, fixed_step=spec.fixed_step, integrator=spec.integrator)
        else:
            cfg = _spong_config(spec)
            cfg = cfg.replace(simulation=cfg.simulation.replace(t_final=cfg.simulation.log_period))
            simulate_spong_ensemble(cfg, plant, fixed_step=spec.fixed_step,
                                    integrator=spec.integrator)
        times[ctrl] = time.perf_counter() - t0
    return times


def _fmt(x) -> str:
    return repr(float(x))


def _rows_text(spec: StudySpec, start: int, seeds, params, outcomes) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for k, (seed, p) in enumerate(zip(seeds, params)):
        for ctrl in spec.controllers:
            o = outcomes[ctrl][k]
            w.writerow([start + k, ctrl, seed, o.status, o.reason]
                       + [_fmt(p[n]) for n in NAMES] + [_fmt(o.divergence_time)]
                       + [_fmt(o.metrics[m]) for m in METRIC_NAMES])
    return buf.getvalue()


def _assemble(spec, start, stop, seeds, params, outcomes, wall) -> BatchResult:
    counts = {c: {s: sum(o.status == s for o in outcomes[c]) for s in STATUSES}
              for c in spec.controllers}
    e1 = {c: np.stack([o.e1 for o in outcomes[c]], axis=1) for c in spec.controllers}
    return BatchResult(start, stop, _rows_text(spec, start, seeds, params, outcomes), e1,
                       counts, wall)


def run_batch(spec: StudySpec, start: int, stop: int, threads: int = 1) -> BatchResult:
    """Simulate samples ``start`` .. ``stop - 1`` of ``spec`` (module level: workers call it).
    ``threads``: threads of the one-link ensembles' compiled steps (a serial study runs
    its batches with one a core; the rows do not depend on it).

    Never raises for a sample's sake: invalid parameters, simulation errors
    and divergences are rows with their status and reason. A spec with its own
    ``run_batch`` (the n-link studies, :class:`~.arms.ArmStudySpec`) runs that.
    """
    if hasattr(spec, "run_batch"):
        return spec.run_batch(start, stop)
    t0 = time.perf_counter()
    indices = range(start, stop)
    seeds = [spec.sample_seed(i) for i in indices]
    params = [_parameters_from_seed(spec.distributions, s) for s in seeds]
    plants: list = []
    invalid: dict[int, str] = {}
    for k, p in enumerate(params):
        try:
            plants.append(PlantParameters(**p))
        except ConfigError as exc:
            plants.append(None)
            invalid[k] = f"invalid sampled parameters: {exc}"
    valid = [k for k, p in enumerate(plants) if p is not None]
    outcomes = {}
    for ctrl in spec.controllers:
        got: list = [None] * len(plants)
        for k, why in invalid.items():
            got[k] = _error_outcome(spec, why)
        if valid:
            if ctrl == "kwan_yeung":
                sims = _kwan_yeung_outcomes(spec, [plants[k] for k in valid], threads)
            else:
                sims = _spong_outcomes(spec, [plants[k] for k in valid])
            for k, o in zip(valid, sims):
                got[k] = o
        outcomes[ctrl] = got
    res = _assemble(spec, start, stop, seeds, params, outcomes, time.perf_counter() - t0)
    res.peak_rss_mb = _peak_rss_mb()
    return res


def _peak_rss_mb() -> float:
    # Linux: this process's own high-water mark (VmHWM; getrusage's ru_maxrss would carry
    # over the peak of the process that spawned it, across exec)
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    try:
        import resource
    except ImportError:  # pragma: no cover - not on Windows
        return math.nan
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def _failed_batch(spec: StudySpec, start: int, stop: int, reason: str) -> BatchResult:
    """Every sample of the range as an ``error`` row (the batch was lost with its worker)."""
    if hasattr(spec, "failed_batch"):
        return spec.failed_batch(start, stop, reason)
    seeds = [spec.sample_seed(i) for i in range(start, stop)]
    params = [_parameters_from_seed(spec.distributions, s) for s in seeds]
    outcomes = {c: [_error_outcome(spec, reason) for _ in seeds] for c in spec.controllers}
    return _assemble(spec, start, stop, seeds, params, outcomes, 0.0)


def sample_rows(spec: StudySpec, index: int) -> str:
    """The CSV row(s) of sample ``index``, simulated alone (N = 1); equal to its rows in
    ``samples.csv`` (one row per controller)."""
    if not 0 <= index < spec.samples:
        raise ConfigError(f"sample index must be in [0, {spec.samples}), got {index}")
    return run_batch(spec, index, index + 1).csv_text
