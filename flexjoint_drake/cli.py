"""Command line: ``flexjoint-drake reproduce`` and ``flexjoint-drake simulate``.

Also ``python -m flexjoint_drake ...``. Every option's default is the paper's value.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import (ConfigError, DisturbanceConfig, Gains, INTEGRATORS, InitialState,
                     KwanYeungConfig, PAPER_BOX, SimulationOptions, TRAJECTORY_KINDS, TRUE_PLANT,
                     TrajectoryConfig)
from .estimator import dead_zone_radius

__all__ = ["main", "reproduce", "build_parser", "config_from_args"]


def _run_and_save(config, name, out: Path, plot: bool):
    from .results import write_summary
    from .simulation import simulate
    print(f"[{name}] simulating {config.simulation.t_final:g} s ...", flush=True)
    res = simulate(config, name=name)
    csv_path = res.to_csv(out / name / "trajectory.csv")
    write_summary(out / "summary.json", {name: res.summary()})
    print(res.table())
    print(f"[{name}] wrote {csv_path}")
    if plot:
        import matplotlib.pyplot as plt
        plt.close(res.plot(out / f"{name}.png"))
        print(f"[{name}] wrote {out / f'{name}.png'}")
    return res


def reproduce(out="results", plot: bool = True) -> dict:
    """Reproduce the paper's figures into ``out``; returns the results by run name.

    Runs: ``kwan_yeung`` (the paper's example from the all-zero initial state,
    theta_hat(0) nominal) and ``kwan_yeung_on_surface`` (link on the desired
    trajectory, q1'(0) = q1d'(0) = 1, and q2, q2' set so that sigma(0) = 0).
    """
    from .plotting import plot_runs
    from .results import write_summary
    from .simulation import simulate
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary_path = out / "summary.json"
    if summary_path.exists():
        summary_path.unlink()  # a reproduction starts a fresh summary
    runs = {
        "kwan_yeung": KwanYeungConfig(),
        "kwan_yeung_on_surface": KwanYeungConfig(initial=InitialState(q1dot=1.0, on_surface=True)),
    }
    results = {}
    for name, cfg in runs.items():
        print(f"[{name}] simulating {cfg.simulation.t_final:g} s ...", flush=True)
        res = simulate(cfg, name=name)
        res.to_csv(out / name / "trajectory.csv")
        write_summary(summary_path, {name: res.summary()})
        print(res.table(), flush=True)
        results[name] = res
    if plot:
        import matplotlib.pyplot as plt
        fig = plot_runs(list(results.values()), out / "fig1_kwan_yeung.png")
        plt.close(fig)
        print(f"wrote {out / 'fig1_kwan_yeung.png'}")
    print(f"wrote {summary_path} and {out}/<run>/trajectory.csv")
    return results


def _add_simulation_options(p: argparse.ArgumentParser) -> None:
    g = Gains()
    d = DisturbanceConfig()
    s = SimulationOptions()
    true = TRUE_PLANT
    plant = p.add_argument_group("true plant (must lie in the parameter box unless --allow-outside-box)")
    plant.add_argument("--stiffness", type=float, default=true.k, metavar="K",
                       help=f"true joint stiffness k [N m/rad] (default {true.k})")
    plant.add_argument("--link-inertia", type=float, default=true.I, metavar="I",
                       help=f"true link inertia I [kg m^2] (default {true.I})")
    plant.add_argument("--motor-inertia", type=float, default=true.J, metavar="J",
                       help=f"true motor inertia J [kg m^2] (default {true.J})")
    plant.add_argument("--mgl", type=float, default=true.MgL, metavar="MGL",
                       help=f"true gravity moment MgL [N m] (default {true.MgL})")
    plant.add_argument("--allow-outside-box", action="store_true",
                       help="simulate a true plant outside the parameter box (no reaching guarantee)")
    init = p.add_argument_group("initial state")
    init.add_argument("--q1-0", type=float, default=0.0, help="link angle q1(0) [rad] (default 0)")
    init.add_argument("--q1dot-0", type=float, default=0.0, help="link velocity q1'(0) [rad/s] (default 0)")
    init.add_argument("--q2-0", type=float, default=0.0, help="motor angle q2(0) [rad] (default 0)")
    init.add_argument("--q2dot-0", type=float, default=0.0, help="motor velocity q2'(0) [rad/s] (default 0)")
    init.add_argument("--theta-hat-0", type=float, nargs=2, metavar=("TH1", "TH2"), default=None,
                      help="initial estimates of [I/k, MgL/k] [kg m^2/(N m), rad] "
                           "(default nominal: I0/k0, MgL0/k0 = 0.2, 2)")
    init.add_argument("--on-surface", action="store_true",
                      help="override q2(0), q2'(0) so that eta(0) = eta'(0) = 0, i.e. sigma(0) = 0")
    ctl = p.add_argument_group("controller gains")
    ctl.add_argument("--lambda", dest="lam", type=float, default=g.lam, help=f"lambda [1/s] (default {g.lam})")
    ctl.add_argument("--kd", type=float, default=g.k_D, help=f"k_D (default {g.k_D})")
    ctl.add_argument("--gamma-inv", type=float, nargs=2, metavar=("G1", "G2"), default=list(g.gamma_inv),
                     help=f"adaptation gains g1 g2 (default {g.gamma_inv[0]:g} {g.gamma_inv[1]:g})")
    ctl.add_argument("--phi", type=float, default=g.phi, help=f"sliding slope phi [1/s] (default {g.phi})")
    ctl.add_argument("--boundary-layer", type=float, default=g.delta, metavar="DELTA",
                     help=f"boundary-layer width delta [rad/s] (default {g.delta})")
    ctl.add_argument("--eps", type=float, default=g.eps,
                     help=f"reaching rate eps in sigma sigma' <= -eps|sigma| [rad/s^2] (default {g.eps})")
    ctl.add_argument("--switching", choices=("sat", "sign"), default=g.switching,
                     help="sat(sigma/delta) boundary layer, or the ideal sgn(sigma) simulated with a "
                          "fixed step (default sat)")
    ctl.add_argument("--dead-zone", default="0", metavar="RADIUS|auto",
                     help="Remark 2 dead zone on ||[e1, e1']|| [rad]: a radius, 'auto' for the "
                          "radius from delta/phi, or 0 for none (default 0)")
    dist = p.add_argument_group("disturbance d = offset + amplitude sin(frequency t)")
    dist.add_argument("--disturbance-amplitude", type=float, default=d.amplitude,
                      help=f"[N m] (default {d.amplitude})")
    dist.add_argument("--disturbance-frequency", type=float, default=d.frequency,
                      help=f"[rad/s] (default {d.frequency})")
    dist.add_argument("--disturbance-offset", type=float, default=d.offset, help=f"[N m] (default {d.offset})")
    traj = p.add_argument_group("desired trajectory")
    traj.add_argument("--trajectory", choices=TRAJECTORY_KINDS, default="exponential",
                      help="exponential: 1 - exp(-t) (the paper's); sinusoid: A sin(w t); "
                           "waypoints: C^4 rest-to-rest segments (default exponential)")
    traj.add_argument("--amplitude", type=float, default=0.5, help="sinusoid amplitude A [rad] (default 0.5)")
    traj.add_argument("--frequency", type=float, default=1.0, help="sinusoid frequency w [rad/s] (default 1)")
    sim = p.add_argument_group("simulation")
    sim.add_argument("--t-final", type=float, default=s.t_final, help=f"duration [s] (default {s.t_final})")
    sim.add_argument("--log-period", type=float, default=s.log_period,
                     help=f"logging period [s] (default {s.log_period}); the integrator stops at each log time")
    sim.add_argument("--integrator", choices=INTEGRATORS, default=s.integrator,
                     help=f"Drake integration scheme (default {s.integrator})")
    sim.add_argument("--accuracy", type=float, default=s.accuracy,
                     help=f"error-control accuracy (default {s.accuracy})")
    sim.add_argument("--fixed-step", type=float, default=None,
                     help="fixed step [s] without error control (default: error control; "
                          "sign switching uses 2e-4)")
    out = p.add_argument_group("output")
    out.add_argument("--out", default="results", help="output directory (default ./results)")
    out.add_argument("--name", default="simulate", help="run name in summary.json (default simulate)")
    out.add_argument("--no-plot", action="store_true", help="do not write the figure")


def config_from_args(a: argparse.Namespace) -> KwanYeungConfig:
    """The :class:`KwanYeungConfig` that ``simulate``'s options describe."""
    gains = Gains(lam=a.lam, k_D=a.kd, gamma_inv=tuple(a.gamma_inv), phi=a.phi,
                  delta=a.boundary_layer, eps=a.eps, switching=a.switching)
    if a.dead_zone == "auto":
        gains = gains.replace(dead_zone=dead_zone_radius(gains))
    else:
        try:
            dz = float(a.dead_zone)
        except ValueError:
            raise ConfigError(f"--dead-zone must be a number or 'auto', got {a.dead_zone!r}") from None
        gains = gains.replace(dead_zone=dz)
    plant = TRUE_PLANT.replace(I=a.link_inertia, J=a.motor_inertia, MgL=a.mgl, k=a.stiffness)
    return KwanYeungConfig(
        plant=plant, box=PAPER_BOX, gains=gains,
        initial=InitialState(q1=a.q1_0, q1dot=a.q1dot_0, q2=a.q2_0, q2dot=a.q2dot_0,
                             theta_hat=tuple(a.theta_hat_0) if a.theta_hat_0 else None,
                             on_surface=a.on_surface),
        disturbance=DisturbanceConfig(amplitude=a.disturbance_amplitude,
                                      frequency=a.disturbance_frequency,
                                      offset=a.disturbance_offset),
        trajectory=TrajectoryConfig(kind=a.trajectory, amplitude=a.amplitude, frequency=a.frequency),
        simulation=SimulationOptions(t_final=a.t_final, log_period=a.log_period,
                                     integrator=a.integrator, accuracy=a.accuracy,
                                     fixed_step=a.fixed_step),
        allow_outside_box=a.allow_outside_box)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flexjoint-drake", allow_abbrev=False,
        description="Kwan & Yeung (1993) robust adaptive sliding control of a flexible joint, "
                    "simulated as a Drake diagram.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reproduce", help="reproduce the paper's figures (Fig. 1) into --out",
                       description="Simulate Section 3's one-link example and write "
                                   "fig1_kwan_yeung.png, summary.json and <run>/trajectory.csv.")
    r.add_argument("--out", default="results", help="output directory (default ./results)")
    r.add_argument("--no-plot", action="store_true", help="do not write figures")
    s = sub.add_parser("simulate", help="one configurable simulation", allow_abbrev=False,
                       description="One closed-loop run; writes <out>/<name>/trajectory.csv, "
                                   "<out>/<name>.png and the run in <out>/summary.json.")
    _add_simulation_options(s)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "reproduce":
            reproduce(args.out, plot=not args.no_plot)
        elif args.command == "simulate":
            cfg = config_from_args(args)
            res = _run_and_save(cfg, args.name, Path(args.out), plot=not args.no_plot)
            return 1 if res.diverged else 0
    except ConfigError as exc:
        print(f"flexjoint-drake: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
