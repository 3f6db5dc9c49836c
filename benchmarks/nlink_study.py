#!/usr/bin/env python
"""Throughput of n-link Monte Carlo studies against a per-sample loop of single runs (issue 14).

    python benchmarks/nlink_study.py            # the issue's figures, ~20 min quiet, ~45 min under load
    python benchmarks/nlink_study.py --quick    # smoke run, ~1 min: every part, small sizes

Everything is measured in one invocation (the machine is shared and noisy: the load
average is recorded before and after each part; compare the ratios):

1. **2-link arm, Case 2, 10 s runs**, the default uncertainty. The study is run as a user
   runs it, ``flexjoint-drake montecarlo --model two-link --case 2 --samples N --seed 1
   --t-final 10`` (a subprocess, ``--workers`` processes; its own ``summary.json`` gives
   samples/s over the sampling, start-up apart). Then, in this process, a per-sample loop
   of the library's own single runs, ``flexjoint_drake.simulate``, of the same sampled
   arms (samples 0 .. ``--loop``-1, rebuilt from the study's seeds) in two variants:

   * ``fixed``: the same fixed-step RK3 at the ensemble's step (1 ms): the same
     discretisation, hence the same accuracy by construction (Drake's RK3 in the single
     run, the numpy stepper repeating it in the ensemble; the single run also isolates
     its reaching-time witness, so a few steps differ);
   * ``adaptive``: error-controlled RK3 at simulate's n-link default accuracy 1e-4.

   The accuracy of each route is stated against a reference single run of sample 0
   (error-controlled RK3 at ``--reference-accuracy``, default 1e-8): the relative error
   of max |e1|, the error of max |u|, and max |e1| over the last second. The ratio
   "study / loop" divides the study's samples/s by the loop's on the same cores: the
   loop's single-process rate times ``--workers`` (ideal scaling, which favours the loop).
   Targets: >= 10 samples/s and >= 10x the loop (the faster of its two variants).
2. **chain7, Case 2, 2 s runs**, K = 500 N m/rad (the ``[options]`` of a study file), the
   default uncertainty, at the study's default fixed step: derived from chain7's own loop
   (flexjoint_drake.nlink.step: 0.85 of RK3's stability limit at its fastest pole,
   -32 + 7730i 1/s, on the fast corner of the uncertainty at t = 1.4 s: 1.923e-4 s =
   10 ms / 52), or ``--chain7-step`` if given. Before the derivation the default was the
   planar arm's 1 ms, with which every chain7 sample diverged at ~0.8 s, as at 5e-4 and
   4e-4 s; 2.5e-4 s stays bounded but reaches max |u| ~ 1e5 N m against ~39 N m; 2e-4 s
   matches the error-controlled single run, which the loop here checks. With ``--cold``
   (default) the study runs on an empty compile cache (``FLEXJOINT_DRAKE_CACHE``), so its
   start-up line is the compile of chain7's laws; a second, tiny study on that cache gives
   the warm start-up. Target >= 2 samples/s.
3. **Peak memory per worker** (the largest worker's VmHWM, ``summary.json``
   ``timing.peak_rss_mb.largest_worker``) of 2-link Case 2 studies of each ``--memory``
   size at a fixed ``--memory-batch`` (so that flat means: does not grow with the number
   of samples), ``--memory-t-final`` s runs (default 10, the issue's runs). A study of part
   1 with the same size, batch and length is reused, not run again.

The last line of stdout is one JSON object with every figure (``--json FILE`` also writes
it). Not collected by pytest.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CHAIN7 = ROOT / "flexjoint_drake" / "rigid" / "data" / "chain7.urdf"


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _montecarlo(args: list[str], out: Path, env: dict | None = None) -> dict:
    """Run ``flexjoint-drake montecarlo ARGS --out OUT`` as a user would (a new process);
    returns its summary.json with the outer wall time (process start included) and the load."""
    cmd = [sys.executable, "-m", "flexjoint_drake", "montecarlo", *args, "--out", str(out),
           "--no-plot", "--no-progress", "--overwrite"]
    shown = "flexjoint-drake montecarlo " + " ".join(args)
    print(f"$ {shown}", flush=True)
    load0 = _load()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})})
    wall = time.perf_counter() - t0
    print(proc.stdout.rstrip(), flush=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{shown} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    t = summary["timing"]
    return {"command": shown, "samples": summary["study"]["samples"],
            "samples_per_s": t["samples_per_s"], "sampling_s": t["sampling_s"],
            "startup_s": t["startup_s"], "wall_time_s": t["wall_time_s"],
            "process_wall_s": round(wall, 2), "workers": t["workers"], "batch_size": t["batch_size"],
            "peak_rss_mb": t["peak_rss_mb"], "counts": summary["counts"],
            "load_before": load0, "load_after": _load(), "_summary": summary}


def _spec_of(summary: dict):
    from flexjoint_drake.study.arms import ArmStudySpec
    names = {f.name for f in dataclasses.fields(ArmStudySpec)}
    return ArmStudySpec.from_dict({k: v for k, v in summary["study"].items() if k in names})


def _rows(out: Path) -> dict:
    from flexjoint_drake.study import load_samples
    return load_samples(out)


def _single(spec, case: int, index: int, fixed_step, accuracy: float = 1e-4) -> dict:
    """Sample ``index`` of ``spec`` as one ``simulate`` run (fixed_step None: error-controlled)."""
    from flexjoint_drake import simulate
    from flexjoint_drake.nlink.uncertainty import sample_arms
    from flexjoint_drake.study.arms import _prepared
    config, _ = _prepared(spec, case)
    t0 = time.perf_counter()
    arm = sample_arms(config.nominal_arm, spec.uncertainty, case, [spec.sample_seed(index)])[0]
    run = config.replace(true_arm=arm, simulation=config.simulation.replace(
        fixed_step=fixed_step, accuracy=accuracy))
    res = simulate(run)           # builds its own diagram, as a user's loop would
    wall = time.perf_counter() - t0
    s = res.summary()
    u = np.asarray(res.signals["u"])
    return {"wall_s": wall, "steps": int(res.steps), "diverged": bool(res.diverged),
            "max_abs_e1": s["max_abs_e1"]["whole"],
            "max_abs_e1_last_second": s["max_abs_e1"]["last_second"],
            "max_abs_u": float(np.nanmax(np.abs(u)))}


def _loop(spec, case: int, count: int, step: float, variants=("fixed", "adaptive")) -> dict:
    """The per-sample loop, variants alternated sample by sample (same load for both)."""
    runs = {v: [] for v in variants}
    for i in range(count):
        for v in variants:
            r = _single(spec, case, i, step if v == "fixed" else None)
            runs[v].append(r)
            print(f"  loop {v} sample {i}: {r['wall_s']:.2f} s, {r['steps']} steps, "
                  f"max|e1| {r['max_abs_e1']:.6e}, max|u| {r['max_abs_u']:.4g}", flush=True)
    return runs


def _accuracy(study_rows: dict, label: str, runs: dict, ref: dict | None) -> dict:
    """Study row vs loop runs on the same samples; each route vs the reference (sample 0)."""
    idx = [k for k, c in enumerate(study_rows["controller"]) if c == label]
    ens = {m: np.asarray(study_rows[m], float)[idx]
           for m in ("max_abs_e1", "max_abs_e1_last_second", "max_abs_u")}
    out = {}
    for v, rs in runs.items():
        n = len(rs)
        e = np.array([r["max_abs_e1"] for r in rs])
        u = np.array([r["max_abs_u"] for r in rs])
        out[f"study_vs_{v}"] = {
            "max_abs_e1_rel_diff": float(np.max(np.abs(ens["max_abs_e1"][:n] / e - 1))),
            "max_abs_u_rel_diff": float(np.max(np.abs(ens["max_abs_u"][:n] / u - 1))),
            "max_abs_e1_last_second_abs_diff": float(np.max(np.abs(
                ens["max_abs_e1_last_second"][:n] - [r["max_abs_e1_last_second"] for r in rs])))}
    if ref is not None:
        routes = {"study": {m: float(ens[m][0]) for m in ens},
                  **{v: rs[0] for v, rs in runs.items()}}
        out["vs_reference_sample0"] = {
            name: {"max_abs_e1_rel_err": abs(r["max_abs_e1"] / ref["max_abs_e1"] - 1),
                   "max_abs_u_rel_err": abs(r["max_abs_u"] / ref["max_abs_u"] - 1),
                   "max_abs_e1_last_second": r["max_abs_e1_last_second"]}
            for name, r in routes.items()}
        out["reference_sample0"] = {k: ref[k] for k in ("max_abs_e1", "max_abs_e1_last_second",
                                                         "max_abs_u", "steps", "wall_s")}
    return out


def _strip(study: dict) -> dict:
    return {k: v for k, v in study.items() if not k.startswith("_")}


def two_link(a, tmp: Path) -> dict:
    out = tmp / "two_link"
    args = ["--model", "two-link", "--case", "2", "--samples", str(a.samples), "--seed", "1",
            "--t-final", str(a.t_final), "--workers", str(a.workers)]
    study = _montecarlo(args, out)
    spec = _spec_of(study["_summary"])
    step = spec.step(2)
    load0 = _load()
    runs = _loop(spec, 2, a.loop, step)
    ref = None
    if a.reference_accuracy:
        ref = _single(spec, 2, 0, None, a.reference_accuracy)
        print(f"  reference (accuracy {a.reference_accuracy:g}) sample 0: {ref['wall_s']:.1f} s, "
              f"{ref['steps']} steps, max|e1| {ref['max_abs_e1']:.6e}, max|u| {ref['max_abs_u']:.4g}",
              flush=True)
    loop = {v: {"samples_per_s_one_process": round(len(rs) / sum(r["wall_s"] for r in rs), 4),
                "s_per_sample": round(sum(r["wall_s"] for r in rs) / len(rs), 3),
                "steps_per_sample": round(float(np.mean([r["steps"] for r in rs])))}
            for v, rs in runs.items()}
    rate = study["samples_per_s"]
    for v in loop:
        on_cores = loop[v]["samples_per_s_one_process"] * a.workers
        loop[v]["samples_per_s_on_workers_cores"] = round(on_cores, 4)
        loop[v]["study_over_loop"] = round(rate / on_cores, 1)
        loop[v]["study_over_loop_one_process"] = round(rate / loop[v]["samples_per_s_one_process"], 1)
    best = max(loop.values(), key=lambda x: x["samples_per_s_one_process"])
    result = {**_strip(study), "t_final": a.t_final, "fixed_step": step,
              "loop": {"count": a.loop, "variants": loop, "load_before": load0, "load_after": _load(),
                       "accuracy": _accuracy(_rows(out), "case2", runs, ref),
                       "reference_accuracy": a.reference_accuracy},
              "targets": {"samples_per_s >= 10": rate >= 10,
                          "study/loop >= 10 (faster loop, on the same cores)":
                              rate / (best["samples_per_s_one_process"] * a.workers) >= 10}}
    return result


def chain7(a, tmp: Path) -> dict:
    out = tmp / "chain7"
    toml = tmp / "chain7.toml"
    toml.write_text("[options]\nstiffness = [500.0]\n")
    env = {}
    cache = None
    if a.cold:
        cache = tempfile.mkdtemp(prefix="fjd-cache-", dir=tmp)
        env["FLEXJOINT_DRAKE_CACHE"] = cache
    base = ["--study", str(toml), "--model", str(CHAIN7.relative_to(ROOT)), "--case", "2",
            "--seed", "1"] + ([] if a.chain7_step is None else ["--fixed-step", str(a.chain7_step)])
    study = _montecarlo(base + ["--samples", str(a.chain7_samples), "--t-final",
                                str(a.chain7_t_final), "--workers", str(a.workers)], out, env)
    described = study["_summary"]["study"]
    step = described["fixed_steps"]["case2"]
    result = {**_strip(study), "cold_cache": a.cold, "fixed_step": step,
              "fixed_step_source": described.get("fixed_step_source", "given"),
              "fixed_step_derivation": (described.get("fixed_step_derivation") or {}).get("case2"),
              "stiffness": 500.0, "t_final": a.chain7_t_final}
    if a.cold:     # the warm start-up: the same laws from the cache just filled (0.1 s: >= the envelope period)
        warm = _montecarlo(base + ["--samples", "1", "--t-final", "0.1", "--backend", "serial"],
                           tmp / "chain7_warm", env)
        result["warm_startup_s"] = warm["startup_s"]
    rows = _rows(out)
    q = study["_summary"]["quantiles"]["case2"]
    result["max_abs_u_quantiles"] = {k: q["max_abs_u"].get(k) for k in ("q50", "q95", "max")}
    if a.chain7_loop:
        spec = _spec_of(study["_summary"])
        runs = _loop(spec, 2, a.chain7_loop, step, variants=("adaptive",))
        rs = runs["adaptive"]
        one = len(rs) / sum(r["wall_s"] for r in rs)
        result["loop"] = {"count": a.chain7_loop, "variant": "adaptive (accuracy 1e-4)",
                          "samples_per_s_one_process": round(one, 4),
                          "study_over_loop": round(study["samples_per_s"] / (one * a.workers), 1),
                          "accuracy": _accuracy(rows, "case2", runs, None)}
    result["targets"] = {"samples_per_s >= 2": study["samples_per_s"] >= 2}
    return result


def memory(a, tmp: Path, reuse: dict | None) -> dict:
    out = {}
    for n in a.memory:
        if (reuse and reuse["samples"] == n and reuse["batch_size"] == a.memory_batch
                and reuse["t_final"] == a.memory_t_final):
            s, reused = reuse, True
        else:
            s, reused = _strip(_montecarlo(
                ["--model", "two-link", "--case", "2", "--samples", str(n), "--seed", "1",
                 "--t-final", str(a.memory_t_final), "--workers", str(a.workers),
                 "--batch-size", str(a.memory_batch)], tmp / f"memory_{n}")), False
        out[str(n)] = {"largest_worker_mb": s["peak_rss_mb"]["largest_worker"],
                       "this_process_mb": s["peak_rss_mb"]["this_process"],
                       "batch_size": s["batch_size"], "samples_per_s": s["samples_per_s"],
                       "sampling_s": s["sampling_s"], "t_final": a.memory_t_final,
                       "reused_from_two_link": reused, "load_before": s["load_before"],
                       "load_after": s["load_after"], "command": s["command"]}
        print(f"memory {n}: {out[str(n)]}", flush=True)
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="smoke run: small sizes and short runs (the figures mean little)")
    p.add_argument("--samples", type=int, default=1000, help="2-link study size (default 1000)")
    p.add_argument("--t-final", type=float, default=10.0, help="2-link run length [s] (default 10)")
    p.add_argument("--loop", type=int, default=3, help="samples in the per-sample loop (default 3)")
    p.add_argument("--reference-accuracy", type=float, default=1e-8,
                   help="accuracy of the reference run of sample 0 (0: none; default 1e-8)")
    p.add_argument("--chain7-samples", type=int, default=400)
    p.add_argument("--chain7-t-final", type=float, default=2.0)
    p.add_argument("--chain7-step", type=float, default=None,
                   help="chain7's fixed step [s] (default: the study's own, derived from its loop)")
    p.add_argument("--chain7-loop", type=int, default=1, help="chain7 loop samples (default 1)")
    p.add_argument("--cold", action=argparse.BooleanOptionalAction, default=True,
                   help="chain7 on an empty compile cache (default; --no-cold: the user's cache)")
    p.add_argument("--memory", type=int, nargs="*", default=[1000, 10000])
    p.add_argument("--memory-batch", type=int, default=500)
    p.add_argument("--memory-t-final", type=float, default=10.0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--skip", nargs="*", default=[], choices=("two-link", "chain7", "memory"))
    p.add_argument("--json", default=None, help="also write the JSON result here")
    a = p.parse_args(argv)
    if a.quick:
        a.samples, a.t_final, a.loop, a.reference_accuracy = 40, 1.0, 1, 0.0
        a.chain7_samples, a.chain7_t_final, a.chain7_loop, a.cold = 4, 0.2, 0, False
        a.memory, a.memory_batch, a.memory_t_final = [40, 120], 20, 1.0
    result = {"argv": sys.argv[1:] if argv is None else list(argv), "cpus": os.cpu_count(),
              "load_start": _load()}
    with tempfile.TemporaryDirectory(prefix="nlink_study-") as d:
        tmp = Path(d)
        parts = [("two-link", "two_link_case2", lambda: two_link(a, tmp)),
                 ("chain7", "chain7_case2", lambda: chain7(a, tmp)),
                 ("memory", "memory_two_link_case2",
                  lambda: memory(a, tmp, result.get("two_link_case2")))]
        for name, key, run in parts:
            if name in a.skip or (name == "memory" and not a.memory):
                continue
            try:          # a part that fails is recorded; the others still run
                result[key] = run()
            except Exception as exc:  # noqa: BLE001
                result[key] = {"error": f"{type(exc).__name__}: {exc}"}
            print(f"{name}:", json.dumps(result[key]), flush=True)
            if a.json:    # what was measured so far, in case a later part is interrupted
                Path(a.json).write_text(json.dumps(result) + "\n")
    result["load_end"] = _load()
    line = json.dumps(result)
    if a.json:
        Path(a.json).write_text(line + "\n")
    print(line)
    return result


if __name__ == "__main__":
    main()
