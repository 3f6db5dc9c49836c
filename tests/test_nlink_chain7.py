"""The 7-joint chain (URDF) simulates with each case, end to end through the CLI.

`flexjoint-drake simulate --model-file chain7.urdf --case C` for 1 s of the
CLI's move (each joint 0 -> +/-0.5 rad over 2 s, C^4 smoothstep: 0.25 rad
covered by t = 1 s), K = 500 I, started at rest (springs pre-tensioned).
Every case uses the certified F bound (f_bound auto; the CLI's boxes, +/-3 % and Case 3's
+/-2 %, certify: sampled max rho(E_bar) 0.32 and 0.21), recorded in the fused reference law.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flexjoint_drake.cli import main
from flexjoint_drake.results import load_trajectory_csv

CHAIN7 = Path(__file__).resolve().parents[1] / "flexjoint_drake" / "rigid" / "data" / "chain7.urdf"


@pytest.mark.parametrize("case, extra, e1_bound", [
    # measured max |e1| over 1 s: 5.6e-6 (Case 1), 2.2e-5 (Case 2): 1e-3 is 0.4 % of the
    # 0.25 rad moved, far below an arm that does not track (a lag of the order of the move)
    (1, [], 1e-3),
    (2, [], 1e-3),
    # Case 3 (Craig's law; Kp = 100, Kv = 20 as in the 2-link example, adaptation slowed as
    # the README says): measured 1.9e-2, its error is driven by the parameter error through
    # e1'' + Kv e1' + Kp e1; 2.5e-2 = 10 % of the move
    (3, ["--gamma-inv", "1e-6", "--kp", "100", "--kv", "20"], 2.5e-2),
])
def test_chain7_simulates_and_tracks_with_each_case(tmp_path, case, extra, e1_bound):
    argv = ["simulate", "--model-file", str(CHAIN7), "--case", str(case), "--stiffness", "500",
            "--t-final", "1", "--out", str(tmp_path), "--name", "c7", "--no-plot", *extra]
    assert main(argv) == 0
    run = json.loads((tmp_path / "summary.json").read_text())["runs"]["c7"]
    assert run["n"] == 7 and run["finite"] and not run["diverged"]
    assert abs(run["t_final"] - 1.0) < 1e-9
    assert run["max_abs_e1"]["whole"] <= e1_bound
    # started on the surface at rest: the reaching condition keeps |sigma| <= delta = 0.1
    assert run["max_abs_sigma"] <= 0.1 and run["reaching_time"] == 0.0
    assert run["f_bound"] == "certified" and run["bound"] == "certified"
    if case == 3:       # D1_hat depends on 6 angles: its invertibility is proven per configuration
        assert run["d1_hat_invertible"] == "per-configuration"
        assert "6 joint angles" in run["d1_hat_certificate"]["reason"]
        assert run["d1_hat_certificate"]["rho"] < 1.0
    csv = load_trajectory_csv(tmp_path / "c7" / "trajectory.csv")
    assert {"q1_7", "e1_7", "u_7", "sigma_7", "V", "V_dot"} <= set(csv)
    assert np.all(np.isfinite(csv["V"]))
