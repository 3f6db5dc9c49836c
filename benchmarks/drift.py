"""Long-horizon drift of theta_hat (issue 15): the planar 2-link arm, Cases 1, 2, 3, 200 s.

Each case of the 2-link example (:mod:`flexjoint_drake.two_link_example`: the same
off-nominal true arm, boxes and gains, torque ripple d_i = 0.5 sin(t + i) N m at each
motor, the ``rest`` start) is run for ``--t-final`` s with a persistent reference: by
default (``--reference moves``) the example's rest-to-rest moves, joint 1 0 -> 0.6 -> -0.3
-> 0 rad, joint 2 0 -> -0.5 -> 0.4 -> 0 rad, 2 s C^4 segments, repeated every 6 s (one
``kind="waypoints"`` trajectory per joint), so the excitation does not stop after the
example's 6 s; ``--reference sinusoid``: q1d = 0.5 sin(0.5 t), 0.4 sin(0.8 t) rad, whose
velocity at t = 0 (0.25, 0.32 rad/s) meets links at rest (a start-up jolt the estimates
answer with a jump). Variants:

* ``none``: no dead zone (``gains.dead_zone = 0``; Case 3 keeps its projection, on by default);
* ``dz_auto``: the Remark 2 dead zone at its derived radius (``dead_zone="auto"``:
  ``nlink.model.dead_zone_radius`` for Cases 1, 2, ``nlink.craig.dead_zone_radius`` for
  Case 3);
* ``dz_<R>`` (``--dead-zone R``, Cases 1 and 2): the dead zone at a radius R [rad] given by
  hand;
* ``noproj`` (Case 3 only): neither projection nor dead zone.

Each run is :func:`flexjoint_drake.simulate` (simulate_nlink: RK3, error control at
accuracy 1e-4, as the example), whose log holds the estimator's ``theta_hat`` port.
Writes ``<out>/drift.json`` (per case and variant: max ||theta_hat|| over each 50 s window,
the slope of ||theta_hat - theta_hat(0)|| over the last 100 s from a linear fit, max |e1|
over the last 10 s, the dead-zone radius and the share of log times inside it, steps,
wall time), ``<out>/drift.png`` and ``<out>/runs/<case>_<variant>.npz`` (t, theta_hat, e1,
e1'), from which ``--plot-only`` redraws the figure.

    python benchmarks/drift.py                      # 200 s, 2 processes
    python benchmarks/drift.py --t-final 10 --out /tmp/drift10   # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SINUSOID = ((0.5, 0.5), (0.4, 0.8))    # --reference sinusoid: (amplitude [rad], frequency [rad/s])
MOVES = ((0.6, -0.3, 0.0), (-0.5, 0.4, 0.0))   # --reference moves: the example's, repeated
SEGMENT = 2.0                          # [s] per move
WINDOW = 50.0                          # [s], the windows of max ||theta_hat||
FIT = 100.0                            # [s], the last stretch the drift slope is fitted over
LAST = 10.0                            # [s], the stretch of max |e1| at the end


def variants(cases, dead_zones):
    out = []
    for case in cases:
        out += [(case, "none"), (case, "dz_auto")]
        if case in (1, 2):
            out += [(case, f"dz_{r:g}") for r in dead_zones]
        else:
            out.append((case, "noproj"))
    return out


def trajectories(reference: str, t_final: float):
    """q1d per joint: ``moves``, the example's rest-to-rest moves (two_link_example.TRAJECTORIES)
    repeated every 6 s up to t_final (kind "waypoints"); ``sinusoid``: :data:`SINUSOID`."""
    from flexjoint_drake.config import TrajectoryConfig
    if reference == "sinusoid":
        return tuple(TrajectoryConfig(kind="sinusoid", amplitude=a, frequency=w) for a, w in SINUSOID)
    periods = int(t_final // (SEGMENT * 3)) + 1
    times = tuple(SEGMENT * k for k in range(3 * periods + 1))
    return tuple(TrajectoryConfig(kind="waypoints", times=times, waypoints=(0.0,) + tuple(m) * periods)
                 for m in MOVES)


def describe(reference: str) -> list:
    if reference == "sinusoid":
        return [f"{a} sin({w} t) rad" for a, w in SINUSOID]
    return [f"0 -> {' -> '.join(f'{x:g}' for x in m)} rad, C^4 rest-to-rest {SEGMENT:g} s segments, "
            f"repeated every {3 * SEGMENT:g} s" for m in MOVES]


def config_of(case: int, variant: str, t_final: float, log_period: float, reference: str):
    from flexjoint_drake.two_link_example import example_config
    traj = trajectories(reference, t_final)
    cfg = example_config(case, t_final=t_final, log_period=log_period).replace(trajectories=traj)
    g = cfg.gains
    if variant == "dz_auto":
        g = _replace(g, dead_zone="auto")
    elif variant.startswith("dz_"):
        g = _replace(g, dead_zone=float(variant[3:]))
    elif variant == "noproj":
        g = _replace(g, projection=False)
    return cfg.replace(gains=g)


def theta_true(case: int) -> np.ndarray:
    """The true arm's value of what each case estimates: theta_r (Case 1), theta_r / k
    (Case 2), the active blocks of theta_r / K_i (Case 3), in the nominal arm's basis."""
    from flexjoint_drake.nlink import craig
    from flexjoint_drake.two_link_example import K_TRUE, example_arms
    true, nominal, _ = example_arms(case)
    reg = nominal.rigid.regressor_model
    theta_r = np.asarray(reg.theta(true.rigid.lumped_parameters()), float)
    if case == 1:
        return theta_r
    if case == 2:
        return theta_r / K_TRUE
    return craig.case3_theta(craig.active_columns(reg), theta_r, np.full(2, K_TRUE))


def distance_to_true(t, theta, truth) -> dict:
    """||th(t) - th_true|| / ||th_true|| at 0, 50, 100, 150 s and the end, and its slope
    over the last 100 s: a drift moves away from the truth, a slow convergence towards it."""
    rel = np.linalg.norm(theta - truth, axis=1) / np.linalg.norm(truth)
    at = {f"t={x:g}": float(rel[min(np.searchsorted(t, x), len(t) - 1)])
          for x in (0.0, 50.0, 100.0, 150.0, float(t[-1]))}
    fit = t >= t[-1] - min(FIT, t[-1] / 2)
    return {"relative": at, "slope_last_100s_per_s": float(np.polyfit(t[fit], rel[fit], 1)[0])}


def _replace(gains, **kw):
    import dataclasses
    return dataclasses.replace(gains, **kw)


def run_one(case: int, variant: str, t_final: float, log_period: float, out: str,
            reference: str) -> dict:
    """One run; writes its npz and returns its metrics."""
    from flexjoint_drake.closed_loop import build_closed_loop, simulate
    tag = f"[drift] Case {case} {variant}"
    cfg = config_of(case, variant, t_final, log_period, reference)
    system = build_closed_loop(cfg, log_period=log_period)
    radius = float(system.estimator.dead_zone) if hasattr(system.estimator, "dead_zone") else 0.0
    last = [time.perf_counter()]

    def progress(line):                 # simulate's lines come every 5 s: keep one in 30 s
        if time.perf_counter() - last[0] >= 30.0:
            last[0] = time.perf_counter()
            print(f"{tag}: {line}", flush=True)

    print(f"{tag}: simulating {t_final:g} s (dead-zone radius {radius:.4g}) ...", flush=True)
    start = time.perf_counter()
    res = simulate(cfg, system=system, progress=progress)
    wall = time.perf_counter() - start
    n = res.n
    port = np.asarray(res["theta_hat"])
    m = (port.shape[1] - n) // 5 if case == 3 else port.shape[1] // 2
    theta = port[:, :m]
    e1, e1dot = res.block("tracking_error", 0), res.block("tracking_error", 1)
    t = np.asarray(res.t)
    np.savez_compressed(Path(out) / "runs" / f"case{case}_{variant}.npz", t=t, theta_hat=theta,
                        e1=e1, e1dot=e1dot, radius=radius)
    metrics = summarize(t, theta, e1, e1dot, radius, t_final)
    metrics.update(steps=int(res.steps), wall_time_s=round(wall, 1), diverged=bool(res.diverged),
                   divergence_reason=res.divergence_reason if res.diverged else None)
    print(f"{tag}: done, {res.steps} steps, {wall:.0f} s wall; slope of ||dtheta|| over the last "
          f"{FIT:g} s {metrics['drift_slope_last_100s']:.3g}/s, max|e1| last {LAST:g} s "
          f"{metrics['max_abs_e1_last_10s']:.3g} rad", flush=True)
    return metrics


def summarize(t, theta, e1, e1dot, radius, t_final) -> dict:
    th0 = theta[0]
    norm = np.linalg.norm(theta, axis=1)
    dev = np.linalg.norm(theta - th0, axis=1)
    windows = []
    for a in np.arange(0.0, t_final, WINDOW):
        sel = (t >= a) & (t <= min(a + WINDOW, t_final))
        windows.append({"from_s": float(a), "to_s": float(min(a + WINDOW, t_final)),
                        "max_norm_theta_hat": float(norm[sel].max()) if sel.any() else None})
    fit = t >= t_final - min(FIT, t_final / 2)
    slope = float(np.polyfit(t[fit], dev[fit], 1)[0])
    last = t >= t_final - LAST
    y = np.sqrt(np.sum(e1 ** 2, axis=1) + np.sum(e1dot ** 2, axis=1))
    return {
        "norm_theta_hat0": float(np.linalg.norm(th0)),
        "max_norm_theta_hat_per_window": windows,
        "drift_slope_last_100s": slope,
        "drift_slope_relative_per_s": slope / float(np.linalg.norm(th0)),
        "rel_change_final": float(dev[-1] / np.linalg.norm(th0)),
        "max_abs_e1_last_10s": float(np.abs(e1[last]).max()),
        "max_norm_y_last_10s": float(y[last].max()),
        "dead_zone_radius": radius,
        "share_inside_dead_zone": float(np.mean(y <= radius)) if radius > 0 else 0.0,
        "theta_hat0": th0.tolist(),
        "theta_hat_final": theta[-1].tolist(),
    }


LABELS = {"none": "no dead zone", "dz_auto": "dead zone, Remark 2 radius", "noproj":
          "no projection, no dead zone"}


def label(case, variant, radius):
    if variant == "none" and case == 3:
        return "no dead zone (projection on)"
    if variant == "dz_auto":
        return f"dead zone R = {radius:.3g} (Remark 2{', projection on' if case == 3 else ''})"
    if variant.startswith("dz_"):
        return f"dead zone R = {float(variant[3:]):g} (by hand)"
    return LABELS.get(variant, variant)


def plot(out: Path, runs: dict, t_final: float, reference: str = "moves", truths=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cases = sorted({c for c, _ in runs})
    rows = 2 if truths is None else 3
    fig, axes = plt.subplots(rows, len(cases), figsize=(5.0 * len(cases), 3.5 * rows + 0.6),
                             squeeze=False)
    styles = {"none": ("C3", "-"), "dz_auto": ("C0", "--"), "noproj": ("C1", ":")}
    extra = iter(["C2", "C4", "C5", "C6"])
    for k, case in enumerate(cases):
        ax = axes[0, k]
        mine = {v: d for (c, v), d in sorted(runs.items()) if c == case}
        for variant, d in mine.items():
            th, t = d["theta_hat"], d["t"]
            rel = np.linalg.norm(th - th[0], axis=1) / np.linalg.norm(th[0])
            fit = t >= t[-1] - min(FIT, t[-1] / 2)
            slope = np.polyfit(t[fit], rel[fit], 1)[0]
            name = label(case, variant, float(d["radius"]))
            name += (": never adapts" if not np.any(rel > 0.0) else
                     "; slope 0 (frozen)" if abs(slope) < 1e-12 else f"; slope {slope:.1e}/s")
            color, ls = styles.get(variant) or (next(extra), "-.")
            ax.plot(t, rel, color=color, ls=ls, lw=1.1, label=name)
        ax.set_title(f"Case {case}")
        ax.set_ylabel("||th(t) - th(0)|| / ||th(0)||")
        ax.set_ylim(bottom=0.0)
        ax.legend(fontsize=7, loc="lower right", title=f"slope: last {FIT:g} s, linear fit",
                  title_fontsize=7)
        ax.grid(alpha=0.3)
        # components of the no-dead-zone run, each relative to ||theta_hat(0)||
        ax = axes[1, k]
        d = runs.get((case, "none"))
        if d is not None:
            th = d["theta_hat"]
            scale = np.linalg.norm(th[0])
            moved = np.flatnonzero(np.abs(th - th[0]).max(axis=0) > 1e-9 * scale)
            for j in moved:
                ax.plot(d["t"], (th[:, j] - th[0, j]) / scale, lw=1.0, label=f"th_{j + 1}")
            ax.legend(fontsize=7, ncol=3, loc="upper left")
        ax.set_title(f"Case {case}, no dead zone{' (projection on)' if case == 3 else ''}: components",
                     fontsize=10)
        ax.set_ylabel("(th_j(t) - th_j(0)) / ||th(0)||")
        ax.grid(alpha=0.3)
        if truths is not None:     # the distance to the true arm's value, every variant
            ax = axes[2, k]
            for variant, d in mine.items():
                rel = (np.linalg.norm(d["theta_hat"] - truths[case], axis=1)
                       / np.linalg.norm(truths[case]))
                color, ls = styles.get(variant) or ("C2", "-.")
                ax.plot(d["t"], rel, color=color, ls=ls, lw=1.1,
                        label=label(case, variant, float(d["radius"])))
            ax.set_title(f"Case {case}: distance to the true arm's value", fontsize=10)
            ax.set_ylabel("||th(t) - th_true|| / ||th_true||")
            ax.legend(fontsize=7, loc="best")
            ax.grid(alpha=0.3)
        axes[-1, k].set_xlabel("t [s]")
    for ax in axes.ravel():
        ax.set_xlim(0.0, t_final)
    ref = ("q1d = 0.5 sin(0.5 t), 0.4 sin(0.8 t) rad" if reference == "sinusoid" else
           "q1d: the example's moves repeated every 6 s")
    fig.suptitle(f"Planar 2-link arm, {t_final:g} s, {ref}, ripple d_i = 0.5 sin(t + i) N m: "
                 f"drift of the estimates th = theta_hat", fontsize=11)
    fig.tight_layout()
    path = out / "drift.png"
    fig.savefig(path, dpi=72)
    plt.close(fig)
    return path


def load_runs(out: Path) -> dict:
    runs = {}
    for f in sorted((out / "runs").glob("case*_*.npz")):
        case, variant = f.stem[4:].split("_", 1)
        with np.load(f) as z:
            runs[(int(case), variant)] = {k: z[k] for k in z.files}
    return runs


def table(summary: dict) -> str:
    """The markdown table of drift.json (the README's)."""
    rows = ["| case | variant | dead-zone radius [rad] | share of logs inside | max \\|\\|th\\|\\| "
            "per 50 s window | \\|\\|th(0)\\|\\| | slope of \\|\\|th - th(0)\\|\\|, last 100 s [1/s] "
            "| final \\|\\|th - th(0)\\|\\| / \\|\\|th(0)\\|\\| | max \\|e1\\|, last 10 s [rad] | steps | wall [s] |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(k for k in summary if k != "meta"):
        for variant, m in summary[key].items():
            w = ", ".join(f"{x['max_norm_theta_hat']:.5g}" for x in m["max_norm_theta_hat_per_window"])
            rows.append(f"| {key[4:]} | {variant} | {m['dead_zone_radius']:.3g} | "
                        f"{m['share_inside_dead_zone']:.3f} | {w} | {m['norm_theta_hat0']:.5g} | "
                        f"{m['drift_slope_last_100s']:.2e} | {m['rel_change_final']:.3g} | "
                        f"{m['max_abs_e1_last_10s']:.2e} | {m['steps']} | {m['wall_time_s']:.0f} |")
    return "\n".join(rows)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--t-final", type=float, default=200.0, help="simulated time [s] (default 200)")
    p.add_argument("--out", default=str(HERE / "results" / "drift"), help="output directory")
    p.add_argument("--cases", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--variants", nargs="+", default=None,
                   help="only these variants (none, dz_auto, dz_<R>, noproj)")
    p.add_argument("--dead-zone", type=float, nargs="*", default=[],
                   help="extra dead-zone radii [rad] for Cases 1 and 2 (variant dz_<R>)")
    p.add_argument("--reference", choices=("moves", "sinusoid"), default="moves",
                   help="q1d: the example's moves repeated every 6 s (default), or sinusoids "
                        "0.5 sin(0.5 t), 0.4 sin(0.8 t) rad (a velocity step at t = 0: the links "
                        "start at rest)")
    p.add_argument("--log-period", type=float, default=0.05, help="[s] (default 0.05)")
    p.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    p.add_argument("--plot-only", action="store_true", help="redraw drift.png from the saved runs")
    p.add_argument("--table", action="store_true",
                   help="print drift.json as the README's markdown table (with --plot-only)")
    a = p.parse_args(argv)
    out = Path(a.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    summary_path = out / "drift.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    if not a.plot_only:
        todo = [(c, v) for c, v in variants(a.cases, a.dead_zone)
                if a.variants is None or v in a.variants]
        print(f"[drift] {len(todo)} runs of {a.t_final:g} s, {a.jobs} processes: "
              + ", ".join(f"Case {c} {v}" for c, v in todo), flush=True)
        start = time.perf_counter()
        meta = {"t_final_s": a.t_final, "log_period_s": a.log_period,
                "reference_kind": a.reference, "reference": describe(a.reference),
                "disturbance": "0.5 sin(t + i) N m at motor i (two_link_example.RIPPLE)",
                "command": "python benchmarks/drift.py " + " ".join(sys.argv[1:] if argv is None else argv)}
        summary.setdefault("meta", {}).update(meta)
        with ProcessPoolExecutor(max_workers=a.jobs) as pool:
            futures = {pool.submit(run_one, c, v, a.t_final, a.log_period, str(out), a.reference): (c, v)
                       for c, v in todo}
            for fut in as_completed(futures):
                c, v = futures[fut]
                summary.setdefault(f"case{c}", {})[v] = fut.result()
                summary_path.write_text(json.dumps(summary, indent=1))
        print(f"[drift] all runs done in {time.perf_counter() - start:.0f} s wall", flush=True)
    ref = summary.get("meta", {}).get("reference_kind", a.reference)
    summary.setdefault("meta", {})["reference_kind"] = ref
    summary_path.write_text(json.dumps(summary, indent=1))
    runs = load_runs(out)
    truths = {c: theta_true(c) for c in {c for c, _ in runs}}
    for (c, v), d in runs.items():
        if v in summary.get(f"case{c}", {}):
            summary[f"case{c}"][v]["distance_to_true"] = distance_to_true(
                d["t"], d["theta_hat"], truths[c])
    summary_path.write_text(json.dumps(summary, indent=1))
    path = plot(out, runs, a.t_final, ref, truths) if runs else None
    print(f"[drift] wrote {summary_path}" + (f" and {path}" if path else ""), flush=True)
    if a.table:
        print(table(summary))
    print(json.dumps({k: {v: {"slope": m["drift_slope_last_100s"], "max_e1_last_10s":
                               m["max_abs_e1_last_10s"], "wall_s": m["wall_time_s"]}
                          for v, m in d.items()} for k, d in summary.items() if k != "meta"}))


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    main()
