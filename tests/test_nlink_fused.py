"""The linearized bound F (NLinkGains(f_bound="linear")), the fused reference law and C compilation.

- jerk_deviation_linear is the first-order change of the jerk deviation over
  the box: for a tiny box it must equal the exact vertex maximum
  (jerk_deviation_bound over all vertices) to second order;
- with the default margin it covers the deviation sampled densely over a
  +/-3 % box (vertices and interior), the claim of model.py's "Bound F";
- the recorded (and compiled) NLinkReferenceLaw law equals the numpy route;
- compilation: cached by hash, falls back to the virtual machine with a
  warning when the compiler fails, and can be switched off.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import casadi_backend, mirrored_context, numpy_backend
from flexjoint_drake import Backend, compile_cache
from flexjoint_drake.backend import find_compiler
from flexjoint_drake.config import ConfigError
from flexjoint_drake.nlink import NLinkBox, NLinkGains, build_nlink_diagram, fused, model
from flexjoint_drake.rigid import (FlexibleArm, MultibodyArm, PlanarTwoLinkParameters, fast,
                                   planar_two_link_urdf)

NOM = PlanarTwoLinkParameters()
TRUE = NOM.replace(m1=1.02, m2=1.02, I1=0.085)
K0 = 20.0


@pytest.fixture(scope="module")
def arms():
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(NOM)), J=[1.0, 1.0], K=K0)
    true = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(TRUE)), J=[1.03, 1.03], K=21.0)
    return nominal, true


def _box(arm, rel):
    return NLinkBox.around(arm.rigid.theta(), arm.J, K0, theta_rel=rel, J_rel=0.05, k_rel=rel)


def _state(reg, rng):
    n = reg.n
    q, qd, qdd, zdot = rng.uniform(-np.pi, np.pi, n), *rng.standard_normal((3, n))
    T, _, _ = model.mass_and_bias_regressors(reg, q, qd)
    Yb = model.jerk_bias_regressor(reg, q, qd, qdd)
    return T, Yb, zdot


def _half_widths(box):
    dth = np.maximum(box.theta_upper - box.theta0, box.theta0 - box.theta_lower)
    return dth, max(box.k_upper - box.k0, box.k0 - box.k_lower) / box.k0


def test_linear_bound_is_the_vertex_maximum_of_a_tiny_box(arms):
    """Box +/-1e-5: the exact vertex maximum equals the first-order bound to second order.

    The rest is ~rho = |D0^-1| |T| dtheta relative (<= 0.47 on a +/-3 % box, linear in the
    width: <= 1.6e-4 at 1e-5); rounding is ~1e-16 / 1e-5. A wrong first-order term (a
    dropped T x or dk part, a sign) changes the bound by O(1): 1e-3 separates the two.
    """
    nominal, _ = arms
    box = _box(nominal, 1e-5)
    theta_c, k_c, exhaustive = box.corners()
    assert exhaustive
    dth, dk = _half_widths(box)
    reg = nominal.rigid.regressor_model
    rng = np.random.default_rng(0)
    for _ in range(10):
        T, Yb, zdot = _state(reg, rng)
        exact = model.jerk_deviation_bound(T, Yb, zdot, box.theta0, 1.0, (theta_c, k_c / box.k0))
        linear = model.jerk_deviation_linear(T, Yb, zdot, box.theta0, dth, dk)
        assert np.all(np.abs(linear - exact) <= 1e-3 * exact), (linear, exact)
    # margin multiplies
    assert np.allclose(model.jerk_deviation_linear(T, Yb, zdot, box.theta0, dth, dk, 1.5), 1.5 * linear,
                       rtol=1e-15, atol=0)


@pytest.mark.parametrize("which", ["two-link", "chain7"])
def test_default_margin_covers_the_deviation_sampled_over_the_box(arms, which):
    """The claim of model.py: on +/-3 % boxes the sup over the box (2000 vertices + 2000
    interior points per state) stays below 1.5 x the first-order bound (measured ratio
    <= 1.22 / 1.27). Also reported: the ratio exceeds 1 somewhere, i.e. the margin is needed."""
    nominal, _ = arms
    arm = nominal if which == "two-link" else FlexibleArm(MultibodyArm.chain7(), J=np.ones(7), K=K0)
    box = _box(arm, 0.03)
    dth, dk = _half_widths(box)
    reg = arm.rigid.regressor_model
    rng = np.random.default_rng(1)
    p, worst = box.p, 0.0
    for _ in range(8):
        T, Yb, zdot = _state(reg, rng)
        lin = model.jerk_deviation_linear(T, Yb, zdot, box.theta0, dth, dk)
        u = rng.integers(0, 2, (4000, p)) * 2.0 - 1.0
        u[:2000] = rng.uniform(-1, 1, (2000, p))
        ths = box.theta0 + u * dth
        ks = 1.0 + dk * (rng.integers(0, 2, 4000) * 2.0 - 1.0)
        D0 = T @ box.theta0
        x1, x2 = np.linalg.solve(D0, zdot), np.linalg.solve(D0, Yb @ box.theta0)
        Ds = np.einsum("ijk,mk->mij", T, ths)
        s1 = np.linalg.solve(Ds, (ks[:, None] * zdot)[..., None])[..., 0]
        s2 = np.linalg.solve(Ds, (ths @ Yb.T)[..., None])[..., 0]
        sup = np.abs(s1 - x1).max(0) + np.abs(s2 - x2).max(0)
        assert np.all(sup <= 1.5 * lin), (sup / lin)
        worst = max(worst, float(np.max(sup / lin)))
    assert worst > 1.0      # first order alone would not do: the margin is needed


def _random_context(system, rng):
    n = system.n
    q1, q1dot = rng.uniform(-1, 1, (2, n))
    ctx = system.create_context(q1=q1, q1dot=q1dot, q2=q1 + 0.3 * rng.standard_normal(n),
                                q2dot=q1dot + 0.3 * rng.standard_normal(n))
    ctx.SetTime(rng.uniform(0, 2))
    est = system.estimator.GetMyMutableContextFromRoot(ctx)
    th = est.get_continuous_state_vector().CopyToVector()
    est.SetContinuousState(th * (1 + 0.2 * rng.standard_normal(len(th))))
    return ctx


@pytest.mark.filterwarnings("ignore:f_bound=:UserWarning")     # the uncertified bounds warn
@pytest.mark.parametrize("bound", ["certified", "linear", "vertices"])
@pytest.mark.parametrize("case, dead_zone", [(2, 0.0), (1, 0.0), (2, 1e3)])
def test_fused_reference_law_equals_the_numpy_route(arms, case, dead_zone, bound):
    """NLinkReferenceLaw's zd port (one recorded, compiled call) equals signals() on the numpy
    back end (model.fast_reference_signals + certified.jerk_deviation_certified /
    jerk_deviation_linear / jerk_deviation_bound).

    Tolerance 1e-11 of each block's scale: the same sums in another order, but CasADi
    solves with D0 by QR and numpy by LU; cond(D0) <~ 1e2 on the planar arm, so ~1e-14.
    dead_zone = 1e3: always inside, adaptation 0 (theta_hat'' = 0 in both).
    """
    casadi = casadi_backend()
    nominal, true = arms
    if case == 1:   # K known (and unequal): the same K in both arms
        nominal, true = (FlexibleArm(a.rigid, J=a.J, K=[20.0, 30.0]) for a in (nominal, true))
    box = _box(nominal, 0.03)
    # gamma_inv = 1: the gains this was measured with (NLinkGains' default before "auto")
    gains = NLinkGains(case=case, f_bound=bound, dead_zone=dead_zone, gamma_inv=1.0)
    system, numpy_system = (build_nlink_diagram(true, nominal, box=box, gains=gains, backend=b)
                            for b in (casadi, numpy_backend()))
    ref, ref_np = system.reference, numpy_system.reference
    assert ref.f_bound == bound
    if bound == "vertices":     # all vertices, few enough to be recorded in the law
        assert ref.exhaustive and fused.records_vertex_law(fast.for_regressor(ref.reg, casadi), ref._m)
    rng = np.random.default_rng(2)
    for _ in range(4):
        ctx = _random_context(system, rng)
        port = ref.get_output_port(0).Eval(ref.GetMyContextFromRoot(ctx))
        s = ref_np.signals(ref_np.GetMyContextFromRoot(mirrored_context(numpy_system, ctx)))
        for k, name in enumerate(("zd", "zd_dot", "zd_ddot0", "F")):
            got = port[2 * k:2 * k + 2]
            scale = max(1.0, np.abs(s[name]).max())
            assert np.abs(got - s[name]).max() <= 1e-11 * scale, (name, got, s[name])
        assert np.all(s["F"] > 0)


def test_auto_bound_is_certified_the_others_warn_and_errors(arms):
    nominal, true = arms
    box = _box(nominal, 0.03)
    ref = build_nlink_diagram(true, nominal, box=box).reference
    assert ref.f_bound == "certified" and 0.0 < ref.rho < 1.0
    for bound in ("linear", "vertices"):          # the uncertified route: used, with a warning
        with pytest.warns(UserWarning, match="not proven"):
            assert build_nlink_diagram(true, nominal, box=box, gains=NLinkGains(f_bound=bound)
                                       ).reference.f_bound == bound
    with pytest.raises(ConfigError, match="f_bound"):
        NLinkGains(f_bound="interval").resolved(2, 6)
    with pytest.raises(ConfigError, match="f_margin"):
        NLinkGains(f_margin=0.5).resolved(2, 6)
    with pytest.raises(ConfigError, match="f_margin"):
        NLinkGains(f_margin=float("nan")).resolved(2, 6)


def _tiny_function():
    ca = pytest.importorskip("casadi")
    x = ca.SX.sym("x", 3)
    return ca.Function("fj_test_tiny", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[2] ** 2)])


def test_compiled_function_is_cached_and_equals_the_virtual_machine(tmp_path, monkeypatch):
    if find_compiler() is None:
        pytest.skip("no C compiler on this machine")
    monkeypatch.setenv("FLEXJOINT_DRAKE_CACHE", str(tmp_path))
    f = _tiny_function()
    g = compile_cache.compiled(f)
    assert g.is_a("External") if hasattr(g, "is_a") else g is not f
    assert len(list(tmp_path.glob("fj_test_tiny-*.so"))) == 1
    x = np.array([0.3, -1.2, 2.5])
    # same operations in C as in the virtual machine: bitwise here (sin, *, ^2)
    assert np.array_equal(np.array(g(x)).ravel(), np.array(f(x)).ravel())
    before = compile_cache.COMPILE_TIMES["fj_test_tiny"]
    compile_cache.compiled(f)                            # second time: the cached library
    assert compile_cache.COMPILE_TIMES["fj_test_tiny"] - before < 0.5
    assert len(list(tmp_path.glob("fj_test_tiny-*.so"))) == 1


def test_compile_falls_back_with_a_warning_and_can_be_switched_off(tmp_path, monkeypatch):
    f = _tiny_function()
    monkeypatch.setenv("FLEXJOINT_DRAKE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "false")                    # a "compiler" that always fails
    with pytest.warns(RuntimeWarning, match="virtual machine"):
        assert compile_cache.compiled(f) is f
    # switched off: the casadi-vm route records its laws and compiles none of them
    cr = fast.for_regressor(MultibodyArm.from_string(planar_two_link_urdf(NOM)).regressor_model,
                            Backend("casadi-vm"))
    assert cr.compiler is None
    assert not cr.plant.function.is_a("External") and not list(tmp_path.glob("*.so"))
    with pytest.raises(ValueError, match="laws"):
        Backend("sometimes")


def test_compiler_without_native_flags_builds_portable(tmp_path, monkeypatch):
    """A compiler that refuses -march=native (compile_cache._CFLAGS) still compiles, with the portable
    flags, and no warning: the library loads and gives the virtual machine's numbers."""
    import shutil
    import warnings
    cc = find_compiler()
    if cc is None or shutil.which("sh") is None:
        pytest.skip("no C compiler or sh on this machine")
    fake = tmp_path / "cc-no-native"
    fake.write_text('#!/bin/sh\nfor a in "$@"; do [ "$a" = "-march=native" ] && exit 1; done\n'
                    f'exec {cc} "$@"\n')
    fake.chmod(0o755)
    monkeypatch.setenv("FLEXJOINT_DRAKE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", str(fake))
    f = _tiny_function()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g = compile_cache.compiled(f)
    assert g is not f and len(list((tmp_path / "cache").glob("fj_test_tiny-*.so"))) == 1
    x = np.array([0.3, -1.2, 2.5])
    assert np.array_equal(np.array(g(x)).ravel(), np.array(f(x)).ravel())


@pytest.mark.filterwarnings("ignore:f_bound=:UserWarning")
@pytest.mark.parametrize("bound", ["linear", "certified"])
def test_run_with_linear_bound_keeps_the_reaching_condition(arms, bound):
    """A 2-link run with f_bound="linear" or "certified": sigma stays in the layer and
    |f - f0| <= F along it.

    f - f0 = -Psi (j - j0) with the true jerk j = D^-1 (k z' - b) (as in test_nlink.py's
    vertex version); 1e-9 absolute is the rounding of the D^-1 solves.
    """
    from flexjoint_drake.config import TrajectoryConfig
    from flexjoint_drake.nlink import simulate_nlink
    nominal, true = arms
    box = _box(nominal, 0.03)
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 1.0), waypoints=(0.0, 0.3)),
            TrajectoryConfig(kind="waypoints", times=(0.0, 1.0), waypoints=(0.0, -0.2))]
    system = build_nlink_diagram(true, nominal, box=box, trajectories=traj, log_period=0.01,
                                 gains=NLinkGains(delta=0.1, lam=2.0, f_bound=bound))
    r = simulate_nlink(system, 1.0, system.create_context(on_surface=True))
    assert not r.diverged
    # started on sigma = 0: the reaching condition keeps |sigma| <= delta; 1.05 allows the
    # integrator's local error at the layer's edge (as test_nlink.py)
    assert np.max(np.abs(r.sigma)) <= 1.05 * 0.1
    theta_r, _, K = system.plant.get_parameters(system.plant.GetMyContextFromRoot(
        system.diagram.CreateDefaultContext()))
    # signals(): the numpy route (a twin diagram), checked equal to the port above
    numpy_system = build_nlink_diagram(true, nominal, box=box, trajectories=traj,
                                       gains=NLinkGains(delta=0.1, lam=2.0, f_bound=bound),
                                       backend=numpy_backend())
    ref, n = numpy_system.reference, numpy_system.n
    ctx = numpy_system.diagram.CreateDefaultContext()
    for i in range(0, len(r.t), 10):
        meas = r.ports["measurement"][i].reshape(5, n)
        numpy_system.plant.GetMyMutableContextFromRoot(ctx).SetContinuousState(meas[[0, 1, 3, 4]].ravel())
        numpy_system.estimator.GetMyMutableContextFromRoot(ctx).SetContinuousState(
            r.ports["theta_hat"][i][:numpy_system.estimator.p])
        ctx.SetTime(r.t[i])
        s = ref.signals(ref.GetMyContextFromRoot(ctx))
        j = model.nominal_jerk(s["T"], s["Yb"], theta_r, 1.0, K * (meas[4] - meas[1]))
        assert np.all(np.abs(s["Psi"] @ (j - s["j0"])) <= s["F"] + 1e-9), r.t[i]


@pytest.mark.parametrize("dead_zone", [0.0, 1e3])
def test_fused_adaptation_rate_equals_the_numpy_route(arms, dead_zone):
    """NLinkEstimatorLaw's theta_hat port: [theta_hat, -Gamma^-1 Y^T r] by the recorded call
    (fused.adaptation_rate) and by numpy (tracking_errors + Regressor.transpose_times).

    1e-12 of the rate's scale: the same products summed in another order. dead_zone = 1e3
    (always inside): the rate is 0 on both routes.
    """
    nominal, true = arms
    systems = {name: build_nlink_diagram(true, nominal, box=_box(nominal, 0.03),
                                         gains=NLinkGains(dead_zone=dead_zone), backend=b)
               for name, b in (("casadi", casadi_backend()), ("numpy", numpy_backend()))}
    system = systems["casadi"]
    est = system.estimator
    rng = np.random.default_rng(5)
    for _ in range(4):
        ctx = _random_context(system, rng)
        ec = est.GetMyContextFromRoot(ctx)
        values = {}
        for backend, s in systems.items():
            values[backend] = s.estimator.get_output_port(1).Eval(
                s.estimator.GetMyContextFromRoot(mirrored_context(s, ctx)))
        scale = max(1.0, np.abs(values["numpy"]).max())
        assert np.abs(values["casadi"] - values["numpy"]).max() <= 1e-12 * scale
        rate = values["numpy"][est.p:]
        assert (np.all(rate == 0.0) if dead_zone else np.any(rate != 0.0))
        assert np.array_equal(values["numpy"][:est.p],
                              ec.get_continuous_state_vector().CopyToVector())


def test_fused_plant_measurement_equals_the_numpy_route(arms):
    """NLinkPlantLaw's measurement (q1'' = D^-1 (K z - C q1' - G)) by the recorded call and by
    numpy (model.mass_and_bias + LU). 1e-12 of the scale: QR against LU on D with
    cond(D) <~ 1e2 (~1e-14); the state blocks are copied, bitwise."""
    nominal, true = arms
    systems = {name: build_nlink_diagram(true, nominal, box=_box(nominal, 0.03), backend=b)
               for name, b in (("casadi", casadi_backend()), ("numpy", numpy_backend()))}
    system = systems["casadi"]
    rng = np.random.default_rng(6)
    for _ in range(4):
        ctx = _random_context(system, rng)
        values = {}
        for backend, s in systems.items():
            values[backend] = s.plant.get_output_port(0).Eval(
                s.plant.GetMyContextFromRoot(mirrored_context(s, ctx))).reshape(5, 2)
        scale = max(1.0, np.abs(values["numpy"][2]).max())
        assert np.abs(values["casadi"][2] - values["numpy"][2]).max() <= 1e-12 * scale
        assert np.abs(values["numpy"][2]).max() > 0.0
        assert np.array_equal(values["casadi"][[0, 1, 3, 4]], values["numpy"][[0, 1, 3, 4]])


def _case3_box(arm, rel):
    from flexjoint_drake.nlink.craig import Case3Box
    return Case3Box.around(arm.rigid.theta(), arm.J, np.full(arm.n, K0), theta_rel=rel, J_rel=0.05,
                           k_rel=rel)


def test_case3_linear_bound_is_the_vertex_maximum_of_a_tiny_box(arms):
    """Case 3 (K diagonal): as the Case 2 test above, box +/-1e-5, all 2^(6+2) vertices; the
    same error budget (second-order rest <= 1.6e-4 relative, rounding ~1e-11)."""
    from flexjoint_drake.nlink.craig import jerk_deviation_linear_diag
    # the vertex bound with K diagonal is model's, with K0 (n) and the corners K_c (m, n)
    from flexjoint_drake.nlink.model import jerk_deviation_bound
    nominal, _ = arms
    box = _case3_box(nominal, 1e-5)
    theta_c, K_c, exhaustive = box.corners()
    assert exhaustive
    r = box.rigid
    dth = np.maximum(r.theta_upper - r.theta0, r.theta0 - r.theta_lower)
    dK = np.maximum(box.K_upper - box.K0, box.K0 - box.K_lower)
    reg = nominal.rigid.regressor_model
    rng = np.random.default_rng(3)
    for _ in range(10):
        T, Yb, zdot = _state(reg, rng)
        exact = jerk_deviation_bound(T, Yb, zdot, r.theta0, box.K0, (theta_c, K_c))
        linear = jerk_deviation_linear_diag(T, Yb, zdot, r.theta0, box.K0, dth, dK)
        assert np.all(np.abs(linear - exact) <= 1e-3 * exact), (linear, exact)


def test_case3_default_margin_covers_the_deviation_sampled_over_the_box(arms):
    """Case 3's box of the CLI and example (+/-2 % theta_r, +/-6 % K) on chain7: the sup over
    2000 vertices + 2000 interior points per state stays below 1.5 x the first-order bound
    (measured ratio <= 1.08)."""
    from flexjoint_drake.nlink.craig import jerk_deviation_linear_diag
    arm = FlexibleArm(MultibodyArm.chain7(), J=np.ones(7), K=K0)
    from flexjoint_drake.nlink.craig import Case3Box
    box = Case3Box.around(arm.rigid.theta(), arm.J, np.full(7, 500.0), theta_rel=0.02, J_rel=0.05,
                          k_rel=0.06)
    r = box.rigid
    dth = np.maximum(r.theta_upper - r.theta0, r.theta0 - r.theta_lower)
    dK = np.maximum(box.K_upper - box.K0, box.K0 - box.K_lower)
    reg = arm.rigid.regressor_model
    rng = np.random.default_rng(4)
    p, worst = box.p, 0.0
    for _ in range(8):
        T, Yb, zdot = _state(reg, rng)
        lin = jerk_deviation_linear_diag(T, Yb, zdot, r.theta0, box.K0, dth, dK)
        u = rng.integers(0, 2, (4000, p)) * 2.0 - 1.0
        u[:2000] = rng.uniform(-1, 1, (2000, p))
        uk = rng.integers(0, 2, (4000, 7)) * 2.0 - 1.0
        uk[:2000] = rng.uniform(-1, 1, (2000, 7))
        ths, Ks = r.theta0 + u * dth, box.K0 + uk * dK
        D0 = np.einsum("ikp,p->ik", T, r.theta0)
        x1, x2 = np.linalg.solve(D0, box.K0 * zdot), np.linalg.solve(D0, Yb @ r.theta0)
        Ds = np.einsum("ikp,mp->mik", T, ths)
        s1 = np.linalg.solve(Ds, (Ks * zdot)[..., None])[..., 0]
        s2 = np.linalg.solve(Ds, (ths @ Yb.T)[..., None])[..., 0]
        sup = np.abs(s1 - x1).max(0) + np.abs(s2 - x2).max(0)
        assert np.all(sup <= 1.5 * lin), (sup / lin)
        worst = max(worst, float(np.max(sup / lin)))
    assert worst > 1.0     # measured 1.08: first order alone would not do here either


def test_a_damaged_cached_library_is_replaced(tmp_path, monkeypatch):
    """A file in the cache that does not load (here: not a library at all) is removed with a
    warning; that call falls back to the virtual machine (same numbers) and the next use
    compiles anew."""
    f = _tiny_function()
    if find_compiler() is None:
        pytest.skip("no C compiler on this machine")
    monkeypatch.setenv("FLEXJOINT_DRAKE_CACHE", str(tmp_path))
    first = compile_cache.compiled(f)
    (lib,) = tmp_path.glob("fj_test_tiny-*.so")
    del first                                         # unload before damaging the file
    lib.write_bytes(b"not a shared library")
    with pytest.warns(RuntimeWarning, match="could not load"):
        again = compile_cache.compiled(f)
    x = np.array([0.3, -1.2, 2.5])
    assert np.array_equal(np.array(again(x)).ravel(), np.array(f(x)).ravel())
    assert not lib.exists()
    compile_cache.compiled(f)
    assert lib.exists()


def test_cache_prune_and_clear(tmp_path, monkeypatch, capsys):
    """prune_cache removes the libraries not loaded for the given days and keeps the rest
    (loading marks a library as used); `flexjoint-drake cache --clear` empties the cache;
    a negative age is refused."""
    import os
    import time

    from flexjoint_drake.cli import main
    monkeypatch.setenv("FLEXJOINT_DRAKE_CACHE", str(tmp_path))
    old, new = tmp_path / "a-1.so", tmp_path / "b-2.so"
    for f in (old, new):
        f.write_bytes(b"x" * 10)
    week = time.time() - 7 * 86400.0
    os.utime(old, (week, week))
    info = compile_cache.cache_info()
    # +/-0.1 day: the file was dated exactly 7 days back a few milliseconds ago
    assert info["files"] == 2 and info["bytes"] == 20 and 6.9 < info["oldest_days"] < 7.1
    assert compile_cache.prune_cache(30.0) == 0        # both used within 30 days
    assert compile_cache.prune_cache(3.0) == 1 and not old.exists() and new.exists()
    assert main(["cache"]) == 0 and "1 compiled library" in capsys.readouterr().out
    assert main(["cache", "--clear"]) == 0 and not new.exists()
    assert "removed 1 compiled library" in capsys.readouterr().out
    assert main(["cache", "--prune", "-1"]) == 2
    with pytest.raises(ValueError, match="older_than_days"):
        compile_cache.prune_cache(-1.0)


def test_cache_key_follows_the_recorded_code_only():
    """compile_cache.source_hash (the compiled laws' cache key): a change to a formula function or a
    constant changes it; a change to a LeafSystem's calc, to a docstring-free layout (blank
    lines moving the code) does not."""
    import types

    source_hash = compile_cache.source_hash

    def module(src):
        m = types.ModuleType("fake_formulas")
        exec(compile(src, "fake_formulas.py", "exec"), m.__dict__)
        return m

    base = ("from pydrake.systems.framework import LeafSystem\nSCALE = 2.0\n"
            "def law(x):\n    return SCALE * x + 1.0\n"
            "class Calc(LeafSystem):\n    def calc(self, x):\n        return law(x)\n")
    key = source_hash([], [module(base)])
    assert source_hash([], [module("\n\n\n" + base)]) == key            # moved
    assert source_hash([], [module(base.replace("return law(x)", "return law(x) + 0"))]) == key
    assert source_hash([], [module(base.replace("+ 1.0", "+ 1.5"))]) != key
    # a system's law object (marked system_glue) is glue too; an unmarked class is not
    glue = base + "class CalcLaw:\n    system_glue = True\n    def calc(self, x):\n        return law(x)\n"
    assert source_hash([], [module(glue.replace("return law(x)\n", "return law(x) + 0\n")
                                        )]) == source_hash([], [module(glue)])
    plain = glue.replace("    system_glue = True\n", "")
    assert source_hash([], [module(plain.replace("return law(x)\n", "return law(x) + 0\n")
                                        )]) != source_hash([], [module(plain)])
    assert source_hash([], [module(base.replace("SCALE = 2.0", "SCALE = 3.0"))]) != key
    # an object default (its repr holds an address): the same key for two instances
    odd = base.replace("def law(x):", "OPS = object()\ndef law(x, ops=OPS):")
    assert source_hash([], [module(odd)]) == source_hash([], [module(odd)])


def test_cache_key_is_the_same_in_every_process():
    """The keys of the real recording code, computed in two fresh processes, agree (a key
    that differed would recompile every law in every process)."""
    import subprocess
    import sys
    code = ("from flexjoint_drake.nlink import fused; from flexjoint_drake.rigid import fast; "
            "print(fused._source(), fast._sources())")
    keys = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           check=True).stdout for _ in range(2)}
    assert len(keys) == 1
