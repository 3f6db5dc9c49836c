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

    python benchmarks/one_link_as_nlink.py --fused-vs-ports [--samples 500] [--t-final 10]
        [--two-link-samples 100 500] [--two-link-t-final 2] [--repeats 3]

measures instead the n-link ensemble's two routes of the derivatives against each other,
alternated in this process: through the diagram's ports (``fused=False``) and fused
(nlink.ensemble.fused_nlink_derivatives, the default), for (a) the one-link arm as n = 1
(``--samples`` plants as above, ``--t-final`` s) and (b) the planar 2-link arm of the tests
(tests/conftest.py), Case 2, ``--two-link-samples`` copies of its true arm for
``--two-link-t-final`` s; each at the 1 ms step. Reported per repeat: wall time of each
route, their ratio (ports / fused) and whether e1 and the metrics are bitwise equal; the
median ratio over the warm repeats (all but the first).

    python benchmarks/one_link_as_nlink.py --fused-vs-ports --case3 [--case3-samples 100]
        [--two-link-t-final 2] [--chain7-samples 10] [--chain7-t-final 0.2] [--repeats 3]

the same for Case 3 (Craig's law with projection) instead: (c) the planar 2-link arm,
``--case3-samples`` arms sampled in the Case 3 box of tests/test_nlink_ensemble.py (the
default gains, 0.5 ms step: 1 ms diverges) for ``--two-link-t-final`` s; (d) chain7
(K = 500, the gains, box and 0.2 ms step of tests/test_chain7_reaching.py, whose D1^
certificate is checked at every configuration), ``--chain7-samples`` random arms (seed 0)
for ``--chain7-t-final`` s.

    python benchmarks/one_link_as_nlink.py --steps-vs-evaluations [--samples 500]
        [--t-final 10] [--two-link-samples 100 500] [--two-link-t-final 2]
        [--chain7-samples 10] [--chain7-t-final 0.2] [--case3] [--case3-samples 100] [--repeats 3]

measures the fused route with its compiled steps (nlink/loop_kernel.py: the steps between
guard events, the logs and sigma' in compiled calls of the laws' C code, the default where
the laws are compiled) against its per-evaluation calls (``compiled_steps=False``), for (a)
the one-link arm as n = 1, (b) the planar 2-link arm, Case 2 and Case 1 (gamma_inv 1), and
(c) chain7 Case 2 (tests/test_chain7_reaching.py's box, gains and step), and Case 3 as
``--fused-vs-ports --case3`` runs it (the 2-link arm's ``--case3-samples`` sampled arms at
0.5 ms for ``--two-link-t-final`` s; chain7 ``--chain7-samples`` arms for ``--chain7-t-final``
s); with ``--case3`` only the Case 3 parts. Ratio is evaluations over steps.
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
    ap.add_argument("--fused-vs-ports", action="store_true",
                    help="the n-link ensemble's fused route against its ports (see above)")
    ap.add_argument("--two-link-samples", type=int, nargs="*", default=[100, 500])
    ap.add_argument("--two-link-t-final", type=float, default=2.0)
    ap.add_argument("--steps-vs-evaluations", action="store_true",
                    help="the fused n-link route with and without its compiled steps")
    ap.add_argument("--case3", action="store_true",
                    help="with --fused-vs-ports or --steps-vs-evaluations: Case 3 on the 2-link "
                    "arm and chain7 only (see above)")
    ap.add_argument("--case3-samples", type=int, default=100)
    ap.add_argument("--chain7-samples", type=int, default=10)
    ap.add_argument("--chain7-t-final", type=float, default=0.2)
    a = ap.parse_args(argv)
    if a.fused_vs_ports:
        return fused_vs_ports(a)
    if a.steps_vs_evaluations:
        return steps_vs_evaluations(a)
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


#: The routes ``--fused-vs-ports`` compares (name, simulate_nlink_ensemble options).
FUSED_VS_PORTS = (("ports", dict(fused=False)), ("fused", dict(fused=True, compiled_steps=False)))

#: ``--steps-vs-evaluations``: the fused route's per-evaluation calls against its compiled steps.
STEPS_VS_EVALUATIONS = (("evaluations", dict(fused=True, compiled_steps=False)),
                        ("steps", dict(fused=True, compiled_steps=True)))


def _routes(label: str, config, arms, repeats: int, step: float = STEP,
            routes=FUSED_VS_PORTS) -> dict:
    """The n-link ensemble of ``arms`` through the two ``routes`` (default: the ports and
    fused), alternated ``repeats`` times at the fixed ``step``: wall times, ratio (first over
    second), bitwise agreement."""
    (name_a, opts_a), (name_b, opts_b) = routes
    rows = []
    for rep in range(repeats):
        times, results = {}, {}
        for name, opts in routes:
            t0 = time.perf_counter()
            results[name] = simulate_nlink_ensemble(config, arms, fixed_step=step, **opts)
            times[name] = time.perf_counter() - t0
        a, b = results[name_a], results[name_b]
        same = bool(np.array_equal(a.e1, b.e1, equal_nan=True) and all(
            np.array_equal(a.metrics[k], b.metrics[k], equal_nan=True) for k in a.metrics))
        row = {"repeat": rep, f"{name_a}_s": times[name_a], f"{name_b}_s": times[name_b],
               "ratio": times[name_a] / times[name_b], "bitwise_equal": same,
               "evaluations": 3 * a.steps, "fused_route": bool(b.extra["fused"]),
               "compiled_steps": bool(b.extra["compiled_steps"]),
               "diverged": int(np.sum(b.diverged))}
        rows.append(row)
        print(f"{label} repeat {rep}: {name_a} {times[name_a]:6.2f} s   {name_b} "
              f"{times[name_b]:6.2f} s   ratio {row['ratio']:4.2f}   bitwise equal {same}",
              flush=True)
    warm = rows[1:] or rows
    return {"label": label, "step": step, "routes": [name_a, name_b],
            "samples": len(arms) if isinstance(arms, list) else arms.batch_size,
            "repeats": rows,
            f"median_{name_a}_s": statistics.median(r[f"{name_a}_s"] for r in warm),
            f"median_{name_b}_s": statistics.median(r[f"{name_b}_s"] for r in warm),
            "median_ratio_warm": statistics.median(r["ratio"] for r in warm)}


def steps_vs_evaluations(a) -> int:
    """``--steps-vs-evaluations``: the fused route with and without its compiled steps
    (nlink/loop_kernel.py) for (a) the one-link arm as n = 1, (b) the planar 2-link arm,
    Case 2 and Case 1, (c) chain7 Case 2 (the CLI's box and gains of tests/test_chain7_reaching.py),
    then Case 3 (:func:`_case3_parts`); with ``--case3`` only Case 3."""
    import os
    import sys
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
    from conftest import planar_two_link_arms
    from flexjoint_drake.nlink import NLinkConfig, NLinkGains

    warnings.simplefilter("ignore")   # none expected (the vertex bound is a proof for n = 1)
    case3 = _case3_parts(a, routes=STEPS_VS_EVALUATIONS)
    if a.case3:
        return _report_steps(case3)
    config = KwanYeungConfig(simulation=SimulationOptions(t_final=a.t_final))
    arms = [one_link_arm(p) for p in paper_plants(config, a.samples)]
    parts = [_routes(f"one-link as n=1, N={a.samples}, {a.t_final:g} s",
                     one_link_nlink_config(config), arms, a.repeats, routes=STEPS_VS_EVALUATIONS)]
    from flexjoint_drake.rigid import FlexibleArm
    nominal, true, box = planar_two_link_arms()
    for case in (2, 1):
        gains = NLinkGains(case=case, gamma_inv=1.0)
        if case == 1:
            true = FlexibleArm(true.rigid, J=true.J, K=nominal.K)     # Case 1: K known
        two = NLinkConfig(true, nominal, box=box, gains=gains,
                          simulation=SimulationOptions(t_final=a.two_link_t_final))
        for N in a.two_link_samples:
            parts.append(_routes(f"2-link Case {case}, N={N}, {a.two_link_t_final:g} s", two,
                                 [true] * N, a.repeats, routes=STEPS_VS_EVALUATIONS))
    parts.append(_chain7_part(a, 2, STEPS_VS_EVALUATIONS))
    return _report_steps(parts + case3)


def _report_steps(parts) -> int:
    """``--steps-vs-evaluations``' summary lines and JSON."""
    for p in parts:
        print(f"{p['label']}: evaluations {p['median_evaluations_s']:.2f} s, steps "
              f"{p['median_steps_s']:.2f} s, ratio {p['median_ratio_warm']:.2f} (median of the "
              "warm repeats)")
    print(json.dumps(dict(step=STEP, parts=parts)))
    return 0


def _case3_parts(a, routes=FUSED_VS_PORTS) -> list:
    """``--fused-vs-ports --case3`` (and the Case 3 part of ``--steps-vs-evaluations``, with
    ``routes``): (c) the planar 2-link arm, (d) chain7, Case 3."""
    from conftest import planar_two_link_arms
    from flexjoint_drake.nlink import NLinkConfig, NLinkGains, craig
    from flexjoint_drake.nlink.uncertainty import Uncertainty, sample_arms

    nominal, true, _ = planar_two_link_arms()
    box = craig.Case3Box.around(nominal.rigid.theta(), nominal.J, np.asarray(nominal.K, float),
                                theta_rel=0.02, J_rel=0.05, k_rel=0.05)
    # gamma_inv = 1: the gains of the recorded results (NLinkGains' default before "auto",
    # the per-case default 0.005)
    two = NLinkConfig(true, nominal, box=box, gains=NLinkGains(case=3, gamma_inv=1.0),
                      simulation=SimulationOptions(t_final=a.two_link_t_final))
    arms, _, _ = sample_arms(nominal, Uncertainty(mass=0.01, inertia=0.01, J=0.02, K=0.05), 3,
                             range(a.case3_samples))
    parts = [_routes(f"2-link Case 3, N={a.case3_samples}, {a.two_link_t_final:g} s", two, arms,
                     a.repeats, step=5e-4, routes=routes)]
    parts.append(_chain7_part(a, 3, routes))
    return parts


def _chain7_part(a, case: int, routes) -> dict:
    """chain7 (K = 500, tests/test_chain7_reaching.py's gains, box and step for ``case``),
    ``--chain7-samples`` random arms (seed 0) for ``--chain7-t-final`` s, through ``routes``."""
    from test_chain7_reaching import SETTINGS, STEP as CHAIN7_STEP, _setup

    uncertainty, options = SETTINGS[case]
    chain7, arms, _ = _setup(case, uncertainty, options,
                             [f"random {i}" for i in range(a.chain7_samples)])
    chain7 = dataclasses.replace(chain7, simulation=chain7.simulation.replace(
        t_final=a.chain7_t_final))
    return _routes(f"chain7 Case {case}, N={a.chain7_samples}, {a.chain7_t_final:g} s", chain7,
                   arms, a.repeats, step=CHAIN7_STEP, routes=routes)


def fused_vs_ports(a) -> int:
    """``--fused-vs-ports``: (a) the one-link arm as n = 1, (b) the planar 2-link arm, Case 2;
    with ``--case3`` (c), (d) instead."""
    import os
    import sys
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
    from conftest import planar_two_link_arms
    from flexjoint_drake.nlink import NLinkConfig

    warnings.simplefilter("ignore")   # none expected (the vertex bound is a proof for n = 1)
    if a.case3:
        parts = _case3_parts(a)
    else:
        config = KwanYeungConfig(simulation=SimulationOptions(t_final=a.t_final))
        arms = [one_link_arm(p) for p in paper_plants(config, a.samples)]
        parts = [_routes(f"one-link as n=1, N={a.samples}, {a.t_final:g} s",
                         one_link_nlink_config(config), arms, a.repeats)]
        nominal, true, box = planar_two_link_arms()
        two = NLinkConfig(true, nominal, box=box,
                          simulation=SimulationOptions(t_final=a.two_link_t_final))
        for N in a.two_link_samples:
            parts.append(_routes(f"2-link Case 2, N={N}, {a.two_link_t_final:g} s", two,
                                 [true] * N, a.repeats))
    for p in parts:
        print(f"{p['label']}: ports {p['median_ports_s']:.2f} s, fused {p['median_fused_s']:.2f} s,"
              f" ratio {p['median_ratio_warm']:.2f} (median of the warm repeats)")
    print(json.dumps(dict(step=None if a.case3 else STEP, parts=parts)))   # parts: their own
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
