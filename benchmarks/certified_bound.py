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
   conservatism; and D1_hat's Neumann certificate over the widened projection box (the
   builder proves D1_hat invertible by craig.certify_invertible_over_box's vertex argument
   instead, where tractable; chain7 is sampled): rho(|D1c^-1| B) at the sampled
   configurations, where B bounds the rows' deviations (module doc of certified.py, applied
   to D1_hat's independent rows).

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


def d1_hat_certificate(reg, theta0, rel, k_rel, K=500.0):
    """Sampled max rho(|D1c^-1| B) over Case 3's widened projection box (see module doc)."""
    n = reg.n
    mask = craig.active_columns(reg)
    box = craig.Case3Box.around(theta0, np.ones(n), np.full(n, K), theta_rel=rel, J_rel=0.05,
                                k_rel=k_rel)
    lo, hi = craig.parameter_bounds(mask, box)
    adapt, band = craig.projection_band(lo, hi)
    lo, hi = lo - np.where(adapt, band, 0.0), hi + np.where(adapt, band, 0.0)
    c, h = np.zeros(mask.shape), np.zeros(mask.shape)
    c[mask], h[mask] = (lo + hi) / 2, (hi - lo) / 2
    _, T = certified.sampled_mass_columns(reg)
    D1c = np.einsum("sikm,im->sik", T, c)
    B = np.einsum("sikm,im->sik", np.abs(T), h)
    return float(certified.spectral_radius(np.abs(np.linalg.inv(D1c)) @ B).max())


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
        d1 = {f"{r}/{k}": d1_hat_certificate(reg, theta0, r, k)
              for r, k in ((0.02, 0.06), (0.01, 0.05), (0.005, 0.02))}
        print(f"  Case 3 (+/-2 %, K +/-6 %): bound/sup min {b['min']:.4f} median {b['median']:.3f} "
              f"max {b['max']:.3f} | D1_hat certificate rho over the widened projection box: "
              + ", ".join(f"{k} {v:.3f}" for k, v in d1.items()), flush=True)
        out[name] = {"widest": w, "case2": rows, "case3": c3, "d1_hat_rho": d1,
                     "seconds": time.perf_counter() - t}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
