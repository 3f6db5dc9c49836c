"""NLinkGains' gamma_inv default "auto": the CLI's per-case table, in one place.

``model.default_gamma_inv`` (Case 1: mean of the known K, Case 2: 1, Case 3: 0.005) is what
``NLinkGains(gamma_inv="auto")`` (the default) resolves to and what ``simulate``'s
``--gamma-inv`` defaults to; runs record the number used. Before, NLinkGains had 1.0 for
every case, and ``NLinkGains(case=3)`` was stiff: 31 of 100 sampled 2-link arms diverged at
Case 3's 0.5 ms fixed step (against 0 of 100 with 0.005; the measurement is
:func:`test_case3_python_defaults_track_sampled_arms_at_the_study_step` at N = 100).
"""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake.cli import build_parser
from flexjoint_drake.config import ConfigError, SimulationOptions
from flexjoint_drake.nlink import NLinkConfig, NLinkGains, build_nlink_diagram, default_gamma_inv
from flexjoint_drake.nlink.ensemble import build_nlink_ensemble, simulate_nlink_ensemble
from flexjoint_drake.nlink.step import CASE_FIXED_STEPS
from flexjoint_drake.nlink.uncertainty import Uncertainty, derive_box, sample_arms
from flexjoint_drake.simulate_arm import nlink_config
from flexjoint_drake.simulate_options import resolve

from conftest import planar_two_link_arms

#: --stiffness per case for the CLI comparison: unequal in Cases 1 and 3 (Case 1's default is
#: their mean, 25, neither 1 nor an entry). Case 1's K is known, so the box's k interval (+/-10 %
#: around the mean, which 20 lies outside) does not apply (nlink.config.outside_box).
STIFFNESS = {1: ["20", "30"], 2: ["20"], 3: ["20", "30"]}


def test_auto_resolves_per_case():
    """default_gamma_inv's table, and NLinkGains(case=c).resolved(n, p, K) with it for every
    adapted parameter; numbers and per-parameter sequences pass unchanged. Exact equality:
    the values are copied, not computed (Case 1's mean of 20 and 30 is exact in floats)."""
    K = np.array([20.0, 30.0])
    assert default_gamma_inv(1, K) == 25.0
    assert default_gamma_inv(2) == 1.0 and default_gamma_inv(3) == 0.005
    for case, want in ((1, 25.0), (2, 1.0), (3, 0.005)):
        g = NLinkGains(case=case)
        assert g.gamma_inv == "auto"
        assert np.array_equal(g.resolved(2, 6, K=K)["gamma_inv"], np.full(6, want))
    assert np.array_equal(NLinkGains(case=3, gamma_inv=1.0).resolved(2, 3)["gamma_inv"], np.ones(3))
    seq = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert np.array_equal(NLinkGains(case=1, gamma_inv=seq).resolved(2, 6)["gamma_inv"], seq)
    with pytest.raises(ConfigError, match=r"gamma_inv 'auto' in Case 1 .*known stiffness K"):
        NLinkGains(case=1).resolved(2, 6)            # Case 1 needs K for its mean


@pytest.mark.parametrize("bad", ["fast", "AUTO", ""])
def test_unknown_gamma_inv_string_is_refused(bad):
    """A string other than "auto" raises a ConfigError naming gamma_inv and what it may be,
    at resolution and when the diagram is built."""
    message = r"gamma_inv must be a positive number, one per base parameter or 'auto'"
    with pytest.raises(ConfigError, match=message):
        NLinkGains(case=2, gamma_inv=bad).resolved(2, 6)
    nominal, true, box = planar_two_link_arms()
    with pytest.raises(ConfigError, match=message):
        build_nlink_diagram(true, nominal, box=box, gains=NLinkGains(gamma_inv=bad))


def _monitor_gamma_inv(system, case) -> np.ndarray:
    """The gamma_inv the built diagram uses: the monitor's parameter ([lambda, k_D (n),
    gamma_inv (p)] in Cases 1, 2; [gamma_inv (m), P, Q] in Case 3)."""
    mon = system.monitor
    mc = mon.GetMyContextFromRoot(system.diagram.CreateDefaultContext())
    n, p = system.n, mon.p
    values = mc.get_numeric_parameter(mon._p).get_value()
    return np.array(values[:p] if case == 3 else values[2 * n:2 * n + p])


@pytest.mark.parametrize("case", [1, 2, 3])
def test_python_defaults_equal_the_cli_defaults(case):
    """``simulate --model two-link --case c`` (parsed and resolved as the command line does)
    gets the gamma_inv that NLinkGains(case=c) resolves to, the diagram builder uses it with
    the Python defaults, and both runs' records store that number, not "auto". Exact: the
    same function computes both."""
    args = build_parser().parse_args(["simulate", "--model", "two-link", "--case", str(case),
                                      "--stiffness", *STIFFNESS[case]])
    _, ns = resolve(args)
    cli = nlink_config(ns)
    K = np.broadcast_to(np.asarray(cli.nominal_arm.K, float), (cli.n,))
    want = float(np.mean(K)) if case == 1 else {2: 1.0, 3: 0.005}[case]
    assert cli.gains.gamma_inv == want                       # the CLI passes the number
    py = cli.replace(gains=NLinkGains(case=case))             # the Python default: "auto"
    system = build_nlink_diagram(py.true_arm, py.nominal_arm, box=py.box, gains=py.gains)
    p = system.monitor.p
    assert np.array_equal(py.gains.resolved(cli.n, p, K=K)["gamma_inv"], np.full(p, want))
    assert np.array_equal(_monitor_gamma_inv(system, case), np.full(p, want))
    assert py.record()["gains"]["gamma_inv"] == want == cli.record()["gains"]["gamma_inv"]


def test_case3_python_defaults_track_sampled_arms_at_the_study_step():
    """NLinkGains(case=3) with its defaults on 20 sampled 2-link arms (the n-link study's
    default uncertainty and derived box), 2 s of the default 0 -> 0.5 rad moves at Case 3's
    0.5 ms study step (CASE_FIXED_STEPS): no arm diverges and every arm tracks. Measured
    (N = 100, seeds 0..99): 0 of 100 diverged, max |e1| 0.033 rad, median max |u| 206 N m;
    with the old gamma_inv = 1: 31 of 100 diverged (5 of these 20), median max |u| 2.3e4 N m."""
    nominal, _, _ = planar_two_link_arms()
    U = Uncertainty(mass=(0.03,), inertia=(0.03,), J=(0.05,), K=(0.05,))   # ArmStudySpec's default
    box, _ = derive_box(nominal, U, 3)
    arms, _, _ = sample_arms(nominal, U, 3, range(20))
    h = CASE_FIXED_STEPS[3]
    config = NLinkConfig(true_arm=nominal, nominal_arm=nominal, box=box, gains=NLinkGains(case=3),
                         simulation=SimulationOptions(t_final=2.0, log_period=0.01, fixed_step=h))
    system = build_nlink_ensemble(config, arms)
    assert np.all(_monitor_gamma_inv(system, 3) == 0.005)
    res = simulate_nlink_ensemble(config, arms, fixed_step=h, system=system)
    assert not np.any(res.diverged), res.divergence_time
    # 0.05 rad: 1.5x the largest max |e1| measured over 100 arms (0.033 rad, on a 0.5 rad
    # move); a stiff or untracking loop (adaptation off: 1.35 rad) is far above it
    assert np.max(res.metrics["max_abs_e1"]) < 0.05
    # 5e3 N m: 2x the largest max |u| over 100 arms (2.5e3); the old default's median is 2.3e4
    assert np.max(res.metrics["max_abs_u"]) < 5e3
