"""``flexjoint-drake nlink``: one n-link Case 1 or Case 2 run, summary JSON and figure.

Models: ``two-link`` (the planar 2-link arm of :mod:`flexjoint_drake.rigid.planar`;
the true plant is a perturbed arm inside the +/-3 % base-parameter box, as in
tests/test_nlink.py) or a ``.urdf`` / ``.sdf`` file (the true plant is the
file's arm itself: no inertia mismatch; only J differs, by half the J box).

Desired trajectories: joint i moves 0 -> +/-``--step`` rad (alternating sign)
with a C^4 rest-to-rest segment over 2 s. The run starts with q1(0) = 0.05
rad (alternating sign) off the trajectory and on the sliding surface
(sigma(0) = 0), unless ``--off-surface``.

Gains default to the Case 2 values (k_D = 10, gamma_inv = 1). For Case 1 the
defaults are those rescaled by the stiffness (k_D,i = 10 K_i, gamma_inv =
1 x mean K), which for K = k I is the same closed loop (see
tests/test_nlink.py::test_case1_equals_case2_rescaled_when_k_is_known).

The float-only n-link systems cost a few ms per evaluation: a 2-link run
takes ~2-3 min per simulated second.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..config import ConfigError, TrajectoryConfig

__all__ = ["add_cli_arguments", "cli_main", "run_nlink"]


def add_cli_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="two-link", metavar="two-link|FILE",
                   help="'two-link' (planar 2-link arm) or a .urdf/.sdf file (default two-link)")
    p.add_argument("--case", type=int, choices=(1, 2), default=2,
                   help="1: K known (2.3); 2: K = k I, k unknown (2.14) (default 2)")
    p.add_argument("--stiffness", type=float, nargs="+", default=None, metavar="K",
                   help="joint stiffness [N m/rad]: one value (K = k I) or one per joint "
                        "(Case 1 only); nominal k0 in Case 2, the true k is k0 (1 + --k-error) "
                        "(default 20)")
    p.add_argument("--k-error", type=float, default=0.05,
                   help="Case 2: relative error of the true k against k0, inside the +/-10 %% "
                        "k box (default 0.05)")
    p.add_argument("--motor-inertia", type=float, default=1.0, metavar="J0",
                   help="nominal motor inertia [kg m^2] of every joint (default 1)")
    p.add_argument("--lambda", dest="lam", type=float, default=2.0, help="lambda [1/s] (default 2)")
    p.add_argument("--kd", type=float, default=None,
                   help="k_D (default Case 2: 10; Case 1: 10 K_i)")
    p.add_argument("--gamma-inv", type=float, default=None,
                   help="adaptation gain, every base parameter (default Case 2: 1; Case 1: mean K)")
    p.add_argument("--phi", type=float, default=25.0, help="sliding slope phi [1/s] (default 25)")
    p.add_argument("--boundary-layer", type=float, default=0.1, metavar="DELTA",
                   help="boundary-layer width delta [rad/s] (default 0.1)")
    p.add_argument("--step", type=float, default=0.5,
                   help="size of the desired 2 s rest-to-rest move [rad] (default 0.5)")
    p.add_argument("--off-surface", action="store_true",
                   help="start with q2 = q1, q2' = q1' instead of on the sliding surface")
    p.add_argument("--t-final", type=float, default=0.5, help="duration [s] (default 0.5)")
    p.add_argument("--log-period", type=float, default=0.01, help="logging period [s] (default 0.01)")
    p.add_argument("--accuracy", type=float, default=1e-6, help="integrator accuracy (default 1e-6)")
    p.add_argument("--out", default="results", help="output directory (default ./results)")
    p.add_argument("--name", default=None, help="run name (default nlink_<model>_case<case>)")
    p.add_argument("--no-plot", action="store_true", help="do not write the figure")


def _arms(args):
    from ..rigid import FlexibleArm, MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf
    from .model import NLinkBox
    J0 = args.motor_inertia
    if args.model == "two-link":
        nom = PlanarTwoLinkParameters()
        rigid_nom = MultibodyArm.from_string(planar_two_link_urdf(nom))
        rigid_true = MultibodyArm.from_string(planar_two_link_urdf(nom.replace(m1=1.02, m2=1.02,
                                                                               I1=0.085)))
    else:
        rigid_nom = rigid_true = MultibodyArm.from_file(args.model)
    n = rigid_nom.n
    K = np.array(args.stiffness if args.stiffness is not None else [20.0], dtype=float)
    if K.shape not in ((1,), (n,)):
        raise ConfigError(f"--stiffness takes 1 or {n} values, got {len(K)}")
    if args.case == 2 and K.shape != (1,) and not np.all(K == K[0]):
        raise ConfigError("Case 2 needs K = k I: give one --stiffness (or use --case 1)")
    K = np.broadcast_to(K, (n,)).copy()
    if args.case == 2 and not abs(args.k_error) <= 0.1:
        raise ConfigError(f"--k-error must lie in the +/-10 % k box, got {args.k_error}")
    K_true = K * (1.0 + args.k_error) if args.case == 2 else K
    nominal = FlexibleArm(rigid_nom, J=np.full(n, J0), K=K)
    true = FlexibleArm(rigid_true, J=np.full(n, 1.03 * J0), K=K_true)
    box = NLinkBox.around(rigid_nom.theta(), nominal.J, float(np.mean(K)), theta_rel=0.03,
                          J_rel=0.05, k_rel=0.1)
    return nominal, true, box


def run_nlink(args) -> dict:
    """Build, run and save one n-link run described by parsed ``args``; returns the summary."""
    from .diagram import build_nlink_diagram, simulate_nlink
    from .model import NLinkGains
    if not args.t_final > 0.0 or not args.log_period > 0.0:
        raise ConfigError("--t-final and --log-period must be > 0")
    nominal, true, box = _arms(args)
    n, K = nominal.n, np.asarray(nominal.K, float)
    kd = args.kd if args.kd is not None else (10.0 if args.case == 2 else 10.0 * K)
    gi = args.gamma_inv if args.gamma_inv is not None else (1.0 if args.case == 2 else float(np.mean(K)))
    gains = NLinkGains(case=args.case, lam=args.lam, k_D=kd, gamma_inv=gi, phi=args.phi,
                       delta=args.boundary_layer)
    sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, float(s * args.step)))
            for s in sign]
    system = build_nlink_diagram(true, nominal, box=box, gains=gains, trajectories=traj,
                                 log_period=args.log_period)
    ctx = system.create_context(q1=0.05 * sign, on_surface=not args.off_surface)
    print(f"[nlink] {args.model}, n = {n}, case {args.case}: simulating {args.t_final:g} s ...",
          flush=True)
    res = simulate_nlink(system, args.t_final, ctx, accuracy=args.accuracy)
    e1 = res.block("tracking_error", 0)
    sigma = res.sigma
    delta = np.broadcast_to(args.boundary_layer, (n,))
    reach = []
    for i in range(n):
        hit = np.flatnonzero(np.abs(sigma[:, i]) <= delta[i])
        reach.append(float(res.t[hit[0]]) if len(hit) else None)
    finite = bool(all(np.all(np.isfinite(v)) for v in res.data.values()))
    name = args.name or f"nlink_{Path(args.model).stem}_case{args.case}"
    summary = dict(model=args.model, case=args.case, n=n, t_final=float(res.t[-1]),
                   stiffness=K.tolist(), wall_time=res.wall_time, steps=res.steps, finite=finite,
                   max_abs_e1=np.abs(e1).max(axis=0).tolist(), final_abs_e1=np.abs(e1[-1]).tolist(),
                   max_abs_sigma=np.abs(sigma).max(axis=0).tolist(), reaching_time=reach,
                   V_initial=float(res.V[0]), V_final=float(res.V[-1]),
                   vertex_bound_exhaustive=bool(system.reference.exhaustive))
    if not finite:
        summary = {k: v for k, v in summary.items() if not k.startswith(("max", "final", "V_"))}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    print(json.dumps(summary, indent=2))
    print(f"[nlink] wrote {out / f'{name}.json'}")
    if not args.no_plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        q1d = res.data["q1d"][:, :n]
        fig, axes = plt.subplots(n, 1, figsize=(7, 2.2 * n + 0.8), sharex=True, squeeze=False)
        for i, ax in enumerate(axes[:, 0]):
            ax.plot(res.t, res.q1[:, i], label="q1")
            ax.plot(res.t, q1d[:, i], "--", label="q1d")
            ax.set_ylabel(f"joint {i + 1} [rad]")
            ax.legend(loc="best")
        axes[-1, 0].set_xlabel("t [s]")
        fig.suptitle(f"Kwan-Yeung Case {args.case}, {args.model} (n = {n})")
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=100)
        plt.close(fig)
        print(f"[nlink] wrote {out / f'{name}.png'}")
    return summary


def cli_main(args) -> int:
    from ..rigid.base import ModelError
    try:
        summary = run_nlink(args)
    except ModelError as exc:
        raise ConfigError(str(exc)) from exc
    return 0 if summary["finite"] else 1
