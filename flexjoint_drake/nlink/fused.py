"""The n-link calcs recorded as single CasADi functions (compiled to C when possible).

Each n-link LeafSystem calc that dominates an evaluation is recorded here, once
per arm, on top of the regressor's SX building blocks (:mod:`..rigid.fast`:
the products Y theta, Y^T r and their Taylor jets through the Newton-Euler
terms), and then runs as one call: the system passes its ports and numeric
parameter concatenated, and gets its output back. The numpy route of
:mod:`.model` stays the reference; tests/test_nlink_fused.py checks both give
the same numbers (to the rounding of QR against LU solves).

- :func:`reference_law`: NLinkReferenceLaw's [zd, zd', zd''_0, F] (4n) with the
  certified bound F (``f_bound="certified"``: certified.jerk_deviation_certified
  itself on SX, +inf where the certificate fails), the linearized one (``"linear"``)
  or the bound over the box's m vertices (``"vertices"``, only while
  m n^2 p <= :data:`MAX_VERTEX_WORK`): model.fast_reference_signals +
  jerk_deviation_linear / jerk_deviation_bound.
- :func:`case3_reference_law`: Case3ReferenceLaw's output, by recording
  craig.fast_craig_reference_signals itself on SX (the same code as the numpy route).
- :func:`plant_measurement`: NLinkPlantLaw's measurement, q1'' by the solve with D.
- :func:`case3_adaptation_function`: Case3EstimatorLaw's rates, projection and w
  (craig.adaptation_terms itself on SX).
- :func:`adaptation_rate`: NLinkEstimatorLaw's theta_hat' = -Gamma^-1 Y^T r
  (2.14b) with the tracking errors of tracking.tracking_errors (the same
  function, run on SX).

Measured on chain7 (``python benchmarks/nlink.py``): the reference law is
~53k SX instructions (57k before Y theta_hat, its two derivatives and Psi's
columns were one product each), ~16 us compiled at -O1 and ~11 us at
-O2 -march=native (~180 us on CasADi's virtual machine), against ~0.5 ms for
the regressor bundle, numpy and the 256-vertex bound it replaces.
The certified bound (the default) adds ~16k (chain7's reference law ~69k; compiled in
~58 s against ~27 s for the linear one, one session under load; benchmarks/README.md).
chain7's Case 3 laws: the reference ~68k instructions (104k when it ran the
craig bundle of rigid/fast.py; :func:`_craig_regressors` says what changed), the
adaptation ~18k (22k with the n x n x p T); compiled, ~21 -> ~15 us and ~8 -> ~7 us
(hot loop; inside a diagram evaluation, with cold caches, about twice that).

The cache key of each function (compile_cache.py, :func:`_source`) hashes the recording functions
here and the formula modules they run, so a change to them records and
compiles again (about 13 s for chain7's reference law, ~35 s for its Case 3
reference law (~75 s before) and ~15 s for its Case 3 adaptation law).
"""

from __future__ import annotations

import hashlib

import numpy as np

from ..tracking import reference_jet, tracking_errors, tracking_signals
from ..compile_cache import source_hash
from ..rigid.fast import _column, _cse, _elements, _matrix
from . import craig, model
from .certified import jerk_deviation_certified

__all__ = ["MAX_VERTEX_WORK", "reference_law", "records_vertex_law", "adaptation_rate",
           "plant_measurement", "reference_law_sizes", "case3_reference_law", "case3_sizes",
           "reference_function", "adaptation_function", "plant_function",
           "case3_reference_function", "case3_adaptation_function", "case3_adaptation_sizes",
           "monitor_function", "monitor_sizes"]

#: The vertex bound is recorded only while m n^2 p (its multiplications) stays below
#: this (planar 2-link: 32 x 4 x 6); above, NLinkReferenceLaw uses the numpy route.
MAX_VERTEX_WORK = 50_000


def _source() -> str:
    # The recording code (this file's recorders and input layouts, and the shared formulas
    # they run on SX, compile_cache.source_hash): part of the cache key.
    key = _source.__dict__.get("key")
    if key is None:
        from .. import tracking
        from . import _linalg, certified, craig
        key = _source.key = source_hash(
            [reference_law_sizes, case3_sizes, case3_adaptation_sizes, _inputs,
             _record_reference_law, _record_adaptation_rate, _record_plant_measurement,
             _record_case3_reference, _record_case3_adaptation, _craig_regressors, monitor_sizes,
             _record_monitor],
            [tracking, craig, model, certified, _linalg])
    return key


def records_vertex_law(cr, m: int) -> bool:
    """Whether the vertex bound over ``m`` vertices is small enough to record for ``cr``."""
    return m * cr.n * cr.n * cr.p <= MAX_VERTEX_WORK


def reference_law_sizes(n, p, m=0):
    """(name, size) of the reference law's inputs, in the order of NLinkReferenceLaw's
    ports and numeric parameter (so that its calc passes them with one concatenate)."""
    base = (("meas", 5 * n), ("qd", 5 * n), ("theta_hat", p), ("theta_hat_dot", p),
            ("adaptation", 1), ("lam", n), ("k_D", n), ("gamma_inv", p), ("theta0", p),
            ("K0", n), ("zscale", n), ("dtheta", p), ("dk", 1), ("margin", 1))
    return base + ((("theta_c", m * p), ("k_c", m)) if m else ())


def _reference_name(vertices, certified):
    return (f"reference_law_v{vertices}" if vertices else
            "reference_law_certified" if certified else "reference_law")


def reference_function(cr, vertices: int = 0, certified: bool = False):
    """:func:`reference_law` as its compiled callable (``f(x)``, or ``f.into(parts, out)``)."""
    return cr.function(_reference_name(vertices, certified),
                       lambda cr, ca: _record_reference_law(cr, ca, vertices, certified), _source())


def reference_law(cr, x, vertices: int = 0, certified: bool = False):
    """[zd, zd', zd''_0, F] (4n) of NLinkReferenceLaw in one call.

    ``cr``: the arm's :class:`~..rigid.fast.CasadiRegressor`. ``x`` concatenates the
    inputs of :func:`reference_law_sizes`: meas (5n), qd (5n), theta_hat, theta_hat_dot
    (p each), adaptation (1: adapting, 0: in the dead zone), lam, k_D (n), gamma_inv,
    theta0 (p), K0, zscale (n), dtheta (p), dk, margin; with ``vertices`` = m > 0 (the
    vertex bound) then the m vertices theta_c (m p) and their k / k0 (m). ``certified``
    (with ``vertices`` 0): the certified bound (``margin`` unused) instead of the linear one.
    """
    return reference_function(cr, vertices, certified)(x)


def adaptation_function(cr):
    """:func:`adaptation_rate` as its compiled callable."""
    return cr.function("adaptation_rate", _record_adaptation_rate, _source())


def adaptation_rate(cr, x):
    """theta_hat' = -Gamma^-1 Y(q1, q1', v, a)^T r (p) of NLinkEstimatorLaw in one call.

    ``x`` = [meas (5n), qd (5n), lam (n), gamma_inv (p), dead_zone (1, unused here)]:
    the estimator's ports and numeric parameter.
    """
    return adaptation_function(cr)(x)


def plant_function(cr):
    """:func:`plant_measurement` as its compiled callable."""
    return cr.function("plant_measurement", _record_plant_measurement, _source())


def plant_measurement(cr, x):
    """NLinkPlantLaw's [q1, q1', q1'', q2, q2'] (5n), q1'' = D^-1 (K (q2 - q1) - C q1' - G)
    (model.link_acceleration with model.mass_and_bias), in one call.

    ``x`` = [state (4n), theta_r (p), J (n), K (n)]: the plant's state and numeric parameter.
    """
    return plant_function(cr)(x)


def _record_plant_measurement(cr, ca):
    n, p = cr.n, cr.p
    s, parts, E = _inputs(ca, (("x", 4 * n), ("theta_r", p), ("J", n), ("K", n)))
    q1, q1dot, q2, q2dot = E["x"].reshape(4, n)
    th, zero, eye = parts["theta_r"], np.zeros(n), np.eye(n)
    tau = cr.block("tau")

    def prod(w, vv, aa):
        return _elements(tau(ca.vertcat(_column(ca, np.concatenate([q1, w, vv, aa])), th)))

    G = prod(zero, zero, zero)
    D = np.stack([prod(zero, zero, eye[k]) - G for k in range(n)], 1)
    h = prod(q1dot, q1dot, zero)                               # C(q1, q1') q1' + G
    q1ddot = ca.solve(_matrix(ca, D), _column(ca, E["K"] * (q2 - q1) - h))
    out = ca.vertcat(_column(ca, q1), _column(ca, q1dot), q1ddot, _column(ca, q2),
                     _column(ca, q2dot))
    return ca.Function("plant_measurement", [s], [ca.densify(_cse(ca, out))])


def _case3_name(vertices, certified):
    return (f"case3_reference_v{vertices}" if vertices else
            "case3_reference_certified" if certified else "case3_reference")


def case3_reference_function(cr, mask, vertices: int = 0, certified: bool = False):
    """:func:`case3_reference_law` as its compiled callable."""
    tag = hashlib.sha256(np.asarray(mask, bool).tobytes()).hexdigest()[:12]
    return cr.function(_case3_name(vertices, certified),
                       lambda cr, ca: _record_case3_reference(cr, ca, mask, vertices, certified),
                       _source() + tag)


def case3_reference_law(cr, mask, x, vertices: int = 0, certified: bool = False):
    """Case3ReferenceLaw's [zd, zd', zd''_0, F] (4n) in one call: craig.fast_craig_reference_signals
    itself, run once on SX symbols (its regressors from the Case 3 bundle, recorded inline),
    with the linear bound (``vertices`` 0, craig.jerk_deviation_linear_diag), the certified
    one (``certified``, certified.jerk_deviation_certified) or the bound over ``vertices``
    vertices (model.jerk_deviation_bound, K per joint).

    ``x`` = [meas (5n), qd (5n), theta_hat port (5m + n), kp, kv (n), gamma_inv (m),
    theta0 (p), K0 (n), P (4n^2), dtheta (p), dK (n), margin] (+ the vertices: theta_c
    (V p), K_c (V n)): the reference's ports, numeric parameter and bound constants.
    """
    return case3_reference_function(cr, mask, vertices, certified)(x)


def case3_adaptation_function(cr, mask, projection: bool = True):
    """Case3EstimatorLaw's [theta^' (projected), raw rate, c, dc, w] (4m + n) in one call:
    craig.adaptation_terms itself, run once on SX symbols (projection and dead zone as
    symbolic if_else). ``f(x)``, x = [meas (5n), qd (5n), the estimator's numeric parameter
    (lam, kp, kv (n), gamma_inv, lower, upper (m), P (4n^2), dead_zone (1)), theta^ (m),
    band (1)] (:func:`case3_adaptation_sizes`)."""
    tag = hashlib.sha256(np.asarray(mask, bool).tobytes() + bytes([bool(projection)])).hexdigest()[:12]
    name = "case3_adaptation" if projection else "case3_adaptation_free"
    return cr.function(name, lambda cr, ca: _record_case3_adaptation(cr, ca, mask, projection, name),
                       _source() + tag)


def case3_adaptation_sizes(n, m):
    """(name, size) of :func:`case3_adaptation_function`'s inputs."""
    return (("meas", 5 * n), ("qd", 5 * n), ("lam", n), ("kp", n), ("kv", n), ("gamma_inv", m),
            ("lower", m), ("upper", m), ("P", 4 * n * n), ("dead_zone", 1), ("theta", m),
            ("band", 1))


def _record_case3_adaptation(cr, ca, mask, projection, name):
    n, p = cr.n, cr.p
    m = int(np.sum(mask))
    s, _, E = _inputs(ca, case3_adaptation_sizes(n, m))
    meas, qd = E["meas"].reshape(5, n), E["qd"].reshape(5, n)
    Y = cr.block("Y")
    zero, eye = np.zeros(n), np.eye(n)

    tau0 = cr.block("tau_free")

    def regressors(q, qdot, qddot):
        # (T, Y1, d1) (craig.adaptation_terms): no T, D1^ row by row instead: row i of
        # D(theta_i) is its column i (D = D^T), the product Y(q, 0, 0, e_i) theta_i without
        # gravity (as T[i] theta_i with T = Y(q, 0, 0, e_k) - Y(q, 0, 0, 0), to rounding)
        def d1(blocks):
            return np.stack([_elements(tau0(_column(ca, np.concatenate([q, zero, zero, eye[i],
                                                                         blocks[i]]))))
                             for i in range(n)])
        Y1 = _elements(Y(_column(ca, np.concatenate([q, qdot, qdot, qddot])))).reshape(n, p)
        return None, Y1, d1

    # band as a (1,) array: SX * ndarray would make one SX matrix, not an array of entries
    t = craig.adaptation_terms(None, mask, meas, qd, E["kp"], E["kv"], E["P"].reshape(2 * n, 2 * n),
                               E["theta"], E["gamma_inv"], E["lower"], E["upper"], E["band"],
                               projection, E["dead_zone"][0], regressors=regressors)
    out = _cse(ca, _column(ca, np.concatenate([t["rate"], t["raw_rate"], t["c"], t["dc"], t["w"]])))
    return ca.Function(name, [s], [ca.densify(out)])


def case3_sizes(n, p, m, vertices=0):
    """(name, size) of :func:`case3_reference_law`'s inputs."""
    base = (("meas", 5 * n), ("qd", 5 * n), ("theta_hat", 5 * m + n), ("kp", n), ("kv", n),
            ("gamma_inv", m), ("theta0", p), ("K0", n), ("P", 4 * n * n), ("dtheta", p),
            ("dK", n), ("margin", 1))
    return base + ((("theta_c", vertices * p), ("K_c", vertices * n)) if vertices else ())


def _record_case3_reference(cr, ca, mask, vertices, certified=False):
    n, p = cr.n, cr.p
    m = int(np.sum(mask))
    s, _, E = _inputs(ca, case3_sizes(n, p, m, vertices))
    meas, qd = E["meas"].reshape(5, n), E["qd"].reshape(5, n)
    th = E["theta_hat"]
    theta, rate, raw, c, dc = (th[i * m:(i + 1) * m] for i in range(5))
    w = th[5 * m:]
    regs = {}

    def record_regressors(*args):
        regs.update(_craig_regressors(cr, ca, *args))
        return regs

    zdot = meas[4] - meas[1]
    zd, zd_dot, zd_ddot0, Psi, _, _, T, Yb = craig.fast_craig_reference_signals(
        None, mask, meas, qd, E["kp"], E["kv"], E["P"].reshape(2 * n, 2 * n), theta, rate, raw,
        c, dc, w, E["gamma_inv"], E["theta0"], E["K0"] * zdot, craig=record_regressors)
    if vertices:
        dev = model.jerk_deviation_bound(T, Yb, zdot, E["theta0"], E["K0"], (
            E["theta_c"].reshape(vertices, p), E["K_c"].reshape(vertices, n)))
    elif certified:
        dev = jerk_deviation_certified(T, Yb, E["K0"] * zdot, E["theta0"], E["dtheta"],
                                       dKzdot=np.abs(zdot) * E["dK"])
    else:
        dev = craig.jerk_deviation_linear_diag(T, Yb, zdot, E["theta0"], E["K0"], E["dtheta"],
                                               E["dK"], E["margin"],   # (1,): not SX * array
                                               T_times=regs["T_times"])
    F = np.abs(Psi) @ dev
    out = _cse(ca, _column(ca, np.concatenate([zd, zd_dot, zd_ddot0, F])))
    return ca.Function(_case3_name(vertices, certified), [s], [ca.densify(out)])


def _craig_regressors(cr, ca, q, qdot, qddot, ac, acd, acdd0):
    # craig.craig_regressors' dict on SX from the Y and Y-jet blocks, with less work than
    # the craig bundle (rigid/fast.py) and the same values to rounding:
    # - the mass columns T[:, k] = Y(q, 0, 0, e_k) - Y(q, 0, 0, 0) from the block without
    #   gravity (Y_free; the difference is its value), so G is never computed, and only
    #   bodies k on enter (in a serial chain bodies before k do not move);
    # - T is symmetric in (i, k) (D = D^T for every theta, so the regressor rows of D_ik and
    #   D_ki are equal): T[i, k] for i > k is taken from column i's point (row k), so column
    #   k's point needs its rows i <= k only (CasADi drops the rest);
    # - no T' (n n p): D1_jet gives D1^ and T' theta (craig._d1_hat_jet) by products;
    # - T_times(x) = sum_k T[:, k] x_k (Y linear in a) as one point Y_free(q, 0, 0, x);
    # - C_rows(theta) = (Yqv[k] + Yvq[k])_i . theta_i (craig._c_rows) by products instead of
    #   the 2n regressor points Yqv, Yvq: see below.
    n, p = cr.n, cr.p
    J, Y0, tau0, tauJ0 = (cr.block(k) for k in ("J", "Y_free", "tau_free", "tauJ_free"))
    zero, eye = np.zeros(n), np.eye(n)

    def jet(w, v, a):                    # derivative stacks (3, n) each -> (3, n, p)
        x = np.concatenate([q, qdot, qddot, np.ravel(w), np.ravel(v), np.ravel(a)])
        return _elements(J(_column(ca, x))).reshape(3, n, p)

    def T_times(x):
        return _elements(Y0(_column(ca, np.concatenate([q, zero, zero, x])))).reshape(n, p)

    cols = [T_times(eye[k]) for k in range(n)]
    T = np.empty((n, n, p), dtype=object)
    for i in range(n):
        for k in range(n):
            T[i, k] = cols[k][i] if i <= k else cols[i][k]
    vel = np.stack([qdot, qddot, zero])
    m1 = jet(vel, vel, np.stack([qddot, zero, zero]))
    yc = jet(vel, vel, np.stack([ac, acd, acdd0]))

    def D1_jet(th):
        # D1^ and T' theta row by row: row i of D(theta_i) is its column i (D = D^T), the
        # product Y_free(q, 0, 0, e_i) theta_i, and T'[i] theta_i that product's derivative
        # (theta_i fixed): n products instead of contracting T' (n n p), which is then not needed
        M, Dd = np.empty((n, n), dtype=object), np.empty((n, n), dtype=object)
        for i in range(n):
            x = np.concatenate([q, qdot, qddot, np.zeros(6 * n), eye[i], zero, zero, th[i]])
            M[i], Dd[i] = _elements(tauJ0(_column(ca, x))).reshape(3, n)[:2]
        return M, Dd

    def C_rows(th, Dd):
        # Yqv[k] = Yvq[k] (Spong's polarised C(q, w) v is symmetric in (w, v): Christoffel
        # symbols c_ijk = c_ikj), so the entry is 2 C(theta_i)[i, k] with C = C(q, q'); by
        # D' = C + C^T, C(theta_i)[i, k] = D'(theta_i)[i, k] - C(theta_i)[k, i], where
        # D'(theta_i)[i, k] = T'[i, k] . theta_i and column i of C(theta_i) is one product
        # without gravity, Y_free(q, q', e_i, 0) theta_i: n products, no regressor points.
        out = np.empty((n, n), dtype=object)
        for i in range(n):
            col = _elements(tau0(_column(ca, np.concatenate([q, qdot, eye[i], zero, th[i]]))))
            out[i] = 2.0 * (Dd[i] - col)
        return out

    return dict(T=T, Y1m=m1[0], Y1m_d0=m1[1], Yb=m1[1], Yc=yc[0], Yc_d=yc[1],
                Yc_dd0=yc[2], T_times=T_times, C_rows=C_rows, D1_jet=D1_jet)


def monitor_sizes(n, p):
    """(name, size) of the Case 1 / 2 monitor law's inputs: NLinkMonitorLaw's five ports
    (one sample's rows) and its numeric parameter."""
    return (("meas", 5 * n), ("tracking", 8 * n), ("theta_hat", 2 * p), ("sliding", 6 * n),
            ("true_parameters", p + 2 * n), ("lam", n), ("k_D", n), ("gamma_inv", p))


def monitor_function(cr, case: int):
    """NLinkMonitorLaw's [V, V', r^T W eta] (Case ``case``, 1 or 2) as a compiled callable:
    model.lyapunov_values recorded on SX, D r and Y^T r by the regressor's products."""
    return cr.function(f"monitor_case{case}", lambda cr, ca: _record_monitor(cr, ca, case),
                       _source())


def _record_monitor(cr, ca, case):
    n, p = cr.n, cr.p
    s, parts, E = _inputs(ca, monitor_sizes(n, p))
    meas, tr = E["meas"].reshape(5, n), E["tracking"].reshape(8, n)
    e1, e1dot, r, v, a = tr[0], tr[1], tr[3], tr[5], tr[6]
    th, par = E["theta_hat"], E["true_parameters"]
    theta_r, K = par[:p], par[p + n:]
    # k as a 0-d object array: numpy then divides entry by entry (an SX divisor would turn
    # theta_r / k into one SX column)
    k, w = (np.array(K[0], dtype=object), np.ones(n)) if case == 2 else (1.0, K)
    zero = np.zeros(n)
    tau, yt = cr.block("tau"), cr.block("yt")
    col = lambda *xs: ca.vertcat(*[_column(ca, x) for x in xs])   # noqa: E731
    # D r = Y(q, 0, 0, r) theta_r - G (linear in a)
    Dr = (_elements(tau(ca.vertcat(col(meas[0], zero, zero, r), parts["true_parameters"][:p])))
          - _elements(tau(ca.vertcat(col(meas[0], zero, zero, zero), parts["true_parameters"][:p]))))
    YTr = _elements(yt(col(meas[0], meas[1], v, a, r)))
    values = model.lyapunov_values(Dr, YTr, theta_r, k, w, e1, e1dot, r, E["sliding"].reshape(6, n)[1],
                                   th[:p], th[p:], E["lam"], E["k_D"], E["gamma_inv"])
    return ca.Function(f"monitor_case{case}", [s], [ca.densify(_cse(ca, ca.vertcat(*values)))])


def _inputs(ca, sizes):
    s = ca.SX.sym("s", sum(k for _, k in sizes))
    parts, at = {}, 0
    for name, k in sizes:
        parts[name], at = s[at:at + k], at + k
    return s, parts, {name: _elements(v) for name, v in parts.items()}


def _record_adaptation_rate(cr, ca):
    n, p = cr.n, cr.p
    s, _, E = _inputs(ca, (("meas", 5 * n), ("qd", 5 * n), ("lam", n), ("gamma_inv", p),
                           ("dead_zone", 1)))
    meas, qd, lam = E["meas"].reshape(5, n), E["qd"].reshape(5, n), E["lam"]
    e1, _, _, r, _, a, _ = tracking_errors(meas[0], meas[1], meas[2], qd, lam)
    yt = _elements(cr.block("yt")(_column(ca, np.concatenate([meas[0], meas[1], qd[1] - lam * e1,
                                                              a, r]))))
    rate = -E["gamma_inv"] * yt
    return ca.Function("adaptation_rate", [s], [ca.densify(_column(ca, rate))])


def _record_reference_law(cr, ca, m=0, certified=False):
    # The products Y theta by the Newton-Euler terms (building blocks tau, tauJt, ytJ)
    # instead of the n x p regressors, but for the few the bound needs (Y, J), and the
    # solves with D0 symbolic (QR). Formulas: model.fast_reference_signals.
    n, p = cr.n, cr.p
    s, parts, E = _inputs(ca, reference_law_sizes(n, p, m))
    meas, qd = E["meas"].reshape(5, n), E["qd"].reshape(5, n)
    lam, k_D, zscale, dth = E["lam"], E["k_D"], E["zscale"], E["dtheta"]
    gi = np.array([g * E["adaptation"][0] for g in E["gamma_inv"]], dtype=object)  # 0: dead zone
    th, thd, th0 = parts["theta_hat"], parts["theta_hat_dot"], parts["theta0"]
    q, qdot, qddot = meas[0], meas[1], meas[2]
    e1, e1d, e1dd, r, rd, v, a, ad = tracking_signals(q, qdot, qddot, qd, lam)
    add0 = qd[4] + lam * qd[3]
    Kzdot = E["K0"] * (meas[4] - meas[1])
    zero = np.zeros(n)
    eye = np.eye(n)
    col = lambda *xs: ca.vertcat(*[_column(ca, x) for x in xs])   # noqa: E731
    tau, tauJt, Y, J, ytJ = (cr.block(k) for k in ("tau", "tauJt", "Y", "J", "ytJ"))
    step1 = col(q, qdot, qddot, qdot, qddot, zero, v, a, ad, a, ad, add0)   # (4, 3, n)
    step1_1 = col(q, qdot, qdot, qddot, v, a, a, ad)                       # (4, 2, n)
    YTr = _elements(ytJ(ca.vertcat(step1_1, col(r, rd)))).reshape(2, p)
    thdd = -gi * YTr[1]                                     # -Gamma^-1 (Y'^T r + Y^T r')
    # The jet of Y(t) theta_hat(t) in one pass: rows Y th, Y' th + Y th', and
    # Y''(j=0) th + 2 Y' th' + Y th'' (model.fast_reference_signals' three products)
    Yjet = _elements(tauJt(ca.vertcat(step1, th, thd, col(thdd)))).reshape(3, n)
    prod = lambda w, vv, aa, x: _elements(tau(ca.vertcat(col(q, w, vv, aa), x)))  # noqa: E731
    reg = lambda aa: _elements(Y(col(q, zero, zero, aa))).reshape(n, p)   # noqa: E731
    bias = col(q, qdot, zero, qdot, qddot, zero, qdot, qddot, zero, qddot, zero, zero)
    Yg = reg(zero)                                          # G = Yg theta
    Yb = _elements(J(bias)).reshape(3, n, p)[1]             # b0 = Yb theta0 (model.nominal_jerk)
    G_th, G_0 = Yg @ E["theta_hat"], Yg @ E["theta0"]
    D0 = np.stack([prod(zero, zero, eye[k], th0) - G_0 for k in range(n)], 1)
    # PsiY = C(q, v) - D Lambda column by column in one product each (linear in w and a):
    # Y(q, e_i, v, -lambda_i e_i) th - G = C(q, e_i) v - lambda_i D e_i
    ramp = lambda i: np.array([-lam[i] * e for e in eye[i]], dtype=object)   # noqa: E731
    PsiY = np.stack([prod(eye[i], v, ramp(i), th) - G_th for i in range(n)], 1)
    b0 = Yb @ E["theta0"]
    D0m = _matrix(ca, D0)
    x12 = ca.solve(D0m, ca.horzcat(_column(ca, Kzdot), _column(ca, b0)))
    x1 = np.array([x12[i, 0] for i in range(n)], dtype=object)
    x2 = np.array([x12[i, 1] for i in range(n)], dtype=object)
    j0 = x1 - x2                                            # D0^-1 (K0 z' - b0)
    zd, zd_dot, zd_ddot0 = reference_jet(Yjet[0], Yjet[1], Yjet[2] + PsiY @ j0, k_D, lam, r, rd,
                                         e1dd, j0 - qd[3])
    Psi = zscale[:, None] * (PsiY - np.diag(k_D))
    if m or certified:       # T[:, k] = Y(q, 0, 0, e_k) without gravity: no G to subtract
        free = cr.block("Y_free")
        T = np.stack([_elements(free(col(q, zero, zero, eye[k]))).reshape(n, p)
                      for k in range(n)], 1)                                # (n, n, p)
    if m:
        # model.jerk_deviation_bound itself on SX (T from the n columns of D)
        dev = model.jerk_deviation_bound(T, Yb, Kzdot, E["theta0"], 1.0,
                                         (E["theta_c"].reshape(m, p), E["k_c"]))
    elif certified:
        # certified.jerk_deviation_certified itself on SX (dk as a (1,) array: not SX * array)
        dev = jerk_deviation_certified(T, Yb, Kzdot, E["theta0"], dth, E["dk"])
    else:
        # model.jerk_deviation_linear itself on SX: T x as the regressor of the accelerations x
        # (minus gravity's), D0 the products above (dk, margin as (1,): not SX * array)
        dev = model.jerk_deviation_linear(None, Yb, Kzdot, E["theta0"], dth, E["dk"], E["margin"],
                                          T_times=lambda x: reg(x) - Yg, D0=D0)
    F = [sum((ca.fabs(Psi[i, k]) * dev[k] for k in range(n)), ca.SX(0)) for i in range(n)]
    out = _cse(ca, ca.vertcat(_column(ca, zscale * zd), _column(ca, zscale * zd_dot),
                              _column(ca, zscale * zd_ddot0), ca.vertcat(*F)))
    return ca.Function(_reference_name(m, certified), [s], [ca.densify(out)])

