"""The 2-link example: the planar arm tracking rest-to-rest joint moves, Cases 1, 2 and 3 side by side.

One true arm for all three cases, so each case's assumption holds and the
runs compare the controllers, not the plants:

* true arm: the planar 2-link arm with link masses +1.5 % and link-1 inertia
  +1.4 % against the nominal model (base parameters within 1.5 %), motor
  inertias J = 1.03 J0, stiffness K = 21 I N m/rad, torque ripple
  d_i = 0.5 sin(t + i) N m at each motor;
* Case 1 knows K = 21 I exactly; Case 2 has k0 = 20 in [18, 22] (K = k I,
  k unknown) and a +/-3 % base-parameter box; Case 3 has K0 = diag(20, 20),
  each K_i in [18.8, 21.2], unknown, and a +/-2 % box (Case 3's box is the
  interval quotient of the theta_r and K bounds, and on the +/-3 %, +/-10 %
  box of Case 2 D1_hat turns singular near the stretched arm,
  q2 = 0: see craig.certify_invertible_over_box);
* desired moves: joint 1 0 -> 0.6 -> -0.3 -> 0 rad, joint 2 0 -> -0.5 -> 0.4
  -> 0 rad, C^4 rest-to-rest segments of 2 s each (then held);
* start at rest on the trajectory with the motors pre-tensioned against
  gravity (q2 = q1 + zd(0), so eta(0) = 0) and at rest (q2' = 0): sigma(0) =
  -zd'(0) is small but not 0, and the reaching phase is short. (Starting
  exactly on the surface would need q2'(0) = zd'(0) = -K_D q1''(0), a motor
  velocity step whose first instant costs a torque spike of ~1e4 N m.)

``flexjoint-drake two-link-example --out DIR`` runs it and writes
``two_link_cases.png``, ``summary.json`` (runs ``two_link_case1`` ...) and a
``trajectory.csv`` per run.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .closed_loop import build_closed_loop, simulate
from .config import DisturbanceConfig, SimulationOptions, TrajectoryConfig
from .nlink.config import NLinkConfig

__all__ = ["example_arms", "example_config", "build_example", "run_example", "plot_cases", "CASES"]

CASES = (1, 2, 3)


def true_links(nom):
    """The true links: masses +1.5 %, link-1 inertia 0.0845 (nominal 1/12)."""
    return nom.replace(m1=1.015, m2=1.015, I1=0.0845)
K_TRUE = 21.0
K_NOMINAL = 20.0
TRAJECTORIES = (TrajectoryConfig(kind="waypoints", times=(0.0, 2.0, 4.0, 6.0), waypoints=(0.0, 0.6, -0.3, 0.0)),
                TrajectoryConfig(kind="waypoints", times=(0.0, 2.0, 4.0, 6.0), waypoints=(0.0, -0.5, 0.4, 0.0)))
RIPPLE = tuple(DisturbanceConfig(amplitude=0.5, frequency=1.0, phase=float(i)) for i in range(2))
#: Per-case gains: Case 1 works on the torque scale (k_D, gamma_inv times K; the same closed
#: loop as Case 2 for K = k I), Case 3 on Craig's (Kp = lambda^2, Kv = 2 lambda, see simulate_arm).
GAINS = {1: dict(k_D=10.0 * K_TRUE, gamma_inv=K_TRUE), 2: dict(k_D=10.0, gamma_inv=1.0),
         3: dict(gamma_inv=0.005, kp=100.0, kv=20.0)}


def example_arms(case: int):
    """(true arm, nominal arm, box) of the example for ``case``."""
    from .rigid import FlexibleArm, MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf
    from .nlink.craig import Case3Box
    from .nlink.model import NLinkBox
    nom = PlanarTwoLinkParameters()
    rigid_nom = MultibodyArm.from_string(planar_two_link_urdf(nom))
    rigid_true = MultibodyArm.from_string(planar_two_link_urdf(true_links(nom)))
    J0 = np.ones(2)
    K_nom = K_TRUE if case == 1 else K_NOMINAL
    nominal = FlexibleArm(rigid_nom, J=J0, K=K_nom)
    true = FlexibleArm(rigid_true, J=1.03 * J0, K=K_TRUE)
    theta0 = rigid_nom.theta()
    if case == 3:
        box = Case3Box.around(theta0, J0, [K_NOMINAL] * 2, theta_rel=0.02, J_rel=0.05, k_rel=0.06)
    else:
        box = NLinkBox.around(theta0, J0, K_nom, theta_rel=0.03, J_rel=0.05, k_rel=0.1)
    return true, nominal, box


def example_config(case: int, t_final: float = 8.0, log_period: float = 0.01, lam: float = 2.0,
                   delta: float = 0.1) -> NLinkConfig:
    """The :class:`~flexjoint_drake.nlink.NLinkConfig` of the example for ``case``.

    ``t_final`` [s] and ``log_period`` [s] of the run; ``lam`` [1/s] and ``delta`` [rad/s]
    the gains lambda and the boundary layer. The start is ``rest``: pre-tension,
    q2 = q1 + zd(0) (eta(0) = 0), motors at rest (q2' = 0, so sigma(0) = -zd'(0)).
    The integration is simulate_nlink's default (RK3, accuracy 1e-4).
    """
    from .nlink.model import NLinkGains
    true, nominal, box = example_arms(case)
    gains = NLinkGains(case=case, lam=lam, delta=delta, **GAINS[case])
    return NLinkConfig(true_arm=true, nominal_arm=nominal, box=box, gains=gains,
                       trajectories=TRAJECTORIES, disturbances=RIPPLE, start="rest",
                       simulation=SimulationOptions(t_final=t_final, log_period=log_period,
                                                    accuracy=1e-4))


def build_example(case: int, log_period: float = 0.01, lam: float = 2.0, delta: float = 0.1):
    """(NLinkDiagram, context) of the example for ``case``, ready to simulate."""
    config = example_config(case, log_period=log_period, lam=lam, delta=delta)
    system = build_closed_loop(config, log_period=log_period)
    # pre-tension: q2 = q1 + zd(0) (eta(0) = 0), motors at rest (q2' = 0, so sigma(0) = -zd'(0))
    return system, system.create_context(pretension=True)


def run_example(t_final: float = 8.0, cases=CASES, out=None, log_period: float = 0.01,
                plot: bool = True, progress=print) -> dict:
    """Simulate each case for ``t_final`` s; returns {case: (Result, NLinkDiagram)}.

    Each run is :func:`example_config` through :func:`flexjoint_drake.simulate`.
    With ``out``: writes ``summary.json`` (runs ``two_link_case<c>``), each run's
    ``trajectory.csv`` and ``two_link_cases.png``.
    """
    results = {}
    for case in cases:
        config = example_config(case, t_final=t_final, log_period=log_period)
        system = build_closed_loop(config, log_period=log_period)
        start = time.perf_counter()
        if progress:
            progress(f"[two-link] Case {case}: simulating {t_final:g} s ...")
        res = simulate(config, system=system, progress=progress or None)
        if progress:
            progress(f"[two-link] Case {case}: {res.steps} steps, {time.perf_counter() - start:.1f} s wall"
                     + (f"; DIVERGED at t = {res.divergence_time:.4g} s: {res.divergence_reason}"
                        if res.diverged else ""))
        results[case] = (res, system)
    if out is not None:
        from .results import write_summary
        out = Path(out)
        runs = {}
        for case, (res, system) in results.items():
            name = f"two_link_case{case}"
            res.to_csv(out / name / "trajectory.csv")
            runs[name] = res.summary()
        write_summary(out / "summary.json", runs)
        if plot:
            import matplotlib.pyplot as plt
            fig = plot_cases(results)
            fig.savefig(out / "two_link_cases.png", dpi=110)
            plt.close(fig)
            if progress:
                progress(f"[two-link] wrote {out / 'two_link_cases.png'} and {out / 'summary.json'}")
    return results


def plot_cases(results: dict):
    """q1 against q1d, e1 per joint, u per joint, V and max_i |sigma_i| for each case
    (columns: joints). One legend above the panels names the cases and q1d; the torque
    axes are kept on the body of the signals (:func:`~flexjoint_drake.plotting.clip_spikes`:
    the start-up peaks are marked, their values in the panel's legend); V and |sigma| are
    on log axes (each decays by decades)."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from .plotting import clip_spikes, clipped_legend, tight_layout, top_title
    fig, axes = plt.subplots(4, 2, figsize=(11, 10), sharex=True)
    styles = {1: "-", 2: "--", 3: ":"}
    colors = {1: "C0", 2: "C1", 3: "C2"}
    torques = [[], []]
    first = True
    for case, (res, _) in results.items():
        q1d, e1, u = res.block("q1d", 0), res.block("tracking_error", 0), res.block("sliding", 5)
        line = dict(ls=styles[case], color=colors[case])
        for i in range(res.n):
            if first:
                axes[0, i].plot(res.t, q1d[:, i], color="0.6", lw=3)
            axes[0, i].plot(res.t, res.q1[:, i], **line)
            axes[1, i].plot(res.t, e1[:, i], **line)
            axes[2, i].plot(res.t, u[:, i], **line)
            torques[i].append((res.t, u[:, i], colors[case], f"Case {case}"))
        axes[3, 0].semilogy(res.t, np.maximum(res.V, 1e-300), **line)
        axes[3, 1].semilogy(res.t, np.maximum(np.abs(res.sigma).max(axis=1), 1e-300), **line)
        first = False
    for i in range(2):
        axes[0, i].set_title(f"joint {i + 1}")
        axes[0, i].set_ylabel("q1, q1d [rad]")
        axes[1, i].set_ylabel("e1 [rad]")
        axes[2, i].set_ylabel("u [N m]")
        marks = clip_spikes(axes[2, i], torques[i], " N m")
        if marks:
            clipped_legend(axes[2, i], marks, " N m", loc="best")
    axes[3, 0].set_ylabel("V (each case's own; log)")
    axes[3, 1].set_ylabel("max_i |sigma_i| [rad/s] (log)")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    handles = [Line2D([], [], color="0.6", lw=3, label="q1d")]
    handles += [Line2D([], [], ls=styles[c], color=colors[c], label=f"Case {c}") for c in results]
    fig.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=9,
               frameon=False, bbox_to_anchor=(0.5, 1.0 - 0.45 / fig.get_figheight()))
    top_title(fig, "Planar 2-link flexible-joint arm: Kwan-Yeung Cases 1-3, parameter "
                   "uncertainty, torque ripple 0.5 N m")
    tight_layout(fig, rect=(0.0, 0.0, 1.0, 1.0 - 0.45 / fig.get_figheight()))
    return fig
