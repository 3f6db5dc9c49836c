"""Drake's analysis tools on the closed loops: operating point, linearisation, stability map.

Operating point
---------------
The paper's task q1d = 1 - exp(-t) settles to q1d = 1 with all derivatives
0. At a time ``t`` where it has settled (default :data:`OPERATING_TIME` =
50 s: exp(-50) ~ 2e-22) and with the disturbance switched off (d = 0; for
Kwan-Yeung this also zeroes the d_bound term of k_s), the closed loop has
an equilibrium where the link rests at q1 = 1:
q1' = q2' = 0, e1 = 0 (so r = 0 and adaptation stops), and

* Spong: k (q2 - q1) = MgL sin q1 = u_s, so theta_hat_2 = MgL and
  q2 = 1 + MgL sin(1)/k;
* Kwan-Yeung: the spring holds the link, k z = MgL sin 1, while u = k0 z +
  J0(-f0 - k_s sat(sigma/delta)) must equal k z: with k != k0 this needs
  sigma = phi eta != 0 inside the boundary layer (the linear region of sat),
  i.e. zd = theta_hat_2 sin 1 != z. theta_hat_2 is solved for.

theta_hat_1 multiplies a = 0 there: it is a free direction (a line of
equilibria) and is set to its ideal value (I + J for Spong, I/k for
Kwan-Yeung). :func:`operating_point` solves the remaining unknowns
(q1, q2, theta_hat_2) by Newton's method on the diagram's own derivatives.

Linearisation
-------------
:func:`linearize_closed_loop` takes the first-order Taylor expansion of
the *whole diagram* at that point, by scalar conversion to AutoDiffXd:

* ``A_adaptive``: the full Jacobian, estimates included (the adaptive loop).
  It has one structural zero eigenvalue (the free theta_hat_1 direction),
  left out of ``max_real_adaptive``.
* ``A_frozen``: the estimates frozen at their operating-point values:
  the adaptation gains g1 = g2 = 0 are written into the estimator's Context
  (numeric parameters) and the plant-state block of the Jacobian is taken
  (the estimator rows are then zero). For Kwan-Yeung this also removes
  theta_hat' and theta_hat'' from zd' and zd''.

Drake's :func:`~pydrake.systems.primitives.FirstOrderTaylorApproximation`
linearises both loops. It needs a diagram with only continuous state (with
discrete state it aborts the process, so :func:`taylor_jacobian` refuses
such a diagram up front): :func:`linearizable_loop` therefore builds the
Kwan-Yeung loop without its reaching-time witness (``detect_reaching=False``),
whose discrete state is not part of the dynamics. ``taylor_jacobian(...,
"autodiff")`` computes the same Jacobian directly (``ToAutoDiffXd()``, state
seeded with unit derivatives, ``EvalTimeDerivatives``); a test checks that
both routes agree on both loops.

Kwan-Yeung's k_s contains |z'|, |q1'| and |f0|, all zero at the operating
point: its vector field is not differentiable there (one-sided derivatives
differ). The reported Jacobian uses AutoDiffXd's convention at exactly 0;
``one_sided_max_real`` gives the range of the frozen max real part over the
eight sides of those switching surfaces (Jacobians at points 1e-9 away),
so a reader sees whether the kinks matter (they do not change the
dominant mode of this example; see the tests).

Stability map
-------------
:func:`stability_map` sweeps the stiffness k for both controllers: the
largest real part of the frozen and of the adaptive closed-loop eigenvalues,
and whether the nonlinear run (the paper's task from rest) diverged.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.systems.framework import InputPortSelection, OutputPortSelection
from pydrake.systems.primitives import FirstOrderTaylorApproximation

from .config import (DELTA, NOMINAL, TRUE_PLANT, DisturbanceConfig, KwanYeungConfig, ParameterBox,
                     SimulationOptions)
from .closed_loop import simulate
from .spong import SpongConfig, SpongGains

__all__ = ["OPERATING_TIME", "CONTROLLERS", "nominal_stiffness_box", "stiffness_box",
           "config_for_stiffness",
           "linearizable_loop", "taylor_jacobian", "operating_point", "ClosedLoopLinearization",
           "linearize_closed_loop", "growth_rate", "stability_map", "stability_threshold",
           "stiffness_threshold", "eigenvalue_record", "save_stability_map",
           "plot_stability_map"]

#: Time [s] at which the closed loop is linearised: q1d = 1 - exp(-t) has settled.
OPERATING_TIME = 50.0
CONTROLLERS = ("kwan-yeung", "spong")


def nominal_stiffness_box(k0: float) -> ParameterBox:
    """The paper's box with nominal stiffness ``k0`` and delta k = k0 / 2 (the paper's ratio).

    I, J, MgL keep the paper's nominal values and deltas.
    """
    return ParameterBox.symmetric(NOMINAL.replace(k=k0), dict(DELTA, k=0.5 * k0))


def stiffness_box(k: float) -> ParameterBox:
    """The paper's box placed around the true stiffness ``k``: k0 = k / 1.5, delta k = k0 / 2.

    The paper's true k = 7.5 is k0 + delta k (k0 = 5, delta k = 2.5): the
    true plant sits on the upper corner. This box keeps that relative place
    for any k (k = 7.5 gives the paper's box; k = 1600 gives k0 = 1066.7,
    k in [533.3, 1600]).
    """
    return nominal_stiffness_box(k / 1.5)


def config_for_stiffness(controller: str, k: float, *, spong_gains: SpongGains | None = None,
                         simulation: SimulationOptions | None = None):
    """The paper's run (true plant nominal + delta) with true stiffness ``k``.

    Both controllers get :func:`stiffness_box` ``(k)``; Spong's law uses only its
    nominal I0, J0, MgL0 (initial estimates), so the box does not change it.
    """
    plant = TRUE_PLANT.replace(k=k)
    sim = simulation or SimulationOptions()
    if controller == "spong":
        return SpongConfig(plant=plant, box=stiffness_box(k), gains=spong_gains or SpongGains(),
                           simulation=sim)
    if controller == "kwan-yeung":
        return KwanYeungConfig(plant=plant, box=stiffness_box(k), simulation=sim)
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")


def linearizable_loop(config, log_period=None):
    """The diagram handle of ``config``'s controller (Kwan-Yeung or Spong), for linearizing.

    Unlike :func:`flexjoint_drake.build_closed_loop` (every config, the run's diagram),
    the Kwan-Yeung loop is built without its reaching-time witness (see below).
    """
    if getattr(config, "controller", "kwan_yeung") == "spong":
        from .spong import build_spong_diagram
        return build_spong_diagram(config, log_period=log_period)
    from .diagram import build_kwan_yeung_diagram
    # no reaching-time witness: its discrete state would keep Drake's
    # FirstOrderTaylorApproximation from applying
    return build_kwan_yeung_diagram(config, log_period=log_period, detect_reaching=False)


def _ideal_estimates(config) -> tuple[float, float]:
    p = config.plant
    if getattr(config, "controller", "kwan_yeung") == "spong":
        return (p.I + p.J, p.MgL)
    return p.theta


def taylor_jacobian(system, context, method: str = "auto"):
    """(xdot, A): the diagram's time derivatives at ``context`` and their Jacobian.

    ``method`` = "taylor" uses Drake's FirstOrderTaylorApproximation (only for
    a diagram with only continuous state), "autodiff" the AutoDiffXd
    conversion directly, "auto" the first when it applies.
    """
    diagram = system.diagram
    if method == "auto":
        method = "taylor" if context.has_only_continuous_state() else "autodiff"
    if method == "taylor":
        if not context.has_only_continuous_state():
            raise ValueError("FirstOrderTaylorApproximation needs a diagram with only continuous "
                             "state (it aborts otherwise); use method='autodiff'")
        lin = FirstOrderTaylorApproximation(diagram, context, InputPortSelection.kNoInput,
                                            OutputPortSelection.kNoOutput)
        A = np.array(lin.A())
        x = context.get_continuous_state_vector().CopyToVector()
        return A @ x + np.array(lin.f0()), A
    if method != "autodiff":
        raise ValueError(f"method must be 'auto', 'taylor' or 'autodiff', got {method!r}")
    ad = diagram.ToAutoDiffXd()
    ad_context = ad.CreateDefaultContext()
    ad_context.SetTimeStateAndParametersFrom(context)
    x = context.get_continuous_state_vector().CopyToVector()
    ad_context.SetContinuousState(InitializeAutoDiff(x))
    xdot = ad.EvalTimeDerivatives(ad_context).CopyToVector()
    return ExtractValue(xdot).ravel(), ExtractGradient(xdot)


def _estimator_parameters(system, context):
    """The estimator's numeric parameter [lambda, g1, g2, dead_zone] in ``context``."""
    return system.estimator.GetMyMutableContextFromRoot(context).get_mutable_numeric_parameter(0)


def _set_adaptation(system, context, on: bool) -> None:
    g1, g2 = system.config.gains.gamma_inv
    p = _estimator_parameters(system, context)
    p.SetAtIndex(1, g1 if on else 0.0)
    p.SetAtIndex(2, g2 if on else 0.0)


@dataclass
class OperatingPoint:
    """A closed loop's context at its operating point, and how well it was solved."""

    system: object
    context: object
    residual: float
    iterations: int


def operating_point(system, *, t: float = OPERATING_TIME, tol: float = 1e-9,
                    max_iterations: int = 60) -> OperatingPoint:
    """Solve the settled equilibrium described in the module docstring.

    Unknowns (q1, q2, theta_hat_2) with q1' = q2' = 0 and theta_hat_1 at its
    ideal value; equations q1'' = q2'' = 0 and theta_hat_2' = 0 (adaptation on,
    d = 0, time ``t``). Newton's method with the diagram's AutoDiffXd Jacobian.
    Raises RuntimeError if the residual (accelerations and theta_hat_2', over
    max(1, MgL)) does not fall below ``tol``. (Kwan-Yeung's residual stalls at
    its round-off, ~1e-11 at k = 1600, because its f involves k/I-sized terms.)
    """
    cfg = system.config
    context = system.diagram.CreateDefaultContext()
    context.SetTime(t)
    system.disturbance.set_disturbance(system.disturbance.GetMyMutableContextFromRoot(context),
                                       DisturbanceConfig(amplitude=0.0, offset=0.0))
    _set_adaptation(system, context, True)
    p = cfg.plant
    q1 = cfg.trajectory.final if cfg.trajectory.kind == "exponential" else 0.0
    theta = list(_ideal_estimates(cfg))
    unknown = np.array([q1, q1 + p.MgL * math.sin(q1) / p.k, theta[1]])
    plant_ctx = system.plant.GetMyMutableContextFromRoot(context)
    est_ctx = system.estimator.GetMyMutableContextFromRoot(context)
    names = system.state_names()
    rows = [names.index(n) for n in ("q1_dot", "q2_dot", "theta_hat_2")]
    cols = [names.index(n) for n in ("q1", "q2", "theta_hat_2")]
    scale = max(1.0, p.MgL)
    residual = math.inf
    for it in range(1, max_iterations + 1):
        plant_ctx.SetContinuousState([unknown[0], 0.0, unknown[1], 0.0])
        est_ctx.SetContinuousState([theta[0], unknown[2]])
        xdot, A = taylor_jacobian(system, context, "autodiff")
        # q1' = q2' = 0 makes the position rows vanish; q1'' and q2'' are the
        # velocity rows (index of q1_dot/q2_dot), theta_hat_2' the estimator row.
        f = xdot[rows]
        residual = float(np.max(np.abs(f))) / scale
        if residual < tol:
            break
        unknown = unknown - np.linalg.solve(A[np.ix_(rows, cols)], f)
    if not residual < tol:
        raise RuntimeError(f"operating point not found: residual {residual:.3g} after "
                           f"{max_iterations} Newton iterations")
    return OperatingPoint(system=system, context=context, residual=residual, iterations=it)


def _max_real(eigs, exclude_zero: bool = False, scale: float = 1.0) -> float:
    eigs = np.asarray(eigs)
    if exclude_zero:
        eigs = eigs[np.abs(eigs) > 1e-9 * max(1.0, scale)]
    return float(np.max(eigs.real)) if len(eigs) else float("nan")


def _sorted(eigs):
    return sorted(np.asarray(eigs), key=lambda z: (-z.real, -abs(z.imag), -z.imag))


@dataclass
class ClosedLoopLinearization:
    """The closed loop's Jacobians at its operating point (see the module docstring)."""

    controller: str
    stiffness: float
    time: float
    state_names: list
    x0: np.ndarray
    A_adaptive: np.ndarray
    A_frozen: np.ndarray
    method: str
    residual: float
    one_sided_max_real: tuple = (float("nan"), float("nan"))
    eigenvalues: list = field(init=False)
    eigenvalues_adaptive: list = field(init=False)

    def __post_init__(self):
        self.eigenvalues = _sorted(np.linalg.eigvals(self.A_frozen))
        self.eigenvalues_adaptive = _sorted(np.linalg.eigvals(self.A_adaptive))

    @property
    def max_real(self) -> float:
        """Largest real part of the frozen-estimate eigenvalues [1/s]."""
        return _max_real(self.eigenvalues)

    @property
    def max_real_adaptive(self) -> float:
        """Largest real part of the adaptive loop's eigenvalues, structural zero left out [1/s]."""
        return _max_real(self.eigenvalues_adaptive, exclude_zero=True,
                         scale=float(np.max(np.abs(self.A_adaptive))))

    @property
    def stable(self) -> bool:
        return self.max_real < 0.0

    def dominant_eigenvector(self, adaptive: bool = False):
        """(eigenvalue, eigenvector) with the largest real part (frozen or adaptive)."""
        A = self.A_adaptive if adaptive else self.A_frozen
        w, V = np.linalg.eig(A)
        if adaptive:
            keep = np.abs(w) > 1e-9 * max(1.0, float(np.max(np.abs(A))))
            w, V = w[keep], V[:, keep]
        i = int(np.argmax(w.real))
        return w[i], V[:, i]

    def to_dict(self) -> dict:
        pairs = lambda eigs: [[float(z.real), float(z.imag)] for z in eigs]  # noqa: E731
        return {
            "controller": self.controller, "stiffness": self.stiffness, "time": self.time,
            "operating_point": dict(zip(self.state_names, map(float, self.x0))),
            "method": self.method, "residual": self.residual,
            "eigenvalues": pairs(self.eigenvalues), "max_real": self.max_real,
            "eigenvalues_adaptive": pairs(self.eigenvalues_adaptive),
            "max_real_adaptive": self.max_real_adaptive,
            "one_sided_max_real": [float(x) for x in self.one_sided_max_real],
        }


def _one_sided(system, context, x0, plant_rows, h=1e-9, hq=1e-7):
    """(min, max) frozen max real part over Jacobians just off the kinks (see module doc)."""
    names = system.state_names()
    i_q1d, i_q2, i_q2d = (names.index(n) for n in ("q1_dot", "q2", "q2_dot"))
    out = []
    for s1, s2, s3 in itertools.product((-1.0, 1.0), repeat=3):
        x = x0.copy()
        x[i_q1d] += s1 * h
        x[i_q2d] += s1 * h + s2 * h   # z' = q2' - q1' = s2 h
        x[i_q2] += s3 * hq            # moves q1'' and so the sign of f0
        context.SetContinuousState(x)
        _, A = taylor_jacobian(system, context, "autodiff")
        out.append(_max_real(np.linalg.eigvals(A[np.ix_(plant_rows, plant_rows)])))
    context.SetContinuousState(x0)
    return (min(out), max(out))


def linearize_closed_loop(config_or_system, *, t: float = OPERATING_TIME,
                          method: str = "auto", one_sided: bool = True) -> ClosedLoopLinearization:
    """Linearise a closed loop (a config or a built diagram handle) at its operating point."""
    system = config_or_system
    if not hasattr(system, "diagram"):
        system = linearizable_loop(config_or_system)
    op = operating_point(system, t=t)
    context = op.context
    names = system.state_names()
    plant_rows = [names.index(n) for n in ("q1", "q1_dot", "q2", "q2_dot")]
    x0 = context.get_continuous_state_vector().CopyToVector()
    used = "taylor" if method == "auto" and context.has_only_continuous_state() else (
        "autodiff" if method == "auto" else method)
    _, A_adaptive = taylor_jacobian(system, context, used)
    _set_adaptation(system, context, False)
    _, A = taylor_jacobian(system, context, used)
    A_frozen = A[np.ix_(plant_rows, plant_rows)]
    sides = _one_sided(system, context, x0, plant_rows) if one_sided else (math.nan, math.nan)
    _set_adaptation(system, context, True)
    controller = "spong" if getattr(system.config, "controller", "") == "spong" else "kwan_yeung"
    return ClosedLoopLinearization(
        controller=controller, stiffness=system.config.plant.k, time=t, state_names=names,
        x0=x0, A_adaptive=A_adaptive, A_frozen=A_frozen,
        method="FirstOrderTaylorApproximation" if used == "taylor" else "AutoDiffXd Jacobian",
        residual=op.residual, one_sided_max_real=sides)


def growth_rate(t, x, min_peaks: int = 4) -> float:
    """Log-amplitude slope [1/s] of an oscillation x(t): least squares through log |peaks|.

    For a mode exp(alpha t) cos(omega t + phi) successive peaks of |x| are
    half a period apart and their ratio is exp(alpha T/2) exactly, so the
    slope through log|x| at the peaks is alpha (a non-oscillating x falls
    back to the slope through all samples).
    """
    t, x = np.asarray(t, float), np.abs(np.asarray(x, float))
    inner = (x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:])
    idx = np.nonzero(inner)[0] + 1
    if len(idx) < min_peaks:
        idx = np.arange(len(x))
    return float(np.polyfit(t[idx], np.log(x[idx]), 1)[0])


def _simulate_summary(config) -> dict:
    res = simulate(config, name="map")
    s = res.summary()
    return {"diverged": s["diverged"], "divergence_time": s["divergence_time"],
            "divergence_reason": s["divergence_reason"],
            "max_abs_e1_last_second": s["max_abs_e1"]["last_second"],
            "wall_time_s": s["wall_time_s"]}


def stability_map(k_values, *, controllers=CONTROLLERS, spong_gains: SpongGains | None = None,
                  simulate: bool = True, simulation: SimulationOptions | None = None,
                  progress=None) -> dict:
    """Sweep the stiffness: eigenvalue margins and nonlinear outcome per controller and k.

    Parameters
    ----------
    k_values : sequence of float
        True stiffnesses [N m/rad] (e.g. ``np.geomspace(2, 5000, 13)``); each
        run uses :func:`config_for_stiffness`.
    controllers : sequence of {"kwan-yeung", "spong"}
    spong_gains : SpongGains, optional
        Spong's gains (default :class:`SpongGains`).
    simulate : bool
        Also run the nonlinear simulation (the paper's task from rest) per point.
    simulation : SimulationOptions, optional
        Options of those runs (default: :class:`SimulationOptions`, 10 s).
    progress : callable, optional
        Called with a one-line message after every point.

    Returns
    -------
    dict
        ``{"k": [...], "spong_gains": {...}, "controllers": {name: [point, ...]}}``;
        a point has ``k``, ``max_real`` (frozen), ``max_real_adaptive``,
        ``eigenvalues`` ([re, im] pairs), ``one_sided_max_real`` and, with
        ``simulate``, ``diverged``, ``divergence_time``, ``max_abs_e1_last_second``.
    """
    gains = spong_gains or SpongGains()
    ks = [float(k) for k in k_values]
    out = {"k": ks, "spong_gains": gains.to_dict(), "operating_time": OPERATING_TIME,
           "controllers": {}}
    start = time.perf_counter()
    total, done = len(ks) * len(controllers), 0
    for name in controllers:
        points = []
        for k in ks:
            cfg = config_for_stiffness(name, k, spong_gains=gains, simulation=simulation)
            lin = linearize_closed_loop(cfg)
            point = {"k": k, "max_real": lin.max_real, "max_real_adaptive": lin.max_real_adaptive,
                     "eigenvalues": lin.to_dict()["eigenvalues"],
                     "one_sided_max_real": list(lin.one_sided_max_real)}
            if simulate:
                point.update(_simulate_summary(cfg))
            points.append(point)
            done += 1
            if progress is not None:
                div = "" if not simulate else (" diverged at %.2f s" % point["divergence_time"]
                                               if point["diverged"] else " tracked")
                progress(f"[{done}/{total}] {name} k = {k:.4g}: max Re = {lin.max_real:+.3f} "
                         f"(adaptive {lin.max_real_adaptive:+.3f}){div}  "
                         f"[{time.perf_counter() - start:.1f} s]")
        out["controllers"][name] = points
    out["threshold"] = {name: stability_threshold(out, name) for name in controllers}
    return out


def stability_threshold(result: dict, controller: str, key: str = "max_real"):
    """The smallest k of the sweep above which every point has ``key`` < 0 (None if none)."""
    pts = result["controllers"][controller]
    stable = [p[key] < 0.0 for p in pts]
    if not stable or not stable[-1]:
        return None
    i = len(stable) - 1
    while i > 0 and stable[i - 1]:
        i -= 1
    return pts[i]["k"]


def stiffness_threshold(controller: str = "spong", *, key: str = "max_real",
                        k_lo: float = 2.0, k_hi: float = 5000.0, rtol: float = 1e-3,
                        spong_gains: SpongGains | None = None) -> float | None:
    """The stiffness where ``key`` (max_real or max_real_adaptive) crosses 0, by bisection in log k.

    Assumes one crossing in [k_lo, k_hi] (unstable below, stable above; check
    with :func:`stability_map`). Returns None if both ends have the same sign.
    """
    def margin(k):
        lin = linearize_closed_loop(config_for_stiffness(controller, k, spong_gains=spong_gains),
                                    one_sided=False)
        return getattr(lin, key)
    lo, hi = margin(k_lo), margin(k_hi)
    if (lo < 0.0) == (hi < 0.0):
        return None
    a, b = math.log(k_lo), math.log(k_hi)
    while b - a > rtol:
        mid = 0.5 * (a + b)
        if (margin(math.exp(mid)) < 0.0) == (hi < 0.0):
            b = mid
        else:
            a = mid
    return math.exp(0.5 * (a + b))


def eigenvalue_record(config) -> dict:
    """Summary entries for a run: its closed loop's eigenvalues at the operating point.

    Returns ``closed_loop_eigenvalues`` (estimates frozen, [re, im] pairs),
    ``closed_loop_eigenvalues_adaptive``, their largest real parts and the
    operating point; an empty dict where the operating point cannot be found
    (e.g. a trajectory that does not settle).
    """
    if config.trajectory.kind != "exponential":
        return {}
    try:
        lin = linearize_closed_loop(config)
    except (RuntimeError, np.linalg.LinAlgError):  # Newton failed: no settled point to report
        return {}
    d = lin.to_dict()
    return {"closed_loop_eigenvalues": d["eigenvalues"],
            "closed_loop_eigenvalues_adaptive": d["eigenvalues_adaptive"],
            "closed_loop_max_real": d["max_real"],
            "closed_loop_max_real_adaptive": d["max_real_adaptive"],
            "linearization": {"time": d["time"], "operating_point": d["operating_point"],
                              "method": d["method"], "residual": d["residual"],
                              "one_sided_max_real": d["one_sided_max_real"],
                              "note": "estimates frozen (adaptation gains 0 in the context), "
                                      "d = 0, q1d settled; see flexjoint_drake.analysis"}}


def plot_stability_map(result: dict, path=None):
    """Largest real part vs k (log axis) per controller; crosses mark diverged runs."""
    from .plotting import plt, tight_layout
    fig, ax = plt.subplots(figsize=(8, 5))
    colors = {"kwan-yeung": "tab:blue", "spong": "tab:red"}
    for name, pts in result["controllers"].items():
        k = np.array([p["k"] for p in pts])
        c = colors.get(name)
        ax.semilogx(k, [p["max_real"] for p in pts], "o-", color=c,
                    label=f"{name}: estimates frozen")
        ax.semilogx(k, [p["max_real_adaptive"] for p in pts], "s--", color=c, mfc="none",
                    label=f"{name}: with adaptation")
        div = np.array([bool(p.get("diverged")) for p in pts])
        if np.any(div):
            ax.semilogx(k[div], [p["max_real"] for p, d in zip(pts, div) if d], "kx", ms=11,
                        mew=2, label=f"{name}: nonlinear run diverged" if name == "spong"
                        else f"{name}: diverged")
    ax.axhline(0.0, color="k", lw=0.8)
    g = result.get("spong_gains", {})
    ax.set_xlabel("joint stiffness k [N m/rad]")
    ax.set_ylabel("largest real part of closed-loop eigenvalues [1/s]")
    kv = (f"fixed Kv = {g['Kv']:g} N m s/rad" if g.get("Kv") is not None else
          f"Kv = critical fast damping at k0 (zeta_f = {g.get('zeta_f', 1.0):g})")
    ax.set_title("Closed-loop stability over stiffness (linearised at the settled point q1 = 1)\n"
                 f"Spong: K_D = {g.get('K_D', float('nan')):g} N m s/rad, {kv}\n"
                 "Kwan-Yeung: paper gains; both: box k0 = k/1.5 +/- 50 %", fontsize=9)
    # the two reference stiffnesses: dotted verticals named on a top axis (written along
    # the verticals, the names ran through the curves and markers)
    marks = {7.5: "paper\nk = 7.5", 1600.0: "Spong's example\nk = 1600"}
    for k_mark in marks:
        ax.axvline(k_mark, color="0.5", ls=":", lw=1)
    top = ax.secondary_xaxis("top")
    top.set_xticks(list(marks), list(marks.values()), fontsize=7, color="0.35")
    top.tick_params(length=0, pad=2)
    top.xaxis.set_minor_locator(plt.NullLocator())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="center right")
    tight_layout(fig)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig


def save_stability_map(result: dict, out) -> tuple[Path, Path]:
    """Write ``stability_map.json`` and ``stability_map.png`` into directory ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    json_path, png_path = out / "stability_map.json", out / "stability_map.png"
    doc = json.loads(json.dumps(result, default=float), parse_constant=lambda c: None)
    json_path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    from .plotting import plt
    plt.close(plot_stability_map(result, png_path))
    return json_path, png_path
