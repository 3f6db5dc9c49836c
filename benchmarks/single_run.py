#!/usr/bin/env python
"""One closed-loop run of the paper example: the Drake diagram against a plain scipy peer.

    python benchmarks/single_run.py [--repeats N] [--no-profile] [--quick]

What it does, in one process:

1. Reference: the peer (below) integrated by scipy DOP853 at rtol = atol = 1e-12,
   sampled every 0.01 s over [0, 10] (its own error is estimated against 1e-11).
2. Cross-check: the diagram at a tight accuracy (runge_kutta3, 1e-8) must match the
   reference in every state (q1, q1', q2, q2', theta_hat_1, theta_hat_2). The peer is
   written from the equations in the package's module docstrings, not from its code,
   so this validates both.
3. Sweeps: for each diagram integrator and each scipy method, the loosest tolerance
   whose run, and every tighter run of the sweep, reaches max|q1 - q1_ref| <= 1e-6 at
   the common sample times. Among those, the fastest (best of 3 diagram runs, of 7
   scipy runs) is chosen.
4. Timing: the chosen diagram setting and the chosen scipy setting, interleaved,
   best of ``--repeats`` (default 5). The diagram time is the simulation only
   (Simulator.Initialize + AdvanceTo, as ``simulate()`` measures it); building the
   diagram and making its simulator are reported separately.
5. Per-evaluation costs (wall / nfev, and an isolated loop of derivative evaluations
   over the reference states), and a cProfile of the diagram run.

The diagram is run exactly as ``flexjoint_drake.simulate`` runs it (public API:
``build_kwan_yeung_diagram`` with the 8 logged ports at 0.01 s, ``make_simulator``,
``DivergenceGuard`` as monitor); that the two agree is checked once.

The last line of stdout is one JSON object (diagram_s, scipy_s, ratio, accuracies,
settings, nfev, per-evaluation costs, sweeps, noise). The machine is noisy (+-30 %
run to run): both sides are timed in the same process, interleaved, and every repeat
is reported.

This is outside the test run (not collected by pytest).
"""

from __future__ import annotations

import argparse
import cProfile
import importlib.metadata
import json
import math
import os
import platform
import pstats
import sys
import time

import numpy as np
import scipy
from scipy.integrate import solve_ivp

import flexjoint_drake
from flexjoint_drake import (DivergenceGuard, KwanYeungConfig, SimulationOptions,
                             build_kwan_yeung_diagram, make_simulator, simulate)

DRAKE_VERSION = importlib.metadata.version("drake")
TARGET = 1e-6            # max |q1 - q1_ref| at the sample times [rad]
T_FINAL = 10.0
SAMPLE_PERIOD = 0.01     # diagram log period = scipy t_eval spacing
REF_TOL = 1e-12
CROSS_CHECK_ACCURACY = 1e-8

DIAGRAM_INTEGRATORS = ("runge_kutta3", "bogacki_shampine3", "runge_kutta5")
DIAGRAM_ACCURACIES = (1e-4, 5e-5, 2e-5, 1e-5, 5e-6, 2e-6, 1e-6, 1e-7)
SCIPY_METHODS = ("RK45", "DOP853", "LSODA")
SCIPY_TOLERANCES = (1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9)

STATE_NAMES = ("q1", "q1_dot", "q2", "q2_dot", "theta_hat_1", "theta_hat_2")


# ---------------------------------------------------------------------------
# The scipy peer: the same closed loop as one plain right-hand side.
# Written from the equations in the docstrings of model.py, estimator.py,
# reference.py and sliding.py (paper: Kwan & Yeung 1993, Section 3, Case 2).
# ---------------------------------------------------------------------------

def make_peer(cfg: KwanYeungConfig):
    """(rhs, x0) of the closed loop for ``cfg`` (paper example kind only).

    State x = [q1, q1', q2, q2', theta_hat_1, theta_hat_2]. Only plain numbers are
    read from ``cfg``; every equation is written out here.
    """
    g, tr, dist = cfg.gains, cfg.trajectory, cfg.disturbance
    if tr.kind != "exponential" or g.switching != "sat" or g.dead_zone != 0.0:
        raise SystemExit("the peer implements the paper example only "
                         "(exponential q1d, sat switching, no dead zone)")
    I, J, MgL, k = cfg.plant.I, cfg.plant.J, cfg.plant.MgL, cfg.plant.k
    nom, lo, hi = cfg.box.nominal, cfg.box.lower, cfg.box.upper
    I0, J0, MgL0, k0 = nom.I, nom.J, nom.MgL, nom.k
    lam, kD, phi, delta, eps = g.lam, g.k_D, g.phi, g.delta, g.eps
    g1, g2 = g.gamma_inv
    # |q1''' - q1'''_0| <= A_z |z'| + A_g |cos(q1) q1'| over the box: extreme ratio
    # deviations at the (I, MgL, k) vertices.
    A_z = max(abs(kk / ii - k0 / I0) for ii in (lo.I, hi.I) for kk in (lo.k, hi.k))
    A_g = max(abs(mm / ii - MgL0 / I0) for ii in (lo.I, hi.I) for mm in (lo.MgL, hi.MgL))
    Jmax, dJ, dk = hi.J, max(J0 - lo.J, hi.J - J0), max(k0 - lo.k, hi.k - k0)
    # k_s = (Jmax/J0)(F + eps) + (dJ/J0)|f0| + (dk |z| + d_bound)/J0
    cF, cf0, cz = Jmax / J0, dJ / J0, dk / J0
    c_const = cF * eps + (abs(dist.offset) + abs(dist.amplitude)) / J0
    qf, rho = tr.final, tr.rate
    d_off, d_amp, d_w, d_ph = dist.offset, dist.amplitude, dist.frequency, dist.phase
    sin, cos, exp = math.sin, math.cos, math.exp

    def rhs(t, x):
        q1, q1dot, q2, q2dot, th1, th2 = x.tolist()
        # q1d = qf (1 - e^{-rho t}) and four derivatives
        e = qf * exp(-rho * t)
        qd0, qd1, qd2, qd3, qd4 = (qf - e, rho * e, -rho * rho * e, rho ** 3 * e,
                                   -rho ** 4 * e)
        s, c = sin(q1), cos(q1)
        z, zdot = q2 - q1, q2dot - q1dot
        q1ddot = (k * z - MgL * s) / I                       # (3.1a), measured
        # tracking errors
        e1, e1d, e1dd = q1 - qd0, q1dot - qd1, q1ddot - qd2
        r, rd = e1d + lam * e1, e1dd + lam * e1d
        a, ad = qd2 - lam * e1d, qd3 - lam * e1dd
        # adaptation law (2.14b) and its derivative
        th1d, th2d = -g1 * a * r, -g2 * s * r
        th1dd, th2dd = -g1 * (ad * r + a * rd), -g2 * (c * q1dot * r + s * rd)
        # zd (3.3) and derivatives; nominal link jerk in zd''
        e1ddd = (k0 * zdot - MgL0 * c * q1dot) / I0 - qd3
        add, rdd = qd4 - lam * e1ddd, e1ddd + lam * e1dd
        zd = th1 * a + th2 * s - kD * r
        zd_d = th1d * a + th1 * ad + th2d * s + th2 * c * q1dot - kD * rd
        zd_dd0 = (th1dd * a + 2.0 * th1d * ad + th1 * add + th2dd * s
                  + 2.0 * th2d * c * q1dot + th2 * (c * q1ddot - s * q1dot * q1dot)
                  - kD * rdd)
        F = abs(lam * th1 + kD) * (A_z * abs(zdot) + A_g * abs(c * q1dot))
        # sliding law (3.4), (3.5), (2.7)
        eta, eta_d = z - zd, zdot - zd_d
        sigma = eta_d + phi * eta
        f0 = phi * eta_d - q1ddot - zd_dd0
        ks = cF * F + cf0 * abs(f0) + cz * abs(z) + c_const
        sw = sigma / delta
        sw = 1.0 if sw > 1.0 else (-1.0 if sw < -1.0 else sw)
        u = k0 * z + J0 * (-f0 - ks * sw)
        d = d_off + d_amp * sin(d_w * t + d_ph)
        return [q1dot, q1ddot, q2dot, (u + d - k * z) / J, th1d, th2d]     # (3.1b)

    ini = cfg.initial
    if ini.on_surface:
        raise SystemExit("the peer does not implement on_surface initial states")
    th0 = ini.theta_hat if ini.theta_hat is not None else (I0 / k0, MgL0 / k0)
    x0 = np.array([ini.q1, ini.q1dot, ini.q2, ini.q2dot, th0[0], th0[1]], dtype=float)
    return rhs, x0


def run_scipy(rhs, x0, t_eval, method, rtol, atol):
    """(wall_s, sol) of one solve_ivp run sampled at t_eval (dense interpolation)."""
    start = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, T_FINAL), x0, method=method, rtol=rtol, atol=atol,
                    t_eval=t_eval)
    wall = time.perf_counter() - start
    if not sol.success:
        raise RuntimeError(f"solve_ivp {method} rtol={rtol}: {sol.message}")
    return wall, sol


# ---------------------------------------------------------------------------
# The diagram, run as flexjoint_drake.simulate() runs it.
# ---------------------------------------------------------------------------

def diagram_config(integrator: str, accuracy: float) -> KwanYeungConfig:
    return KwanYeungConfig(simulation=SimulationOptions(
        t_final=T_FINAL, log_period=SAMPLE_PERIOD, integrator=integrator, accuracy=accuracy))


def run_diagram(cfg: KwanYeungConfig, profile: cProfile.Profile | None = None) -> dict:
    """One run with the package's public API, mirroring ``simulate()``.

    Times: build (diagram), setup (context + simulator + monitor), sim
    (Initialize + AdvanceTo, the part ``simulate()`` reports as wall_time).
    """
    opts = cfg.simulation
    t0 = time.perf_counter()
    system = build_kwan_yeung_diagram(cfg, log_period=opts.log_period)
    t1 = time.perf_counter()
    context = system.create_context()
    simulator = make_simulator(system, context, opts, cfg.gains.switching)
    guard = DivergenceGuard(system, opts.divergence)
    simulator.set_monitor(guard)
    t2 = time.perf_counter()
    if profile is not None:
        profile.enable()
    simulator.Initialize()
    simulator.AdvanceTo(opts.t_final)
    if profile is not None:
        profile.disable()
    t3 = time.perf_counter()
    if guard.tripped:
        raise RuntimeError(f"diagram run diverged: {guard.reason}")
    integrator = simulator.get_integrator()
    meas = system.logs["measurement"].FindLog(context)
    theta = system.logs["theta_hat"].FindLog(context)
    t = np.array(meas.sample_times(), copy=True)
    m, th = np.array(meas.data(), copy=True), np.array(theta.data(), copy=True)
    states = np.vstack([m[0], m[1], m[3], m[4], th[0], th[1]])  # q1, q1', q2, q2', th1, th2
    return dict(build_s=t1 - t0, setup_s=t2 - t1, sim_s=t3 - t2, t=t, states=states,
                steps=simulator.get_num_steps_taken(),
                nfev=integrator.get_num_derivative_evaluations(),
                rejected=integrator.get_num_step_shrinkages_from_error_control())


# ---------------------------------------------------------------------------

def max_q1_error(t, q1, t_ref, q1_ref) -> float:
    if len(t) != len(t_ref) or np.max(np.abs(t - t_ref)) > 1e-9:
        raise RuntimeError("sample times differ from the reference's")
    return float(np.max(np.abs(q1 - q1_ref)))


def robust_loosest(rows, target):
    """Loosest tolerance whose run and every tighter run in the sweep meet ``target``.

    ``rows`` are dicts with 'tol' and 'err', loosest first. None if none qualifies.
    """
    chosen = None
    for row in reversed(rows):  # tightest first
        if row["err"] <= target:
            chosen = row
        else:
            break
    return chosen


def isolated_eval_us(fn, t_ref, x_ref, repeats=5) -> float:
    """Best-of-``repeats`` mean cost [us] of fn(t, x) over the reference states."""
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for t, x in zip(t_ref, x_ref):
            fn(t, x)
        best = min(best, time.perf_counter() - start)
    return 1e6 * best / len(t_ref)


def fmt(x, digits=3):
    return f"{x:.{digits}g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats (best of N)")
    ap.add_argument("--no-profile", action="store_true", help="skip the cProfile section")
    ap.add_argument("--quick", action="store_true",
                    help="shorter sweeps (fewer tolerances) for a smoke run")
    args = ap.parse_args(argv)
    bench_start = time.perf_counter()

    print(f"flexjoint_drake {flexjoint_drake.__version__}, drake {DRAKE_VERSION}, "
          f"scipy {scipy.__version__}, numpy {np.__version__}, python {platform.python_version()}, "
          f"{os.cpu_count()} cpus, load average {os.getloadavg()[0]:.2f}")
    print("closed loop: KwanYeungConfig() (paper example, zero initial state, "
          "theta_hat(0) = nominal, true plant I=J=1.1 MgL=15 k=7.5, sat switching, 10 s)")
    print(f"accuracy target: max|q1 - q1_ref| <= {TARGET:g} rad at t = 0, {SAMPLE_PERIOD}, ..., "
          f"{T_FINAL:g} s")

    base_cfg = KwanYeungConfig()
    rhs, x0 = make_peer(base_cfg)
    n_samples = int(round(T_FINAL / SAMPLE_PERIOD)) + 1
    t_eval = np.linspace(0.0, T_FINAL, n_samples)

    # 1. reference --------------------------------------------------------------
    ref_s, ref = run_scipy(rhs, x0, t_eval, "DOP853", REF_TOL, REF_TOL)
    _, ref_b = run_scipy(rhs, x0, t_eval, "DOP853", 10 * REF_TOL, 10 * REF_TOL)
    ref_self = float(np.max(np.abs(ref.y[0] - ref_b.y[0])))
    q1_ref = ref.y[0]
    print(f"\n[reference] peer, DOP853 rtol=atol={REF_TOL:g}: {ref.nfev} evaluations, "
          f"{ref_s:.3f} s; vs rtol=atol={10 * REF_TOL:g}: max|dq1| = {ref_self:.1e}")

    # 2. cross-check: diagram (tight) vs peer reference, every state -------------
    tight = run_diagram(diagram_config("runge_kutta3", CROSS_CHECK_ACCURACY))
    if np.max(np.abs(tight["t"] - t_eval)) > 1e-9:
        raise RuntimeError("diagram log times differ from t_eval")
    diffs = {name: float(np.max(np.abs(tight["states"][i] - ref.y[i])))
             for i, name in enumerate(STATE_NAMES)}
    scales = {name: float(np.max(np.abs(ref.y[i]))) for i, name in enumerate(STATE_NAMES)}
    print(f"[cross-check] diagram runge_kutta3 accuracy={CROSS_CHECK_ACCURACY:g} "
          f"({tight['steps']} steps, {tight['sim_s']:.2f} s) vs peer reference, max |diff|:")
    print("    " + ", ".join(f"{n} {diffs[n]:.1e} (of max {scales[n]:.3g})" for n in STATE_NAMES))
    bad = [n for n in STATE_NAMES if diffs[n] > 1e-6 * max(1.0, scales[n])]
    if bad or diffs["q1"] > 1e-8:
        print(f"CROSS-CHECK FAILED: the peer and the diagram disagree in {bad or ['q1']}")
        return 1
    print("    peer and diagram implement the same closed loop (agree to the "
          "integration error)")

    # 3a. diagram sweep ----------------------------------------------------------
    accs = DIAGRAM_ACCURACIES[::2] + (DIAGRAM_ACCURACIES[-1],) if args.quick else DIAGRAM_ACCURACIES
    print(f"\n[diagram sweep] SimulationOptions(integrator, accuracy), max_step=0.01, "
          f"log_period={SAMPLE_PERIOD} (8 logged ports), DivergenceGuard monitor")
    print(f"    {'integrator':18s} {'accuracy':>9s} {'sim_s':>7s} {'steps':>6s} {'nfev':>6s} "
          f"{'rejected':>8s} {'max err':>9s}")
    diagram_sweep, diagram_choice = [], {}
    for integ in DIAGRAM_INTEGRATORS:
        rows = []
        for acc in accs:
            r = run_diagram(diagram_config(integ, acc))
            err = max_q1_error(r["t"], r["states"][0], t_eval, q1_ref)
            row = dict(integrator=integ, tol=acc, sim_s=r["sim_s"], steps=r["steps"],
                       nfev=r["nfev"], rejected=r["rejected"], err=err)
            rows.append(row)
            print(f"    {integ:18s} {acc:9.0e} {r['sim_s']:7.3f} {r['steps']:6d} {r['nfev']:6d} "
                  f"{r['rejected']:8d} {err:9.2e} {'ok' if err <= TARGET else ''}")
        diagram_sweep += rows
        chosen = robust_loosest(rows, TARGET)
        if chosen is not None:
            diagram_choice[integ] = chosen

    # 3b. scipy sweep ------------------------------------------------------------
    tols = SCIPY_TOLERANCES[::2] if args.quick else SCIPY_TOLERANCES
    print(f"\n[scipy sweep] solve_ivp(method, rtol=atol=tol, t_eval every {SAMPLE_PERIOD} s)")
    print(f"    {'method':18s} {'tol':>9s} {'wall_s':>7s} {'nfev':>6s} {'max err':>9s}")
    scipy_sweep, scipy_choice = [], {}
    for method in SCIPY_METHODS:
        rows = []
        for tol in tols:
            wall, sol = run_scipy(rhs, x0, t_eval, method, tol, tol)
            err = max_q1_error(sol.t, sol.y[0], t_eval, q1_ref)
            rows.append(dict(method=method, tol=tol, wall_s=wall, nfev=int(sol.nfev), err=err))
            print(f"    {method:18s} {tol:9.0e} {wall:7.4f} {sol.nfev:6d} {err:9.2e} "
                  f"{'ok' if err <= TARGET else ''}")
        scipy_sweep += rows
        chosen = robust_loosest(rows, TARGET)
        if chosen is not None:
            scipy_choice[method] = chosen
    if not diagram_choice or not scipy_choice:
        print("no setting met the target on one side; widen the sweep")
        return 1

    # 3c. pick the fastest candidate of each side (best of 3) --------------------
    def best_diagram(integ, acc, n):
        runs = [run_diagram(diagram_config(integ, acc)) for _ in range(n)]
        return min(r["sim_s"] for r in runs), runs[-1]

    def best_scipy(method, tol, n):
        walls, sol = [], None
        for _ in range(n):
            w, sol = run_scipy(rhs, x0, t_eval, method, tol, tol)
            walls.append(w)
        return min(walls), sol

    print("\n[candidates] loosest tolerance meeting the target (and all tighter ones); "
          "best of 3 (diagram), of 7 (scipy):")
    d_cand = {}
    for integ, row in diagram_choice.items():
        d_cand[integ] = best_diagram(integ, row["tol"], 3)[0]
        print(f"    diagram {integ:18s} accuracy={row['tol']:.0e}: {d_cand[integ]:.3f} s "
              f"(err {row['err']:.2e})")
    s_cand = {}
    for method, row in scipy_choice.items():
        s_cand[method] = best_scipy(method, row["tol"], 7)[0]
        print(f"    scipy   {method:18s} rtol=atol={row['tol']:.0e}: {s_cand[method]:.4f} s "
              f"(err {row['err']:.2e})")
    d_integ = min(d_cand, key=d_cand.get)
    s_method = min(s_cand, key=s_cand.get)
    d_acc, s_tol = diagram_choice[d_integ]["tol"], scipy_choice[s_method]["tol"]
    print(f"    chosen: diagram {d_integ} accuracy={d_acc:g}; scipy {s_method} rtol=atol={s_tol:g}")

    # 4. timing, interleaved -----------------------------------------------------
    d_cfg = diagram_config(d_integ, d_acc)
    d_runs, s_walls, s_sol = [], [], None
    for _ in range(args.repeats):
        d_runs.append(run_diagram(d_cfg))
        w, s_sol = run_scipy(rhs, x0, t_eval, s_method, s_tol, s_tol)
        s_walls.append(w)
    d_walls = [r["sim_s"] for r in d_runs]
    d_best = min(d_runs, key=lambda r: r["sim_s"])
    diagram_s, scipy_s = d_best["sim_s"], min(s_walls)
    d_err = max_q1_error(d_best["t"], d_best["states"][0], t_eval, q1_ref)
    s_err = max_q1_error(s_sol.t, s_sol.y[0], t_eval, q1_ref)
    d_nfev, s_nfev = d_best["nfev"], int(s_sol.nfev)
    build_s = min(r["build_s"] for r in d_runs)
    setup_s = min(r["setup_s"] for r in d_runs)

    # simulate() itself: same steps and trajectory as the mirror above
    sim_start = time.perf_counter()
    res = simulate(d_cfg)
    simulate_total = time.perf_counter() - sim_start
    same = (res.steps == d_best["steps"]
            and float(np.max(np.abs(res["q1"] - d_best["states"][0]))) == 0.0)

    # 5. per-evaluation costs ----------------------------------------------------
    tmp = build_kwan_yeung_diagram(base_cfg, log_period=None)
    ctx = tmp.create_context()
    diagram_sys = tmp.diagram

    def diagram_eval(t, x):
        ctx.SetTimeAndContinuousState(t, x)   # invalidates every cached port value
        diagram_sys.EvalTimeDerivatives(ctx)

    x_ref = ref.y.T.copy()
    names = tmp.state_names()
    if names != list(("q1", "q1_dot", "q2", "q2_dot", "theta_hat_1", "theta_hat_2")):
        raise RuntimeError(f"unexpected diagram state order {names}")
    d_iso = isolated_eval_us(diagram_eval, t_eval, x_ref)
    s_iso = isolated_eval_us(rhs, t_eval, x_ref)
    d_per = 1e6 * diagram_s / d_nfev
    s_per = 1e6 * scipy_s / s_nfev

    def spread(xs):
        return max(xs) / min(xs) - 1.0

    print(f"\n[timing] best of {args.repeats}, interleaved in this process "
          f"(load average {os.getloadavg()[0]:.2f})")
    print(f"    diagram {d_integ} accuracy={d_acc:g}: {diagram_s:.4f} s "
          f"(repeats {', '.join(f'{w:.3f}' for w in d_walls)}; spread {100 * spread(d_walls):.0f} %), "
          f"{d_best['steps']} steps, {d_nfev} derivative evaluations, max err {d_err:.2e}")
    print(f"        build {build_s:.3f} s, context+simulator {setup_s:.4f} s (not in the time); "
          f"simulate(config) end to end {simulate_total:.3f} s "
          f"(same steps and q1 as the timed runs: {same})")
    print(f"    scipy {s_method} rtol=atol={s_tol:g}: {scipy_s:.4f} s "
          f"(repeats {', '.join(f'{w:.4f}' for w in s_walls)}; spread {100 * spread(s_walls):.0f} %), "
          f"{s_nfev} evaluations, max err {s_err:.2e}")
    print(f"    ratio diagram/scipy = {diagram_s / scipy_s:.1f}  "
          f"(= {d_nfev / s_nfev:.2f} x evaluations  times  {d_per / s_per:.1f} x wall per evaluation)")
    print(f"[per evaluation] wall/nfev: diagram {d_per:.1f} us, scipy {s_per:.1f} us; "
          f"isolated derivative evaluation: diagram {d_iso:.1f} us "
          f"(SetTimeAndContinuousState + EvalTimeDerivatives), peer rhs {s_iso:.2f} us")

    # 6. profile -----------------------------------------------------------------
    profile_summary = None
    if not args.no_profile:
        prof = cProfile.Profile()
        pr = run_diagram(d_cfg, profile=prof)
        stats = pstats.Stats(prof)
        rows = []
        for (file, line, func), (cc, nc, tt, ct, _) in stats.stats.items():
            rows.append((tt, ct, nc, f"{os.path.basename(file)}:{line}({func})"))
        rows.sort(reverse=True)
        total = sum(r[0] for r in rows)
        print(f"\n[profile] diagram run under cProfile: {pr['sim_s']:.3f} s "
              f"(profiler overhead included), {pr['nfev']} derivative evaluations, "
              f"{pr['steps']} steps; top functions by own time:")
        for tt, ct, nc, name in rows[:14]:
            print(f"    {100 * tt / total:5.1f} %  own {tt:.3f} s  cum {ct:.3f} s  "
                  f"{nc:7d} calls  {name}")
        counts = {}
        for (file, line, func), (cc, nc, tt, ct, _) in stats.stats.items():
            base = os.path.basename(file)
            if base in ("plant.py", "estimator.py", "reference.py", "sliding.py",
                        "trajectories.py", "disturbance.py", "lyapunov.py", "simulation.py") \
                    and (func.startswith(("_calc", "Do", "_on_"))
                         or func in ("_reaching_margin", "_margins", "check")):
                counts[f"{base[:-3]}.{func}"] = nc
        print("    Python callback calls per run: "
              + ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])))
        print(f"    (derivative evaluations {pr['nfev']}: every chain calc above "
              f"{pr['nfev']} is a step-end evaluation for the witness, the monitor or the logs)")
        profile_summary = dict(top=[dict(name=n, own_s=round(tt, 4), cum_s=round(ct, 4), calls=nc)
                                    for tt, ct, nc, n in rows[:10]],
                               callback_calls=counts, nfev=pr["nfev"], steps=pr["steps"])

    total_s = time.perf_counter() - bench_start
    print(f"\nratio {diagram_s / scipy_s:.1f}: the diagram is "
          f"{'NOT ' if diagram_s > scipy_s else ''}within the target (no slower than scipy). "
          f"Benchmark took {total_s:.0f} s.")

    out = dict(
        diagram_s=round(diagram_s, 5), scipy_s=round(scipy_s, 5),
        ratio=round(diagram_s / scipy_s, 3),
        diagram_max_err=d_err, scipy_max_err=s_err, target=TARGET,
        diagram_setting=dict(integrator=d_integ, accuracy=d_acc, max_step=d_cfg.simulation.max_step,
                             log_period=SAMPLE_PERIOD, logged_ports=8, monitor="DivergenceGuard"),
        scipy_setting=dict(method=s_method, rtol=s_tol, atol=s_tol, t_eval=n_samples),
        diagram_nfev=d_nfev, scipy_nfev=s_nfev, diagram_steps=d_best["steps"],
        diagram_us_per_eval=round(d_per, 2), scipy_us_per_eval=round(s_per, 2),
        diagram_us_per_eval_isolated=round(d_iso, 2), scipy_us_per_eval_isolated=round(s_iso, 2),
        nfev_ratio=round(d_nfev / s_nfev, 3), per_eval_ratio=round(d_per / s_per, 3),
        diagram_build_s=round(build_s, 4), diagram_setup_s=round(setup_s, 4),
        simulate_end_to_end_s=round(simulate_total, 4), simulate_matches=bool(same),
        reference=dict(method="DOP853", rtol=REF_TOL, atol=REF_TOL, nfev=int(ref.nfev),
                       self_check_max_dq1=ref_self),
        cross_check=dict(integrator="runge_kutta3", accuracy=CROSS_CHECK_ACCURACY,
                         max_abs_diff=diffs),
        candidates=dict(diagram={k: round(v, 4) for k, v in d_cand.items()},
                        scipy={k: round(v, 5) for k, v in s_cand.items()}),
        sweep=dict(
            diagram=[[r["integrator"], r["tol"], round(r["sim_s"], 4), r["nfev"], r["err"]]
                     for r in diagram_sweep],
            scipy=[[r["method"], r["tol"], round(r["wall_s"], 5), r["nfev"], r["err"]]
                   for r in scipy_sweep]),
        noise=dict(repeats=args.repeats, diagram_repeats_s=[round(w, 4) for w in d_walls],
                   scipy_repeats_s=[round(w, 5) for w in s_walls],
                   diagram_spread=round(spread(d_walls), 3), scipy_spread=round(spread(s_walls), 3),
                   loadavg_1min=os.getloadavg()[0], cpus=os.cpu_count(),
                   note="noisy shared machine (+-30% run to run): best of N, both sides "
                        "interleaved in one process"),
        profile=profile_summary,
        versions=dict(flexjoint_drake=flexjoint_drake.__version__, drake=DRAKE_VERSION,
                      scipy=scipy.__version__, numpy=np.__version__,
                      python=platform.python_version()),
        benchmark_s=round(total_s, 1),
    )
    sys.stdout.flush()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
