"""Monte Carlo studies over the parameter box: reproducible, batched, in parallel.

A study (:class:`StudySpec`, plain frozen data) draws ``samples`` true plants
from distributions of the uncertain parameters (default: uniform over the
configuration's box, the paper's ``PAPER_BOX``), runs every controller of the
study on each, and writes one CSV row per sample and controller.

Seeds. Sample ``i`` has its own seed, ``SeedSequence(entropy=seed,
spawn_key=(i,))`` reduced to one 64-bit integer (:func:`sample_seed`,
written to the CSV); parameter ``j`` of that sample is drawn from
``default_rng([sample_seed, j])``. A sample's parameters therefore depend on
(study seed, index) only: not on the batch size, the backend, the order in
which batches finish, nor the distributions of the other parameters.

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

Backends: ``serial`` (in-process), ``processes`` (a forkserver
``ProcessPoolExecutor``; the fork server preloads this module, so workers
start with Drake imported) and ``dask`` (``dask.distributed``: a scheduler
address, or a ``LocalCluster`` of one-thread worker processes). Results come
back in any order; the parent writes them in index order as soon as they are
contiguous, so ``samples.csv`` is the same byte for byte for the same spec,
whatever the backend, worker count or batch size. At most two batches per
worker are in flight, so memory stays flat however many samples.

Failures. A sample whose parameters are invalid (e.g. I <= 0 drawn from a
wide distribution with ``allow_outside_box``) is an ``error`` row; a batch
whose simulation raises is re-run sample by sample, so only the samples that
raise alone are ``error`` rows; a diverged sample is a ``diverged`` row (time
and reason from the divergence guard); a batch lost with its worker process
is re-run alone and recorded as ``error`` if it is lost again. The study
goes on in every case.

Files under the output directory:

``study.json``
    the spec (``StudySpec.to_dict``), the CSV columns and the e1 grid; a
    resumed study must match it.
``samples.csv``
    :data:`COLUMNS`; floats as ``repr(float)`` (shortest round trip, ``nan``
    where undefined); no timings.
``e1_<controller>.npy``
    float32, shape (len(grid), samples): e1 on the coarse grid
    ``spec.grid`` (every ``envelope_period`` s), NaN after a divergence. Time
    major, so the envelope's quantiles are computed one time point at a time
    (memory O(samples), never O(samples x time)).
``summary.json``, ``envelope.csv`` and the figures (:mod:`study_plots`)
    written when the study completes.

Resume: rows are only ever appended in index order, a whole batch per write
(SIGINT deferred during the write), so the file is always a prefix of the
finished study; ``resume=True`` drops a torn last line, keeps every complete
sample and continues after it.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import signal
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .config import NAMES, ConfigError, KwanYeungConfig, PlantParameters, _finite, _positive
from .ensemble import (ENSEMBLE_FIXED_STEP, METRIC_NAMES, build_ensemble_system,
                       default_stepper, simulate_ensemble)
from .spong import SpongGains

__all__ = ["Uniform", "TruncatedNormal", "Fixed", "parse_distribution", "StudySpec",
           "sample_seed", "run_batch", "BatchResult", "run_study", "sample_rows",
           "load_samples", "COLUMNS", "CONTROLLERS", "BACKENDS", "STATUSES", "MAX_AUTO_BATCH"]

CONTROLLERS = ("kwan_yeung", "spong")
BACKENDS = ("serial", "processes", "dask")
STATUSES = ("ok", "diverged", "error")
COLUMNS = (("index", "controller", "seed", "status", "reason") + NAMES
           + ("divergence_time",) + METRIC_NAMES)
#: Largest batch chosen automatically. With the numpy stepper one process's throughput
#: still grows past N = 1000 (measured on one core: ~1.25x from N = 1000 to 2000, ~1.05x
#: more to 4000; benchmarks/montecarlo.py), while a batch's memory grows as N (~40 KB per
#: sample: a serial study peaked at 154 MB with batches of 250, 297 MB with 4000).
MAX_AUTO_BATCH = 4000
_REASON_MAX = 300


# ---------------------------------------------------------------------------
# Distributions of one parameter
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Uniform:
    """Uniform on [lo, hi]; ``None`` bounds are the box's (filled in by :class:`StudySpec`)."""

    lo: float | None = None
    hi: float | None = None

    def resolve(self, name: str, lo: float, hi: float) -> "Uniform":
        a = lo if self.lo is None else _finite(f"{name}: uniform lower bound", self.lo)
        b = hi if self.hi is None else _finite(f"{name}: uniform upper bound", self.hi)
        if not a <= b:
            raise ConfigError(f"{name}: uniform bounds must satisfy lo <= hi, got [{a}, {b}]")
        return Uniform(a, b)

    def support(self) -> tuple[float, float]:
        return (self.lo, self.hi)

    def sample(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.lo, self.hi))

    def to_dict(self) -> dict:
        return {"kind": "uniform", "lo": self.lo, "hi": self.hi}


@dataclass(frozen=True)
class TruncatedNormal:
    """Gaussian N(mean, std^2) truncated to [lo, hi] (``None``: the box's bound).

    Drawn by rejection (deterministic for a given generator); the truncation
    must keep at least 1e-3 of the probability.
    """

    mean: float
    std: float
    lo: float | None = None
    hi: float | None = None

    def resolve(self, name: str, lo: float, hi: float) -> "TruncatedNormal":
        mean = _finite(f"{name}: normal mean", self.mean)
        std = _positive(f"{name}: normal std", self.std)
        a = lo if self.lo is None else _finite(f"{name}: normal lower bound", self.lo)
        b = hi if self.hi is None else _finite(f"{name}: normal upper bound", self.hi)
        if not a <= b:
            raise ConfigError(f"{name}: truncation bounds must satisfy lo <= hi, got [{a}, {b}]")
        cdf = lambda x: 0.5 * (1.0 + math.erf((x - mean) / (std * math.sqrt(2.0))))  # noqa: E731
        if cdf(b) - cdf(a) < 1e-3:
            raise ConfigError(
                f"{name}: N({mean}, {std}^2) puts less than 1e-3 of its mass in [{a}, {b}]")
        return TruncatedNormal(mean, std, a, b)

    def support(self) -> tuple[float, float]:
        return (self.lo, self.hi)

    def sample(self, rng: np.random.Generator) -> float:
        while True:  # acceptance >= 1e-3 (checked in resolve)
            x = float(rng.normal(self.mean, self.std))
            if self.lo <= x <= self.hi:
                return x

    def to_dict(self) -> dict:
        return {"kind": "normal", "mean": self.mean, "std": self.std, "lo": self.lo, "hi": self.hi}


@dataclass(frozen=True)
class Fixed:
    """A parameter held at one value in every sample."""

    value: float

    def resolve(self, name: str, lo: float, hi: float) -> "Fixed":
        return Fixed(_finite(f"{name}: fixed value", self.value))

    def support(self) -> tuple[float, float]:
        return (self.value, self.value)

    def sample(self, rng: np.random.Generator) -> float:
        return float(self.value)

    def to_dict(self) -> dict:
        return {"kind": "fixed", "value": self.value}


_KINDS = {"uniform": Uniform, "normal": TruncatedNormal, "fixed": Fixed}


def _distribution_from_dict(d: Mapping) -> Any:
    d = dict(d)
    kind = d.pop("kind", None)
    if kind not in _KINDS:
        raise ConfigError(f"distribution kind must be one of {sorted(_KINDS)}, got {kind!r}")
    return _KINDS[kind](**d)


def parse_distribution(text: str):
    """A distribution from the CLI's text form.

    ``uniform`` (the box), ``uniform:LO:HI``, ``normal:MEAN:STD`` (truncated to
    the box), ``normal:MEAN:STD:LO:HI``, ``fixed:VALUE`` or a bare number (fixed).
    """
    parts = text.strip().split(":")
    kind, args = parts[0].lower(), parts[1:]
    try:
        nums = [float(a) for a in args]
        if kind == "uniform" and len(nums) in (0, 2):
            return Uniform(*nums)
        if kind == "normal" and len(nums) in (2, 4):
            return TruncatedNormal(*nums)
        if kind == "fixed" and len(nums) == 1:
            return Fixed(nums[0])
        if not args:
            return Fixed(float(kind))
    except ValueError:
        pass
    raise ConfigError(f"cannot read distribution {text!r}; use uniform, uniform:LO:HI, "
                      "normal:MEAN:STD, normal:MEAN:STD:LO:HI, fixed:VALUE or a number")


# ---------------------------------------------------------------------------
# The study specification
# ---------------------------------------------------------------------------

def sample_seed(seed: int, index: int) -> int:
    """The seed of sample ``index`` of a study with seed ``seed`` (a 64-bit integer)."""
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=(int(index),))
    return int(ss.generate_state(1, np.uint64)[0])


def _parameters_from_seed(distributions: Mapping, seed: int) -> dict:
    return {name: distributions[name].sample(np.random.default_rng([seed, j]))
            for j, name in enumerate(NAMES)}


def _normal_controller(name: str) -> str:
    key = str(name).replace("-", "_").lower()
    if key not in CONTROLLERS:
        raise ConfigError(f"controller must be one of {CONTROLLERS}, got {name!r}")
    return key


@dataclass(frozen=True)
class StudySpec:
    """Everything that determines a study's results (plain data; pickles).

    Parameters
    ----------
    samples : int
        Number of plant samples, >= 1.
    seed : int
        Study seed, >= 0; sample i's seed is :func:`sample_seed` (seed, i).
    distributions : mapping
        Parameter name (``I``, ``J``, ``MgL``, ``k``) -> :class:`Uniform`,
        :class:`TruncatedNormal` or :class:`Fixed`. Missing names are uniform
        over ``base.box``; ``None`` bounds are the box's bounds.
    controllers : tuple of str
        ``"kwan_yeung"`` and/or ``"spong"``, run on the same samples.
    base : KwanYeungConfig
        Everything but the true plant: box, gains, initial state, disturbance,
        trajectory, t_final, log period, divergence bounds (its ``plant`` is
        not used).
    spong_gains : SpongGains
        Gains of Spong's controller (``"spong"`` runs; theta_s_hat(0) nominal).
    fixed_step, integrator
        The ensemble integration (default RK3, h = ENSEMBLE_FIXED_STEP).
    envelope_period : float
        Spacing [s] of the coarse grid on which e1 is kept for the envelope.
    allow_outside_box : bool
        Let distributions reach outside ``base.box`` (no reaching guarantee;
        samples with invalid values, e.g. I <= 0, become ``error`` rows).
    """

    samples: int
    seed: int = 0
    distributions: Mapping = field(default_factory=dict)
    controllers: tuple = ("kwan_yeung",)
    base: KwanYeungConfig = field(default_factory=KwanYeungConfig)
    spong_gains: SpongGains = field(default_factory=SpongGains)
    fixed_step: float = ENSEMBLE_FIXED_STEP
    integrator: str = "runge_kutta3"
    envelope_period: float = 0.05
    allow_outside_box: bool = False

    def __post_init__(self):
        if isinstance(self.samples, bool) or not isinstance(self.samples, (int, np.integer)) \
                or self.samples < 1:
            raise ConfigError(f"samples must be an integer >= 1, got {self.samples!r}")
        object.__setattr__(self, "samples", int(self.samples))
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) \
                or self.seed < 0:
            raise ConfigError(f"seed must be an integer >= 0, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        if not isinstance(self.base, KwanYeungConfig):
            raise ConfigError(f"base must be a KwanYeungConfig, got {type(self.base).__name__}")
        if not isinstance(self.spong_gains, SpongGains):
            raise ConfigError(f"spong_gains must be a SpongGains, got {type(self.spong_gains).__name__}")
        ctrls = (self.controllers,) if isinstance(self.controllers, str) else tuple(self.controllers)
        ctrls = tuple(_normal_controller(c) for c in ctrls)
        if not ctrls or len(set(ctrls)) != len(ctrls):
            raise ConfigError(f"controllers must be a non-empty list without repeats, got {ctrls}")
        object.__setattr__(self, "controllers", ctrls)
        object.__setattr__(self, "distributions", self._resolve(self.distributions))
        object.__setattr__(self, "fixed_step", _positive("fixed_step", self.fixed_step))
        from .config import INTEGRATORS
        if self.integrator not in INTEGRATORS:
            raise ConfigError(f"integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        opts = self.base.simulation
        period = _positive("envelope_period", self.envelope_period)
        if not opts.log_period <= period <= opts.t_final:
            raise ConfigError(f"envelope_period ({period}) must lie between the log period "
                              f"({opts.log_period}) and t_final ({opts.t_final})")
        object.__setattr__(self, "envelope_period", period)
        object.__setattr__(self, "allow_outside_box", bool(self.allow_outside_box))

    def _resolve(self, given) -> dict:
        given = dict(given or {})
        unknown = sorted(set(given) - set(NAMES))
        if unknown:
            raise ConfigError(f"unknown parameter(s) {unknown} in distributions; valid: {list(NAMES)}")
        box = self.base.box
        out = {}
        for name in NAMES:
            dist = given.get(name, Uniform())
            if isinstance(dist, Mapping):
                dist = _distribution_from_dict(dist)
            elif isinstance(dist, (int, float)) and not isinstance(dist, bool):
                dist = Fixed(dist)
            if not isinstance(dist, (Uniform, TruncatedNormal, Fixed)):
                raise ConfigError(f"distribution of {name} must be Uniform, TruncatedNormal or "
                                  f"Fixed, got {dist!r}")
            lo, hi = getattr(box.lower, name), getattr(box.upper, name)
            dist = dist.resolve(name, lo, hi)
            a, b = dist.support()
            tol = 1e-12 * max(abs(lo), abs(hi), 1.0)
            if (a < lo - tol or b > hi + tol) and not self.allow_outside_box:
                raise ConfigError(
                    f"distribution of {name} reaches [{a}, {b}], outside the parameter box "
                    f"[{lo}, {hi}]; pass allow_outside_box=True (CLI: --allow-outside-box)")
            out[name] = dist
        return out

    # --- samples ------------------------------------------------------------
    def sample_seed(self, index: int) -> int:
        """The seed of sample ``index`` (see :func:`sample_seed`)."""
        return sample_seed(self.seed, index)

    def sample_parameters(self, index: int) -> dict:
        """{name: value} of sample ``index`` (raw draws; may be invalid outside the box)."""
        return _parameters_from_seed(self.distributions, self.sample_seed(index))

    @property
    def grid(self) -> np.ndarray:
        """Times [s] at which e1 is kept for the envelope."""
        n = int(math.floor(self.base.simulation.t_final / self.envelope_period + 1e-9)) + 1
        return np.arange(n) * self.envelope_period

    @property
    def varied(self) -> tuple[str, ...]:
        """Names of the parameters that are not fixed."""
        return tuple(n for n in NAMES if not isinstance(self.distributions[n], Fixed))

    # --- plain-data form ----------------------------------------------------
    def to_dict(self) -> dict:
        """A JSON-ready dict (written to ``study.json``); :meth:`from_dict` inverts it."""
        return json.loads(json.dumps({
            "samples": self.samples, "seed": self.seed,
            "distributions": {n: self.distributions[n].to_dict() for n in NAMES},
            "controllers": list(self.controllers),
            "base": dataclasses.asdict(self.base),
            "spong_gains": dataclasses.asdict(self.spong_gains),
            "fixed_step": self.fixed_step, "integrator": self.integrator,
            "envelope_period": self.envelope_period,
            "allow_outside_box": self.allow_outside_box,
        }))

    @classmethod
    def from_dict(cls, d: Mapping) -> "StudySpec":
        d = dict(d)
        d["distributions"] = {n: _distribution_from_dict(v) for n, v in d["distributions"].items()}
        d["base"] = _dataclass_from_dict(KwanYeungConfig(), d["base"])
        d["spong_gains"] = _dataclass_from_dict(SpongGains(), d["spong_gains"])
        d["controllers"] = tuple(d["controllers"])
        return cls(**d)

    @classmethod
    def load(cls, out) -> "StudySpec":
        """The spec of the study in directory ``out`` (its ``study.json``)."""
        return cls.from_dict(json.loads((Path(out) / "study.json").read_text())["spec"])

    def replace(self, **changes) -> "StudySpec":
        return dataclasses.replace(self, **changes)


def _dataclass_from_dict(template, d: Mapping):
    """Rebuild a (nested) frozen dataclass like ``template`` from its asdict form."""
    kwargs = {}
    for f in dataclasses.fields(template):
        if f.name not in d:
            continue
        value, default = d[f.name], getattr(template, f.name)
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            value = _dataclass_from_dict(default, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return type(template)(**kwargs)


# ---------------------------------------------------------------------------
# One batch (runs in the worker)
# ---------------------------------------------------------------------------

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


def _kwan_yeung_outcomes(spec: StudySpec, plants: list) -> list[_Outcome]:
    """Simulate ``plants`` in one ensemble; if it raises, each sample alone."""
    try:
        stepper = default_stepper(spec.integrator)
        system = _cached_system(("kwan_yeung", spec.base, len(plants), stepper),
                                lambda: build_ensemble_system(spec.base, plants, stepper))
        res = simulate_ensemble(spec.base, plants, fixed_step=spec.fixed_step,
                                integrator=spec.integrator, system=system, stepper=stepper)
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
    from .spong import SpongConfig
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
    from .spong import build_spong_ensemble_system, simulate_spong_ensemble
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


def run_batch(spec: StudySpec, start: int, stop: int) -> BatchResult:
    """Simulate samples ``start`` .. ``stop - 1`` of ``spec`` (module level: workers call it).

    Never raises for a sample's sake: invalid parameters, simulation errors
    and divergences are rows with their status and reason.
    """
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
                sims = _kwan_yeung_outcomes(spec, [plants[k] for k in valid])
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


# ---------------------------------------------------------------------------
# Backends: generators of BatchResult in completion order
# ---------------------------------------------------------------------------

def _ignore_sigint():
    # Workers ignore Ctrl-C: the parent stops them and keeps the files consistent.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _serial_batches(spec, ranges, workers):
    for a, b in ranges:
        yield run_batch(spec, a, b)


def _process_batches(spec, ranges, workers):
    """Forkserver pool (no fork of a process that may run Drake/Meshcat threads).

    A batch lost with a dead worker (BrokenProcessPool: the pool dies with
    every batch in flight) is re-run alone in a fresh pool; lost again, it is
    recorded as ``error``.
    """
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__])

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
    import logging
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


# ---------------------------------------------------------------------------
# The study's files
# ---------------------------------------------------------------------------

class _deferred_sigint:
    """Hold Ctrl-C while a batch is written (raised right after), so files end on whole rows."""

    def __enter__(self):
        self.hit = False
        self.main = threading.current_thread() is threading.main_thread()
        if self.main:
            self.old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        self.hit = True

    def __exit__(self, *exc):
        if self.main:
            signal.signal(signal.SIGINT, self.old)
            if self.hit and exc[0] is None:
                raise KeyboardInterrupt
        return False


class _StudyFiles:
    """``samples.csv`` and the e1 files of one study directory (append-only, in index order)."""

    def __init__(self, out: Path, spec: StudySpec, resume: bool, overwrite: bool):
        self.out, self.spec = out, spec
        self.csv_path = out / "samples.csv"
        self.header = ",".join(COLUMNS) + "\n"
        self.counts = {c: dict.fromkeys(STATUSES, 0) for c in spec.controllers}
        out.mkdir(parents=True, exist_ok=True)
        study_path = out / "study.json"
        meta = {"spec": spec.to_dict(), "columns": list(COLUMNS), "grid_period": spec.envelope_period,
                "grid_points": len(spec.grid), "e1_files": {c: f"e1_{c}.npy" for c in spec.controllers},
                "format": 1}
        exists = self.csv_path.exists() or study_path.exists()
        if exists and resume:
            self._check_same(study_path, meta)
            self.done = self._recover()
        elif exists and not overwrite:
            raise ConfigError(f"{out} already holds a study; pass resume=True (--resume) to "
                              "continue it, overwrite=True (--overwrite) to start again, or "
                              "choose another output directory")
        else:
            study_path.write_text(json.dumps(meta, indent=2) + "\n")
            self.csv_path.write_text(self.header)
            self.done = 0
        self.e1 = {}
        for c in spec.controllers:
            path = out / f"e1_{c}.npy"
            shape = (len(spec.grid), spec.samples)
            if not path.exists() and self.done > 0:
                raise ConfigError(f"cannot resume: {path} is missing")
            if self.done == 0:
                np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=shape).flush()
            mm = np.load(path, mmap_mode="r")
            if mm.shape != shape or mm.dtype != np.float32:
                raise ConfigError(f"{path} has shape {mm.shape}, expected {shape}")
            offset = mm.offset
            del mm
            self.e1[c] = (open(path, "r+b"), offset)
        self.csv = open(self.csv_path, "a", newline="")

    def _check_same(self, study_path: Path, meta: dict):
        if not study_path.exists():
            raise ConfigError(f"cannot resume: {study_path} is missing")
        saved = json.loads(study_path.read_text())
        if saved.get("spec") != meta["spec"]:
            diff = sorted(k for k in set(saved.get("spec", {})) | set(meta["spec"])
                          if saved.get("spec", {}).get(k) != meta["spec"].get(k))
            raise ConfigError(f"cannot resume: the study in {self.out} was made with a different "
                              f"specification (differs in: {', '.join(diff)})")

    def _recover(self) -> int:
        """Keep the longest prefix of complete samples; truncate the rest. Returns its length.

        Streams the file (memory O(one row)); a torn last line (no newline, from a
        hard kill) and any row out of sequence end the prefix.
        """
        if not self.csv_path.exists():
            self.csv_path.write_text(self.header)
            return 0
        ctrls, n_c = self.spec.controllers, len(self.spec.controllers)
        with open(self.csv_path, "rb") as fh:
            if fh.readline() != self.header.encode():
                raise ConfigError(f"cannot resume: {self.csv_path} does not start with the "
                                  "expected header")
            keep = pos = fh.tell()
            done, group = 0, []
            while done < self.spec.samples:
                line = fh.readline()
                if not line.endswith(b"\n"):
                    break
                pos += len(line)
                row = next(csv.reader([line.decode()]))
                if len(row) != len(COLUMNS) or row[0] != str(done) \
                        or row[1] != ctrls[len(group)] or row[3] not in STATUSES:
                    break
                group.append(row)
                if len(group) == n_c:
                    for r in group:
                        self.counts[r[1]][r[3]] += 1
                    done, keep, group = done + 1, pos, []
            size = fh.seek(0, os.SEEK_END)
        if keep != size:
            with open(self.csv_path, "r+b") as fh:
                fh.truncate(keep)
        return done

    def write(self, batch: BatchResult):
        """Append one batch (e1 first, then the rows: the CSV is the record of what is done)."""
        S = self.spec.samples
        with _deferred_sigint():
            for c, (fh, offset) in self.e1.items():
                block = np.ascontiguousarray(batch.e1[c], dtype=np.float32)
                for j in range(block.shape[0]):
                    fh.seek(offset + 4 * (j * S + batch.start))
                    fh.write(block[j].tobytes())
                fh.flush()
            self.csv.write(batch.csv_text)
            self.csv.flush()
            for c, n in batch.counts.items():
                for s, k in n.items():
                    self.counts[c][s] += k
            self.done = batch.stop

    def close(self):
        self.csv.close()
        for fh, _ in self.e1.values():
            fh.close()


def load_samples(path) -> dict:
    """``samples.csv`` (a path or a study directory) as {column: array}.

    Numeric columns are float arrays (``index`` and ``seed``: int arrays),
    ``controller`` and ``status`` str arrays, ``reason`` an object array of str.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "samples.csv"
    from array import array
    text_cols = ("controller", "status", "reason")
    cols: dict = {c: ([] if c in text_cols else array("q") if c == "index"
                      else array("Q") if c == "seed" else array("d")) for c in COLUMNS}
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        if tuple(header) != COLUMNS:
            raise ConfigError(f"{path}: unexpected columns {header}")
        for row in reader:
            for c, v in zip(COLUMNS, row):
                cols[c].append(v if c in text_cols else int(v) if c in ("index", "seed")
                               else float(v))
    # numeric columns arrive as typed arrays (8 bytes a value), not lists of objects
    # (reasons as objects: a fixed-width str array would take 4 bytes x the longest reason)
    return {c: np.array(v, dtype=object if c == "reason" else str if c in text_cols else None)
            for c, v in cols.items()}


# ---------------------------------------------------------------------------
# Running a study
# ---------------------------------------------------------------------------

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


def run_study(spec: StudySpec, out, *, backend: str = "serial", workers: int | None = None,
              batch_size: int | None = None, scheduler: str | None = None, resume: bool = False,
              overwrite: bool = False, progress: bool = True, plot: bool = True) -> dict:
    """Run (or resume) the study ``spec`` into directory ``out``; returns the summary.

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
    timing = {"wall_time_s": round(wall, 3), "samples_this_run": run_now,
              "samples_per_s": round(run_now / wall, 3) if wall > 0 and run_now else None,
              "worker_busy_s": round(sim_time, 3), "backend": backend, "workers": workers,
              "batch_size": B, "batches": len(ranges), "resumed_from": done0,
              "peak_rss_mb": {"this_process": round(_peak_rss_mb(), 1),
                              "largest_worker": round(worker_rss, 1) if ranges else None}}
    from .study_plots import summarize_study
    return summarize_study(out, spec, timing, plot=plot)


def _postfix(counts: dict) -> dict:
    return {("" if len(counts) == 1 else f"{c[:2]} ") + s: n[s]
            for c, n in counts.items() for s in ("diverged", "error")}


# ---------------------------------------------------------------------------
# Command line (``flexjoint-drake montecarlo``; wired in cli.py)
# ---------------------------------------------------------------------------

def add_cli_arguments(p) -> None:
    """The options of ``flexjoint-drake montecarlo`` (added to the sub-parser ``p``)."""
    from .config import SimulationOptions
    s = SimulationOptions()
    p.add_argument("--samples", type=int, default=1000, help="number of plant samples (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="study seed; sample i's seed derives from "
                                                      "(seed, i) (default 0)")
    p.add_argument("--controller", choices=("kwan-yeung", "spong", "both"), default="kwan-yeung",
                   help="controller(s) run on the same samples (default kwan-yeung)")
    p.add_argument("--backend", choices=BACKENDS, default="processes",
                   help="serial (this process), processes (all cores) or dask (default processes)")
    p.add_argument("--workers", type=int, default=None, help="parallel workers (default: all cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="Dask scheduler address, e.g. tcp://HOST:8786 (implies --backend dask; "
                        "default with --backend dask: a local cluster of --workers processes)")
    p.add_argument("--batch-size", type=int, default=None, metavar="B",
                   help=f"samples per diagram (default: samples / workers, at most {MAX_AUTO_BATCH}); "
                        "results do not depend on it")
    p.add_argument("--param", action="append", default=[], metavar="NAME=DIST",
                   help="distribution of I, J, MgL or k: uniform (the box, the default), "
                        "uniform:LO:HI, normal:MEAN:STD (truncated to the box), "
                        "normal:MEAN:STD:LO:HI, fixed:VALUE; repeatable")
    p.add_argument("--allow-outside-box", action="store_true",
                   help="let distributions leave the parameter box (invalid draws become error rows)")
    p.add_argument("--t-final", type=float, default=s.t_final, help=f"duration [s] (default {s.t_final:g})")
    p.add_argument("--fixed-step", type=float, default=ENSEMBLE_FIXED_STEP,
                   help=f"fixed RK3 step [s] (default {ENSEMBLE_FIXED_STEP:g})")
    p.add_argument("--resume", action="store_true", help="continue the study in --out, skipping "
                                                         "finished samples")
    p.add_argument("--overwrite", action="store_true", help="replace a study already in --out")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-plot", action="store_true", help="do not write figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def spec_from_args(a) -> StudySpec:
    """The :class:`StudySpec` that ``montecarlo``'s options describe."""
    from .config import SimulationOptions
    dists = {}
    for item in a.param:
        name, sep, text = item.partition("=")
        if not sep or name.strip() not in NAMES:
            raise ConfigError(f"--param must be NAME=DIST with NAME in {list(NAMES)}, got {item!r}")
        dists[name.strip()] = parse_distribution(text)
    controllers = CONTROLLERS if a.controller == "both" else (a.controller,)
    base = KwanYeungConfig(simulation=SimulationOptions(t_final=a.t_final))
    return StudySpec(samples=a.samples, seed=a.seed, distributions=dists, controllers=controllers,
                     base=base, fixed_step=a.fixed_step, allow_outside_box=a.allow_outside_box)


def cli_main(a) -> int:
    """Run ``flexjoint-drake montecarlo`` with parsed options; 0 done, 130 interrupted."""
    spec = spec_from_args(a)
    backend = "dask" if a.scheduler else a.backend
    print(f"montecarlo: {spec.samples} samples, seed {spec.seed}, controllers "
          f"{', '.join(spec.controllers)}, {spec.base.simulation.t_final:g} s each, backend "
          f"{backend}" + (f" ({a.scheduler})" if a.scheduler else ""), flush=True)
    try:
        summary = run_study(spec, a.out, backend=backend, workers=a.workers,
                            batch_size=a.batch_size, scheduler=a.scheduler, resume=a.resume,
                            overwrite=a.overwrite, progress=not a.no_progress, plot=not a.no_plot)
    except KeyboardInterrupt:
        return 130
    for c in spec.controllers:
        n = summary["counts"][c]
        q = summary["quantiles"][c]
        med = q["max_abs_e1_last_second"].get("q50")
        q95 = q["max_abs_e1_last_second"].get("q95")
        print(f"  {c}: ok {n['ok']}, diverged {n['diverged']}, error {n['error']}; "
              f"max|e1| last second median {_num(med)}, 95 % {_num(q95)} rad; "
              f"max|u| 95 % {_num(q['max_abs_u'].get('q95'))} N m")
    t = summary["timing"]
    print(f"  {t['samples_this_run']} samples in {t['wall_time_s']:.1f} s "
          f"({_num(summary['samples_per_s'])} samples/s, {t['workers']} workers, batch size "
          f"{t['batch_size']})")
    print(f"wrote {Path(a.out) / 'samples.csv'}, summary.json and {len(summary['files'])} files "
          f"in {a.out}")
    return 0


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.4g}"
