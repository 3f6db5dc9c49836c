#!/usr/bin/env python
"""Monte Carlo throughput on the paper example: ensembles in one diagram vs per-sample loops.

    python benchmarks/montecarlo.py [--quick]

Every sample is the paper's example (KwanYeungConfig(): 10 s, zero initial
state, theta_hat(0) nominal) with its true plant drawn uniformly from the
paper's box (StudySpec(seed=0)). What it measures, on this machine's cores:

1. Accuracy. For a few samples, the reference is the scipy peer of
   benchmarks/single_run.py (the same closed loop as one right-hand side,
   written from the equations) at DOP853 rtol = atol = 1e-12. The error of a
   run is max |e1 - e1_ref| over the 0.01 s grid. The ensemble (fixed-step
   RK3, h = 2e-3) gets an error E_ens. The per-sample loops are then run at
   *matched accuracy*: the loosest tolerance (of a sweep) whose error, and
   that of every tighter one, is <= E_ens on every checked sample, for the
   project's single-run diagram (``simulate``, error-controlled RK3) and for
   scipy (DOP853 and LSODA, both timed; the faster is the comparison).
2. Steppers: one ensemble (N = 1000 and 4000) advanced by Drake's Simulator
   and by the ensemble's numpy RK3 loop (the study's default), interleaved
   twice in one process, best of each; the per-sample results must be
   bitwise equal (checked, and reported).
3. Throughput of the study (``run_study``, files written, no figures):
   in-process at several batch sizes (growth with the batch size); then,
   interleaved twice so that both sides see the same load of this shared
   machine, the process backend (2 workers, the spec's 10,000 samples in
   batches of 2,500) against (a) a per-sample loop of ``simulate`` and (b)
   per-sample ``solve_ivp`` loops, both over the same 2 cores (a 2-process
   pool); the headline ratios compare the best of each side's interleaved
   runs (each repeat's own ratio is reported too). Then, not in the ratios,
   a 4,000-sample study on the process backend and on Dask (LocalCluster, 2
   workers). Wall times include starting the pools/cluster.
4. Memory: peak RSS of the study's own process and of its largest worker,
   for studies of 4,000 and 10,000 samples (flat: the parent keeps only the
   batches in flight; a worker's peak grows with the batch size, not with
   the number of samples).

Compiled kernels: with numba installed (the ``montecarlo`` extra) the
ensemble's calcs run compiled per-sample loops (the default
:class:`~flexjoint_drake.backend.Backend`); ``FLEXJOINT_DRAKE_JIT=0``, which
that default reads in every worker, measures the pure numpy path (same results, bitwise).

The last line of stdout is one JSON object. The machine is shared and noisy
(+-30 % run to run, other jobs may be running): figures are from one run.
Not collected by pytest.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from single_run import make_peer  # noqa: E402  (the scipy peer right-hand side)

from flexjoint_drake import KwanYeungConfig, PlantParameters, SimulationOptions, simulate  # noqa: E402
from flexjoint_drake.ensemble import METRIC_NAMES, build_ensemble_system, simulate_ensemble  # noqa: E402
from flexjoint_drake.study import StudySpec, run_study  # noqa: E402

T_FINAL = 10.0
T_EVAL = np.linspace(0.0, T_FINAL, 1001)  # the diagrams' 0.01 s log grid
SPEC = StudySpec(samples=10_000, seed=0)
WORKERS = 2


def plant(i: int) -> PlantParameters:
    return PlantParameters(**SPEC.sample_parameters(i))


def q1d(t):
    return 1.0 - np.exp(-t)


# --- per-sample runs (module level: the pools' workers call them) -------------

def scipy_e1(p: PlantParameters, method: str, tol: float):
    rhs, x0 = make_peer(KwanYeungConfig(plant=p))
    sol = solve_ivp(rhs, (0.0, T_FINAL), x0, method=method, rtol=tol, atol=tol, t_eval=T_EVAL)
    if not sol.success:
        raise RuntimeError(sol.message)
    return sol.y[0] - q1d(sol.t)


def scipy_sample(args):
    """One sample of the scipy loop: solve and reduce to the study's metrics."""
    i, method, tol = args
    e1 = scipy_e1(plant(i), method, tol)
    last = T_EVAL >= T_FINAL - 1.0
    return float(np.max(np.abs(e1))), float(np.max(np.abs(e1[last]))), float(np.sqrt(np.mean(e1 ** 2)))


def diagram_e1(p: PlantParameters, accuracy: float):
    r = simulate(KwanYeungConfig(plant=p, simulation=SimulationOptions(accuracy=accuracy)))
    if len(r.t) != len(T_EVAL) or np.max(np.abs(r.t - T_EVAL)) > 1e-9:
        raise RuntimeError("log grid differs")
    return r["e1"]


def diagram_sample(args):
    """One sample of the single-diagram loop (``simulate``, the project's single run)."""
    i, accuracy = args
    r = simulate(KwanYeungConfig(plant=plant(i), simulation=SimulationOptions(accuracy=accuracy)))
    return r.summary()["max_abs_e1"]["last_second"]


def pool_loop(fn, args) -> dict:
    """Run fn over args on a WORKERS-process pool (forkserver); wall time incl. pool start."""
    ctx = multiprocessing.get_context("forkserver")
    start = time.perf_counter()
    with ProcessPoolExecutor(WORKERS, mp_context=ctx) as pool:
        list(pool.map(fn, args))
    wall = time.perf_counter() - start
    return {"samples": len(args), "wall_s": round(wall, 2), "samples_per_s": round(len(args) / wall, 2)}


# --- the study -----------------------------------------------------------------

def study(samples: int, backend: str, batch_size: int, workers: int | None = None) -> dict:
    spec = SPEC.replace(samples=samples)
    with tempfile.TemporaryDirectory() as tmp:
        s = run_study(spec, tmp, backend=backend, workers=workers, batch_size=batch_size,
                      progress=False, plot=False)
    t = s["timing"]
    row = {"backend": backend, "workers": t["workers"], "batch_size": batch_size,
           "samples": samples, "wall_s": t["wall_time_s"], "samples_per_s": t["samples_per_s"],
           "parent_peak_rss_mb": t["peak_rss_mb"]["this_process"],
           "worker_peak_rss_mb": t["peak_rss_mb"]["largest_worker"],
           "ok": s["counts"]["kwan_yeung"]["ok"]}
    print(f"    {backend:9s} workers {row['workers']}  batch {batch_size:5d}  samples {samples:5d}: "
          f"{row['wall_s']:7.2f} s  {row['samples_per_s']:7.1f} samples/s  "
          f"(peak RSS worker {row['worker_peak_rss_mb']:.0f} MB, this process "
          f"{row['parent_peak_rss_mb']:.0f} MB; ok {row['ok']})", flush=True)
    return row


def stepper_comparison(N: int) -> dict:
    """One ensemble of N samples, Simulator vs numpy stepper, interleaved twice (best of each)."""
    plants = [plant(i) for i in range(N)]
    systems = {s: build_ensemble_system(SPEC.base, plants, s) for s in ("simulator", "numpy")}
    best, results = {}, {}
    for _ in range(2):
        for s in ("simulator", "numpy"):
            start = time.perf_counter()
            results[s] = simulate_ensemble(SPEC.base, plants, system=systems[s], stepper=s)
            best[s] = min(best.get(s, np.inf), time.perf_counter() - start)
    a, b = results["simulator"], results["numpy"]
    equal = bool(np.array_equal(a.e1, b.e1, equal_nan=True) and all(
        np.array_equal(a.metrics[m], b.metrics[m], equal_nan=True) for m in METRIC_NAMES))
    return {"N": N, "simulator_s": round(best["simulator"], 2), "numpy_s": round(best["numpy"], 2),
            "simulator_samples_per_s": round(N / best["simulator"], 1),
            "numpy_samples_per_s": round(N / best["numpy"], 1),
            "speedup": round(best["simulator"] / best["numpy"], 2), "bitwise_equal": equal}


def in_fresh_process(fn, *args):
    """fn(*args) in a new spawned process, so its peak RSS is its own."""
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=ctx) as pool:
        return pool.submit(fn, *args).result()


def _kernels() -> str:
    # the studies build with the default backend (in every worker process)
    from flexjoint_drake import Backend
    return "numba" if Backend.default().kernels else "numpy"


def matched_tolerance(errors: dict, target: float):
    """Loosest tolerance whose error and every tighter one's is <= target (tolerances descending)."""
    chosen = None
    for tol in sorted(errors):  # tightest first
        if errors[tol] <= target:
            chosen = tol
        else:
            break
    return chosen


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples everywhere (smoke run)")
    args = ap.parse_args(argv)
    q = 0.25 if args.quick else 1.0
    n = lambda k: max(WORKERS, int(k * q))  # noqa: E731
    bench_start = time.perf_counter()
    print(f"{os.cpu_count()} cpus, load average {os.getloadavg()[0]:.2f}; paper example, "
          f"{T_FINAL:g} s per sample, plants uniform over the paper's box (seed 0)", flush=True)

    # 1. accuracy -------------------------------------------------------------------
    check = list(range(4))
    refs = {i: scipy_e1(plant(i), "DOP853", 1e-12) for i in check}
    ens = simulate_ensemble(SPEC.base, [plant(i) for i in check])
    ens_err = {i: float(np.max(np.abs(ens.e1[k] - refs[i]))) for k, i in enumerate(check)}
    target = max(ens_err.values())
    print(f"\n[accuracy] ensemble (fixed-step RK3, h = {ens.extra['fixed_step']:g}) max|e1 - e1_ref| "
          f"per sample: {', '.join(f'{e:.1e}' for e in ens_err.values())}; target for the loops "
          f"E_ens = {target:.1e} rad", flush=True)
    diag_err = {}
    for acc in (1e-4, 1e-5, 1e-6, 1e-7):
        diag_err[acc] = max(float(np.max(np.abs(diagram_e1(plant(i), acc) - refs[i]))) for i in check)
        print(f"    simulate() runge_kutta3 accuracy {acc:.0e}: max err {diag_err[acc]:.1e}", flush=True)
    diag_acc = matched_tolerance(diag_err, target)
    scipy_err, scipy_choice = {}, {}
    for method in ("DOP853", "LSODA"):
        errs = {}
        for tol in (1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
            errs[tol] = max(float(np.max(np.abs(scipy_e1(plant(i), method, tol) - refs[i])))
                            for i in check)
        scipy_err[method] = errs
        tol = matched_tolerance(errs, target)
        if tol is not None:
            start = time.perf_counter()
            for i in check:
                scipy_e1(plant(i), method, tol)
            scipy_choice[method] = (tol, (time.perf_counter() - start) / len(check))
        print(f"    scipy {method:6s}: " + ", ".join(f"{t:.0e}: {e:.1e}" for t, e in errs.items())
              + (f" -> rtol=atol={tol:.0e}, {scipy_choice[method][1]:.3f} s/sample"
                 if tol is not None else " -> none matches"), flush=True)
    if diag_acc is None or not scipy_choice:
        print("no per-sample setting matched the ensemble's accuracy; widen the sweeps")
        return 1
    s_method = min(scipy_choice, key=lambda m: scipy_choice[m][1])
    s_tol = scipy_choice[s_method][0]
    print(f"    matched: simulate() accuracy {diag_acc:.0e} (err {diag_err[diag_acc]:.1e}); "
          f"scipy {s_method} rtol=atol={s_tol:.0e} (err {scipy_err[s_method][s_tol]:.1e})", flush=True)

    # 2. steppers ---------------------------------------------------------------------
    print("\n[steppers] one ensemble, Drake's Simulator vs the numpy RK3 loop, one process, "
          "interleaved twice (best of each); fresh process per N", flush=True)
    steppers = []
    for N in (1000, 4000):
        steppers.append(in_fresh_process(stepper_comparison, n(N)))
        r = steppers[-1]
        print(f"    N = {r['N']:5d}: simulator {r['simulator_s']:6.2f} s ({r['simulator_samples_per_s']:.1f}"
              f" samples/s), numpy {r['numpy_s']:6.2f} s ({r['numpy_samples_per_s']:.1f} samples/s): "
              f"x{r['speedup']:.2f}; per-sample e1 and metrics bitwise equal: {r['bitwise_equal']}",
              flush=True)

    # 3. throughput -------------------------------------------------------------------
    print("\n[ensemble study, batch size] run_study in one process (samples.csv + e1 files "
          "written, no figures); each row in a fresh process", flush=True)
    rows = []
    for B, N in ((250, 500), (500, 1000), (1000, 2000), (2000, 2000), (4000, 4000)):
        rows.append(in_fresh_process(study, n(N), "serial", min(B, n(N))))
    batch_scan = list(rows)

    def scipy_loop(method):
        tol, per = scipy_choice[method]
        count = n(int(min(400, max(40, 8.0 / per))))  # ~4 s of work per core
        r = dict(pool_loop(scipy_sample, [(i, method, tol) for i in range(count)]),
                 workers=WORKERS, method=method, tol=tol)
        print(f"    scipy {method} rtol=atol={tol:.0e} per-sample loop: {r['wall_s']} s for "
              f"{r['samples']} samples = {r['samples_per_s']} samples/s", flush=True)
        return r

    # The machine is shared: the study and the loops it is compared with run interleaved,
    # twice, so that both see the same load; each side's best is compared.
    print(f"\n[head to head, {WORKERS} cores, interleaved twice] study (processes backend) vs "
          "per-sample loops at matched accuracy, each over a "
          f"{WORKERS}-process pool", flush=True)
    loops: dict = {m: [] for m in scipy_choice}
    d_loops, head = [], []
    for _ in range(2):
        for m in scipy_choice:
            loops[m].append(scipy_loop(m))
        head.append(in_fresh_process(study, n(10000), "processes",
                                     min(2500, n(10000) // WORKERS), WORKERS))
        rows.append(head[-1])
        d_loops.append(pool_loop(diagram_sample, [(i, diag_acc) for i in range(n(10))]))
        print(f"    simulate() per-sample loop (accuracy {diag_acc:.0e}): {d_loops[-1]['wall_s']} s "
              f"for {d_loops[-1]['samples']} samples = {d_loops[-1]['samples_per_s']} samples/s",
              flush=True)
    scipy_loops = {m: max(rs, key=lambda r: r["samples_per_s"]) for m, rs in loops.items()}
    d_loop = max(d_loops, key=lambda r: r["samples_per_s"])
    s_loop = max(scipy_loops.values(), key=lambda r: r["samples_per_s"])
    s_method, s_tol = s_loop["method"], s_loop["tol"]

    pairs = [round(h["samples_per_s"] / max(loops[m][k]["samples_per_s"] for m in loops), 2)
             for k, h in enumerate(head)]

    print("\n[workers, backends, memory] (not in the ratios)", flush=True)
    rows.append(in_fresh_process(study, n(4000), "processes", min(2000, n(4000) // WORKERS),
                                 WORKERS))
    rows.append(in_fresh_process(study, n(4000), "dask", min(2000, n(4000) // WORKERS), WORKERS))

    best = max(rows, key=lambda r: r["samples_per_s"])
    best_2 = max(head, key=lambda r: r["samples_per_s"])  # interleaved with the loops
    print(f"\n[result] best study throughput {best['samples_per_s']:.1f} samples/s "
          f"({best['backend']}, {best['workers']} workers, batch {best['batch_size']}); "
          f"interleaved study {best_2['samples_per_s']:.1f} samples/s "
          f"({best_2['samples']} samples, batch {best_2['batch_size']}) "
          f"vs simulate() loop x{best_2['samples_per_s'] / d_loop['samples_per_s']:.0f}, "
          f"vs scipy loop x{best_2['samples_per_s'] / s_loop['samples_per_s']:.1f} ({s_method}; "
          + ", ".join(f"{m} x{best_2['samples_per_s'] / r['samples_per_s']:.1f}"
                      for m, r in scipy_loops.items()) +
          f"; same {WORKERS} cores, interleaved; per repeat vs the faster scipy loop: "
          f"{', '.join(f'x{r}' for r in pairs)}). Targets: >= 100 samples/s "
          f"({'met' if best['samples_per_s'] >= 100 else 'NOT met'}), >= 10x scipy "
          f"({'met' if best_2['samples_per_s'] >= 10 * s_loop['samples_per_s'] else 'NOT met'}).")
    total = time.perf_counter() - bench_start
    print(f"benchmark took {total:.0f} s; load average now {os.getloadavg()[0]:.2f}")
    out = {
        "accuracy": {"metric": "max |e1 - e1_ref| on the 0.01 s grid, reference scipy DOP853 1e-12",
                     "ensemble": {"integrator": "runge_kutta3", "fixed_step": ens.extra["fixed_step"],
                                  "max_err": target},
                     "simulate_loop": {"accuracy": diag_acc, "max_err": diag_err[diag_acc],
                                       "sweep": {str(k): v for k, v in diag_err.items()}},
                     "scipy_loop": {"method": s_method, "rtol": s_tol, "atol": s_tol,
                                    "max_err": scipy_err[s_method][s_tol],
                                    "sweep": {m: {str(k): v for k, v in e.items()}
                                              for m, e in scipy_err.items()}}},
        "steppers": steppers,
        "batch_scan": [{k: r[k] for k in ("batch_size", "samples", "samples_per_s",
                                          "worker_peak_rss_mb")} for r in batch_scan],
        "study": rows,
        "peak_rss_mb": {"largest_worker": max(r["worker_peak_rss_mb"] or 0 for r in rows),
                        "largest_parent": max(r["parent_peak_rss_mb"] for r in rows)},
        "best_2_workers": {k: best_2[k] for k in ("backend", "workers", "batch_size", "samples",
                                                   "samples_per_s")},
        "simulate_loop": dict(d_loop, workers=WORKERS, accuracy=diag_acc),
        "scipy_loop": s_loop,
        "scipy_loops": scipy_loops,
        "loop_repeats": {"scipy": loops, "simulate": d_loops},
        "speedup_vs_each_scipy_loop": {m: round(best_2["samples_per_s"] / r["samples_per_s"], 2)
                                       for m, r in scipy_loops.items()},
        "best_samples_per_s": best["samples_per_s"],
        "speedup_vs_simulate_loop": round(best_2["samples_per_s"] / d_loop["samples_per_s"], 1),
        "speedup_vs_scipy_loop": round(best_2["samples_per_s"] / s_loop["samples_per_s"], 2),
        "speedup_vs_scipy_loop_per_repeat": pairs,
        "kernels": _kernels(),
        "targets": {"samples_per_s_ge_100": best["samples_per_s"] >= 100,
                    "ge_10x_scipy_loop_same_cores":
                        best_2["samples_per_s"] >= 10 * s_loop["samples_per_s"]},
        "cpus": os.cpu_count(), "loadavg_end": os.getloadavg()[0], "benchmark_s": round(total, 1),
        "quick": args.quick,
    }
    sys.stdout.flush()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
