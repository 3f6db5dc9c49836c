"""Reproduce the measurements behind flexjoint_drake/nlink/layer.py (not collected by pytest).

    cd REPO && PYTHONPATH=. MPLBACKEND=Agg python tests/measure_case3_layer.py runs [T_FINAL]
    cd REPO && PYTHONPATH=. python tests/measure_case3_layer.py modes
    cd REPO && PYTHONPATH=. python tests/measure_case3_layer.py rule

chain7, K = 500, Case 3 with the README's chain7 gains (tests/test_chain7_reaching.py's
SETTINGS[3] without its layer and offset: from rest), box mass=0.02,inertia=0.02,J=0.05,K=0.05.

- ``runs``: random arms 0, 1 (seed 0) and "J-low" (nominal links, every J = 0.95 J0), fixed
  step 2e-4 s, T_FINAL (default 1 s), at per-joint delta vectors: divergence times, max |e1|
  per arm, joint 7's max |e1| over the last 0.1 s. ~5-12 s a vector (the first includes
  compiling).
- ``modes``: the rightmost modes of the whole loop's finite-difference Jacobian
  (.step.closed_loop_eigenvalues) at the rest start (t = 0) and on the moving reference
  (t = 0.1 .. 0.3 s), for the random arms, the nominal arm and J-low, against the model of
  nlink/layer.py (layer_modes with each arm's own J_7, K_7 and (D^-1 K)_77 at q = 0).
- ``rule``: the rule's limits and derived delta for this box.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import warnings

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_chain7_reaching as T  # noqa: E402

from flexjoint_drake.nlink import craig, layer  # noqa: E402
from flexjoint_drake.nlink.diagram import ArmParameters  # noqa: E402
from flexjoint_drake.nlink.ensemble import simulate_nlink_ensemble  # noqa: E402
from flexjoint_drake.nlink.model import mass_and_bias  # noqa: E402
from flexjoint_drake.nlink.step import closed_loop_eigenvalues  # noqa: E402

VECTORS = ["[0.1]*7", "[0.1]*6+[0.01]", "[0.01]*6+[0.1]", "[0.1]*6+[0.07]", "[0.1]*6+[0.04]",
           "[0.1]*6+[0.03]", "[0.1]*6+[0.02]", "'auto'"]


def _setup():
    unc, options = T.SETTINGS[3]
    options = {k: v for k, v in options.items() if k not in ("boundary_layer", "q1_offset")}
    config, a, _ = T._setup(3, unc, options, ("random 0", "random 1", "nominal", "nominal"))
    J = a.J.copy()
    J[3] = 0.95 * config.nominal_arm.J          # the 4th: J-low
    return config, ArmParameters(a.theta_r, J, a.K), ("random 0", "random 1", "nominal", "J-low")


def _with_delta(config, delta):
    return config.replace(gains=dataclasses.replace(config.gains, delta=delta))


def runs(t_final=1.0):
    warnings.simplefilter("ignore", RuntimeWarning)     # the layer warnings, all-NaN slices
    config, arms, names = _setup()
    keep = [0, 1, 3]
    arms = ArmParameters(*(x[keep] for x in (arms.theta_r, arms.J, arms.K)))
    print("arms:", [names[i] for i in keep])
    for spec in VECTORS:
        delta = eval(spec)
        delta = delta if isinstance(delta, str) else np.array(delta, float)
        c = _with_delta(config, delta)
        c = c.replace(simulation=c.simulation.replace(t_final=t_final))
        t0 = time.time()
        res = simulate_nlink_ensemble(c, arms, fixed_step=T.STEP)
        e = np.abs(res.e1)
        last = res.t >= t_final - 0.1 - 1e-12
        tail = (np.nanmax(e[:, last, 6], axis=1).round(5) if last.any() and
                not np.all(np.isnan(e[:, last, 6])) else "all diverged (the log stops)")
        print(f"delta {spec}: used {np.round(res.extra['delta'], 4).tolist()}\n"
              f"  diverged at {np.round(res.divergence_time, 3)}, max|e1| "
              f"{np.nanmax(e, axis=(1, 2)).round(5)}, joint 7 last 0.1 s "
              f"{tail} ({time.time() - t0:.0f} s)", flush=True)


def _rightmost(modes, k=1):
    modes = modes[np.abs(modes) > 1e-9]          # not the estimates' zero modes
    return np.round(modes[np.argsort(-modes.real)][:k], 1)


def modes():
    config, arms, names = _setup()
    nominal = config.nominal_arm
    reg = nominal.rigid.regressor_model
    for d in (0.1, 0.07, 0.05, 0.03, 0.025, 0.02, 0.01):
        delta = np.array([0.1] * 6 + [d])
        lam = closed_loop_eigenvalues(_with_delta(config, delta), arms, [0.0, 0.1, 0.2, 0.3])
        for i, name in enumerate(names):
            D, _ = mass_and_bias(reg, np.zeros(7), np.zeros(7), arms.theta_r[i])
            A = np.linalg.inv(D)[6, 6] * arms.K[i, 6]
            model = layer.layer_modes(d, 25.0, 100.0, 20.0, 1.05 * 10.0, 1.0, arms.J[i, 6], 500.0,
                                      arms.K[i, 6], A)
            print(f"delta_7 {d}: {name:8s} rest {_rightmost(lam[i, 0], 2)}  model "
                  f"{_rightmost(model, 2)}  reference t = 0.1, 0.2, 0.3: "
                  f"{[_rightmost(lam[i, k])[0] for k in (1, 2, 3)]}", flush=True)


def rule():
    config, _, _ = _setup()
    reg = config.nominal_arm.rigid.regressor_model
    mask = craig.active_columns(reg)
    A = layer.d1_inverse_diagonal_range(reg, mask, *craig.parameter_bounds(mask, config.box))
    g = _with_delta(config, 0.1).gains.resolved(7, int(mask.sum()))
    choice = layer.choose_case3_layer(g, config.box, A, warn=False)
    print("diag(D1^-1) range", np.round(A[0]), np.round(A[1]))
    print("limit", np.round(choice.limit, 4), "delta", np.round(choice.delta, 4))


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "rule"
    {"runs": lambda: runs(*(float(x) for x in sys.argv[2:3])), "modes": modes, "rule": rule}[what]()
