"""Command line: ``flexjoint-drake reproduce``, ``simulate``, ``stability-map``, ``montecarlo``,
``two-link-example``, ``cache`` (``nlink`` is an alias of ``simulate --model two-link``).

Also ``python -m flexjoint_drake ...``. Every option's default is the paper's value.
"""

from __future__ import annotations

import argparse
import difflib
import re
import sys
from pathlib import Path

from .config import (ConfigError, DisturbanceConfig, Gains, InitialState,
                     KwanYeungConfig, PAPER_BOX, SimulationOptions, TRUE_PLANT,
                     TrajectoryConfig)
from .results import check_writable
from .estimator import dead_zone_radius
from .analysis import nominal_stiffness_box
from .closed_loop import simulate
from . import __version__
from ._process import freeze_long_lived, own_process
from .simulate_options import ONE_LINK, add_simulate_arguments, dead_zone_value, resolve
from .spong import SpongConfig, SpongGains

__all__ = ["main", "reproduce", "build_parser", "config_from_args", "stability_map_command"]


def _print(line: str) -> None:
    print(line, flush=True)


def run_title(config, name: str) -> str:
    """A figure title that says which run it shows (controller, stiffness, switching, start)."""
    start = ("on-surface start" if config.initial.on_surface else
             f"start q1(0) = {config.initial.q1:g} rad, q1'(0) = {config.initial.q1dot:g} rad/s")
    return (f"Kwan-Yeung controller, run {name}: k = {config.plant.k:g} N m/rad, "
            f"{config.gains.switching} switching, {start}")


def _run_and_save(config, name, out: Path, plot: bool):
    from .results import write_summary
    print(f"[{name}] simulating {config.simulation.t_final:g} s ...", flush=True)
    res = simulate(config, name=name, progress=_print)
    from .analysis import eigenvalue_record
    res.extra.update(eigenvalue_record(config))
    csv_path = res.to_csv(out / name / "trajectory.csv")
    write_summary(out / "summary.json", {name: res.summary()})
    print(res.table())
    print(f"[{name}] wrote {csv_path}")
    if plot:
        import matplotlib.pyplot as plt
        if res.controller == "spong":
            from .spong import plot_fig2
            plt.close(plot_fig2([res], out / f"{name}.png", title=f"Spong's controller: {name}"))
        else:
            plt.close(res.plot(out / f"{name}.png", title=run_title(config, name)))
        print(f"[{name}] wrote {out / f'{name}.png'}")
    return res


def reproduce(out="results", plot: bool = True) -> dict:
    """Reproduce the paper's figures into ``out``; returns the results by run name.

    Runs: ``kwan_yeung`` (the paper's example from the all-zero initial state,
    theta_hat(0) nominal) and ``kwan_yeung_on_surface`` (link on the desired
    trajectory, q1'(0) = q1d'(0) = 1, and q2, q2' set so that sigma(0) = 0);
    then the Fig. 2 comparison ``spong_k7.5``, ``spong_k1600``,
    ``kwan_yeung_k1600`` (:mod:`flexjoint_drake.comparison`, ``fig2_spong.png``).
    Every run's summary has ``closed_loop_eigenvalues`` (:mod:`flexjoint_drake.analysis`).
    """
    from .analysis import eigenvalue_record
    from .comparison import run_comparison
    from .plotting import plot_runs
    from .results import write_summary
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
        res = simulate(cfg, name=name, progress=_print)
        res.extra.update(eigenvalue_record(cfg))
        res.to_csv(out / name / "trajectory.csv")
        write_summary(summary_path, {name: res.summary()})
        print(res.table(), flush=True)
        results[name] = res
    if plot:
        import matplotlib.pyplot as plt
        fig = plot_runs(list(results.values()), out / "fig1_kwan_yeung.png")
        plt.close(fig)
        print(f"wrote {out / 'fig1_kwan_yeung.png'}")
    results.update(run_comparison(out, summary_path, plot=plot, reference=results["kwan_yeung"]))
    print(f"wrote {summary_path} and {out}/<run>/trajectory.csv")
    return results


def config_from_args(a: argparse.Namespace) -> KwanYeungConfig | SpongConfig:
    """The :class:`KwanYeungConfig` (or, ``--controller spong``, :class:`SpongConfig`)
    that ``simulate``'s parsed options describe (``--model one-link``)."""
    kind, a = resolve(a)
    if kind != ONE_LINK:
        raise ConfigError(f"--model {a.model} is an n-link arm: run it with run_nlink")
    gains = Gains(lam=a.lam, k_D=a.kd, gamma_inv=tuple(a.gamma_inv), phi=a.phi,
                  delta=a.boundary_layer, eps=a.eps, switching=a.switching)
    spong = getattr(a, "controller", "kwan-yeung") == "spong"
    dead_zone = dead_zone_value(a.dead_zone)
    if spong and dead_zone == "auto":
        raise ConfigError("--dead-zone auto is the Kwan-Yeung boundary-layer radius; "
                          "give a radius for --controller spong")
    gains = gains.replace(dead_zone=dead_zone_radius(gains) if dead_zone == "auto" else dead_zone)
    plant = TRUE_PLANT.replace(I=a.link_inertia, J=a.motor_inertia, MgL=a.mgl, k=a.stiffness)
    box = PAPER_BOX if getattr(a, "box_k0", None) is None else nominal_stiffness_box(a.box_k0)
    if spong:
        gains = SpongGains(lam=a.lam, K_D=a.spong_kd, gamma_inv=tuple(a.gamma_inv), Kv=a.kv,
                           zeta_f=a.zeta_f, dead_zone=gains.dead_zone)
    return (SpongConfig if spong else KwanYeungConfig)(
        plant=plant, box=box, gains=gains,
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
    p = _Parser(
        prog="flexjoint-drake", allow_abbrev=False,
        description="Kwan & Yeung (1993) robust adaptive sliding control of a flexible joint, "
                    "simulated as a Drake diagram.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser("reproduce", help="reproduce the paper's figures (Fig. 1, Fig. 2) into --out",
                       description="Simulate Section 3's one-link example with Kwan-Yeung's and "
                                   "Spong's controllers and write fig1_kwan_yeung.png, "
                                   "fig2_spong.png, summary.json and <run>/trajectory.csv.")
    r.add_argument("--out", default="results", help="output directory (default ./results)")
    r.add_argument("--no-plot", action="store_true", help="do not write figures")
    s = sub.add_parser("simulate", help="one closed-loop run of any arm (one-link, two-link, URDF/SDF)",
                       allow_abbrev=False,
                       description="One closed-loop run of the arm --model; writes "
                                   "<out>/<name>/trajectory.csv, <out>/<name>.png and the run in "
                                   "<out>/summary.json, and prints its table. Options of one kind "
                                   "of arm only are grouped at the end. (Alias: `nlink`, with "
                                   "--model two-link by default.)")
    add_simulate_arguments(s)
    m = sub.add_parser("stability-map", allow_abbrev=False,
                       help="sweep the joint stiffness: closed-loop eigenvalues and divergence",
                       description="For each k (log-spaced) and both controllers: linearise the "
                                   "closed loop at its settled operating point (largest real part "
                                   "of the eigenvalues, estimates frozen and with adaptation) and "
                                   "run the paper's task; writes stability_map.json and "
                                   "stability_map.png into --out.")
    m.add_argument("--k-min", type=float, default=2.0, help="smallest stiffness [N m/rad] (default 2)")
    m.add_argument("--k-max", type=float, default=5000.0,
                   help="largest stiffness [N m/rad] (default 5000)")
    m.add_argument("--points", type=int, default=13, help="number of k values (default 13)")
    m.add_argument("--spong-kd", type=float, default=SpongGains().K_D, metavar="K_D",
                   help=f"Spong's K_D [N m s/rad] (default {SpongGains().K_D:g})")
    m.add_argument("--kv", type=float, default=None,
                   help="Spong's fixed Kv [N m s/rad] (default: critical fast damping at each k0)")
    m.add_argument("--zeta-f", type=float, default=SpongGains().zeta_f,
                   help="fast-mode damping ratio when --kv is not given (default 1)")
    m.add_argument("--t-final", type=float, default=10.0,
                   help="duration of each nonlinear run [s] (default 10)")
    m.add_argument("--no-simulate", action="store_true",
                   help="eigenvalues only (no nonlinear runs; a few seconds in all)")
    m.add_argument("--out", default="results", help="output directory (default ./results)")
    _add_montecarlo_parser(sub)
    _add_example_parser(sub)
    _add_cache_parser(sub)
    return p


def _add_example_parser(sub) -> None:
    ex = sub.add_parser("two-link-example", allow_abbrev=False,
                        help="the planar 2-link arm, Cases 1-3 side by side (two_link_cases.png)",
                        description="One true planar 2-link arm (masses +1.5 %, link-1 inertia +1.4 %, motor inertias "
                                    "+3 %, K = 21 I, torque ripple 0.5 sin(t + i) N m) tracking "
                                    "rest-to-rest moves with each case's controller, each told "
                                    "what its case allows. Writes two_link_cases.png, "
                                    "summary.json (runs two_link_case1..3) and "
                                    "<run>/trajectory.csv into --out. The derivations: "
                                    "flexjoint_drake/two_link_example.py.")
    ex.add_argument("--t-final", type=float, default=8.0, help="duration [s] (default 8)")
    ex.add_argument("--cases", type=int, nargs="+", choices=(1, 2, 3), default=[1, 2, 3],
                    help="which cases (default 1 2 3)")
    ex.add_argument("--out", default="results", help="output directory (default ./results)")
    ex.add_argument("--no-plot", action="store_true", help="do not write the figure")


def _alias(argv: list) -> list:
    """``nlink ...`` is ``simulate --model two-link ...`` (its --model defaults to two-link)."""
    if argv and argv[0] == "nlink":
        model = any(a in ("--model", "--model-file") or a.startswith(("--model=", "--model-file="))
                    for a in argv[1:])
        return ["simulate"] + ([] if model else ["--model", "two-link"]) + argv[1:]
    return argv


def _add_cache_parser(sub) -> None:
    c = sub.add_parser("cache", allow_abbrev=False,
                       help="the compiled n-link laws' cache: where, how large; prune or clear it",
                       description="The n-link control laws are compiled to C once per machine "
                                   "and arm and kept in $FLEXJOINT_DRAKE_CACHE (default "
                                   "~/.cache/flexjoint_drake). Without options: print its size. "
                                   "Libraries not loaded for 30 days are removed whenever another "
                                   "is compiled.")
    g = c.add_mutually_exclusive_group()
    g.add_argument("--prune", type=float, metavar="DAYS",
                   help="remove the libraries not loaded for DAYS days")
    g.add_argument("--clear", action="store_true", help="remove every library")


def cache_command(args) -> dict:
    """Run ``flexjoint-drake cache`` with parsed ``args``; returns the cache's info after it."""
    from . import compile_cache
    if args.prune is not None and not args.prune >= 0.0:
        raise ConfigError(f"--prune must be >= 0 days, got {args.prune}")
    if args.clear or args.prune is not None:
        removed = compile_cache.prune_cache(0.0 if args.clear else args.prune)
        print(f"removed {removed} compiled librar{'y' if removed == 1 else 'ies'}")
    info = compile_cache.cache_info()
    print(f"{info['dir']}: {info['files']} compiled librar{'y' if info['files'] == 1 else 'ies'}, "
          f"{info['bytes'] / 1e6:.1f} MB" + (f", least recently used {info['oldest_days']:.1f} "
                                              "days ago" if info["files"] else ""))
    return info


def _add_montecarlo_parser(sub) -> None:
    from .study.cli import add_cli_arguments
    mc = sub.add_parser("montecarlo", allow_abbrev=False,
                        help="Monte Carlo study over the parameter box (samples.csv, summary.json, "
                             "figures)",
                        description="Simulate --samples plants drawn from the parameter box "
                                    "(uniform by default), in batches (one diagram per batch), "
                                    "serially, on all cores or on a Dask cluster; the same --seed "
                                    "gives the same samples.csv byte for byte. Ctrl-C leaves a "
                                    "consistent study; --resume finishes it.")
    add_cli_arguments(mc)


def stability_map_command(args) -> dict:
    """Run ``flexjoint-drake stability-map`` with parsed ``args``; returns the map."""
    import numpy as np
    from .analysis import save_stability_map, stability_map
    if not 0.0 < args.k_min < args.k_max:
        raise ConfigError(f"need 0 < --k-min < --k-max, got {args.k_min} and {args.k_max}")
    if args.points < 2:
        raise ConfigError(f"--points must be >= 2, got {args.points}")
    gains = SpongGains(K_D=args.spong_kd, Kv=args.kv, zeta_f=args.zeta_f)
    ks = np.geomspace(args.k_min, args.k_max, args.points)
    print(f"stability map: {args.points} stiffnesses in [{args.k_min:g}, {args.k_max:g}] N m/rad, "
          f"2 controllers{'' if args.no_simulate else f', {args.t_final:g} s runs'}", flush=True)
    result = stability_map(ks, spong_gains=gains, simulate=not args.no_simulate,
                           simulation=SimulationOptions(t_final=args.t_final),
                           progress=lambda msg: print(msg, flush=True))
    json_path, png_path = save_stability_map(result, args.out)
    for name, k in result["threshold"].items():
        print(f"{name}: " + ("unstable at the stiffest k of the sweep" if k is None else
                             f"linearly stable (estimates frozen) for every swept k >= {k:.4g} N m/rad"))
    print(f"wrote {json_path} and {png_path}")
    return result


class _Parser(argparse.ArgumentParser):
    """argparse with "did you mean" for a mistyped option (exit status 2, as argparse's)."""

    #: The sub-command of the command line being parsed (set by :func:`main`), whose options
    #: a "did you mean" suggests first.
    command = None

    def error(self, message):
        match = re.search(r"unrecognized arguments: (\S+)", message)
        if match:
            word = match.group(1).split("=")[0]
            own = [s for a in self._actions for s in a.option_strings]
            others: dict = {}
            for sub in self._subparsers._group_actions if self._subparsers else ():
                for name, parser in getattr(sub, "choices", {}).items():
                    options = [s for a in parser._actions for s in a.option_strings]
                    if name == self.command:
                        own += options
                    else:
                        for o in options:
                            others.setdefault(o, name)
            close = difflib.get_close_matches(word, own, n=1)
            if close:
                message += f" (did you mean {close[0]}?)"
            else:
                close = difflib.get_close_matches(word, list(others), n=1)
                if close:
                    message += (f" ({close[0]} is an option of `{others[close[0]]}`, not of "
                                f"`{self.command}`)" if self.command else
                                f" (did you mean {close[0]}?)")
        super().error(message)


def main(argv=None) -> int:
    if argv is None:                # the console command: this process is the command's
        own_process()
    argv = _alias(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    commands = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)][0].choices
    parser.command = next((a for a in argv if a in commands), None)
    args = parser.parse_args(argv)
    freeze_long_lived()             # the imports' objects live as long as this process
    try:
        out = getattr(args, "out", None)
        if out is not None and args.command in ("reproduce", "simulate", "montecarlo",
                                                "two-link-example", "stability-map"):
            check_writable(out)
        if args.command == "reproduce":
            reproduce(args.out, plot=not args.no_plot)
        elif args.command == "stability-map":
            stability_map_command(args)
        elif args.command == "simulate":
            kind, resolved = resolve(args)
            if kind != ONE_LINK:
                from .simulate_arm import cli_main as nlink_main
                return nlink_main(resolved)
            cfg = config_from_args(args)
            res = _run_and_save(cfg, resolved.name, Path(resolved.out), plot=not resolved.no_plot)
            return 1 if res.diverged else 0
        elif args.command == "montecarlo":
            from .study.cli import cli_main
            return cli_main(args)
        elif args.command == "cache":
            cache_command(args)
        elif args.command == "two-link-example":
            from .two_link_example import run_example
            if not args.t_final > 0.0:
                raise ConfigError(f"--t-final must be > 0, got {args.t_final}")
            results = run_example(args.t_final, cases=tuple(args.cases), out=args.out,
                                  plot=not args.no_plot)
            return 1 if any(res.diverged for res, _ in results.values()) else 0
    except ConfigError as exc:
        print(f"flexjoint-drake: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
