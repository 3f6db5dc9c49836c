#!/usr/bin/env python
"""The certified bound F (nlink/certified.py): widest certified boxes and conservatism.

    python benchmarks/certified_bound.py [--states 100] [--points 10000] [--samples 4096]

For the planar 2-link arm and chain7:

1. The widest certified relative box. For dtheta = theta_rel |theta0|,
   E_bar(q) = theta_rel E_1(q), so the certificate rho(E_bar(q)) < 1 holds at q iff
   theta_rel < 1 / rho(E_1(q)), whatever J_rel and k_rel (J and k do not enter E). Reported:
   sup_q rho(E_1(q)) over ``--samples`` random configurations (and q = 0), refined by
   Nelder-Mead from the 5 largest (a sampled sup: the law checks every state it meets),
   the configuration where it is reached, the widest theta_rel = 1 / sup, and the widest
   the builder accepts (its own BUILD_SAMPLES configurations, certified.check_box).
2. Conservatism: on boxes theta_rel = k_rel = 3 %, 5 %, 10 % and 0.95 x the widest (k_rel
   5 %), at ``--states`` states (q = 0 and random; q', q'', z' standard normal, K0 = 20),
   the certified bound over the sampled sup (>= ``--points`` plants per state,
   nlink.verification.sampled_jerk_deviation), per joint: min (>= 1: a bound), median,
   90 %, max; the same for F = |Psi| bound against sup |Psi (j - j0)|; and the first-order
   value's ratio (sup over model.jerk_deviation_linear at margin 1, for comparison).
   States where the certificate fails are counted (the law would raise there).
3. Case 3 (K diagonal): the CLI's box (+/-2 % theta_r, +/-6 % K, K = 500): the same
   conservatism; and the builder's own check that D1_hat is invertible over the widened
   projection box (craig.certify_invertible_over_box: the all-q vertex/grid proof where
   tractable, the 2-link arm; else the per-configuration certificate of d1_certificate at
   its sampled configurations, chain7): its method on that box and the widest box it
   accepts, as a multiple of (2 %, 6 %) and for K or theta_r alone (bisection).

The last line of stdout is one JSON object with every figure. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from flexjoint_drake.nlink import certified, craig, model
from flexjoint_drake.nlink.verification import sampled_jerk_deviation
from flexjoint_drake.rigid import MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf

K0 = 20.0


def arms():
    return {"two-link": MultibodyArm.from_string(planar_two_link_urdf(PlanarTwoLinkParameters())),
            "chain7": MultibodyArm.chain7()}


def rho_unit(reg, theta0, q):
    """rho(E_1(q)) (dtheta = |theta0|) at configurations q (s, n)."""
    q = np.atleast_2d(q)
    n = reg.n
    b = (len(q), n + 1, n)
    a = np.vstack([np.zeros(n), np.eye(n)])
    Y = reg(np.broadcast_to(q[:, None], b), np.zeros(b), np.zeros(b), np.broadcast_to(a, b))
    T = np.swapaxes(Y[:, 1:] - Y[:, :1], 1, 2)
    return certified.spectral_radius(certified.deviation_matrix(T, theta0, np.abs(theta0)))


def widest(reg, theta0, samples):
    from scipy.optimize import minimize
    rng = np.random.default_rng(11)
    q = rng.uniform(-np.pi, np.pi, (samples, reg.n))
    q[0] = 0.0
    r = rho_unit(reg, theta0, q)
    best_q, best = q[np.argmax(r)], float(r.max())
    for i in np.argsort(r)[-5:]:
        res = minimize(lambda x: -float(rho_unit(reg, theta0, x)[0]), q[i], method="Nelder-Mead",
                       options={"xatol": 1e-6, "fatol": 1e-10, "maxiter": 4000})
        if -res.fun > best:
            best, best_q = float(-res.fun), res.x
    _, Tb = certified.sampled_mass_columns(reg)
    build = float(certified.spectral_radius(certified.deviation_matrix(Tb, theta0, np.abs(theta0))).max())
    return {"sup_rho_unit": best, "at_q": np.round(np.mod(best_q + np.pi, 2 * np.pi) - np.pi, 4).tolist(),
            "widest_theta_rel": 1.0 / best, "sampled_rho_unit": float(r.max()),
            "build_check_rho_unit": build, "widest_accepted_by_build": 1.0 / build}


def conservatism(reg, theta0, rel, k_rel, states, points, dK=None):
    """Ratios bound / sampled sup at ``states`` states (Case 2, or Case 3 with per-joint dK)."""
    n = reg.n
    dtheta = rel * np.abs(theta0)
    rng = np.random.default_rng(7)
    cert_r, F_r, lin_r, failed = [], [], [], 0
    K = K0 if dK is None else 500.0
    for s in range(states):
        q = np.zeros(n) if s == 0 else rng.uniform(-np.pi, np.pi, n)
        q1dot, q1ddot, zdot = rng.standard_normal((3, n))
        meas = np.stack([q, q1dot, q1ddot, q + 0.1 * rng.standard_normal(n), q1dot + zdot])
        theta_hat = theta0 / K * (1.0 + 0.05 * rng.standard_normal(len(theta0)))
        *_, Psi, _, _, T, Yb = model.fast_reference_signals(
            reg, meas, rng.standard_normal((5, n)), np.full(n, 2.0), np.full(n, 10.0),
            np.ones(len(theta0)), theta_hat, 0.1 * rng.standard_normal(len(theta0)), theta0,
            K * zdot)
        if dK is None:
            cert = certified.jerk_deviation_certified(T, Yb, K * zdot, theta0, dtheta, k_rel)
            lin = model.jerk_deviation_linear(T, Yb, K * zdot, theta0, dtheta, k_rel)
            dk = k_rel
        else:
            cert = certified.jerk_deviation_certified(T, Yb, K * zdot, theta0, dtheta,
                                                      dKzdot=np.abs(zdot) * dK)
            lin = craig.jerk_deviation_linear_diag(T, Yb, zdot, theta0, np.full(n, K), dtheta, dK)
            dk = dK / K
        if not np.all(np.isfinite(cert)):
            failed += 1
            continue
        sup, fsup, _ = sampled_jerk_deviation(T, Yb, K * zdot, theta0, dtheta, dk, points, seed=s,
                                              Psi=Psi)
        cert_r.append(cert / sup)
        F_r.append((np.abs(Psi) @ cert) / fsup)
        lin_r.append(sup / lin)

    def stats(x):
        x = np.concatenate(x) if x else np.array([np.nan])
        return {"min": float(x.min()), "median": float(np.median(x)),
                "p90": float(np.quantile(x, 0.9)), "max": float(x.max())}
    return {"theta_rel": rel, "k_rel": k_rel, "states": states, "failed_states": failed,
            "bound_over_sup": stats(cert_r), "F_over_sup": stats(F_r),
            "sup_over_first_order": stats(lin_r)}


def _case3_box(reg, theta0, rel, k_rel, K=500.0):
    """(mask, widened lower, widened upper) of Case 3's projection box around the arm."""
    n = reg.n
    mask = craig.active_columns(reg)
    box = craig.Case3Box.around(theta0, np.ones(n), np.full(n, K), theta_rel=rel, J_rel=0.05,
                                k_rel=k_rel)
    return (mask, *craig.widened_bounds(*craig.parameter_bounds(mask, box)))


def d1_hat_accepts(reg, theta0, rel, k_rel) -> str | None:
    """The builder's own D1_hat check on the (rel, k_rel) box (craig.certify_invertible_over_box:
    the all-q proof where tractable, else the per-configuration certificate at its sampled
    configurations): its method, or None where it refuses the box."""
    from flexjoint_drake.config import ConfigError
    try:
        return craig.certify_invertible_over_box(reg, *_case3_box(reg, theta0, rel, k_rel)).method
    except ConfigError:
        return None


def d1_hat_widest(reg, theta0, rel, k_rel, rtol=1e-3):
    """The largest s for which the builder accepts the (s rel, s k_rel) box: bisection on s
    (the boxes are nested) between an accepted s (from 0.25) and a refused one (doubled
    from 1 up to 2^10; inf if none is refused)."""
    lo, hi = 0.25, 1.0
    if d1_hat_accepts(reg, theta0, lo * rel, lo * k_rel) is None:
        return None
    while d1_hat_accepts(reg, theta0, hi * rel, hi * k_rel) is not None:
        lo, hi = hi, 2.0 * hi
        if hi > 2.0 ** 10:
            return float("inf")
    while hi / lo > 1.0 + rtol:
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if d1_hat_accepts(reg, theta0, mid * rel, mid * k_rel) else (lo, mid)
    return lo


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--states", type=int, default=100)
    ap.add_argument("--points", type=int, default=10_000)
    ap.add_argument("--samples", type=int, default=4096)
    args = ap.parse_args()
    out = {}
    for name, rigid in arms().items():
        reg, theta0 = rigid.regressor_model, rigid.theta()
        t = time.perf_counter()
        w = widest(reg, theta0, args.samples)
        print(f"[{name}] sup_q rho(E_1(q)) = {w['sup_rho_unit']:.4f} at q = {w['at_q']} "
              f"(sampled {w['sampled_rho_unit']:.4f}; build check {w['build_check_rho_unit']:.4f}): "
              f"widest certified theta_rel = {w['widest_theta_rel']:.4f} (any J_rel, k_rel); the "
              f"builder accepts up to {w['widest_accepted_by_build']:.4f}", flush=True)
        rows = []
        wide = float(np.floor(0.95 * w["widest_theta_rel"] * 1000) / 1000)
        for rel, k_rel in ((0.03, 0.03), (0.05, 0.05), (0.10, 0.10), (wide, 0.05)):
            if rel > w["widest_accepted_by_build"]:
                rows.append({"theta_rel": rel, "k_rel": k_rel, "refused": True})
                print(f"  theta_rel {rel:.3f}: refused (rho = {rel * w['build_check_rho_unit']:.3f})")
                continue
            c = conservatism(reg, theta0, rel, k_rel, args.states, args.points)
            rows.append(c)
            b, f, s = c["bound_over_sup"], c["F_over_sup"], c["sup_over_first_order"]
            print(f"  theta_rel {rel:.3f} k_rel {k_rel:.2f}: bound/sup min {b['min']:.4f} median "
                  f"{b['median']:.3f} p90 {b['p90']:.3f} max {b['max']:.3f} | F/sup min "
                  f"{f['min']:.4f} median {f['median']:.3f} max {f['max']:.3f} | sup/first-order "
                  f"max {s['max']:.3f} | failed states {c['failed_states']}", flush=True)
        c3 = conservatism(reg, theta0, 0.02, 0.06, args.states, args.points,
                          dK=np.full(reg.n, 0.06 * 500.0))
        b = c3["bound_over_sup"]
        d1 = {"method": d1_hat_accepts(reg, theta0, 0.02, 0.06),
              "widest_scale_of_2_6": d1_hat_widest(reg, theta0, 0.02, 0.06),
              "widest_K_rel_theta_fixed_0": d1_hat_widest(reg, theta0, 1e-9, 0.06) * 0.06,
              "widest_theta_rel_K_fixed_0": d1_hat_widest(reg, theta0, 0.02, 1e-9) * 0.02}
        print(f"  Case 3 (+/-2 %, K +/-6 %): bound/sup min {b['min']:.4f} median {b['median']:.3f} "
              f"max {b['max']:.3f} | D1_hat over the widened projection box: {d1['method']}; "
              f"accepted up to {d1['widest_scale_of_2_6']:.4f} x (2 %, 6 %), K alone "
              f"{d1['widest_K_rel_theta_fixed_0']:.4f}, theta_r alone "
              f"{d1['widest_theta_rel_K_fixed_0']:.4f}", flush=True)
        out[name] = {"widest": w, "case2": rows, "case3": c3, "d1_hat": d1,
                     "seconds": time.perf_counter() - t}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
