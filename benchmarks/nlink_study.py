#!/usr/bin/env python
"""Throughput of n-link Monte Carlo studies against a per-sample loop of single runs.

    python benchmarks/nlink_study.py [--samples 200] [--loop 3] [--chain7-samples 20]
                                     [--memory 1000 10000] [--workers 2]

Measured in one process (the machine is shared and noisy: compare the ratios):

1. 2-link arm, Case 2, 10 s runs, the default uncertainty: a study of ``--samples``
   arms (``montecarlo``'s route: ensembles, fixed-step RK3, ``--workers`` processes)
   against a loop of the library's own error-controlled single runs
   (``flexjoint_drake.simulate`` of the same sampled arms, accuracy 1e-4, the n-link
   default) over ``--loop`` of them. Reported: samples/s of each (start-up excluded:
   the study's ``prepare`` is timed apart), their ratio, and the largest relative
   difference of max |e1| between the two routes on the looped arms (matched accuracy).
2. chain7, Case 2, 2 s runs (K = 500 N m/rad, uncertainty mass=0.02,inertia=0.02,J=0.05,
   K=0.05, h = 0.5 ms): samples/s of a ``--chain7-samples`` study.
3. Peak memory of the largest worker for 2-link studies of each ``--memory`` size
   (0.5 s runs, so that the large one is affordable; the memory of a batch does not
   depend on the run length, only the log): flat in the number of samples when the
   batches are.

The last line of stdout is one JSON object with every figure. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from flexjoint_drake import simulate
from flexjoint_drake.nlink.uncertainty import Uncertainty, sample_arms
from flexjoint_drake.nlink import build_nlink_diagram
from flexjoint_drake.study.arms import ArmStudySpec, prepare
from flexjoint_drake.study.run import run_study

CHAIN7 = Path(__file__).resolve().parents[1] / "flexjoint_drake" / "rigid" / "data" / "chain7.urdf"


def _study(spec, workers, batch_size=None):
    t0 = time.perf_counter()
    startup = prepare(spec)
    t_prep = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as out:
        s = run_study(spec, out, backend="processes" if workers > 1 else "serial", workers=workers,
                      batch_size=batch_size, progress=False, plot=False, startup=startup)
    return s, t_prep


def two_link(samples, loop, workers) -> dict:
    spec = ArmStudySpec(samples=samples, seed=1, cases=(2,), options={"t_final": 10.0})
    s, t_prep = _study(spec, workers)
    # the same arms as single runs (the first `loop` samples), error-controlled
    from flexjoint_drake.study.arms import _prepared
    config, _ = _prepared(spec, 2)
    config = config.replace(simulation=config.simulation.replace(fixed_step=None))
    arms, _, _ = sample_arms(config.nominal_arm, spec.uncertainty, 2,
                             [spec.sample_seed(i) for i in range(loop)])
    walls, e1_single = [], []
    for i in range(loop):
        t0 = time.perf_counter()
        system = build_nlink_diagram(arms.sample(i), config.nominal_arm, box=config.box,
                                     gains=config.gains, trajectories=config.trajectories,
                                     disturbances=config.disturbances,
                                     theta_hat0=config.theta_hat0,
                                     log_period=config.simulation.log_period)
        res = simulate(config, system=system)
        walls.append(time.perf_counter() - t0)
        e1_single.append(res.summary()["max_abs_e1"]["whole"])
    with tempfile.TemporaryDirectory() as out:     # the looped arms' study rows, for accuracy
        run_study(ArmStudySpec(samples=loop, seed=1, cases=(2,), options={"t_final": 10.0}),
                  out, backend="serial", progress=False, plot=False)   # the same first arms
        from flexjoint_drake.study import load_samples
        e1_ens = load_samples(out)["max_abs_e1"]
    loop_rate = loop / sum(walls)
    return {"samples": samples, "workers": workers, "study_samples_per_s": s["samples_per_s"],
            "study_wall_s": s["wall_time_s"], "prepare_s": round(t_prep, 2),
            "loop_samples_per_s": round(loop_rate, 4), "loop_wall_s_per_sample": round(sum(walls) / loop, 2),
            "ratio": round(s["samples_per_s"] / loop_rate, 1),
            "max_abs_e1_rel_diff": float(np.max(np.abs(np.array(e1_ens) / np.array(e1_single) - 1))),
            "counts": s["counts"], "peak_rss_mb": s["timing"]["peak_rss_mb"]}


def chain7(samples, workers) -> dict:
    spec = ArmStudySpec(samples=samples, seed=1, model=str(CHAIN7), cases=(2,),
                        uncertainty=Uncertainty.parse("mass=0.02,inertia=0.02,J=0.05,K=0.05"),
                        options={"t_final": 2.0, "stiffness": [500.0]}, fixed_step=5e-4)
    s, t_prep = _study(spec, workers)
    return {"samples": samples, "workers": workers, "study_samples_per_s": s["samples_per_s"],
            "study_wall_s": s["wall_time_s"], "prepare_s": round(t_prep, 2), "counts": s["counts"]}


def memory(sizes, workers) -> dict:
    out = {}
    for n in sizes:
        spec = ArmStudySpec(samples=n, seed=2, cases=(2,), options={"t_final": 0.5})
        s, _ = _study(spec, workers, batch_size=500)
        out[str(n)] = {"largest_worker_mb": s["timing"]["peak_rss_mb"]["largest_worker"],
                       "samples_per_s": s["samples_per_s"]}
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--loop", type=int, default=3)
    p.add_argument("--chain7-samples", type=int, default=20)
    p.add_argument("--memory", type=int, nargs="*", default=[1000, 10000])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--skip", nargs="*", default=[], choices=("two-link", "chain7", "memory"))
    a = p.parse_args(argv)
    result = {}
    if "two-link" not in a.skip:
        result["two_link_case2_10s"] = two_link(a.samples, a.loop, a.workers)
        print("2-link:", result["two_link_case2_10s"], flush=True)
    if "chain7" not in a.skip:
        result["chain7_case2_2s"] = chain7(a.chain7_samples, a.workers)
        print("chain7:", result["chain7_case2_2s"], flush=True)
    if "memory" not in a.skip and a.memory:
        result["memory_two_link_0.5s"] = memory(a.memory, a.workers)
        print("memory:", result["memory_two_link_0.5s"], flush=True)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
