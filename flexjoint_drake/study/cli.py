"""Command line ``flexjoint-drake montecarlo`` (wired in :mod:`flexjoint_drake.cli`):
its options (:func:`add_cli_arguments`), the spec they describe
(:func:`spec_from_args`) and the command (:func:`cli_main`).
"""

from __future__ import annotations

from pathlib import Path

from ..config import NAMES, ConfigError, KwanYeungConfig, SimulationOptions
from ..ensemble import ENSEMBLE_FIXED_STEP
from .backends import BACKENDS
from .distributions import parse_distribution
from .run import MAX_AUTO_BATCH, run_study
from .spec import CONTROLLERS, StudySpec

__all__ = ["add_cli_arguments", "spec_from_args", "cli_main"]


def add_cli_arguments(p) -> None:
    """The options of ``flexjoint-drake montecarlo`` (added to the sub-parser ``p``)."""
    s = SimulationOptions()
    p.add_argument("--samples", type=int, default=1000, help="number of plant samples (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="study seed; sample i's seed derives from "
                                                      "(seed, i) (default 0)")
    p.add_argument("--controller", choices=("kwan-yeung", "spong", "both"), default="kwan-yeung",
                   help="controller(s) run on the same samples (default kwan-yeung)")
    p.add_argument("--backend", choices=BACKENDS, default="processes",
                   help="serial (this process), processes (all cores) or dask (default processes)")
    p.add_argument("--workers", type=int, default=None, help="parallel workers (default: all cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="Dask scheduler address, e.g. tcp://HOST:8786 (implies --backend dask; "
                        "default with --backend dask: a local cluster of --workers processes)")
    p.add_argument("--batch-size", type=int, default=None, metavar="B",
                   help=f"samples per diagram (default: samples / workers, at most {MAX_AUTO_BATCH}); "
                        "results do not depend on it")
    p.add_argument("--param", action="append", default=[], metavar="NAME=DIST",
                   help="distribution of I, J, MgL or k: uniform (the box, the default), "
                        "uniform:LO:HI, normal:MEAN:STD (truncated to the box), "
                        "normal:MEAN:STD:LO:HI, fixed:VALUE; repeatable")
    p.add_argument("--allow-outside-box", action="store_true",
                   help="let distributions leave the parameter box (invalid draws become error rows)")
    p.add_argument("--t-final", type=float, default=s.t_final, help=f"duration [s] (default {s.t_final:g})")
    p.add_argument("--fixed-step", type=float, default=ENSEMBLE_FIXED_STEP,
                   help=f"fixed RK3 step [s] (default {ENSEMBLE_FIXED_STEP:g})")
    p.add_argument("--resume", action="store_true", help="continue the study in --out, skipping "
                                                         "finished samples")
    p.add_argument("--overwrite", action="store_true", help="replace a study already in --out")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-plot", action="store_true", help="do not write figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def spec_from_args(a) -> StudySpec:
    """The :class:`StudySpec` that ``montecarlo``'s options describe."""
    dists = {}
    for item in a.param:
        name, sep, text = item.partition("=")
        if not sep or name.strip() not in NAMES:
            raise ConfigError(f"--param must be NAME=DIST with NAME in {list(NAMES)}, got {item!r}")
        dists[name.strip()] = parse_distribution(text)
    controllers = CONTROLLERS if a.controller == "both" else (a.controller,)
    base = KwanYeungConfig(simulation=SimulationOptions(t_final=a.t_final))
    return StudySpec(samples=a.samples, seed=a.seed, distributions=dists, controllers=controllers,
                     base=base, fixed_step=a.fixed_step, allow_outside_box=a.allow_outside_box)


def cli_main(a) -> int:
    """Run ``flexjoint-drake montecarlo`` with parsed options; 0 done, 130 interrupted."""
    spec = spec_from_args(a)
    backend = "dask" if a.scheduler else a.backend
    print(f"montecarlo: {spec.samples} samples, seed {spec.seed}, controllers "
          f"{', '.join(spec.controllers)}, {spec.base.simulation.t_final:g} s each, backend "
          f"{backend}" + (f" ({a.scheduler})" if a.scheduler else ""), flush=True)
    try:
        summary = run_study(spec, a.out, backend=backend, workers=a.workers,
                            batch_size=a.batch_size, scheduler=a.scheduler, resume=a.resume,
                            overwrite=a.overwrite, progress=not a.no_progress, plot=not a.no_plot)
    except KeyboardInterrupt:
        return 130
    for c in spec.controllers:
        n = summary["counts"][c]
        q = summary["quantiles"][c]
        med = q["max_abs_e1_last_second"].get("q50")
        q95 = q["max_abs_e1_last_second"].get("q95")
        print(f"  {c}: ok {n['ok']}, diverged {n['diverged']}, error {n['error']}; "
              f"max|e1| last second median {_num(med)}, 95 % {_num(q95)} rad; "
              f"max|u| 95 % {_num(q['max_abs_u'].get('q95'))} N m")
    t = summary["timing"]
    print(f"  {t['samples_this_run']} samples in {t['wall_time_s']:.1f} s "
          f"({_num(summary['samples_per_s'])} samples/s, {t['workers']} workers, batch size "
          f"{t['batch_size']})")
    print(f"wrote {Path(a.out) / 'samples.csv'}, summary.json and {len(summary['files'])} files "
          f"in {a.out}")
    return 0


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.4g}"
