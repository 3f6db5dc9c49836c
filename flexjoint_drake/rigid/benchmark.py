"""Derivation time and evaluation cost of the rigid-arm layer, for 2 and 7 joints.

Run ``python -m flexjoint_drake.rigid.benchmark`` (add ``--batch N`` for
another batch size). Prints a markdown table. Times are process CPU time
(``time.process_time``), best of several repeats, so that other processes
sharing the cores inflate them less; expect +-30 % run to run all the same.
"""

from __future__ import annotations

import argparse
import time
import timeit

import numpy as np

from .multibody import MultibodyArm
from .planar import planar_two_link_urdf


def _best(f, number: int, repeat: int = 5) -> float:
    """Best time of one call of f [s]."""
    return min(timeit.repeat(f, number=number, repeat=repeat, timer=time.process_time)) / number


def _derivation(load) -> tuple[float, float, MultibodyArm]:
    """Wall times [s] of the first (load + validate + extract) and reduction, and the arm."""
    start = time.perf_counter()
    arm = load()
    t_load = time.perf_counter() - start
    return t_load, arm.regressor_model.derivation_time, arm


def measure(name: str, load, batch: int = 1000) -> dict:
    """Timings [s] of one arm: derivation, single-sample and per-sample batch evaluations."""
    t_load, t_reduce, arm = _derivation(load)
    R = arm.regressor_model
    n = arm.n
    rng = np.random.default_rng(0)
    q, qd, v, a, r = rng.standard_normal((5, n))
    th = R.theta()
    jet = rng.standard_normal((3, n))
    Q, QD, V, A = rng.standard_normal((4, batch, n))
    JET = rng.standard_normal((3, batch, n))
    row = {
        "arm": name, "n": n, "p": R.n_theta, "load": t_load, "reduce": t_reduce,
        "Y": _best(lambda: R(q, qd, v, a), 100),
        "Y theta": _best(lambda: R.times(q, qd, v, a, th), 100),
        "Y^T r": _best(lambda: R.transpose_times(q, qd, v, a, r), 100),
        "dY/dq": _best(lambda: R.dq(q, qd, v, a), 20),
        "Y,Y',Y''": _best(lambda: R.jet(jet, jet, jet, jet), 20),
        "Drake D": _best(lambda: arm.mass_matrix(q), 200),
        "Drake C v": _best(lambda: arm.coriolis_times(q, qd, v), 200),
        "Drake G": _best(lambda: arm.gravity(q), 200),
        "batch Y": _best(lambda: R(Q, QD, V, A), 2, 3) / batch,
        "batch Y,Y',Y''": _best(lambda: R.jet(JET, JET, JET, JET), 1, 3) / batch,
    }
    return row


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1000, help="batch size N (default 1000)")
    args = parser.parse_args(argv)
    rows = [measure("planar 2-link URDF",
                    lambda: MultibodyArm.from_string(planar_two_link_urdf()), args.batch),
            measure("chain7 (iiwa-like)", MultibodyArm.chain7, args.batch)]
    print("derivation [ms, wall, first call in this process]:")
    print("| arm | n | p | load+check+extract | base-parameter reduction |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['arm']} | {r['n']} | {r['p']} | {r['load'] * 1e3:.1f} "
              f"| {r['reduce'] * 1e3:.1f} |")
    keys = ["Y", "Y theta", "Y^T r", "dY/dq", "Y,Y',Y''", "Drake D", "Drake C v", "Drake G",
            "batch Y", "batch Y,Y',Y''"]
    print(f"\nevaluation [us per sample; 'batch' = per sample of a batch of {args.batch}]:")
    print("| arm | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for r in rows:
        print(f"| {r['arm']} | " + " | ".join(f"{r[k] * 1e6:.1f}" for k in keys) + " |")
    return rows


if __name__ == "__main__":
    main()
