"""The study specification (:class:`StudySpec`) and the per-sample seeds.

Seeds. Sample ``i`` has its own seed, ``SeedSequence(entropy=seed,
spawn_key=(i,))`` reduced to one 64-bit integer (:func:`sample_seed`,
written to the CSV); parameter ``j`` of that sample is drawn from
``default_rng([sample_seed, j])``. A sample's parameters therefore depend on
(study seed, index) only: not on the batch size, the backend, the order in
which batches finish, nor the distributions of the other parameters.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from .._math import sample_seed
from ..config import INTEGRATORS, NAMES, ConfigError, KwanYeungConfig, _positive
from ..ensemble import ENSEMBLE_FIXED_STEP
from ..spong import SpongGains
from .distributions import Fixed, TruncatedNormal, Uniform, _distribution_from_dict

__all__ = ["StudySpec", "sample_seed", "CONTROLLERS", "STATUSES"]

CONTROLLERS = ("kwan_yeung", "spong")
STATUSES = ("ok", "diverged", "error")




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
        t_final = self.base.simulation.t_final
        n = int(math.floor(t_final / self.envelope_period + 1e-9)) + 1
        # clipped: 6 x 0.05 is 0.30000000000000004, past a 0.3 s run's last log time
        return np.minimum(np.arange(n) * self.envelope_period, t_final)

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
