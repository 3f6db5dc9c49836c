"""The compiled (numba) per-sample kernels of ensemble calcs against the numpy path.

Every kernel calls the same scalar functions as the numpy path (sliding_control,
reference_signal, ...) and performs the same IEEE operations in the same order
(no fastmath, so no FMA contraction; the same libm sin/cos), so the checks here
are bitwise: any difference means a kernel has drifted from the math it
compiles. The cases are cheap: port evaluations at one perturbed state, and
one short ensemble run.
"""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake import Gains, KwanYeungConfig, PlantParameters, SimulationOptions
from flexjoint_drake import Backend, _batch
from flexjoint_drake.diagram import build_kwan_yeung_diagram
from flexjoint_drake.ensemble import METRIC_NAMES, simulate_ensemble
from flexjoint_drake.study import StudySpec

pytest.importorskip("numba")

N = 7
SPEC = StudySpec(samples=N, seed=4)
PLANTS = [PlantParameters(**SPEC.sample_parameters(i)) for i in range(N)]
CASES = {
    "paper": KwanYeungConfig(),
    # ideal signum switching, and a dead zone that holds 2 of the 7 samples at _state() (Remark 2)
    "sign_dead_zone": KwanYeungConfig(gains=Gains(switching="sign", dead_zone=0.27)),
}
PORTS = [("plant", "measurement"), ("estimator", "tracking_error"), ("estimator", "theta_hat"),
         ("estimator", "adaptation"),
         ("reference", "zd"), ("controller", "sliding"), ("controller", "u"),
         ("disturbance", "d"), ("monitor", "lyapunov")]


KERNELS, NUMPY = Backend("numpy", kernels=True), Backend("numpy", kernels=False)


def _state(seed=0):
    """A perturbed state per sample: [q1, q1', q2, q2'] and theta_hat, one column each."""
    rng = np.random.default_rng(seed)
    x = np.array([0.3, 0.5, 0.4, 0.2])[:, None] + rng.normal(0.0, 0.05, (4, N))
    theta = np.array([0.2, 2.0])[:, None] + rng.normal(0.0, 0.1, (2, N))
    return x, theta


def _evaluate(cfg, plants, x, theta, t=0.3, backend=KERNELS):
    """Every port of PORTS and the diagram's time derivatives at (t, x, theta)."""
    one = len(plants) == 1
    system = build_kwan_yeung_diagram(
        cfg.replace(plant=plants[0] if one else cfg.plant, allow_outside_box=True),
        plants=None if one else plants, detect_reaching=False, backend=backend)
    context = system.diagram.CreateDefaultContext()
    context.SetTime(t)
    if not one:
        system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context), plants)
    system.plant.GetMyMutableContextFromRoot(context).SetContinuousState(x.ravel())
    system.estimator.GetMyMutableContextFromRoot(context).SetContinuousState(theta.ravel())
    out = {}
    for sub, port in PORTS:
        s = getattr(system, sub)
        out[port] = s.GetOutputPort(port).Eval(s.GetMyContextFromRoot(context)).copy()
    out["derivatives"] = system.diagram.EvalTimeDerivatives(context).CopyToVector()
    return out


@pytest.mark.parametrize("case", CASES)
def test_kernels_equal_numpy_and_single_runs(case):
    """Kernel path == numpy path == each sample as a single run (Python floats), bitwise."""
    cfg = CASES[case]
    x, theta = _state()
    fast = _evaluate(cfg, PLANTS, x, theta, backend=KERNELS)
    slow = _evaluate(cfg, PLANTS, x, theta, backend=NUMPY)
    for name in fast:
        assert np.array_equal(fast[name], slow[name]), name
    if case == "sign_dead_zone":  # the dead zone holds some samples and not others
        rates = fast["theta_hat"].reshape(4, N)[2]
        assert 0 < np.count_nonzero(rates == 0.0) < N
    for i in (0, N - 1):
        one = _evaluate(cfg, [PLANTS[i]], x[:, i:i + 1], theta[:, i:i + 1])
        for name in one:
            if name == "derivatives":  # [plant 4 N, estimator 2 N] -> the sample's 6 entries
                column = fast[name].reshape(6, N)[:, i]
            else:
                column = fast[name].reshape(-1, N)[:, i]
            assert np.array_equal(one[name], column), name


def test_ensemble_run_equal_with_and_without_kernels():
    """A short ensemble run (calc kernels and the stepper's RK3 sums): bitwise equal."""
    cfg = KwanYeungConfig(simulation=SimulationOptions(t_final=0.5))
    runs = {}
    for flag in (True, False):
        runs[flag] = simulate_ensemble(cfg, PLANTS, backend=Backend("numpy", kernels=flag))
    a, b = runs[True], runs[False]
    assert np.array_equal(a.e1, b.e1, equal_nan=True)
    for m in METRIC_NAMES:
        assert np.array_equal(a.metrics[m], b.metrics[m], equal_nan=True), m


def test_ensemble_diagram_converts_to_autodiff():
    """Object arrays (AutoDiffXd) take the numpy path: an ensemble still converts, and its
    derivative values match the float diagram's. Tolerance: 1e-14 relative, a few ulps,
    in case Drake's AutoDiffXd sin/cos round differently from numpy's on some platform
    (the arithmetic is otherwise the same double operations)."""
    system = build_kwan_yeung_diagram(KwanYeungConfig(), plants=PLANTS[:3], detect_reaching=False,
                                      backend=KERNELS)
    ad = system.diagram.ToAutoDiffXd()
    assert ad.GetSubsystemByName("plant").backend == KERNELS      # the copies keep it
    ctx, ad_ctx = system.diagram.CreateDefaultContext(), ad.CreateDefaultContext()
    x = np.linspace(0.1, 0.9, len(ctx.get_continuous_state_vector().CopyToVector()))
    ctx.SetContinuousState(x)
    ad_ctx.SetContinuousState(x)
    ctx.SetTime(0.2)
    ad_ctx.SetTime(0.2)
    ref = system.diagram.EvalTimeDerivatives(ctx).CopyToVector()
    got = np.array([v.value() for v in ad.EvalTimeDerivatives(ad_ctx).CopyToVector()])
    np.testing.assert_allclose(got, ref, rtol=1e-14, atol=0.0)


def test_kernel_switch(monkeypatch):
    """FLEXJOINT_DRAKE_JIT=0 makes the default backend's kernels off; use_kernel only for
    float ensembles of a system built with kernels."""
    monkeypatch.setenv("FLEXJOINT_DRAKE_JIT", "0")
    assert not Backend.default().kernels
    monkeypatch.delenv("FLEXJOINT_DRAKE_JIT")
    assert Backend.default().kernels
    assert _batch.use_kernel(np.zeros(10), 5, True)
    assert not _batch.use_kernel(np.zeros(10), 5, False)          # built without kernels
    assert not _batch.use_kernel(np.zeros(5), 5, True)              # one sample: Python floats
    assert not _batch.use_kernel(np.zeros(10, dtype=object), 5, True)  # AutoDiffXd / Expression


def test_systems_keep_the_kernels_they_were_built_with():
    """Two ensembles built with and without kernels in one process each run their own route:
    the numpy-built one never calls a kernel (and both agree bitwise)."""
    from flexjoint_drake import plant as plant_module
    cfg = CASES["paper"]
    x, theta = _state(1)
    calls = []
    real = plant_module._measurement_kernel
    plant_module._measurement_kernel = lambda *a: calls.append(1) or real(*a)
    try:
        slow = _evaluate(cfg, PLANTS, x, theta, backend=NUMPY)
        assert not calls
        fast = _evaluate(cfg, PLANTS, x, theta, backend=KERNELS)
        assert calls
    finally:
        plant_module._measurement_kernel = real
    for name in fast:
        assert np.array_equal(fast[name], slow[name]), name
