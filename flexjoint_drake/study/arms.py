"""Monte Carlo studies of n-link arms: :class:`ArmStudySpec` and its batches.

The arm is the 2-link example (``two-link``) or a URDF/SDF file, its uncertainty
stated per physical quantity (:class:`~flexjoint_drake.nlink.uncertainty.Uncertainty`:
each link's mass, centre of mass and principal moments, each J_i and K_i). Each
sample is one true arm (drawn from its own seed, :func:`~.spec.sample_seed`, so it
does not depend on the batch); every case of the study (1, 2, 3) runs on the same
sampled arms (Case 1 keeps the nominal K, which it assumes known; Case 2 draws one
stiffness factor for all joints). The controller's box is derived from the
uncertainty by machine (:func:`~flexjoint_drake.nlink.uncertainty.derive_box`), so
every sampled arm lies inside it; ``summary.json`` records how.

A batch runs as one ensemble per case
(:func:`~flexjoint_drake.nlink.ensemble.simulate_nlink_ensemble`, fixed-step RK3,
each sample bitwise as alone). Workers get this spec (plain data) and build the arm
from the model name themselves, once per process. The rest (backends, files in
index order, resume, Ctrl-C safety, progress) is the one-link studies' machinery
(:func:`~flexjoint_drake.study.run.run_study`).

The closed loop is ``simulate --model``'s for the same options (gains, trajectories,
disturbance, start: :func:`flexjoint_drake.simulate_arm.nlink_config`); ``options``
overrides its n-link defaults (e.g. ``{"kd": "5", "stiffness": [20.0]}``).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import time
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from ..config import ConfigError
from ..nlink.ensemble import (NLINK_METRIC_NAMES, NLINK_PER_JOINT, build_nlink_ensemble,
                              simulate_nlink_ensemble)
from ..nlink.config import outside_box
from ..nlink.uncertainty import Uncertainty, derive_box, factor_names, sample_arms
from ..nlink.step import CASE_FIXED_STEPS
from .spec import STATUSES, sample_seed
from .worker import BatchResult, _on_grid, _peak_rss_mb, _reason

__all__ = ["ArmStudySpec", "CASE_FIXED_STEPS", "prepare"]


#: Per-joint metrics (``<name>_<joint>`` columns).
_PER_JOINT = NLINK_PER_JOINT

#: The simulate options a study may set (the rest are simulate's n-link defaults).
_OPTIONS = ("stiffness", "motor_inertia", "lam", "kd", "gamma_inv", "phi", "boundary_layer",
            "eps", "switching", "dead_zone", "kp", "kv", "disturbance_amplitude",
            "disturbance_frequency", "disturbance_offset", "trajectory", "amplitude",
            "frequency", "t_final", "log_period", "bandwidth", "no_projection", "f_bound",
            "f_margin", "start", "q1_offset", "base_link")


@dataclass(frozen=True)
class ArmStudySpec:
    """Everything that determines an n-link study's results (plain data; pickles).

    Parameters
    ----------
    samples : int
        Number of sampled true arms, >= 1.
    seed : int
        Study seed, >= 0.
    model : str
        ``two-link`` or a URDF/SDF path (the nominal arm).
    cases : tuple of int
        Cases run on the same arms (1, 2, 3).
    uncertainty : Uncertainty
        Relative half-widths per physical quantity.
    options : mapping
        simulate's n-link options over their defaults (names as in
        ``flexjoint-drake simulate --help``, dashes as underscores); ``t_final``
        defaults to 2 s here.
    fixed_step : float, optional
        The ensembles' RK3 step [s] for every case; None: derived per case from the case's
        closed loop, at most :data:`CASE_FIXED_STEPS` (:meth:`step_derivation`).
    envelope_period : float
        Spacing [s] of the grid on which max_j |e1_j| is kept for the envelope.
    box_uncertainty : Uncertainty, optional
        The controller's: its box is derived from these half-widths (None: from
        ``uncertainty``, so that every sampled arm lies in it). Narrower than
        ``uncertainty`` in some quantity is refused (the sampled arms could leave the
        controller's box: Assumption 1), unless ``allow_outside_box``.
    allow_outside_box : bool
        Study arms outside the controller's box anyway; ``samples.csv`` then has an
        ``outside_box`` column (1.0 where the sampled arm lies outside the case's box).
    """

    samples: int
    seed: int = 0
    model: str = "two-link"
    cases: tuple = (2,)
    uncertainty: Uncertainty = field(default_factory=lambda: Uncertainty(
        mass=(0.03,), inertia=(0.03,), J=(0.05,), K=(0.05,)))
    options: Mapping = field(default_factory=dict)
    fixed_step: float | None = None
    envelope_period: float = 0.05
    box_uncertainty: Uncertainty | None = None
    allow_outside_box: bool = False

    def __post_init__(self):
        for name, lo in (("samples", 1), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ConfigError(f"{name} must be an integer >= {lo}, got {v!r}")
            object.__setattr__(self, name, int(v))
        cases = (self.cases,) if isinstance(self.cases, (int, np.integer)) else tuple(self.cases)
        if not cases or any(c not in (1, 2, 3) for c in cases) or len(set(cases)) != len(cases):
            raise ConfigError(f"cases must be distinct values of 1, 2, 3, got {self.cases!r}")
        object.__setattr__(self, "cases", tuple(int(c) for c in sorted(cases)))
        if not isinstance(self.uncertainty, Uncertainty):
            raise ConfigError(f"uncertainty must be an Uncertainty, got {type(self.uncertainty).__name__}")
        if self.box_uncertainty is not None and not isinstance(self.box_uncertainty, Uncertainty):
            raise ConfigError(f"box_uncertainty must be an Uncertainty or None, got "
                              f"{type(self.box_uncertainty).__name__}")
        if not isinstance(self.allow_outside_box, bool):
            raise ConfigError(f"allow_outside_box must be True or False, got {self.allow_outside_box!r}")
        wider = self.wider_than_box()
        if wider and not self.allow_outside_box:
            raise ConfigError(
                f"uncertainty is wider than the controller's box_uncertainty in {'; '.join(wider)}: "
                f"sampled arms could leave the controller's box (Assumption 1); narrow "
                f"--uncertainty, widen --box-uncertainty, or pass --allow-outside-box to study "
                f"them (samples.csv then marks them: outside_box)")
        unknown = sorted(set(self.options) - set(_OPTIONS))
        if unknown:
            raise ConfigError(f"unknown option(s) {unknown} for an n-link study; valid: {list(_OPTIONS)}")
        options = {k: (list(v) if isinstance(v, (list, tuple)) else v)
                   for k, v in dict(self.options).items()}
        options.setdefault("t_final", 2.0)
        object.__setattr__(self, "options", options)
        if self.fixed_step is not None and not (self.fixed_step > 0.0 and math.isfinite(self.fixed_step)):
            raise ConfigError(f"fixed_step must be > 0 (or None: per case), got {self.fixed_step!r}")
        t_final, log_period = self.args(self.cases[0]).t_final, self.args(self.cases[0]).log_period
        if not (t_final > 0 and log_period > 0):
            raise ConfigError("t_final and log_period must be > 0")
        if not log_period <= self.envelope_period <= t_final:
            raise ConfigError(f"envelope_period ({self.envelope_period}) must lie between the "
                              f"log period ({log_period}) and t_final ({t_final})")

    def wider_than_box(self) -> list[str]:
        """The quantities whose sampled half-width exceeds the controller's
        (``box_uncertainty``), as "mass 0.05 > 0.03" (per link or joint where given so);
        empty without ``box_uncertainty``."""
        if self.box_uncertainty is None:
            return []
        out = []
        for name in ("mass", "com", "inertia", "J", "K"):
            sampled = np.asarray(getattr(self.uncertainty, name), float)
            box = np.asarray(getattr(self.box_uncertainty, name), float)
            try:
                sampled, box = np.broadcast_arrays(sampled, box)
            except ValueError:
                raise ConfigError(f"uncertainty {name} has {sampled.size} values and "
                                  f"box_uncertainty {name} {box.size}: give one, or as many "
                                  f"as the other") from None
            for i in np.flatnonzero(sampled > box):
                where = f"[{i}]" if sampled.size > 1 else ""
                out.append(f"{name}{where} {sampled[i]:g} > {box[i]:g}")
        return out

    # --- what the study machinery reads ---------------------------------------
    @property
    def controllers(self) -> tuple[str, ...]:
        """The runs of each sample, one per case: ``case1``, ``case2``, ``case3``."""
        return tuple(f"case{c}" for c in self.cases)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(factor_names(_nominal(self)))

    @property
    def metric_names(self) -> tuple[str, ...]:
        n = _nominal(self).n
        return NLINK_METRIC_NAMES + tuple(f"{m}_{j}" for m in _PER_JOINT for j in range(n))

    @property
    def columns(self) -> tuple[str, ...]:
        marked = ("outside_box",) if self.box_uncertainty is not None else ()
        return (("index", "controller", "seed", "status", "reason", "redraws") + marked
                + self.parameter_names + ("divergence_time",) + self.metric_names)

    @property
    def varied(self) -> tuple[str, ...]:
        """The sampled quantities that vary (non-zero half-width)."""
        u, arm = self.uncertainty, _nominal(self)
        names, out = self.parameter_names, []
        nb = len(arm.rigid.regressor_model.chain.body_names)
        w = {"m": u.per("mass", nb, "links"), "c": u.per("com", nb, "links"),
             "l": u.per("inertia", nb, "links"), "J": u.per("J", arm.n, "joints"),
             "K": u.per("K", arm.n, "joints")}
        for k, name in enumerate(names):
            group = name[0] if name[0] in "mclJK" else None
            index = k // 7 if group in "mcl" else int(name.rsplit("_", 1)[1])
            if group and w[group][index] > 0.0 and (group != "K" or self.cases != (1,)):
                out.append(name)
        return tuple(out)

    @property
    def grid(self) -> np.ndarray:
        t_final = self.args(self.cases[0]).t_final
        n = int(math.floor(t_final / self.envelope_period + 1e-9)) + 1
        # clipped: 6 x 0.05 is 0.30000000000000004, past a 0.3 s run's last log time
        return np.minimum(np.arange(n) * self.envelope_period, t_final)

    def sample_seed(self, index: int) -> int:
        return sample_seed(self.seed, index)

    def nominal_arm(self):
        """The nominal FlexibleArm (built once per process)."""
        return _nominal(self)

    def args(self, case: int) -> argparse.Namespace:
        """simulate's resolved n-link options for ``case``."""
        from ..simulate_options import DEFAULTS, N_LINK
        values = {**DEFAULTS[N_LINK], "base_link": None, **self.options, "model": self.model,
                  "case": case,
                  "fixed_step": None, "name": None}
        for k in ("stiffness", "motor_inertia", "gamma_inv"):
            if values.get(k) is not None and np.ndim(values[k]) == 0:
                values[k] = [values[k]]
        if values.get("gamma_inv") is not None:
            g = values["gamma_inv"]
            values["gamma_inv"] = g[0] if len(g) == 1 else list(g)
        return argparse.Namespace(**values)

    def step(self, case: int) -> float:
        """The fixed RK3 step [s] of ``case``'s ensembles: ``fixed_step`` if given, else the
        derived one (:meth:`step_derivation`)."""
        if self.fixed_step is not None:
            return self.fixed_step
        return self.step_derivation(case).step

    def step_derivation(self, case: int):
        """How ``case``'s default step is derived (a
        :class:`~flexjoint_drake.nlink.step.DerivedStep`): from the closed loop's fastest
        modes on the nominal arm and the fast corner of ``uncertainty``, at the start and
        on the reference, capped at :data:`CASE_FIXED_STEPS`. A deterministic function of
        the spec (not of the batch, the backend or the seed); derived once per spec object
        and kept in it, so the workers it is sent to do not derive it again. None when
        ``fixed_step`` is given."""
        if self.fixed_step is not None:
            return None
        if case not in self.cases:
            raise ConfigError(f"case {case!r} is not one of the study's cases {list(self.cases)}")
        derived = self.__dict__.setdefault("_derived_steps", {})   # frozen: its fields only
        if case not in derived:
            from ..nlink.step import derive_fixed_step
            config, _ = _configured(self, case)
            derived[case] = derive_fixed_step(config, self.uncertainty, cap=CASE_FIXED_STEPS[case])
        return derived[case]

    def controller_record(self, case: int) -> dict:
        """What the diagram builder chose for ``case``'s controller
        (:meth:`~flexjoint_drake.nlink.diagram.NLinkDiagram.controller_record`: the bound F,
        Case 3's boundary layer and D1_hat certificate), from a one-arm build of the study's
        config: a function of the spec, the same for every sample. Kept in the spec."""
        if case not in self.cases:
            raise ConfigError(f"case {case!r} is not one of the study's cases {list(self.cases)}")
        records = self.__dict__.setdefault("_controller_records", {})   # frozen: its fields only
        if case not in records:
            config, _ = _prepared(self, case)
            records[case] = build_nlink_ensemble(config, [config.nominal_arm]).controller_record()
        return records[case]

    def to_dict(self) -> dict:
        return {"kind": "n-link", "samples": self.samples, "seed": self.seed, "model": self.model,
                "cases": list(self.cases), "uncertainty": self.uncertainty.to_dict(),
                "options": dict(self.options), "fixed_step": self.fixed_step,
                "fixed_steps": {f"case{c}": self.step(c) for c in self.cases},
                "envelope_period": self.envelope_period,
                "box_uncertainty": (None if self.box_uncertainty is None
                                    else self.box_uncertainty.to_dict()),
                "allow_outside_box": self.allow_outside_box}

    @classmethod
    def from_dict(cls, d: Mapping) -> "ArmStudySpec":
        d = dict(d)
        d.pop("kind", None)
        for k in ("fixed_steps", "fixed_step_source", "fixed_step_derivation", "boxes",
                  "controllers_built", "t_final"):
            d.pop(k, None)
        d["uncertainty"] = Uncertainty(**d["uncertainty"])
        if d.get("box_uncertainty") is not None:
            d["box_uncertainty"] = Uncertainty(**d["box_uncertainty"])
        d["cases"] = tuple(d["cases"])
        return cls(**d)

    def describe(self) -> dict:
        """The ``study`` entry of ``summary.json``: the resolved specification, how the
        fixed steps were chosen (``fixed_step_source``: ``"given"`` or ``"derived"``;
        ``fixed_step_derivation``: per case :meth:`DerivedStep.to_dict
        <flexjoint_drake.nlink.step.DerivedStep.to_dict>`, None when given), the boxes and
        what the builder chose per case (``controllers_built``: :meth:`controller_record`)."""
        given = self.fixed_step is not None
        return {**self.to_dict(), "t_final": self.args(self.cases[0]).t_final,
                "fixed_step_source": "given" if given else "derived",
                "fixed_step_derivation": None if given else {
                    f"case{c}": self.step_derivation(c).to_dict() for c in self.cases},
                "boxes": {f"case{c}": _prepared(self, c)[1] for c in self.cases},
                "controllers_built": {f"case{c}": self.controller_record(c) for c in self.cases}}

    def plot_study(self, out, per, envelopes, summary) -> list[str]:
        from .arm_plots import plot_arm_study
        return plot_arm_study(self, out, per, envelopes, summary)

    # --- batches ----------------------------------------------------------------
    def run_batch(self, start: int, stop: int) -> BatchResult:
        return run_arm_batch(self, start, stop)

    def failed_batch(self, start: int, stop: int, reason: str) -> BatchResult:
        seeds = [self.sample_seed(i) for i in range(start, stop)]
        nan = [math.nan] * (int(self.box_uncertainty is not None) + len(self.parameter_names))
        outcomes = {c: [_error(self, reason) for _ in seeds] for c in self.controllers}
        return _assemble(self, start, stop, seeds, {c: [(nan, 0)] * len(seeds) for c in self.controllers},
                         outcomes, 0.0)


# --- per-process caches (plain data in, Drake objects built here) ------------------
_NOMINAL: dict = {}
_CONFIGURED: dict = {}
_PREPARED: dict = {}
_SYSTEMS: dict = {}


def _nominal(spec: ArmStudySpec):
    key = (spec.model, repr(sorted(spec.options.items())))
    if key not in _NOMINAL:
        from ..simulate_arm import nominal_arm
        _NOMINAL[key] = nominal_arm(spec.args(spec.cases[0]), quiet=True)
    return _NOMINAL[key]


def _configured(spec: ArmStudySpec, case: int):
    """(NLinkConfig without a fixed step, box record) of ``case``: the nominal arm, the
    derived box, the gains (what the step is derived from)."""
    key = (spec.model, repr(sorted(spec.options.items())), spec.uncertainty, spec.box_uncertainty,
           case)
    if key not in _CONFIGURED:
        from ..simulate_arm import nlink_config
        nominal = _nominal(spec)
        box, record = derive_box(nominal, spec.box_uncertainty or spec.uncertainty, case)
        config = nlink_config(spec.args(case), arms=(nominal, nominal, box))
        _CONFIGURED[key] = (config.replace(simulation=config.simulation.replace(fixed_step=None)),
                            record)
    return _CONFIGURED[key]


def _prepared(spec: ArmStudySpec, case: int):
    """(NLinkConfig, box record) of ``case``: :func:`_configured`'s, at the study's step."""
    step = spec.step(case)
    key = (spec.model, repr(sorted(spec.options.items())), spec.uncertainty, spec.box_uncertainty,
           case, step)
    if key not in _PREPARED:
        config, record = _configured(spec, case)
        _PREPARED[key] = (config.replace(simulation=config.simulation.replace(fixed_step=step)),
                          record)
    return _PREPARED[key]


def prepare(spec: ArmStudySpec) -> dict:
    """Build every case's closed loop once (the nominal arm, the derived box, the compiled
    laws: the compile cache then serves the workers) and check it: a box that the case
    cannot use (e.g. Case 3's D1_hat singular inside it) raises ConfigError here, before any
    sample runs. Returns {case: seconds}."""
    times = {}
    for c in spec.cases:
        t0 = time.perf_counter()
        config, _ = _prepared(spec, c)
        one = sample_arms(config.nominal_arm, spec.uncertainty, c, [spec.sample_seed(0)])[0]
        opts = config.simulation
        system = build_nlink_ensemble(config, one)
        # the builder's choices, kept in the spec (controller_record does not build again)
        spec.__dict__.setdefault("_controller_records", {})[c] = system.controller_record()
        simulate_nlink_ensemble(config.replace(simulation=opts.replace(t_final=opts.log_period)), one,
                                system=system)
        times[f"case{c}"] = time.perf_counter() - t0
    return times


@dataclass
class _Outcome:
    status: str
    reason: str
    divergence_time: float
    metrics: dict
    e1: np.ndarray


def _error(spec, reason) -> _Outcome:
    return _Outcome("error", reason, math.nan, {m: math.nan for m in spec.metric_names},
                    np.full(len(spec.grid), np.nan, np.float32))


def _case_outcomes(spec, case, arms_list) -> list[_Outcome]:
    """Simulate the arms (a list of one-arm ArmParameters) as one ensemble; if it raises,
    each alone."""
    from ..nlink.diagram import ArmParameters
    config, _ = _prepared(spec, case)
    arms = ArmParameters(np.concatenate([a.theta_r for a in arms_list]),
                         np.concatenate([a.J for a in arms_list]),
                         np.concatenate([a.K for a in arms_list]))
    try:
        key = (id(config), arms.batch_size)
        if key not in _SYSTEMS:
            _SYSTEMS[key] = build_nlink_ensemble(config, arms)
        res = simulate_nlink_ensemble(config, arms, system=_SYSTEMS[key])
    except Exception as exc:  # noqa: BLE001 - recorded, the study goes on
        if len(arms_list) == 1:
            return [_error(spec, _reason(exc))]
        return [o for a in arms_list for o in _case_outcomes(spec, case, [a])]
    grid, out = spec.grid, []
    n = res.e1.shape[2]
    for i in range(arms.batch_size):
        div = bool(res.diverged[i])
        m = {k: float(res.metrics[k][i]) for k in NLINK_METRIC_NAMES}
        for k in _PER_JOINT:
            m.update({f"{k}_{j}": float(res.metrics[f"{k}_per_joint"][i, j]) for j in range(n)})
        worst = np.max(np.abs(res.e1[i]), axis=1)          # max_j |e1_j| (NaN after divergence)
        out.append(_Outcome("diverged" if div else "ok", (res.divergence_reason[i] or "") if div else "",
                            float(res.divergence_time[i]), m, _on_grid(res.t, worst, grid)))
    return out


def run_arm_batch(spec: ArmStudySpec, start: int, stop: int) -> BatchResult:
    """Samples ``start`` .. ``stop - 1`` of ``spec``, every case (never raises for a sample)."""
    t0 = time.perf_counter()
    seeds = [spec.sample_seed(i) for i in range(start, stop)]
    draws, outcomes = {}, {}
    for case, label in zip(spec.cases, spec.controllers):
        config, _ = _prepared(spec, case)
        got, valid, arms = [None] * len(seeds), [], []
        draws[label] = []
        for k, seed in enumerate(seeds):
            try:
                a, factors, redraws = sample_arms(config.nominal_arm, spec.uncertainty, case, [seed])
                if spec.box_uncertainty is not None:   # the outside_box column
                    outside = outside_box(config.box, a.theta_r[0], a.J[0], a.K[0], case)
                    factors = [[1.0 if outside else 0.0] + list(factors[0])]
                draws[label].append((factors[0], int(redraws[0])))
                valid.append(k)
                arms.append(a)
            except ConfigError as exc:
                marked = int(spec.box_uncertainty is not None)
                draws[label].append(([math.nan] * (marked + len(spec.parameter_names)), 0))
                got[k] = _error(spec, f"invalid sampled arm: {exc}")
        if valid:
            for k, o in zip(valid, _case_outcomes(spec, case, arms)):
                got[k] = o
        outcomes[label] = got
    res = _assemble(spec, start, stop, seeds, draws, outcomes, time.perf_counter() - t0)
    res.peak_rss_mb = _peak_rss_mb()
    return res


def _assemble(spec, start, stop, seeds, draws, outcomes, wall) -> BatchResult:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    f = lambda x: repr(float(x))   # noqa: E731
    for k, seed in enumerate(seeds):
        for c in spec.controllers:
            o, (factors, redraws) = outcomes[c][k], draws[c][k]
            w.writerow([start + k, c, seed, o.status, o.reason, redraws] + [f(x) for x in factors]
                       + [f(o.divergence_time)] + [f(o.metrics[m]) for m in spec.metric_names])
    counts = {c: {s: sum(o.status == s for o in outcomes[c]) for s in STATUSES}
              for c in spec.controllers}
    e1 = {c: np.stack([o.e1 for o in outcomes[c]], axis=1) for c in spec.controllers}
    return BatchResult(start, stop, buf.getvalue(), e1, counts, wall)
