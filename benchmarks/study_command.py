#!/usr/bin/env python
"""The one-link study as a user runs it, and the fused evaluation it runs on.

    python benchmarks/study_command.py [--samples 2000] [--repeats 2]

1. Stepper, one process: one ensemble (the paper's example, 10 s, the study's default
   box, N = 1000 and 2000) advanced by the numpy RK3 stepper with the derivatives through
   the diagram's ports (``fused=False``, the baseline) and with the fused evaluation
   (``fused=True``: one compiled loop, :func:`flexjoint_drake.ensemble.fused_derivatives`),
   interleaved ``--repeats`` times, best of each; the per-sample metrics must be bitwise
   equal (checked).
2. The whole command, ``flexjoint-drake montecarlo --samples N --seed 1``, timed by the
   wall clock of the process (imports, start-up, sampling, files, figures), for the
   default backend (processes, 2 workers) and ``--backend serial``, with and without
   figures (``--no-plot``), interleaved; and what the command itself reports (start-up,
   sampling time, samples/s over the sampling). The output folders are compared: every
   ``samples.csv`` must be byte-identical.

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
    out = {}
    for N in sizes:
        spec = StudySpec(samples=N, seed=1)
        plants = [PlantParameters(**spec.sample_parameters(i)) for i in range(N)]
        system = build_ensemble_system(spec.base, plants)
        simulate_ensemble(spec.base, plants[:N], system=system, fused=True)   # compile / warm
        best = {True: float("inf"), False: float("inf")}
        runs = {}
        for _ in range(repeats):
            for fused in (False, True):
                t0 = time.perf_counter()
                runs[fused] = simulate_ensemble(spec.base, plants, system=system, fused=fused)
                best[fused] = min(best[fused], time.perf_counter() - t0)
        same = all(np.array_equal(runs[True].metrics[m], runs[False].metrics[m], equal_nan=True)
                   for m in METRIC_NAMES)
        out[N] = {"ports_s": round(best[False], 3), "fused_s": round(best[True], 3),
                  "ratio": round(best[False] / best[True], 2), "bitwise_equal": same,
                  "load": round(_load(), 2)}
        print(f"stepper N={N}: ports {best[False]:.2f} s, fused {best[True]:.2f} s "
              f"({best[False] / best[True]:.2f}x), bitwise equal {same}, load {_load():.1f}",
              flush=True)
    return out


def command(samples, repeats, tmp):
    exe = [sys.executable, "-m", "flexjoint_drake", "montecarlo", "--samples", str(samples),
           "--seed", "1", "--no-progress"]
    variants = {"processes": [], "processes --no-plot": ["--no-plot"],
                "serial": ["--backend", "serial"],
                "serial --no-plot": ["--backend", "serial", "--no-plot"]}
    best, reported = {}, {}
    for r in range(repeats):
        for name, extra in variants.items():
            out = Path(tmp) / f"{name.replace(' ', '_')}_{r}"
            t0 = time.perf_counter()
            proc = subprocess.run([*exe, "--out", str(out), *extra], capture_output=True,
                                  text=True, check=True)
            wall = time.perf_counter() - t0
            if wall < best.get(name, float("inf")):
                best[name] = wall
                m = re.search(r"start-up: .*?([\d.]+) s", proc.stdout)
                s = re.search(r"samples in ([\d.]+) s \(([\d.]+) samples/s", proc.stdout)
                reported[name] = {"startup_s": float(m.group(1)) if m else None,
                                  "sampling_s": float(s.group(1)) if s else None,
                                  "reported_samples_per_s": float(s.group(2)) if s else None}
            print(f"command [{name}] repeat {r}: {wall:.2f} s wall "
                  f"({samples / wall:.0f} samples/s whole command), load {_load():.1f}",
                  flush=True)
    csvs = sorted(Path(tmp).glob("*/samples.csv"))
    same = all(filecmp.cmp(csvs[0], c, shallow=False) for c in csvs[1:])
    return {name: {"wall_s": round(w, 2), "samples_per_s_whole_command": round(samples / w, 1),
                   **reported[name]} for name, w in best.items()}, same


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=2)
    a = p.parse_args(argv)
    result = {"load_start": round(_load(), 2), "cpus": os.cpu_count()}
    result["stepper"] = stepper((1000, a.samples), a.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        result["command"], result["samples_csv_identical"] = command(a.samples, a.repeats, tmp)
    print(f"samples.csv identical across the command variants: {result['samples_csv_identical']}")
    result["load_end"] = round(_load(), 2)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
