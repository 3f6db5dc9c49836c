#!/usr/bin/env python
"""The one-link study as a user runs it, and the fused evaluation it runs on.

    python benchmarks/study_command.py [--samples 2000] [--repeats 2] [--baseline-tree DIR]

1. Stepper, one process: one ensemble (the paper's example, 10 s, the study's default
   box, N = 1000 and 2000) advanced by the numpy RK3 stepper with the derivatives through
   the diagram's ports (``fused=False``, the baseline) and with the fused evaluation
   (``fused=True``: compiled steps, :func:`flexjoint_drake.ensemble.fused_derivatives`),
   in one thread and in one thread per core (``threads``), interleaved ``--repeats``
   times, best of each; the per-sample metrics must be bitwise equal (checked).
2. The whole command, ``flexjoint-drake montecarlo --samples N --seed 1``, timed by the
   wall clock of the process (imports, start-up, sampling, files, figures), for the
   default backend (auto: serial up to 3000 one-link samples) and ``--backend processes``,
   with and without figures (``--no-plot``), interleaved; and what the command itself
   reports (start-up, sampling time, samples/s over the sampling). With
   ``--baseline-tree DIR`` (a checkout of an older commit, e.g. ``git worktree add
   /tmp/old HEAD~3``) each variant also runs from that tree (``PYTHONPATH=DIR``),
   interleaved with this one, and the ratio old / new of the wall times is reported. The
   output folders are compared: every ``samples.csv`` must be byte-identical.

The machine is shared and noisy: the load average is printed with each figure; compare
the ratios within one run. The last line of stdout is one JSON object. Not collected by
pytest.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _load() -> float:
    return os.getloadavg()[0]


def stepper(sizes, repeats):
    import numpy as np

    from flexjoint_drake import PlantParameters
    from flexjoint_drake.ensemble import METRIC_NAMES, build_ensemble_system, simulate_ensemble
    from flexjoint_drake.study import StudySpec
    cores = os.cpu_count() or 1
    variants = {"ports": dict(fused=False), "fused": dict(fused=True, threads=1),
                f"fused, {cores} threads": dict(fused=True, threads=cores)}
    out = {}
    for N in sizes:
        spec = StudySpec(samples=N, seed=1)
        plants = [PlantParameters(**spec.sample_parameters(i)) for i in range(N)]
        system = build_ensemble_system(spec.base, plants)
        simulate_ensemble(spec.base, plants[:N], system=system, fused=True)   # compile / warm
        best = {k: float("inf") for k in variants}
        runs = {}
        for _ in range(repeats):
            for name, kw in variants.items():
                t0 = time.perf_counter()
                runs[name] = simulate_ensemble(spec.base, plants, system=system, **kw)
                best[name] = min(best[name], time.perf_counter() - t0)
        same = all(np.array_equal(runs[k].metrics[m], runs["ports"].metrics[m], equal_nan=True)
                   for m in METRIC_NAMES for k in variants)
        out[N] = {**{f"{k}_s": round(v, 3) for k, v in best.items()},
                  **{f"ports / {k}": round(best["ports"] / v, 2) for k, v in best.items()
                     if k != "ports"},
                  "bitwise_equal": same, "load": round(_load(), 2)}
        print(f"stepper N={N}: " + ", ".join(f"{k} {v:.2f} s" for k, v in best.items())
              + f"; bitwise equal {same}, load {_load():.1f}", flush=True)
    return out


def command(samples, repeats, tmp, baseline=None):
    exe = [sys.executable, "-m", "flexjoint_drake", "montecarlo", "--samples", str(samples),
           "--seed", "1", "--no-progress"]
    variants = {"default": [], "default --no-plot": ["--no-plot"],
                "processes": ["--backend", "processes"],
                "processes --no-plot": ["--backend", "processes", "--no-plot"]}
    here = str(Path(__file__).resolve().parents[1])
    trees = {"new": here, **({"baseline": str(Path(baseline).resolve())} if baseline else {})}
    best, reported = {}, {}
    for r in range(repeats):
        for name, extra in variants.items():
            for tree, root in trees.items():
                key = name if tree == "new" else f"{name} [baseline]"
                out = Path(tmp) / f"{key.replace(' ', '_')}_{r}"
                env = {**os.environ, "PYTHONPATH": root}
                t0 = time.perf_counter()
                proc = subprocess.run([*exe, "--out", str(out), *extra], capture_output=True,
                                      text=True, check=True, env=env, cwd=tmp)
                wall = time.perf_counter() - t0
                if wall < best.get(key, float("inf")):
                    best[key] = wall
                    m = re.search(r"start-up: .*?([\d.]+) s", proc.stdout)
                    s = re.search(r"samples in ([\d.]+) s \(([\d.]+) samples/s", proc.stdout)
                    reported[key] = {"startup_s": float(m.group(1)) if m else None,
                                     "sampling_s": float(s.group(1)) if s else None,
                                     "reported_samples_per_s": float(s.group(2)) if s else None}
                print(f"command [{key}] repeat {r}: {wall:.2f} s wall "
                      f"({samples / wall:.0f} samples/s whole command), load {_load():.1f}",
                      flush=True)
    csvs = sorted(Path(tmp).glob("*/samples.csv"))
    same = all(filecmp.cmp(csvs[0], c, shallow=False) for c in csvs[1:])
    result = {name: {"wall_s": round(w, 2), "samples_per_s_whole_command": round(samples / w, 1),
                     **reported[name]} for name, w in best.items()}
    for name in variants:
        if baseline:
            result[name]["baseline / new"] = round(best[f"{name} [baseline]"] / best[name], 2)
    return result, same


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--baseline-tree", help="a checkout of an older commit to compare against")
    p.add_argument("--skip-stepper", action="store_true", help="time the command only")
    a = p.parse_args(argv)
    result = {"load_start": round(_load(), 2), "cpus": os.cpu_count()}
    if not a.skip_stepper:
        result["stepper"] = stepper((1000, a.samples), a.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        result["command"], result["samples_csv_identical"] = command(a.samples, a.repeats, tmp,
                                                                     a.baseline_tree)
    print(f"samples.csv identical across the command variants: {result['samples_csv_identical']}")
    result["load_end"] = round(_load(), 2)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
