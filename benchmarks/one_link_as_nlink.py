#!/usr/bin/env python
"""The one-link ensemble against the same arms run as n = 1 through the n-link ensemble.

    python benchmarks/one_link_as_nlink.py [--samples 500] [--t-final 10] [--repeats 3]

The paper's one-link study runs its closed-form laws in one compiled multi-step kernel
(flexjoint_drake/ensemble.py, ``_closed_loop_steps``); the n-link ensemble runs the generic
regressor laws (nlink.one_link.one_link_nlink_config: the pendulum URDF, theta_r = [MgL, I])
through the diagram's ports, one compiled law call per system and evaluation. Both are given
the same ``--samples`` plants drawn uniformly from the paper's box (seed 0), the same fixed
RK3 step (1 ms) and horizon. Reported per repeat, the two alternated: wall time, samples/s,
the ratio n-link / one-link, and max |e1 difference| over every sample and log time (the
two paths are the same arithmetic up to the order of operations). The first repeat includes
each path's compilation (cold where the cache is cold); the ratio is taken over the others.

This is the measurement behind "the one-link study still runs its own closed forms": the
n-link path reproduces its trajectories, at the cost this prints. The last line of stdout
is one JSON object with every figure. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
import warnings

import numpy as np

from flexjoint_drake import KwanYeungConfig
from flexjoint_drake.config import SimulationOptions
from flexjoint_drake.ensemble import simulate_ensemble
from flexjoint_drake.nlink.ensemble import simulate_nlink_ensemble
from flexjoint_drake.nlink.one_link import one_link_nlink_config
from flexjoint_drake.rigid.pendulum import one_link_arm

STEP = 1e-3     # the one-link study's fixed step [s]


def paper_plants(config: KwanYeungConfig, samples: int, seed: int = 0):
    """``samples`` true plants uniform in the paper's box (I, MgL, J, k)."""
    rng = np.random.default_rng(seed)
    lo, hi = config.box.lower, config.box.upper
    return [dataclasses.replace(config.plant, **{name: rng.uniform(getattr(lo, name), getattr(hi, name))
                                                 for name in ("I", "MgL", "J", "k")})
            for _ in range(samples)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--t-final", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    config = KwanYeungConfig(simulation=SimulationOptions(t_final=a.t_final))
    plants = paper_plants(config, a.samples)
    nconfig = one_link_nlink_config(config)
    arms = [one_link_arm(p) for p in plants]
    rows = []
    for rep in range(a.repeats):
        t0 = time.perf_counter()
        one = simulate_ensemble(config, plants, fixed_step=STEP)
        t_one = time.perf_counter() - t0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")       # none expected: the vertex bound is a proof for n = 1
            t0 = time.perf_counter()
            nl = simulate_nlink_ensemble(nconfig, arms, fixed_step=STEP)
            t_nl = time.perf_counter() - t0
        de1 = float(np.nanmax(np.abs(np.asarray(one.e1).reshape(a.samples, -1)
                                     - np.asarray(nl.e1).reshape(a.samples, -1))))
        row = dict(repeat=rep, one_link_s=t_one, nlink_s=t_nl, ratio=t_nl / t_one,
                   one_link_per_s=a.samples / t_one, nlink_per_s=a.samples / t_nl, max_de1=de1,
                   diverged=[int(np.sum(one.diverged)), int(np.sum(nl.diverged))])
        rows.append(row)
        print(f"repeat {rep}: one-link {t_one:6.2f} s ({row['one_link_per_s']:5.0f}/s)   "
              f"n-link n=1 {t_nl:6.2f} s ({row['nlink_per_s']:5.0f}/s)   ratio {row['ratio']:5.1f}"
              f"   max |de1| {de1:.1e} rad", flush=True)
    warm = rows[1:] or rows
    out = dict(samples=a.samples, t_final=a.t_final, step=STEP, repeats=rows,
               median_ratio_warm=statistics.median(r["ratio"] for r in warm),
               max_de1=max(r["max_de1"] for r in rows))
    print(f"median ratio (warm repeats): {out['median_ratio_warm']:.1f}; "
          f"max |de1| {out['max_de1']:.1e} rad")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
