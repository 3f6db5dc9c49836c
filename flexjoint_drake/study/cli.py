"""Command line ``flexjoint-drake montecarlo`` (wired in :mod:`flexjoint_drake.cli`):
its options (:func:`add_cli_arguments`), the spec they describe
(:func:`spec_from_args`) and the command (:func:`cli_main`).
"""

from __future__ import annotations

from pathlib import Path

from .._process import freeze_long_lived
from ..config import NAMES, ConfigError, KwanYeungConfig, SimulationOptions
from ..ensemble import ENSEMBLE_FIXED_STEP
from ..nlink.step import CASE_FIXED_STEPS, STEP_SAFETY
from .backends import BACKENDS
from .distributions import parse_distribution
from .run import MAX_AUTO_BATCH, run_study
from .spec import CONTROLLERS, StudySpec

__all__ = ["add_cli_arguments", "spec_from_args", "cli_main"]


#: Where a study goes without --out (or ``out`` in the study file): under ./results like the
#: other commands' output, in its own directory, since a study's summary.json is not the
#: ``{"runs": ...}`` file that reproduce / simulate / two-link-example merge into ./results.
DEFAULT_OUT = "results/montecarlo"

#: ``--backend auto`` (the default) runs a one-link study of at most this many samples in
#: this process: below it starting a process pool (the fork server's imports, each worker's
#: diagram) costs more than the second core saves (measured on 2 cores at 2000 samples:
#: sampling 3.7 s serial against 5.9 s on 2 workers, benchmarks/study_command.py). Larger
#: one-link studies and every n-link study (seconds per sample) use the process pool.
AUTO_SERIAL_SAMPLES = 3000

#: Defaults of the options a study file may also set (None on the command line: not given).
_DEFAULTS = dict(samples=1000, seed=0, model="one-link", case="2",
                 uncertainty="mass=0.03,inertia=0.03,J=0.05,K=0.05", controller="kwan-yeung",
                 t_final=None, fixed_step=None, backend="auto", workers=None,
                 batch_size=None, out=DEFAULT_OUT, allow_outside_box=False, box_uncertainty=None)

#: Options of one kind of study only, with what the other kind offers instead.
_ONE_LINK_ONLY = {"param": "an n-link arm's uncertainty is --uncertainty",
                  "controller": "n-link studies run Kwan-Yeung's Cases: use --case"}
_N_LINK_ONLY = {"case": "the one-link example is Case 2: use --controller",
                "uncertainty": "use --param NAME=DIST for --model one-link",
                "box_uncertainty": "the one-link box is the paper's; --param distributions "
                                   "may leave it with --allow-outside-box"}


def add_cli_arguments(p) -> None:
    """The options of ``flexjoint-drake montecarlo`` (added to the sub-parser ``p``)."""
    s = SimulationOptions()
    p.add_argument("--study", default=None, metavar="FILE.toml",
                   help="a study file ([study] table: model, case, samples, seed, uncertainty, "
                        "t_final, fixed_step, out, ...; [options]: simulate's n-link options); "
                        "options given here override it")
    p.add_argument("--model", default=None,
                   help="one-link (the paper's example, default), two-link (the planar 2-link "
                        "arm) or a URDF/SDF file")
    p.add_argument("--samples", type=int, default=None, help="number of samples (default 1000)")
    p.add_argument("--seed", type=int, default=None, help="study seed; sample i's seed derives from "
                                                         "(seed, i) (default 0)")
    p.add_argument("--backend", choices=("auto",) + BACKENDS, default=None,
                   help="serial (this process), processes (all cores), dask, or auto (the "
                        f"default: serial for a one-link study of up to {AUTO_SERIAL_SAMPLES} "
                        "samples, where starting worker processes costs more than it saves; "
                        "else processes)")
    p.add_argument("--workers", type=int, default=None, help="parallel workers (default: all cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="Dask scheduler address, e.g. tcp://HOST:8786 (implies --backend dask; "
                        "default with --backend dask: a local cluster of --workers processes)")
    p.add_argument("--batch-size", type=int, default=None, metavar="B",
                   help=f"samples per diagram (default: samples / workers, at most {MAX_AUTO_BATCH}); "
                        "results do not depend on it")
    p.add_argument("--t-final", type=float, default=None,
                   help=f"duration [s] (default: one-link {s.t_final:g}, n-link 2)")
    p.add_argument("--fixed-step", type=float, default=None,
                   help=f"fixed RK3 step [s] (default: one-link {ENSEMBLE_FIXED_STEP:g}; n-link: "
                        f"derived per case from the arm's own closed loop, {STEP_SAFETY:g} of "
                        "RK3's stability limit at its fastest pole, a divisor of the log period, "
                        "at most "
                        + ", ".join(f"Case {c} {h:g}" for c, h in CASE_FIXED_STEPS.items())
                        + "; summary.json records how)")
    one = p.add_argument_group("one-link studies (--model one-link)")
    one.add_argument("--controller", choices=("kwan-yeung", "spong", "both"), default=None,
                     help="controller(s) run on the same samples (default kwan-yeung)")
    one.add_argument("--param", action="append", default=None, metavar="NAME=DIST",
                     help="distribution of I, J, MgL or k: uniform (the box, the default), "
                          "uniform:LO:HI, normal:MEAN:STD (truncated to the box), "
                          "normal:MEAN:STD:LO:HI, fixed:VALUE; repeatable")
    p.add_argument("--allow-outside-box", action="store_true", default=None,
                   help="one-link: let distributions leave the parameter box (invalid draws "
                        "become error rows); n-link: let --uncertainty be wider than "
                        "--box-uncertainty (samples.csv marks the arms outside: outside_box)")
    arm = p.add_argument_group("n-link studies (--model two-link or a URDF/SDF file)")
    arm.add_argument("--case", choices=("1", "2", "3", "all"), default=None,
                     help="Kwan-Yeung Case 1 (K known), 2 (K = k I) or 3 (K diagonal), or all "
                          "three on the same sampled arms (default 2)")
    arm.add_argument("--uncertainty", default=None, metavar="SPEC",
                     help="relative half-widths of each link's mass, centre of mass (com) and "
                          "principal moments (inertia), each motor inertia J and stiffness K, e.g. "
                          "mass=0.05,com=0.02,inertia=0.05,J=0.05,K=0.1 (one value for all links, "
                          "or one per link: mass=0.05:0.03); default "
                          + _DEFAULTS["uncertainty"] + "; the controller's box is derived from it")
    arm.add_argument("--box-uncertainty", default=None, metavar="SPEC",
                     help="the controller's half-widths, as --uncertainty (default: the sampled "
                          "ones): the box is derived from these; wider sampled ones are refused "
                          "unless --allow-outside-box")
    arm.add_argument("--base-link", default=None, metavar="NAME",
                     help="the link welded to the world for a URDF/SDF arm (default: its one root "
                          "link)")
    p.add_argument("--resume", action="store_true", help="continue the study in --out, skipping "
                                                         "finished samples")
    p.add_argument("--overwrite", action="store_true", help="replace a study already in --out")
    p.add_argument("--out", default=None,
                   help=f"output directory (default ./{DEFAULT_OUT}, or the --study file's out)")
    p.add_argument("--no-plot", action="store_true", help="do not write figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _study_file(path) -> tuple[dict, dict]:
    """([study] table, [options] table) of a study file."""
    import tomllib
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"cannot read --study {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--study {path} is not valid TOML: {exc}") from None
    unknown = sorted(set(data) - {"study", "options"})
    if unknown:
        raise ConfigError(f"--study {path}: unknown table(s) {unknown}; use [study] and [options]")
    study, options = dict(data.get("study", {})), dict(data.get("options", {}))
    known = set(_DEFAULTS) | {"param"}
    bad = sorted(set(study) - known)
    if bad:
        raise ConfigError(f"--study {path}: unknown [study] key(s) {bad}; valid: {sorted(known)}")
    if "case" in study:
        study["case"] = str(study["case"])
    return study, options


def resolved_options(a) -> tuple[dict, dict]:
    """(the study's options: command line over the study file over the defaults, the n-link
    simulate options of the file's [options] table)."""
    study, options = _study_file(a.study) if a.study else ({}, {})
    given = {k: v for k, v in vars(a).items() if v is not None and k in set(_DEFAULTS) | {"param"}}
    values = {**_DEFAULTS, "param": [], **study, **given}
    model = values["model"]
    foreign = _N_LINK_ONLY if model == "one-link" else _ONE_LINK_ONLY
    for dest, advice in foreign.items():
        if dest in given or dest in study:
            raise ConfigError(f"--{dest.replace('_', '-')} does not apply to --model {model}: {advice}")
    if model == "one-link" and options:
        raise ConfigError("the study file's [options] are simulate's n-link options: they do not "
                          "apply to --model one-link")
    return values, options


def spec_from_args(a):
    """The study spec that ``montecarlo``'s options describe: a :class:`StudySpec` (one-link)
    or an :class:`~.arms.ArmStudySpec` (n-link)."""
    v, options = resolved_options(a)
    if v["model"] != "one-link":
        from ..nlink.uncertainty import Uncertainty
        from .arms import ArmStudySpec
        if v["t_final"] is not None:
            options = {**options, "t_final": v["t_final"]}
        if getattr(a, "base_link", None) is not None:
            options = {**options, "base_link": a.base_link}
        cases = (1, 2, 3) if v["case"] == "all" else (int(v["case"]),)
        box_u = v["box_uncertainty"]
        return ArmStudySpec(samples=v["samples"], seed=v["seed"], model=v["model"], cases=cases,
                            uncertainty=Uncertainty.parse(v["uncertainty"]), options=options,
                            fixed_step=v["fixed_step"],
                            box_uncertainty=None if box_u is None else Uncertainty.parse(box_u),
                            allow_outside_box=bool(v["allow_outside_box"]))
    dists = {}
    for item in v["param"]:
        name, sep, text = item.partition("=")
        if not sep or name.strip() not in NAMES:
            raise ConfigError(f"--param must be NAME=DIST with NAME in {list(NAMES)}, got {item!r}")
        dists[name.strip()] = parse_distribution(text)
    controllers = CONTROLLERS if v["controller"] == "both" else (v["controller"],)
    t_final = v["t_final"] if v["t_final"] is not None else SimulationOptions().t_final
    base = KwanYeungConfig(simulation=SimulationOptions(t_final=t_final))
    return StudySpec(samples=v["samples"], seed=v["seed"], distributions=dists,
                     controllers=controllers, base=base,
                     fixed_step=v["fixed_step"] or ENSEMBLE_FIXED_STEP,
                     allow_outside_box=bool(v["allow_outside_box"]))


def cli_main(a) -> int:
    """Run ``flexjoint-drake montecarlo`` with parsed options; 0 done, 130 interrupted."""
    spec = spec_from_args(a)
    v, _ = resolved_options(a)
    out = Path(v["out"])
    if a.out is None:                 # the command line's --out was checked before
        from ..results import check_writable
        check_writable(out)
    backend = "dask" if a.scheduler else v["backend"]
    if backend == "auto":
        one_link = not hasattr(spec, "cases")
        backend = ("serial" if one_link and spec.samples <= AUTO_SERIAL_SAMPLES
                   and v["workers"] is None else "processes")
    if hasattr(spec, "cases"):
        from .arms import prepare
        print(f"montecarlo: {spec.samples} sampled arms of {spec.model}, seed {spec.seed}, "
              f"cases {', '.join(map(str, spec.cases))}, {spec.args(spec.cases[0]).t_final:g} s "
              f"each, uncertainty {spec.uncertainty.to_text()}, backend {backend}", flush=True)
        startup = _start_up("building the arm, its box and the diagrams, compiling the laws "
                            "(or loading them from the cache)", prepare, spec)
        for c in spec.cases:
            derived = spec.step_derivation(c)
            print(f"  case {c}: fixed step " + (derived.describe() if derived is not None else
                                                 f"{spec.step(c):g} s (given)"), flush=True)
            layer = spec.controller_record(c).get("boundary_layer")
            if layer is not None:
                from ..nlink.layer import LayerChoice
                print(f"  case {c}: {LayerChoice.describe(layer)}", flush=True)
        note = getattr(spec.nominal_arm().rigid, "base_note", None)
        if note:
            print(f"  {note} (choose another with --base-link)", flush=True)
    else:
        from .worker import prepare
        print(f"montecarlo: {spec.samples} samples, seed {spec.seed}, controllers "
              f"{', '.join(spec.controllers)}, {spec.base.simulation.t_final:g} s each, backend "
              f"{backend}" + (f" ({a.scheduler})" if a.scheduler else ""), flush=True)
        startup = _start_up("building the diagram" + "s" * (len(spec.controllers) > 1), prepare,
                            spec)
    try:
        summary = run_study(spec, out, backend=backend, workers=v["workers"],
                            batch_size=v["batch_size"], scheduler=a.scheduler, resume=a.resume,
                            overwrite=a.overwrite, progress=not a.no_progress, plot=not a.no_plot,
                            startup=startup)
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
        rc = summary.get("reaching_condition", {}).get(c, {})
        if rc.get("measured"):
            until = rc.get("held_until_divergence")
            print(f"    reaching condition held in {rc['held']} of {rc['measured']} samples "
                  f"({rc['fraction_held']:.3f}; violation <= {rc['resolution']:g})"
                  + (f", until their divergence in {until} diverged ones" if until else "")
                  + f"; largest violation {_num(rc['largest_violation'])} rad^2/s^3")
        if n["ok"] == 0 and n["diverged"] > 0:
            # every sample diverged: most often the fixed step is too long for this arm's
            # fastest pole (a joint mode, or the boundary layer's (J0/J) k_s / delta)
            study = summary["study"]
            step = (study.get("fixed_steps") or {}).get(c, study.get("fixed_step"))
            derived = study.get("fixed_step_source") == "derived"
            print(f"    every sample diverged: the fixed step"
                  f"{f' {step:g} s' if isinstance(step, float) else ''}"
                  + (" (derived from the loop's poles at its start and on its reference: "
                     "the runs may pass through faster states)" if derived else
                     " may not resolve this arm's fastest pole")
                  + "; try a smaller --fixed-step (e.g. half of it) on a few samples")
    t = summary["timing"]
    print(f"  {t['samples_this_run']} samples in {t['sampling_s']:.1f} s "
          f"({_num(t['samples_per_s'])} samples/s after {t['startup_s']:.1f} s start-up; "
          f"{t['workers']} worker{'s' * (t['workers'] != 1)}, batch size {t['batch_size']})")
    print(f"wrote {out / 'samples.csv'}, summary.json and {len(summary['files'])} files "
          f"in {out}")
    return 0


def _start_up(what: str, prepare, spec) -> dict:
    """Run ``prepare(spec)`` (the study's start-up, before any sample) on one line
    ``start-up: WHAT ... 3.1 s`` (by part when there are several); returns its {part: s}."""
    print(f"start-up: {what} ...", end="", flush=True)
    try:
        parts = prepare(spec)
    except BaseException:
        print(flush=True)             # end the line before the error
        raise
    freeze_long_lived()               # the diagrams and compiled laws live to the end
    each = f" ({', '.join(f'{k} {t:.1f} s' for k, t in parts.items())})" if len(parts) > 1 else ""
    print(f" {sum(parts.values()):.1f} s{each}; not counted in the samples/s", flush=True)
    return parts


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.4g}"
