"""Numerical checks of the Lyapunov claim with Drake's analysis tools.

The paper's Step 3 claims V' <= 0 on the sliding surface (eta = 0, (2.9b)).
:func:`lyapunov_rate_on_surface` checks that claim at many sampled states,
without using the monitor's V' formula: the closed loop's time derivatives
come from ``BatchEvalTimeDerivatives`` on the whole diagram, and the rate of
V along them from automatic differentiation of the monitor's V output
(AutoDiffXd scalar conversion of the diagram, seeded with the direction
[x'; 1] in (state, time)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.autodiffutils import AutoDiffXd
from pydrake.common import Parallelism
from pydrake.systems.analysis import BatchEvalTimeDerivatives
from pydrake.systems.framework import InputPortSelection

from .config import KwanYeungConfig, ParameterBox, PlantParameters
from .diagram import KwanYeungDiagram, build_kwan_yeung_diagram

__all__ = ["SurfaceCheck", "states_on_surface", "random_states", "box_plants",
           "time_derivatives", "port_rate", "lyapunov_rate", "evaluate_ports",
           "lyapunov_rate_on_surface"]


def _set(system: KwanYeungDiagram, context, t, x):
    context.SetTime(float(t))
    context.SetContinuousState(x)


def states_on_surface(system: KwanYeungDiagram, context, times, q1, q1dot, q2dot, theta_hat):
    """Diagram states with eta = z - zd = 0, i.e. q2 = q1 + zd(q1, q1', theta_hat, t).

    zd does not depend on q2 or q2'. ``q2dot``: the motor velocities (eta' free), or None:
    q2' = q1' + zd' puts eta' = z' - zd' = 0 too, so sigma = eta' + phi eta = 0 (zd'
    depends on q2 through q1'' = (K z - ...)/I, which is set first, and not on q2').
    Returns a (num_states, N) array in the diagram's state order.
    """
    names = system.state_names()
    idx = {n: names.index(n) for n in ("q1", "q1_dot", "q2", "q2_dot", "theta_hat_1", "theta_hat_2")}
    zd_port = system.reference.GetOutputPort("zd")
    ref_ctx = system.reference.GetMyContextFromRoot(context)
    states = np.zeros((len(names), len(times)))
    for i, t in enumerate(times):
        x = np.zeros(len(names))
        x[idx["q1"]], x[idx["q1_dot"]] = q1[i], q1dot[i]
        x[idx["q2_dot"]] = 0.0 if q2dot is None else q2dot[i]
        x[idx["theta_hat_1"]], x[idx["theta_hat_2"]] = theta_hat[i]
        _set(system, context, t, x)
        x[idx["q2"]] = q1[i] + zd_port.Eval(ref_ctx)[0]
        if q2dot is None:
            _set(system, context, t, x)
            x[idx["q2_dot"]] = q1dot[i] + zd_port.Eval(ref_ctx)[1]
        states[:, i] = x
    return states


def time_derivatives(system: KwanYeungDiagram, context, times, states):
    """Closed-loop x' at each column of ``states`` (Drake's BatchEvalTimeDerivatives)."""
    return BatchEvalTimeDerivatives(
        system.diagram, context, np.asarray(times, float).reshape(1, -1),
        np.asfortranarray(states), np.zeros((0, states.shape[1]), order="F"),
        InputPortSelection.kNoInput, Parallelism(False))


def port_rate(system: KwanYeungDiagram, context, times, states, xdots,
              subsystem: str, port: str, index: int):
    """d/dt of one output entry along x' at each sample, by automatic differentiation.

    The output ``subsystem``.``port``[``index``] is differentiated in the
    direction (x', 1) of (state, time): the diagram is converted to AutoDiffXd,
    time and state carry that one derivative, and the port is evaluated.
    """
    ad = system.diagram.ToAutoDiffXd()
    ad_ctx = ad.CreateDefaultContext()
    ad_ctx.SetTimeStateAndParametersFrom(context)
    sub = ad.GetSubsystemByName(subsystem)
    out = sub.GetOutputPort(port)
    sub_ctx = sub.GetMyContextFromRoot(ad_ctx)
    rates = np.empty(states.shape[1])
    for i in range(states.shape[1]):
        ad_ctx.SetTime(AutoDiffXd(float(times[i]), np.array([1.0])))
        ad_ctx.SetContinuousState(np.array(
            [AutoDiffXd(x, np.array([xd])) for x, xd in zip(states[:, i], xdots[:, i])]))
        rates[i] = out.Eval(sub_ctx)[index].derivatives()[0]
    return rates


def lyapunov_rate(system: KwanYeungDiagram, context, times, states, xdots):
    """dV/dt along x' at each sample (AD of the monitor's V; see :func:`port_rate`)."""
    return port_rate(system, context, times, states, xdots, "monitor", "lyapunov", 0)


def evaluate_ports(system: KwanYeungDiagram, context, times, states, ports) -> dict:
    """Values of named ports at each sample: {"subsystem.port": (size, N) array}."""
    out = {key: [] for key in ports}
    for i, t in enumerate(times):
        _set(system, context, t, states[:, i])
        for key in ports:
            name, port = key.split(".")
            sub = getattr(system, name)
            out[key].append(sub.GetOutputPort(port).Eval(sub.GetMyContextFromRoot(context)))
    return {k: np.array(v).T for k, v in out.items()}


def random_states(system: KwanYeungDiagram, context, rng, n: int, box: ParameterBox,
                  off_surface: float = 0.0, sliding: bool = False):
    """(times, states) of ``n`` random samples on (or near) the surface eta = 0.

    q1 in [-pi, pi], q1' in [-3, 3] rad/s, q2' in [-5, 5] rad/s, theta_hat within a
    factor 2 of the box's theta range, t in [0, 10] s; q2 puts eta = 0, then moves
    by a uniform offset in [-off_surface, off_surface] rad. ``sliding``: q2' puts
    eta' = 0 as well (on the sliding surface sigma = 0; the q2' draw is then unused).
    """
    th_lo = np.array([box.lower.I / box.upper.k, box.lower.MgL / box.upper.k]) / 2.0
    th_hi = np.array([box.upper.I / box.lower.k, box.upper.MgL / box.lower.k]) * 2.0
    t = rng.uniform(0.0, 10.0, n)
    q1, q1dot, q2dot = rng.uniform(-np.pi, np.pi, n), rng.uniform(-3, 3, n), rng.uniform(-5, 5, n)
    states = states_on_surface(system, context, t, q1, q1dot, None if sliding else q2dot,
                               rng.uniform(th_lo, th_hi, (n, 2)))
    if off_surface > 0.0:
        states[system.state_index("q2")] += rng.uniform(-off_surface, off_surface, n)
    return t, states


def box_plants(box: ParameterBox, rng, samples: int, include_corners: bool = True) -> list:
    """The box's 16 corners (optionally) and ``samples`` uniform draws inside it."""
    plants = box.corners() if include_corners else []
    lo, hi = np.array(box.lower.as_tuple()), np.array(box.upper.as_tuple())
    return plants + [PlantParameters(*rng.uniform(lo, hi)) for _ in range(samples)]


@dataclass
class SurfaceCheck:
    """Samples on the sliding surface and V' at each (arrays over samples)."""

    parameters: list          # PlantParameters of each sample
    times: np.ndarray
    states: np.ndarray        # (num_states, N)
    eta: np.ndarray           # eta at each sample (0 on the surface)
    eta_dot: np.ndarray       # eta' (0 on the surface)
    sigma: np.ndarray         # sigma = eta' + phi eta (0 on the surface)
    u: np.ndarray             # the controller's torque
    u_equivalent: np.ndarray  # k0 z - J0 f0: the sliding law's u where sigma = 0
    V_dot_autodiff: np.ndarray
    V_dot_monitor: np.ndarray
    V_dot_theory: np.ndarray  # -k_D e1'^2 - k_D lambda^2 e1^2
    e1: np.ndarray
    e1_dot: np.ndarray


def lyapunov_rate_on_surface(config: KwanYeungConfig = KwanYeungConfig(), *,
                             parameter_samples: int = 8, state_samples: int = 25,
                             include_corners: bool = True, seed: int = 0,
                             box: ParameterBox | None = None,
                             off_surface: float = 0.0) -> SurfaceCheck:
    """V' at random states on the sliding surface for plants across the parameter box.

    Plants from :func:`box_plants`, states from :func:`random_states` on the sliding
    surface sigma = 0 (eta = 0 and eta' = 0). With ``off_surface`` > 0 the states are
    moved off it (eta' then free), so that the exact identity
    V' = -k_D e1'^2 - k_D lambda^2 e1^2 + r eta can be checked there.
    """
    rng = np.random.default_rng(seed)
    box = box or config.box
    system = build_kwan_yeung_diagram(config.replace(allow_outside_box=True))
    context = system.diagram.CreateDefaultContext()
    g = config.gains
    acc = {k: [] for k in ("params", "t", "x", "eta", "ad", "mon", "e1", "e1d", "sigma",
                           "eta_dot", "u", "u_eq")}
    names = system.state_names()
    iq1, iq2 = names.index("q1"), names.index("q2")
    k0, J0 = box.nominal.k, box.nominal.J
    for p in box_plants(box, rng, parameter_samples, include_corners):
        system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context), p)
        t, states = random_states(system, context, rng, state_samples, box, off_surface,
                                  sliding=off_surface == 0.0)
        xdots = time_derivatives(system, context, t, states)
        vals = evaluate_ports(system, context, t, states,
                              ["controller.sliding", "monitor.lyapunov", "estimator.tracking_error"])
        acc["params"] += [p] * len(t)
        acc["t"].append(t)
        acc["x"].append(states)
        acc["ad"].append(lyapunov_rate(system, context, t, states, xdots))
        sl = vals["controller.sliding"]          # [sigma, eta, eta', k_s, f0, u]
        acc["sigma"].append(sl[0])
        acc["eta"].append(sl[1])
        acc["eta_dot"].append(sl[2])
        acc["u"].append(sl[5])
        acc["u_eq"].append(k0 * (states[iq2] - states[iq1]) - J0 * sl[4])
        acc["mon"].append(vals["monitor.lyapunov"][1])
        acc["e1"].append(vals["estimator.tracking_error"][0])
        acc["e1d"].append(vals["estimator.tracking_error"][1])
    cat = {k: np.concatenate(v, axis=-1) for k, v in acc.items() if k != "params"}
    return SurfaceCheck(
        parameters=acc["params"], times=cat["t"], states=cat["x"], eta=cat["eta"],
        V_dot_autodiff=cat["ad"], V_dot_monitor=cat["mon"],
        V_dot_theory=-g.k_D * cat["e1d"] ** 2 - g.k_D * g.lam ** 2 * cat["e1"] ** 2,
        e1=cat["e1"], e1_dot=cat["e1d"], eta_dot=cat["eta_dot"], sigma=cat["sigma"],
        u=cat["u"], u_equivalent=cat["u_eq"])
