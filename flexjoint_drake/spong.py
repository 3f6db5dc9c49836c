"""Spong's (1989) adaptive controller for flexible joints, the comparison of the paper's Fig. 2.

M.W. Spong, *Adaptive control of flexible joint manipulators*, Systems & Control
Letters 13 (1989) 15-21: a composite (singular-perturbation) design. The slow
part is the Slotine-Li adaptive law for the *rigid* model the flexible arm
tends to as k -> infinity; the fast part damps the elastic mode.

Rigid model (k -> infinity, q2 = q1), one link::

    (I + J) q1'' + MgL sin q1 = u                        theta_s = [I + J, MgL]

Slotine-Li on it, with the same e1, v, r, a as Kwan-Yeung (estimator.py)::

    e1 = q1 - q1d,  v = q1d' - lambda e1,  r = q1' - v,  a = v'
    u_s = Y_s theta_s_hat - K_D r,     Y_s = [a, sin q1]
    theta_s_hat' = -Gamma^-1 Y_s^T r   (th1' = -g1 a r,  th2' = -g2 sin(q1) r)
    u_f = Kv (q1' - q2')               fast damping of the deflection q2 - q1
    u   = u_s + u_f

Y_s is the Kwan-Yeung regressor Y = [a, sin q1] itself and the adaptation law
has the same form, so the Spong diagram reuses :class:`AdaptiveEstimator`
(its ``theta_hat`` is here [(I+J)^, MgL^]); only the torque law differs
(:func:`spong_control`, :class:`SpongController`). For the rigid model,
V_s = 1/2 (I+J) r^2 + lambda K_D e1^2 + 1/2 thetã^T Gamma thetã has
V_s' = -K_D e1'^2 - K_D lambda^2 e1^2 (the same form as (2.9b)). Along the
flexible plant exactly

    V_s' = -K_D e1'^2 - K_D lambda^2 e1^2 + r ((I + J) q1'' + MgL sin q1 - u_s),

the last term being the rigid model's torque error, which the rigid design
does not control (u_f only damps it): :func:`spong_lyapunov` computes V_s and
this V_s' from the logged signals.

Gains (:class:`SpongGains`) and where each comes from
-----------------------------------------------------

* ``lam`` = 1, ``gamma_inv`` = (g1, g2) = (1, 80), trajectory q1d = 1 - exp(-t),
  disturbance 0.5 sin t: the Kwan-Yeung run's values (Section 3), unchanged.
  (Spong's theta_s is k times Kwan-Yeung's theta, so the *torque-equivalent*
  adaptation gains would be k0 g = (5, 400); we keep the printed numbers.)
* ``K_D`` = 50 N m s/rad = k0 k_D. Kwan-Yeung's k_D = 10 multiplies r in
  zd = theta^T Y - k_D r, a *deflection*; the spring turns a deflection into a
  link torque k zd, so at the torque level the Kwan-Yeung loop applies
  k k_D r, ~ k0 k_D = 50 with the stiffness the designer knows (k0 = 5).
  Taking K_D = 10 literally (torque units) is the other reading.
* ``Kv``: by default (``Kv=None``) the fast subsystem is critically damped
  at the nominal stiffness: with the slow variables frozen the deflection
  w = q2 - q1 obeys w'' + (Kv/J) w' + k (1/I + 1/J) w = ..., so

      Kv = 2 zeta_f J0 omega_f0,   omega_f0 = sqrt(k0 (1/I0 + 1/J0)),   zeta_f = 1

  (:meth:`SpongConfig.fast_damping`). This is Spong's singular-perturbation
  scaling u_f = K eps z' (eps = 1/sqrt(k), z = k w): a fixed damping of the
  fast time scale is a torque gain growing like sqrt(k0). Paper's box
  (k0 = 5): Kv = 6.32 N m s/rad; the k = 1600 runs' box (k0 = 1066.7): 92.4.
  A number given as ``Kv`` is used as is, for every stiffness.

  History of this choice (reported, not hidden): the first documented choice
  was a fixed Kv = 10. It makes the paper's plant blow up within 4 s, but
  Spong's own plant (k = 1600) too: the linearised loop (estimates frozen,
  gravity neglected) has the characteristic polynomial
  J I s^4 + Kv I s^3 + (J (k + g) + k I) s^2 + (Kv g + k b) s + k lambda K_D,
  b = (I + J) lambda + K_D, g = MgL cos q1, and Routh's condition
  a3 a2 > a4 a1 needs, as k -> infinity, Kv > J (lambda + K_D/(I + J)) = 26
  for K_D = 50. A fixed Kv cannot serve both ends of the stiffness range the
  way a sqrt(k0)-scaled one does; the stability map shows both.
* theta_s_hat(0) = [I0 + J0, MgL0] = [2, 10] (nominal, as Kwan-Yeung's
  theta_hat(0) = [I0/k0, MgL0/k0]).

Spong's torque law needs no bound on the parameters: of the configuration's
parameter box it uses only the nominal values (theta_s_hat(0), and k0, I0, J0
in the default Kv).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from pydrake.systems.framework import DiagramBuilder, LeafSystem_, NumericParameterIndex
from pydrake.systems.primitives import LogVectorOutput

from ._drake import declare_parameter, pack, parameters, template_system, unpack
from . import _math as m
from .config import (ADAPTATION_GAIN_LABELS, ClosedLoopConfig, ConfigError, Gains, ParameterBox, PlantParameters,
                     _Replaceable, _nonnegative, _positive, check_entries)
from .diagram import ClosedLoopHandles
from .disturbance import DisturbanceSource
from .ensemble import default_stepper, logged_signal, run_ensemble
from .estimator import AdaptiveEstimator
from .plant import FlexibleJointPlant
from .results import Result, config_record, logged_ports, signals_of
from .simulation import Progress, advance
from .trajectories import DesiredTrajectory

__all__ = ["SpongGains", "SpongConfig", "critical_fast_damping", "SpongController",
           "SpongController_", "spong_control",
           "spong_lyapunov", "SpongDiagram", "build_spong_diagram", "add_spong", "simulate_spong",
           "build_spong_ensemble_system", "simulate_spong_ensemble",
           "plot_fig2", "SPONG_NAMES", "SPONG_LOGGED_PORTS"]

SPONG_NAMES = ("u_s", "u_f", "u")


@dataclass(frozen=True)
class SpongGains(_Replaceable):
    """Gains of Spong's composite adaptive law (see the module docstring for their origin).

    Parameters
    ----------
    lam : float
        lambda in v = q1d' - lambda e1 [1/s], > 0 (Kwan-Yeung's value).
    K_D : float
        Torque-level gain on r [N m s/rad], > 0; default k0 k_D = 5 * 10.
    gamma_inv : tuple of float
        Adaptation gains (g1, g2) of theta_s_hat' = -Gamma^-1 Y_s^T r, each > 0.
    Kv : float or None
        Fast damping u_f = Kv (q1' - q2') [N m s/rad], >= 0 (0: no fast term);
        None: critical damping of the nominal fast mode (``zeta_f``).
    zeta_f : float
        Damping ratio of the nominal fast mode used when ``Kv`` is None, > 0.
    dead_zone : float
        Radius of an adaptation dead zone on ||[e1, e1']|| [rad] (0 = off), as
        the shared estimator offers it.
    """

    lam: float = 1.0
    K_D: float = 50.0
    gamma_inv: tuple[float, ...] = (1.0, 80.0)
    Kv: float | None = None
    zeta_f: float = 1.0
    dead_zone: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "lam", _positive("gain lambda", self.lam))
        object.__setattr__(self, "K_D", _positive("Spong gain K_D", self.K_D))
        if self.Kv is not None:
            object.__setattr__(self, "Kv", _nonnegative("Spong fast damping Kv", self.Kv))
        object.__setattr__(self, "zeta_f", _positive("fast-mode damping ratio zeta_f", self.zeta_f))
        object.__setattr__(self, "dead_zone", _nonnegative("dead_zone", self.dead_zone))
        object.__setattr__(self, "gamma_inv", check_entries(
            "gamma_inv", self.gamma_inv, 2, "positive", labels=ADAPTATION_GAIN_LABELS,
            why=" (g1, g2) for theta_s = [I + J, MgL]"))

    def estimator_gains(self) -> Gains:
        """The shared estimator's gains (lambda, Gamma^-1, dead zone); the rest unused."""
        return Gains(lam=self.lam, gamma_inv=self.gamma_inv, dead_zone=self.dead_zone)


def critical_fast_damping(box: ParameterBox, zeta_f: float = 1.0) -> float:
    """Kv = 2 zeta_f J0 sqrt(k0 (1/I0 + 1/J0)) [N m s/rad] from the box's nominal values."""
    nom = box.nominal
    return 2.0 * zeta_f * nom.J * math.sqrt(nom.k * (1.0 / nom.I + 1.0 / nom.J))


@dataclass(frozen=True)
class SpongConfig(ClosedLoopConfig):
    """One Spong closed-loop run; fields as :class:`~flexjoint_drake.config.KwanYeungConfig`.

    ``initial.theta_hat`` (if given) is theta_s_hat(0) = [(I+J)^, MgL^];
    ``initial.on_surface`` has no meaning here (no sliding surface) and is ignored.
    """

    gains: SpongGains = field(default_factory=SpongGains)

    controller: ClassVar[str] = "spong"
    gains_type: ClassVar[type] = SpongGains

    @property
    def fast_damping(self) -> float:
        """The Kv used: ``gains.Kv``, or :func:`critical_fast_damping` of the box."""
        if self.gains.Kv is not None:
            return self.gains.Kv
        return critical_fast_damping(self.box, self.gains.zeta_f)

    @property
    def resolved_gains(self) -> SpongGains:
        """``gains`` with Kv set to :attr:`fast_damping`."""
        return self.gains.replace(Kv=self.fast_damping)

    @property
    def theta_hat0(self) -> tuple[float, float]:
        """theta_s_hat(0): the given one, or the nominal [I0 + J0, MgL0]."""
        if self.initial.theta_hat is not None:
            return self.initial.theta_hat
        nom = self.box.nominal
        return (nom.I + nom.J, nom.MgL)


def spong_control(meas, tracking, theta, K_D, Kv):
    """(u, u_s, u_f) of Spong's law: u_s = th1 a + th2 sin q1 - K_D r, u_f = Kv (q1' - q2')."""
    _, q1dot, _, _, q2dot = meas
    r, a = tracking[3], tracking[6]
    q1 = meas[0]
    u_s = theta[0] * a + theta[1] * m.sin(q1) - K_D * r
    u_f = Kv * (q1dot - q2dot)
    return u_s + u_f, u_s, u_f


@template_system("SpongController_", __name__)
def SpongController_(T):

    class Impl(LeafSystem_[T]):
        """Spong's composite torque u = u_s + u_f (rigid Slotine-Li + fast damping).

        .. pydrake_system::

            name: SpongController
            input_ports:
            - measurement
            - tracking_error
            - theta_hat
            output_ports:
            - u
            - spong

        ``measurement`` = [q1, q1', q1'', q2, q2'] (only q1, q1', q2' are used);
        ``tracking_error`` = [e1, e1', e1'', r, r', v, a, a'] and ``theta_hat`` =
        [th1, th2, th1', th2'] from :class:`AdaptiveEstimator`
        (th = [(I+J)^, MgL^]). ``u`` motor torque [N m]; ``spong`` = [u_s, u_f, u]
        (computed once; ``u`` is its last entry). Numeric parameter: [K_D, Kv].
        With ``batch_size`` N (an ensemble) every signal has N entries, signal
        by signal, as in the other systems; the gains are shared.
        No direct feedthrough path reaches the plant's state-only measurement,
        so the loop has no algebraic cycle.
        """

        def _construct(self, gains: SpongGains = SpongConfig().resolved_gains, batch_size: int = 1,
                       converter=None):
            LeafSystem_[T].__init__(self, converter)
            if gains.Kv is None:
                raise ConfigError("SpongController needs a numeric Kv; use SpongConfig.resolved_gains")
            self.gains, self.batch_size = gains, int(batch_size)
            N = self.batch_size
            if N < 1:
                raise ValueError(f"batch_size must be >= 1, got {batch_size}")
            self._p = declare_parameter(self, T, [gains.K_D, gains.Kv])
            self._inputs = [self.DeclareVectorInputPort(name, size * N) for name, size in (
                ("measurement", 5), ("tracking_error", 8), ("theta_hat", 4))]
            ticket = {self.all_input_ports_ticket(),
                      self.numeric_parameter_ticket(NumericParameterIndex(self._p))}
            self.DeclareVectorOutputPort("u", N, self._calc_u, prerequisites_of_calc=ticket)
            self._spong = self.DeclareVectorOutputPort("spong", 3 * N, self._calc_spong,
                                                       prerequisites_of_calc=ticket)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.gains, other.batch_size, converter=converter)

        def set_gains(self, context, gains: SpongGains) -> None:
            """Write K_D and Kv into this system's ``context``."""
            context.get_mutable_numeric_parameter(self._p).SetFromVector([gains.K_D, gains.Kv])

        def _calc_spong(self, context, output):
            K_D, Kv = parameters(context, self._p)
            meas, tracking, theta = (unpack(port.Eval(context), size)
                                     for port, size in zip(self._inputs, (5, 8, 4)))
            u, u_s, u_f = spong_control(meas, tracking, theta, K_D, Kv)
            output.SetFromVector(pack((u_s, u_f, u)))

        def _calc_u(self, context, output):
            N = self.batch_size
            output.SetFromVector(self._spong.Eval(context)[2 * N:3 * N])

    return Impl


SpongController = SpongController_[None]


SPONG_LOGGED_PORTS = {
    "measurement": ("plant", "measurement"),
    "q1d": ("trajectory", "q1d"),
    "d": ("disturbance", "d"),
    "tracking_error": ("estimator", "tracking_error"),
    "theta_hat": ("estimator", "theta_hat"),
    "spong": ("controller", "spong"),
}

@dataclass
class SpongDiagram(ClosedLoopHandles):
    """The built Spong closed loop and handles to its systems.

    It has the attributes the divergence guard and the simulator helpers read
    (``diagram``, ``plant``, ``estimator``, ``controller`` with its ``u`` port).
    ``set_initial_state`` sets the plant state and theta_s_hat(0);
    ``initial.on_surface`` has no meaning here and is ignored.
    """

    diagram: object
    plant: object
    trajectory: object
    disturbance: object
    estimator: object
    controller: object
    config: SpongConfig
    logs: dict


def add_spong(builder: DiagramBuilder, config: SpongConfig, plants=None) -> dict:
    """Add the Spong closed loop's systems to ``builder``, connect them, return them by name.

    ``plants``: a list of N true-plant parameter sets simulates an ensemble of N
    samples in this one diagram (every port carries N entries per signal), as
    :func:`~flexjoint_drake.diagram.add_kwan_yeung`; default: the single ``config.plant``.
    """
    g = config.gains
    plants = [config.plant] if plants is None else list(plants)
    N = len(plants)
    plant = builder.AddNamedSystem("plant", FlexibleJointPlant(plants if N > 1 else plants[0]))
    trajectory = builder.AddNamedSystem("trajectory", DesiredTrajectory(config.trajectory))
    disturbance = builder.AddNamedSystem("disturbance", DisturbanceSource(config.disturbance, N))
    estimator = builder.AddNamedSystem(
        "estimator", AdaptiveEstimator(g.estimator_gains(), config.theta_hat0, N))
    controller = builder.AddNamedSystem("controller", SpongController(config.resolved_gains, N))
    wires = [
        (trajectory, "q1d", estimator, "q1d"),
        (plant, "measurement", estimator, "measurement"),
        (plant, "measurement", controller, "measurement"),
        (estimator, "tracking_error", controller, "tracking_error"),
        (estimator, "theta_hat", controller, "theta_hat"),
        (controller, "u", plant, "u"),
        (disturbance, "d", plant, "d"),
    ]
    for src, out, dst, inp in wires:
        builder.Connect(src.GetOutputPort(out), dst.GetInputPort(inp))
    return dict(plant=plant, trajectory=trajectory, disturbance=disturbance,
                estimator=estimator, controller=controller)


def build_spong_diagram(config: SpongConfig = SpongConfig(),
                        log_period: float | None = None, plants=None,
                        logged=None) -> SpongDiagram:
    """Build Spong's closed loop from ``config`` (logging :data:`SPONG_LOGGED_PORTS` if asked).

    ``plants``: see :func:`add_spong` (ensembles); ``logged``: log only these
    names of :data:`SPONG_LOGGED_PORTS`.
    """
    builder = DiagramBuilder()
    handles = add_spong(builder, config, plants)
    logs = {}
    if log_period is not None:
        for name, (system, port) in SPONG_LOGGED_PORTS.items():
            if logged is not None and name not in logged:
                continue
            logs[name] = LogVectorOutput(handles[system].GetOutputPort(port), builder, log_period)
            logs[name].set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name("spong")
    return SpongDiagram(diagram=diagram, config=config, logs=logs, **handles)


def spong_lyapunov(signals: dict, plant: PlantParameters, gains: SpongGains):
    """(V_s, V_s', V_s' + K_D e1'^2 + K_D lambda^2 e1^2) from logged signals.

    V_s = 1/2 (I+J) r^2 + lambda K_D e1^2 + 1/2 sum_j thetã_j^2 / g_j with the
    true theta_s = [I + J, MgL]; V_s' is its exact derivative along the
    flexible plant (from the logged r', e1', theta_hat'); the last value is
    the part of V_s' the rigid design does not make non-positive,
    r ((I + J) q1'' + MgL sin q1 - u_s) (zero on the rigid model).
    """
    H, MgL = plant.I + plant.J, plant.MgL
    lam, K_D, (g1, g2) = gains.lam, gains.K_D, gains.gamma_inv
    e1, e1dot, r, rdot = (signals[k] for k in ("e1", "e1_dot", "r", "r_dot"))
    t1, t2 = signals["theta_hat_1"] - H, signals["theta_hat_2"] - MgL
    with np.errstate(over="ignore", invalid="ignore"):
        V = 0.5 * H * r * r + lam * K_D * e1 * e1 + 0.5 * (t1 * t1 / g1 + t2 * t2 / g2)
        V_dot = (H * r * rdot + 2.0 * lam * K_D * e1 * e1dot
                 + t1 * signals["theta_hat_1_dot"] / g1 + t2 * signals["theta_hat_2_dot"] / g2)
        flex = V_dot + K_D * e1dot * e1dot + K_D * lam * lam * e1 * e1
    return V, V_dot, flex


def collect_spong_result(*, name, system: SpongDiagram, context, config: SpongConfig, outcome):
    """Copy the logs out of ``context`` into a :class:`~flexjoint_drake.results.Result`.

    The Kwan-Yeung-only signals of the CSV contract (sigma, eta, zd, r_eta)
    are NaN: they have no meaning for this controller.
    """
    t, ports = logged_ports(system.logs, context)
    signals = signals_of(ports, 1)
    if "spong" in ports:
        signals.update({sig: ports["spong"][:, i] for i, sig in enumerate(SPONG_NAMES)})
    if len(ports):
        signals["V"], signals["V_dot"], signals["V_dot_flex"] = spong_lyapunov(
            signals, config.plant, config.gains)
        nan = np.full(len(t), np.nan)
        for k in ("sigma", "eta", "eta_dot", "zd", "r_eta"):
            signals[k] = nan
    extra = {"spong_gains": {"K_D": config.gains.K_D, "Kv": config.fast_damping},
             "allow_outside_box": bool(config.allow_outside_box),
             "peak_abs": _peaks(signals)}
    return Result(
        name=name, t=t, signals=signals, t_final=config.simulation.t_final, reaching_time=None,
        diverged=outcome.diverged, divergence_time=outcome.divergence_time,
        divergence_reason=outcome.divergence_reason, wall_time=outcome.wall_time,
        steps=outcome.steps, controller="spong", config=config, record=config_record(config),
        ports=ports, extra=extra)


def _peaks(signals: dict) -> dict:
    """Largest |value| of q1, q2, u and theta_hat over the logged samples."""
    out = {}
    for k in ("q1", "q2", "u", "theta_hat_1", "theta_hat_2"):
        x = signals.get(k)
        finite = x[np.isfinite(x)] if x is not None else np.zeros(0)
        out[k] = float(np.max(np.abs(finite))) if len(finite) else None
    return out


def simulate_spong(config: SpongConfig = SpongConfig(), *, name: str = "spong",
                   system: SpongDiagram | None = None, progress=None,
                   progress_period: float = 5.0) -> Result:
    """Simulate one Spong run (same integrator set-up and divergence guard as Kwan-Yeung).

    The lower-level route of :func:`flexjoint_drake.simulate` for a :class:`SpongConfig`.
    ``system``: a diagram built from ``config`` with its ``simulation.log_period``, reused;
    ``progress`` (e.g. ``print``): called with a line every ``progress_period`` s of wall time.
    """
    if not isinstance(config, SpongConfig):
        raise ConfigError(f"simulate_spong takes a SpongConfig, got {type(config).__name__}")
    opts = config.simulation
    if system is None:
        system = build_spong_diagram(config, log_period=opts.log_period)
    context = system.create_context()
    report = None if progress is None else Progress(progress, progress_period, opts.t_final, name)
    outcome = advance(system, context, opts, report=report)
    return collect_spong_result(name=name, system=system, context=context, config=config,
                                outcome=outcome)


def build_spong_ensemble_system(config: SpongConfig, plants, stepper: str = "numpy") -> SpongDiagram:
    """The diagram :func:`simulate_spong_ensemble` builds for ``len(plants)`` samples.

    Pass it back as ``system=`` to simulate other plants (same count, same
    ``config``, same ``stepper``) without building again (pydrake never frees a
    Diagram of Python LeafSystems; see
    :func:`~flexjoint_drake.ensemble.build_ensemble_system`). The numpy stepper
    reads its signals from the ports and needs no log sinks.
    """
    logged = stepper == "simulator"
    return build_spong_diagram(config.replace(allow_outside_box=True),
                               log_period=config.simulation.log_period if logged else None,
                               plants=list(plants), logged=("tracking_error", "spong"))


def simulate_spong_ensemble(config: SpongConfig, plants, *, fixed_step: float | None = None,
                            integrator: str = "runge_kutta3", system=None, stepper: str | None = None):
    """Spong's closed loop on every entry of ``plants`` in one diagram: the Spong counterpart
    of :func:`~flexjoint_drake.ensemble.simulate_ensemble`.

    Same fixed step (default :data:`~flexjoint_drake.ensemble.ENSEMBLE_FIXED_STEP`,
    RK3), the same per-sample freeze on divergence (the others go on), and an
    :class:`~flexjoint_drake.ensemble.EnsembleResult` with the same metrics; with
    no sliding surface, ``reaching_time`` and ``V_rise_after_reaching`` are NaN.
    Each sample evolves bitwise as it would alone (N = 1). ``config`` supplies
    everything but the true plant; ``system``: a diagram from
    :func:`build_spong_ensemble_system` for the same ``config``, count and
    ``stepper``, reused. ``stepper``: ``"numpy"`` (default for RK3) or
    ``"simulator"``, bitwise the same results (as for Kwan-Yeung ensembles).
    """
    stepper = default_stepper(integrator, stepper)
    return run_ensemble(config, plants, lambda c, p: build_spong_ensemble_system(c, p, stepper),
                        _spong_signals, fixed_step=fixed_step, integrator=integrator, system=system,
                        extra={"controller": "spong"}, stepper=stepper, probes=_spong_probes)


def _spong_probes(system):
    """(e1, sigma, u, V) for the numpy stepper: no sliding variable, V not used (NaN)."""
    return [(system.estimator, "tracking_error", 0), None, (system.controller, "spong", 2), None]


def _spong_signals(system, context, N):
    """Logged (t, e1, sigma, u, V) of a Spong ensemble: no sliding variable, and V
    (only used after reaching) is not defined, so both are NaN."""
    t, tracking = logged_signal(system, context, "tracking_error")
    _, spong = logged_signal(system, context, "spong")
    e1, u = tracking[:N], spong[2 * N:3 * N]
    nan = np.full(e1.shape, np.nan)
    return t, e1, nan, u, nan


def _fig2_rows(results) -> list:
    """Rows of :func:`plot_fig2`: (keys, [(name, unit)] per key, title, clip, controller).

    Each controller's estimates get a row of their own: Spong's are of [I + J, MgL],
    Kwan-Yeung's of [I/k, MgL/k], different quantities (``controller``: the only runs
    drawn in the row; None: every run)."""
    rows = [(("q1",), [("q1", "rad")], "link angle q1", 3.0, None),
            (("q2",), [("q2", "rad")], "motor angle q2", 5.0, None)]
    estimates = ("theta_hat_1", "theta_hat_2")
    if any(r.controller == "spong" for r in results):
        rows.append((estimates, [("I + J", "kg m^2"), ("MgL", "N m")],
                     "Spong's estimates of I + J, MgL", 30.0, "spong"))
    if any(r.controller != "spong" for r in results):
        rows.append((estimates, [("I/k", "s^2"), ("MgL/k", "rad")],
                     "Kwan-Yeung's estimates of I/k, MgL/k", 20.0, "kwan_yeung"))
    return rows + [(("u",), [("u", "N m")], "control torque u", 200.0, None),
                   (("q1_ddot",), [("q1''", "rad/s^2")], "link acceleration q1''", 50.0, None)]


def plot_fig2(results, path=None, title="Kwan & Yeung (1993), Fig. 2: Spong's adaptive controller"):
    """Fig. 2 panels: q1, q2, each controller's estimates, u and q1'', signed and as |value|
    on a log axis.

    ``results`` is a list of :class:`~flexjoint_drake.results.Result`
    (Spong runs and, for contrast, Kwan-Yeung runs). The right column shows
    |value| on a log axis, where a blow-up is a straight line whose slope is
    the growth rate; the left column the signed values, clipped to the
    tracking scale. A cross marks where the divergence guard ended a run.
    Spong's estimates ([I + J, MgL]) and Kwan-Yeung's ([I/k, MgL/k]) are on rows of
    their own; every panel has its legend. Saves a PNG to ``path`` when given;
    returns the figure.
    """
    from matplotlib.lines import Line2D

    from .plotting import plt, tight_layout, top_title
    rows = _fig2_rows(results)
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 2.5 * len(rows) + 1.0), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for row, (keys, names, label, lim, controller) in enumerate(rows):
        top = 1.0
        for i, res in enumerate(results):
            if controller is not None and res.controller != controller:
                continue
            c = colors[i % len(colors)]
            lab = res.name + (f" (diverged at {res.divergence_time:.2f} s)" if res.diverged else "")
            for key, ls in zip(keys, ("-", "--")):
                x = res[key]
                mag = np.abs(x)
                if np.any(np.isfinite(mag)):
                    top = max(top, float(np.nanmax(mag)))
                first = ls == "-"
                axes[row, 0].plot(res.t, x, color=c, ls=ls, label=lab if first else None)
                axes[row, 1].semilogy(res.t, np.where(mag > 0.0, mag, np.nan), color=c, ls=ls,
                                      label=lab if first else None)
                if res.diverged and len(res.t):
                    axes[row, 1].plot(res.t[-1], abs(x[-1]), "x", color=c, ms=8)
        unit = f" {names[0][1]}" if len(names) == 1 else ""
        axes[row, 0].set_title(f"{label}, clipped to +/-{lim:g}{unit}", fontsize=10)
        axes[row, 0].set_ylim(-lim, lim)
        axes[row, 0].set_ylabel(", ".join(f"{n} [{u}]" for n, u in names))
        axes[row, 1].set_title(f"{label}: magnitude, log scale", fontsize=10)
        axes[row, 1].set_ylabel(", ".join(f"|{n}| [{u}]" for n, u in names))
        axes[row, 1].set_ylim(1e-3, 10.0 * top)
        styles = ([Line2D([], [], color="0.4", ls=ls, label=f"{n} ({style})")
                   for (n, _), ls, style in zip(names, ("-", "--"), ("solid", "dashed"))]
                  if len(keys) > 1 else [])
        for ax in axes[row]:
            ax.grid(True, alpha=0.3)
            handles = ax.get_legend_handles_labels()[0]
            ax.legend(handles=handles + styles, fontsize=6.5, loc="best", framealpha=0.85)
    for ax in axes[-1]:
        ax.set_xlabel("time t [s]")
    top_title(fig, title + "\n(paper's Fig. 2: link angle ~4e4 rad, torque ~2e8 N m within 5 s)")
    tight_layout(fig)
    if path is not None:
        from pathlib import Path
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=100)
    return fig
