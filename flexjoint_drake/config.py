"""Configuration of a run: plant, parameter box, gains, initial state, disturbance.

Every object here is a frozen dataclass of plain numbers, validated when it is
made: a bad value raises :class:`ConfigError` (a ``ValueError``) that names the
parameter and the rule it broke. Plain numbers pickle, so worker processes can
be handed a configuration and build their own diagrams from it.

The defaults are the paper's Section 3 example (Kwan & Yeung 1993, Case 2):

=====================  ===========================  =========================
symbol (paper)         here                         default
=====================  ===========================  =========================
I0, J0, (MgL)0, k0     ``NOMINAL``                  1, 1, 10, 5
dI, dJ, dMgL, dk       ``DELTA``                    0.1, 0.1, 5, 2.5
true plant             ``TRUE_PLANT``               nominal + delta (k = 7.5)
k_D, lambda            ``Gains.k_D, Gains.lam``     10, 1
g1, g2 (Gamma^-1)      ``Gains.gamma_inv``          1, 80
phi, delta             ``Gains.phi, Gains.delta``   25, 0.1 rad/s
reaching margin        ``Gains.eps``                10 ("+ 10" in k_s)
d                      ``DisturbanceConfig``        0.5 sin(t) Nm
q1d                    ``TrajectoryConfig``         1 - exp(-t)
=====================  ===========================  =========================
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import numpy as np

__all__ = [
    "ConfigError",
    "PlantParameters",
    "ParameterBox",
    "Gains",
    "InitialState",
    "DisturbanceConfig",
    "TrajectoryConfig",
    "SimulationOptions",
    "SIGN_FIXED_STEP",
    "fixed_step_of",
    "chatter_step_of",
    "DivergenceBounds",
    "ClosedLoopConfig",
    "KwanYeungConfig",
    "NOMINAL",
    "DELTA",
    "TRUE_PLANT",
    "PAPER_BOX",
]


class ConfigError(ValueError):
    """A configuration value broke a rule; the message names it and the rule."""


#: The rules a number may have to keep: name -> (test of a finite value, the words of the rule).
RULES = {"finite": (lambda x: True, "finite"),
         "positive": (lambda x: x > 0.0, "finite and > 0"),
         "nonnegative": (lambda x: x >= 0.0, "finite and >= 0"),
         "at_least_one": (lambda x: x >= 1.0, "finite and >= 1")}


def _rule(rule: str):
    try:
        return RULES[rule]
    except KeyError:
        raise ValueError(f"rule must be one of {tuple(RULES)}, got {rule!r}") from None


def check_real(name: str, value: Any, rule: str = "finite", *, error: type = ConfigError,
               whole_rule: bool = False) -> float:
    """``value`` as a float that keeps ``rule`` (:data:`RULES`), or ``error`` naming ``name``.

    The message names the part of the rule broken ("must be finite" for a NaN or an
    infinity, "must be > 0" for -1); ``whole_rule``: the whole rule ("must be finite
    and > 0") either way.
    """
    keeps, words = _rule(rule)
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise error(f"{name} must be a real number, got {value!r}") from None
    finite = math.isfinite(x)
    if not (finite and keeps(x)):
        part = words if whole_rule else ("finite" if not finite else words.removeprefix("finite and "))
        raise error(f"{name} must be {part}, got {x}")
    return x


def check_values(name: str, value: Any, n: int | None = None, rule: str = "finite", *,
                 scalar: bool = True, error: type = ConfigError,
                 each: str = "joint") -> np.ndarray:
    """``value`` as a float array of ``n`` entries (one per ``each``: joint by default) that
    all keep ``rule``.

    ``scalar``: a scalar stands for all n entries (repeated); ``n=None``: any 1-d length.
    A wrong shape, a value that is not a number, a NaN or a broken rule raises ``error``
    naming ``name`` and the whole rule.
    """
    keeps, words = _rule(rule)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{name} must be real numbers, got {value!r}") from None
    if n is None:
        if arr.ndim != 1:
            raise error(f"{name} must be a 1-d sequence of numbers, got shape {arr.shape}")
    else:
        if scalar and arr.ndim == 0:
            arr = np.full(n, float(arr))
        if arr.shape != (n,):
            raise error(f"{name} must {'be a scalar or ' if scalar else ''}have {n} entries "
                        f"(one per {each}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or not all(keeps(x) for x in arr):
        raise error(f"{name} must be {words}, got {arr.tolist()}")
    return arr


def check_entries(name: str, value: Any, count: int, rule: str = "finite", *,
                  labels=None, why: str = "") -> tuple[float, ...]:
    """``value`` as a tuple of ``count`` floats that keep ``rule``, each checked by
    :func:`check_real` under its label (``labels[i]``, default ``name[i]``); a wrong
    count names ``name`` and ``why`` (what the entries are)."""
    entries = tuple(value)
    if len(entries) != count:
        raise ConfigError(f"{name} must have {count} entries{why}, got {len(entries)}")
    labels = labels or [f"{name}[{i}]" for i in range(count)]
    return tuple(check_real(label, x, rule) for label, x in zip(labels, entries))


#: The names of the one-link adaptation gains gamma_inv = (g1, g2) in error messages.
ADAPTATION_GAIN_LABELS = ("adaptation gain g1", "adaptation gain g2")


def _finite(name: str, value: Any) -> float:
    return check_real(name, value, "finite")


def _positive(name: str, value: Any) -> float:
    return check_real(name, value, "positive")


def _nonnegative(name: str, value: Any) -> float:
    return check_real(name, value, "nonnegative")


def _replace(obj, changes: Mapping[str, Any]):
    names = {f.name for f in dataclasses.fields(obj)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise ConfigError(
            f"{type(obj).__name__} has no option {', '.join(map(repr, unknown))}; "
            f"valid options: {', '.join(sorted(names))}")
    return dataclasses.replace(obj, **changes)


class _Replaceable:
    def replace(self, **changes):
        """A copy with ``changes`` applied (validated; unknown names raise)."""
        return _replace(self, changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class PlantParameters(_Replaceable):
    """Physical parameters of the one-link flexible joint (3.1).

    Parameters
    ----------
    I : float
        Link inertia about the joint [kg m^2], > 0.
    J : float
        Motor (rotor) inertia [kg m^2], > 0.
    MgL : float
        Gravity moment coefficient M g L [N m], >= 0 (0: horizontal arm).
    k : float
        Joint stiffness [N m/rad], > 0.
    """

    I: float = 1.0
    J: float = 1.0
    MgL: float = 10.0
    k: float = 5.0

    def __post_init__(self):
        object.__setattr__(self, "I", _positive("I (link inertia)", self.I))
        object.__setattr__(self, "J", _positive("J (motor inertia)", self.J))
        object.__setattr__(self, "MgL", _nonnegative("MgL (gravity moment)", self.MgL))
        object.__setattr__(self, "k", _positive("k (joint stiffness)", self.k))

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.I, self.J, self.MgL, self.k)

    @property
    def theta(self) -> tuple[float, float]:
        """The paper's parameter vector theta = [I/k, MgL/k] (Section 3)."""
        return (self.I / self.k, self.MgL / self.k)


NAMES = ("I", "J", "MgL", "k")


@dataclass(frozen=True)
class ParameterBox(_Replaceable):
    """Known bounds on the uncertain parameters (Assumption 1).

    ``lower <= nominal <= upper`` must hold for every parameter. The controller
    uses only ``nominal`` (its model) and the bounds (its switching gain).
    """

    nominal: PlantParameters = field(default_factory=PlantParameters)
    lower: PlantParameters = field(
        default_factory=lambda: PlantParameters(I=0.9, J=0.9, MgL=5.0, k=2.5))
    upper: PlantParameters = field(
        default_factory=lambda: PlantParameters(I=1.1, J=1.1, MgL=15.0, k=7.5))

    def __post_init__(self):
        for name in NAMES:
            lo, nom, hi = (getattr(p, name) for p in (self.lower, self.nominal, self.upper))
            if not lo <= nom <= hi:
                raise ConfigError(
                    f"parameter box for {name}: bounds [{lo}, {hi}] do not contain "
                    f"the nominal value {nom}")

    @classmethod
    def symmetric(cls, nominal: PlantParameters, delta: PlantParameters | Mapping[str, float]):
        """The paper's form: nominal +/- delta (each delta >= 0)."""
        if isinstance(delta, PlantParameters):
            delta = {n: getattr(delta, n) for n in NAMES}
        unknown = sorted(set(delta) - set(NAMES))
        if unknown:
            raise ConfigError(f"unknown parameter(s) in delta: {unknown}; valid: {list(NAMES)}")
        d = {n: _nonnegative(f"delta {n}", delta.get(n, 0.0)) for n in NAMES}
        lo = {n: getattr(nominal, n) - d[n] for n in NAMES}
        for n in ("I", "J", "k"):
            if lo[n] <= 0.0:
                raise ConfigError(
                    f"delta {n} = {d[n]} makes the lower bound of {n} non-positive "
                    f"({lo[n]}); {n} must stay > 0 over the box")
        if lo["MgL"] < 0.0:
            raise ConfigError(f"delta MgL = {d['MgL']} makes the lower bound of MgL negative")
        hi = {n: getattr(nominal, n) + d[n] for n in NAMES}
        return cls(nominal=nominal, lower=PlantParameters(**lo), upper=PlantParameters(**hi))

    def contains(self, p: PlantParameters, rtol: float = 1e-12) -> list[str]:
        """Names of the parameters of ``p`` outside the box (empty if inside)."""
        out = []
        for n in NAMES:
            lo, hi, x = getattr(self.lower, n), getattr(self.upper, n), getattr(p, n)
            tol = rtol * max(abs(lo), abs(hi), 1.0)
            if x < lo - tol or x > hi + tol:
                out.append(f"{n}={x} not in [{lo}, {hi}]")
        return out

    def corners(self) -> list[PlantParameters]:
        """The 16 vertices of the box."""
        import itertools
        pts = []
        for pick in itertools.product((0, 1), repeat=len(NAMES)):
            pts.append(PlantParameters(**{
                n: getattr(self.upper if s else self.lower, n) for n, s in zip(NAMES, pick)}))
        return pts


NOMINAL = PlantParameters(I=1.0, J=1.0, MgL=10.0, k=5.0)
DELTA = {"I": 0.1, "J": 0.1, "MgL": 5.0, "k": 2.5}
PAPER_BOX = ParameterBox.symmetric(NOMINAL, DELTA)
#: The paper states only k = 7.5 = k0 + dk; the natural reading is the corner
#: nominal + delta for every parameter.
TRUE_PLANT = PlantParameters(I=1.1, J=1.1, MgL=15.0, k=7.5)

SWITCHING = ("sat", "sign")


@dataclass(frozen=True)
class Gains(_Replaceable):
    """Design gains of the Kwan-Yeung controller (Section 3 values).

    Parameters
    ----------
    lam : float
        lambda in v = q1d' - lambda e1 [1/s], > 0.
    k_D : float
        k_D in zd = ... - k_D r [rad s] (Case 2 divides by k), > 0.
    gamma_inv : tuple of float
        Adaptation gains Gamma^-1 = diag(g1, g2) of (2.14b), each > 0.
    phi : float
        Sliding-surface slope in sigma = eta' + phi eta [1/s], > 0.
    delta : float
        Boundary-layer width of sat(sigma/delta) [rad/s], > 0.
    eps : float
        Reaching rate: sigma sigma' <= -eps |sigma| outside the layer [rad/s^2], > 0.
    switching : {"sat", "sign"}
        Boundary-layer saturation (the paper's simulation) or the ideal signum.
    dead_zone : float
        Radius of the Remark 2 dead zone on ||[e1, e1']|| (0 = off) [rad, rad/s].
    """

    lam: float = 1.0
    k_D: float = 10.0
    gamma_inv: tuple[float, ...] = (1.0, 80.0)
    phi: float = 25.0
    delta: float = 0.1
    eps: float = 10.0
    switching: str = "sat"
    dead_zone: float = 0.0

    def __post_init__(self):
        for name, label in (("lam", "lambda"), ("k_D", "k_D"), ("phi", "phi"),
                            ("delta", "delta (boundary layer)"), ("eps", "eps (reaching margin)")):
            object.__setattr__(self, name, _positive(f"gain {label}", getattr(self, name)))
        object.__setattr__(self, "gamma_inv", check_entries(
            "gamma_inv", self.gamma_inv, 2, "positive", labels=ADAPTATION_GAIN_LABELS,
            why=" (g1, g2) for theta = [I/k, MgL/k]"))
        if self.switching not in SWITCHING:
            raise ConfigError(f"switching must be one of {SWITCHING}, got {self.switching!r}")
        object.__setattr__(self, "dead_zone", _nonnegative("dead_zone", self.dead_zone))


@dataclass(frozen=True)
class InitialState(_Replaceable):
    """Initial plant state [rad, rad/s] and estimates theta_hat(0).

    ``theta_hat=None`` starts the estimates at the nominal theta0 = [I0/k0, MgL0/k0].
    ``on_surface=True`` overrides q2 and q2' so that eta(0) = eta'(0) = 0
    (sigma(0) = 0: ideal sliding from t = 0). Note that q2 = q1 + zd and
    q2' = q1' + zd': with the paper's q1d'(0) = 1 and q1'(0) = 0, r(0) = -1 and
    zd'(0) ~ -k_D q1''(0) is large (q2'(0) ~ -700 rad/s, u(0) ~ 3e4 N m for a few
    ms); start the link on the trajectory (``q1dot=1``) for a gentle start.
    """

    q1: float = 0.0
    q1dot: float = 0.0
    q2: float = 0.0
    q2dot: float = 0.0
    theta_hat: tuple[float, float] | None = None
    on_surface: bool = False

    def __post_init__(self):
        for name in ("q1", "q1dot", "q2", "q2dot"):
            object.__setattr__(self, name, _finite(f"initial {name}", getattr(self, name)))
        if self.theta_hat is not None:
            object.__setattr__(self, "theta_hat", check_entries("initial theta_hat", self.theta_hat, 2))


@dataclass(frozen=True)
class DisturbanceConfig(_Replaceable):
    """d(t) = offset + amplitude sin(frequency t + phase) [N m]; bound |offset| + |amplitude|."""

    amplitude: float = 0.5
    frequency: float = 1.0
    phase: float = 0.0
    offset: float = 0.0

    def __post_init__(self):
        for name in ("amplitude", "frequency", "phase", "offset"):
            object.__setattr__(self, name, _finite(f"disturbance {name}", getattr(self, name)))

    @property
    def bound(self) -> float:
        return abs(self.offset) + abs(self.amplitude)


TRAJECTORY_KINDS = ("exponential", "sinusoid", "waypoints")


@dataclass(frozen=True)
class TrajectoryConfig(_Replaceable):
    """Desired link trajectory q1d(t) (Assumption 2: four bounded derivatives).

    kind="exponential": q1d = final (1 - exp(-rate t)) (the paper's, final=rate=1).
    kind="sinusoid":    q1d = offset + amplitude sin(frequency t).
    kind="waypoints":   rest-to-rest C^4 (9th-order smoothstep) segments through
                        ``waypoints`` at ``times``; held after the last time.
    """

    kind: str = "exponential"
    final: float = 1.0
    rate: float = 1.0
    amplitude: float = 0.5
    frequency: float = 1.0
    offset: float = 0.0
    times: tuple[float, ...] = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0)
    waypoints: tuple[float, ...] = (0.0, 1.0, 0.5, -0.5, 0.0, 0.0)

    def __post_init__(self):
        if self.kind not in TRAJECTORY_KINDS:
            raise ConfigError(f"trajectory kind must be one of {TRAJECTORY_KINDS}, got {self.kind!r}")
        for name in ("final", "amplitude", "frequency", "offset"):
            object.__setattr__(self, name, _finite(f"trajectory {name}", getattr(self, name)))
        object.__setattr__(self, "rate", _positive("trajectory rate", self.rate))
        times = tuple(_finite("trajectory times", t) for t in self.times)
        pts = tuple(_finite("trajectory waypoints", w) for w in self.waypoints)
        if self.kind == "waypoints":
            if len(times) != len(pts):
                raise ConfigError(
                    f"trajectory times and waypoints must have equal length, got {len(times)} and {len(pts)}")
            if len(times) < 2 or any(b <= a for a, b in zip(times, times[1:])):
                raise ConfigError("trajectory times must be at least 2 strictly increasing values")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "waypoints", pts)


INTEGRATORS = ("runge_kutta2", "runge_kutta3", "runge_kutta5", "bogacki_shampine3",
               "explicit_euler", "radau3", "implicit_euler")


@dataclass(frozen=True)
class DivergenceBounds(_Replaceable):
    """A run ends as ``diverged`` when a signal leaves its bound or turns non-finite."""

    angle: float = 1e4      # |q1|, |q2| [rad]
    velocity: float = 1e6   # |q1'|, |q2'| [rad/s]
    torque: float = 1e9     # |u| [N m]
    theta_hat: float = 1e8  # |theta_hat|

    def __post_init__(self):
        for name in ("angle", "velocity", "torque", "theta_hat"):
            object.__setattr__(self, name, _positive(f"divergence bound {name}", getattr(self, name)))


@dataclass(frozen=True)
class SimulationOptions(_Replaceable):
    """How the diagram is integrated and logged.

    With ``fixed_step`` set, the integrator takes steps of that size without
    error control (used for the ideal ``sign`` switching, whose discontinuity
    an error-controlled integrator would resolve by ever smaller steps).
    """

    t_final: float = 10.0
    log_period: float = 0.01
    integrator: str = "runge_kutta3"
    accuracy: float = 1e-6
    max_step: float = 0.01
    fixed_step: float | None = None
    divergence: DivergenceBounds = field(default_factory=DivergenceBounds)

    def __post_init__(self):
        object.__setattr__(self, "t_final", _positive("t_final", self.t_final))
        object.__setattr__(self, "log_period", _positive("log_period", self.log_period))
        object.__setattr__(self, "accuracy", _positive("accuracy", self.accuracy))
        object.__setattr__(self, "max_step", _positive("max_step", self.max_step))
        if self.fixed_step is not None:
            object.__setattr__(self, "fixed_step", _positive("fixed_step", self.fixed_step))
        if self.integrator not in INTEGRATORS:
            raise ConfigError(f"integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        if self.log_period > self.t_final:
            raise ConfigError(f"log_period ({self.log_period}) must not exceed t_final ({self.t_final})")


@dataclass(frozen=True)
class ClosedLoopConfig(_Replaceable):
    """What every closed-loop run needs; subclasses fix the controller and its gains type.

    ``allow_outside_box=True`` lets the true plant leave the parameter box (the
    controller's robustness bounds then no longer cover it).
    """

    plant: PlantParameters = TRUE_PLANT
    box: ParameterBox = PAPER_BOX
    gains: Any = None
    initial: InitialState = field(default_factory=InitialState)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    simulation: SimulationOptions = field(default_factory=SimulationOptions)
    allow_outside_box: bool = False

    controller: ClassVar[str] = ""
    gains_type: ClassVar[type] = object

    def __post_init__(self):
        for name, typ in (("plant", PlantParameters), ("box", ParameterBox),
                          ("gains", self.gains_type), ("initial", InitialState),
                          ("disturbance", DisturbanceConfig), ("trajectory", TrajectoryConfig),
                          ("simulation", SimulationOptions)):
            if not isinstance(getattr(self, name), typ):
                raise ConfigError(f"{name} must be a {typ.__name__}, got {type(getattr(self, name)).__name__}")
        outside = self.box.contains(self.plant)
        if outside and not self.allow_outside_box:
            raise ConfigError(
                "true plant lies outside the parameter box (" + "; ".join(outside) +
                "); move the box with box=... (CLI: --box-k0 K0, the stiffness box K0 +/- K0/2, "
                "e.g. --box-k0 100 for k = 100) or pass allow_outside_box=True (CLI: "
                "--allow-outside-box) to simulate it anyway")


@dataclass(frozen=True)
class KwanYeungConfig(ClosedLoopConfig):
    """Everything one Kwan-Yeung run needs; the defaults are the paper's example.

    ``allow_outside_box=True`` lets the true plant leave the parameter box (the
    switching gain then no longer guarantees the reaching condition).
    """

    gains: Gains = field(default_factory=Gains)

    controller: ClassVar[str] = "kwan_yeung"
    gains_type: ClassVar[type] = Gains

    @property
    def theta_hat0(self) -> tuple[float, float]:
        """Initial estimates: the given ones, or the nominal theta0."""
        return self.initial.theta_hat if self.initial.theta_hat is not None else self.box.nominal.theta


#: Fixed step [s] used for the ideal ``sign`` switching when none is given.
#: The discontinuity of sgn(sigma) is not located by events (on the surface it
#: would switch at every step, Zeno-like); with a fixed step the state chatters
#: in a band |sigma| = O(k_s h) about sigma = 0, a discretisation of the
#: Filippov sliding motion that converges to it as h -> 0.
SIGN_FIXED_STEP = 2e-4


def fixed_step_of(options: SimulationOptions, switching: str = "sat") -> float | None:
    """The fixed step [s] a run takes: ``options.fixed_step``, else :data:`SIGN_FIXED_STEP`
    for ``sign`` switching, else None (error control)."""
    if options.fixed_step is None and switching == "sign":
        return SIGN_FIXED_STEP
    return options.fixed_step


def chatter_step_of(options: SimulationOptions, switching: str = "sat",
                    log_period: float | None = None) -> float | None:
    """The step [s] at which a ``sign`` run also records its sliding port (sigma, u) for
    their min/max band per log interval (:func:`~flexjoint_drake.results.chatter_band`):
    its fixed step, when the log period (``log_period``, default ``options.log_period``) is
    longer. Such a run's torque and sigma
    switch at every step; samples every log period are aliased draws of that chattering
    (often phase-locked to one side), not its range. None otherwise (``sat`` runs, or
    logged at every step)."""
    h = fixed_step_of(options, switching)
    if switching != "sign" or h is None:
        return None
    period = options.log_period if log_period is None else log_period
    return h if period > h * (1.0 + 1e-9) else None  # 1e-9: round-off of equal floats
