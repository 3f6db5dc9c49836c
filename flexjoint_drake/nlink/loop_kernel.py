"""The steps of an n-link ensemble (Cases 1, 2, 3) in one compiled call: the laws' own C code.

:func:`~.ensemble.fused_nlink_derivatives` evaluates an ensemble's time derivatives by
calling, per evaluation, the systems' law methods on the sample rows: the compiled CasADi
laws (the plant's measurement, the estimator's theta_hat', the reference's zd row) through
CasADi's serial map, and numpy between them. Per evaluation that is some 20 Python calls
and array copies, whatever N; for small arms (one link: ~0.1 us of law per sample) they
cost many times the laws themselves.

:func:`loop_calls` takes several RK3 steps of all samples in one numba call instead (and
gives the log-time signals and sigma' from such calls too). Per
sample and stage it calls the *same* compiled C functions (their entry points,
:func:`~flexjoint_drake.compile_cache.entry_point`, through
:func:`~flexjoint_drake._batch.c_call`) on the same inputs, and does what the numpy
between them does, entry by entry in the same order:

    measurement = plant_measurement(state, [theta_r, J, K])          (NLinkPlantLaw)
    flag = ||e1||^2 + ||e1'||^2 > dz^2 (joints summed in order)      (NLinkEstimatorLaw.flags)
    theta_hat' = adaptation_rate(measurement, q1d, values), 0 where flag is 0  (rate_rows)
    [zd, zd', zd''_0, F] = reference_law(measurement, q1d, theta_hat, theta_hat', flag,
                                         values, constants)          (NLinkReferenceLaw.zd_port)
    u_j = sliding law of joint j (sliding._sliding_law, the controller's kernel)
    q2''_j = (u_j + d_j - K_j (q2_j - q1_j)) / J_j                  (NLinkPlantLaw.time_derivatives)
    x' = [q1', q1'', q2', q2''] * mask, theta_hat' * mask

and the stage and step sums of :func:`~flexjoint_drake.ensemble.advance_numpy`
(``x + (0.0 + k1 c1)``, ...). So a sample's trajectory is bitwise the per-evaluation
route's and the ports' (tests/test_nlink_loop_kernel.py), and its own whatever the batch.

A step where a certified F is not finite (the certificate fails at that state) is not
taken: the call hands back before it (the samples restored to the step's start), and the
stepper takes that step through the per-evaluation route, whose check raises the
certificate's error with its time and configuration. After a step where a state entry
left its bound (the divergence guard's cheap test) the call hands back too.

Applies (:func:`loop_applies`) where these laws and the monitor's run as compiled C (a C
compiler, the CasADi route; not on CasADi's virtual machine) and, with a dead zone, n < 8
(numpy's sum of up to 7 squares is the sequential one the kernel makes).

Case 3 (Craig's law with projection, :func:`loop_calls3`, the steps only: its monitor runs
numpy per sample, so the logs and sigma' stay the per-evaluation route's). Per sample and
stage (:func:`_loop_law3`), as :func:`~.ensemble.fused_nlink_derivatives`' Case 3 calls:

    measurement = plant_measurement(state, [theta_r, J, K])              (NLinkPlantLaw)
    D1^'s per-configuration test at q1 (with ``d1_check``): T from the regressor's compiled
        mass_bias at (q1, 0), the whole box's test (d1_certificate.neumann_ratio, the kernel
        RuntimeCheck runs first); where it fails the step is handed back as for a certified
        F (the evaluation's check then decides: it splits the box, or raises)
    row = [theta^', raw, c, dc, w] = adaptation_law(measurement, q1d, values, theta^, band)
        (the free law, then craig.project_row: Case3EstimatorLaw.rate_rows; the dead zone
        is in the law)
    [zd, zd', zd''_0, F] = reference_law(measurement, q1d, [theta^, row], values, constants)
                                                      (theta_port, then Case3ReferenceLaw.zd_port)
    u, q2'', x' = [..] * mask, theta^' * mask, the RK3 sums: as above.

Bitwise the per-evaluation route's and the ports' (tests/test_nlink_loop_kernel.py).
"""

from __future__ import annotations

import numpy as np

from .. import _batch as batch
from ..ensemble import stage_sources
from ..sliding import _sliding_law
from .case3 import Case3EstimatorLaw
from .craig import project_row
from .d1_certificate import neumann_ratio
from .systems import _split_vector

__all__ = ["loop_applies", "loop_calls", "loop_calls3"]

def _entries(*laws):
    """The laws' entry points (address, sz_arg, sz_res, sz_iw, sz_w), or None."""
    out = []
    for law in laws:
        compiled = law._law.get()
        entry = None if compiled is None else compiled.entry()
        if entry is None:
            return None
        out.append(entry)
    return out


def _case3_laws(plant, est, ref):
    """Case 3's compiled laws the steps call: the plant's, the estimator's (the free law
    where the projection runs in its kernel, as :meth:`.Case3EstimatorLaw.rate_rows`), the
    reference's and, with ``d1_check``, the regressor's ``mass_bias``; None unless each has
    an entry point (compiled to C)."""
    kernel = est.projection and est.backend.kernels
    laws = [plant._law.get(), (est._free_law if kernel else est._law).get(), ref._law.get()]
    if est.d1_check is not None:
        laws.append(est.d1_check.mass_law())
    if any(law is None or law.entry() is None for law in laws):
        return None
    return laws


def loop_applies(plant, est, ref, mon, dead_zone: bool) -> bool:
    """Whether the compiled steps can run these laws: Cases 1, 2 (:func:`loop_calls`) each
    of the four compiled to C, and with a dead zone at most 7 joints; Case 3
    (:func:`loop_calls3`, ``est`` a Case3EstimatorLaw) the plant's, estimator's and
    reference's (and D1^'s ``mass_bias`` with a ``d1_check``) compiled to C, any n (its dead
    zone is in the compiled law)."""
    if isinstance(est, Case3EstimatorLaw):
        return _case3_laws(plant, est, ref) is not None
    return (not dead_zone or plant.n < 8) and _entries(plant, est, ref, mon) is not None


class _Buffers:
    """What the Cases 1, 2 and Case 3 steps share for N samples of n joints and k estimates:
    the C calls' pointer and work arrays (sized for every law's ``entries``), the state masks
    as (4, N, n) and (k, N) (None: all 1), the stage inputs of a chunk of ``chunk`` steps, the
    states at a step's start (restored where a step is handed back), and the views of a
    state vector [plant (4 N n), estimator (k N)] the kernels take (:meth:`parts`)."""

    def __init__(self, entries, N: int, n: int, k: int, p_mask, e_mask, chunk: int):
        W = N * n
        self.work = (np.zeros(max(1, *(e[1] for e in entries)), np.uint64),    # argp
                     np.zeros(max(1, *(e[2] for e in entries)), np.uint64),    # resp
                     np.zeros(max(1, *(e[3] for e in entries)), np.int64),     # iw
                     np.zeros(max(1, *(e[4] for e in entries))))               # w
        self.ms = (np.ones((4, N, n)) if p_mask is None
                   else np.asarray(p_mask, float).reshape(4, N, n))
        self.me = np.ones((k, N)) if e_mask is None else np.asarray(e_mask, float).reshape(k, N)
        self._qds, self._ds = np.empty((chunk, 3, 5 * n)), np.empty((chunk, 3, W))
        self._hs, self.d_stage = np.empty(chunk), np.empty(W)
        self.prev = (np.empty((4, N, n)), np.empty((k, N)))
        self._shapes = (slice(0, 4 * W), (4, N, n), slice(4 * W, 4 * W + k * N), (k, N))

    def parts(self, x):
        px, plant, ex, estimates = self._shapes
        return x[px].reshape(plant), x[ex].reshape(estimates)

    def stages(self, plan, q1d, disturbance):
        """(q1d, d, h) of the ``plan``'s steps at their stage times (stage_sources)."""
        m = len(plan)
        stage_sources(plan, q1d, disturbance, self._qds, self._ds, self._hs, self.d_stage)
        return self._qds[:m], self._ds[:m], self._hs[:m]


def loop_calls3(plant, est, ref, sliding_values, saturate: bool, N: int, p_rows, e_values,
                r_values, p_mask, e_mask, d_bound, q1d, disturbance, chunk: int) -> dict:
    """Case 3's compiled ``steps`` (:func:`loop_calls`' protocol) for the laws ``plant``,
    ``est``, ``ref`` (NLinkPlantLaw, Case3EstimatorLaw, Case3ReferenceLaw) of an N-sample
    ensemble, with the values the per-evaluation route reads (:func:`loop_calls`). Per
    sample and stage (:func:`_loop_law3`): the plant's law; D1^'s per-configuration test at
    the measured q1 (``est.d1_check``: T from the regressor's compiled ``mass_bias``, the
    whole box's test :func:`~.d1_certificate.neumann_ratio`, the kernel
    :class:`~.d1_certificate.RuntimeCheck` runs first: where it fails the step is handed
    back, and the evaluation's check decides, splitting the box, or raises); the adaptation
    law (the free law and :func:`~.craig.project_row`, as ``rate_rows``); the theta_hat row
    [theta^, that row] (``theta_port``, then ``ref._thetas.rows``); the reference's law
    (certified F checked as in Cases 1, 2); the sliding law; q2''; masks; the RK3 sums.
    ``d1_check.calls`` counts 3 a step taken (each stage's q of every sample checked).
    The logs and sigma' stay the per-evaluation route's (the monitor runs numpy per sample).
    """
    laws = _case3_laws(plant, est, ref)
    if laws is None:
        raise ValueError("loop_calls3 needs the plant's, estimator's and reference's laws "
                         "compiled to C")
    n, p, m = plant.n, plant.p, est.m
    entries = [law.entry() for law in laws]
    addresses = [e[0] for e in entries] + [0] * (4 - len(entries))
    buf = _Buffers(entries, N, n, m, p_mask, e_mask, chunk)
    argp, resp, iw, w = buf.work
    d1 = est.d1_check is not None
    plant_in = np.empty(4 * n + p_rows.shape[1])
    ada_in = np.concatenate([np.empty(10 * n), e_values, np.empty(m), est._band])
    ref_in = np.concatenate([np.empty(10 * n + 5 * m + n), r_values, ref._law_constants])
    mass_in = np.zeros(2 * n)
    inputs = [plant_in, ada_in, ref_in] + ([mass_in] if d1 else [])
    outputs = [5 * n, 4 * m + n, 4 * n] + ([(n + 2) * n * p] if d1 else [])
    got = [(law.function.nnz_in(0), law.function.nnz_out(0)) for law in laws]
    if got != [(len(a), b) for a, b in zip(inputs, outputs)]:
        raise ValueError(f"loop_calls3: the laws take and give {got}, the kernel "
                         f"{[(len(a), b) for a, b in zip(inputs, outputs)]}")
    Y = np.empty((n + 2) * n * p if d1 else 1)
    Tt = np.empty((n, n, p) if d1 else (1, 1, 1))
    c_box, w_box = ((np.ascontiguousarray(b, float) for b in est.d1_blocks(e_values)) if d1
                    else (np.zeros((1, 1)), np.zeros((1, 1))))
    lower, upper = (np.array(b, float) for b in _split_vector(e_values, est._sizes)[4:6])
    project = bool(est.projection and est.backend.kernels)
    scratch = np.empty(16 * n + 4 * m)    # meas, rows, zd, sl (_loop_kernel3)
    certified = ref.f_bound == "certified"
    work = (argp, resp, iw, w, plant_in, ada_in, ref_in, mass_in, Y, Tt, c_box, w_box, lower,
            upper, est.band, project, d1)
    step_kernel = batch.compiled(_loop_kernel3)

    def steps(plan, x, bound):
        taken = step_kernel(*buf.stages(plan, q1d, disturbance), d_bound, *addresses, *work,
                            scratch, p_rows, *buf.parts(x), buf.ms, buf.me, sliding_values, n,
                            m, saturate, certified, *buf.parts(bound), *buf.prev)
        if d1:
            est.d1_check.calls += 3 * taken
        return taken

    return {"steps": steps}


def loop_calls(plant, est, ref, mon, sliding_values, saturate: bool, N: int, p_rows, e_values,
               r_values, m_values, p_mask, e_mask, d_bound, q1d, disturbance, chunk: int,
               signals, sigma_rate) -> dict:
    """The compiled ``steps``, ``signals`` and ``sigma_rate`` of the fused derivatives
    (:func:`~.ensemble.fused_nlink_derivatives`; the numpy stepper's protocol,
    :func:`~flexjoint_drake.ensemble.advance_numpy`) for the laws ``plant``, ``est``, ``ref``,
    ``mon`` (NLinkPlantLaw, NLinkEstimatorLaw, NLinkReferenceLaw, NLinkMonitorLaw) of an
    N-sample ensemble, with the values the per-evaluation route reads: the plant's parameter
    rows ``p_rows`` (N, p + 2n), the estimator's, reference's and monitor's numeric
    parameters, the state masks, the sliding controller's numeric parameter
    ``sliding_values`` (8n) and switching, the disturbance bound (N n), and ``q1d(t, out)``,
    ``disturbance(t, out)`` the sources. ``signals`` and ``sigma_rate``: the per-evaluation
    route's, called where a certified F is not finite (their check raises there).

    ``steps(plan, x, bound)``: ``plan`` at most ``chunk`` (t, h) steps; returns how many were
    taken: all; or fewer, after a step that left ``bound``; or before a step where the
    certified F is not finite (none: the stepper then takes it through the evaluations).
    """
    n, p = plant.n, plant.p
    W = N * n
    entries = _entries(plant, est, ref)
    mon_law = mon._law.get()
    mon_entry = None if mon_law is None else mon_law.entry()
    if entries is None or mon_entry is None:
        raise ValueError("loop_calls needs the four laws compiled to C")
    entries.append(mon_entry)
    (pf, *_), (af, *_), (rf, *_), (mf, *_) = entries
    buf = _Buffers(entries, N, n, p, p_mask, e_mask, chunk)
    dz = float(e_values[-1])
    lam = np.array(e_values[:n], float)
    plant_in = np.empty(4 * n + p_rows.shape[1])
    ada_in = np.concatenate([np.empty(10 * n), e_values])
    ref_in = np.concatenate([np.empty(10 * n + 2 * p + 1), r_values, ref._law_constants])
    mon_in = np.concatenate([np.empty(19 * n + 2 * p + p_rows.shape[1]), m_values])
    sizes = [f.function.nnz_in(0) for f in (plant._law.get(), est._law.get(), ref._law.get(),
                                            mon_law)]
    if sizes != [len(plant_in), len(ada_in), len(ref_in), len(mon_in)]:
        raise ValueError(f"loop_calls: the laws take {sizes} inputs, the kernels give "
                         f"{[len(plant_in), len(ada_in), len(ref_in), len(mon_in)]}")
    scratch = np.empty(15 * n + p)
    ms, me, parts = buf.ms, buf.me, buf.parts
    certified = ref.f_bound == "certified"
    qd, qd3 = np.empty(5 * n), np.empty((3, 5 * n))
    laws = (pf, af, rf)
    work = (*buf.work, plant_in, ada_in, ref_in)
    step_kernel = batch.compiled(_loop_kernel)

    def steps(plan, x, bound):
        return step_kernel(*buf.stages(plan, q1d, disturbance), d_bound, *laws, *work, scratch,
                           p_rows, *parts(x), ms, me, sliding_values, n, p, dz, saturate,
                           certified, *parts(bound), *buf.prev)

    signals_kernel = batch.compiled(_signals_kernel)

    def compiled_signals(t, x, e1, sigma, u, V):
        q1d(t, qd)
        if not signals_kernel(qd, d_bound, *laws, mf, *work, mon_in, scratch, p_rows,
                              *parts(x), sliding_values, lam, n, p, dz, saturate, certified,
                              e1, sigma, u, V):
            signals(t, x, e1, sigma, u, V)      # raises the certificate's error

    rate_kernel = batch.compiled(_sigma_rate_kernel)

    def compiled_sigma_rate(t, x, s1, s2):
        for j, s in enumerate((0.0, s1, s2)):
            q1d(t if j == 0 else t + s, qd3[j])
        disturbance(t, buf.d_stage)
        out = np.empty(W)
        if not rate_kernel(qd3, buf.d_stage, d_bound, *laws, *work, scratch, p_rows, *parts(x),
                           ms, me, sliding_values, n, p, dz, saturate, certified, s1, s2, out):
            return sigma_rate(t, x, s1, s2)     # raises the certificate's error
        return [out]

    return {"steps": steps, "signals": compiled_signals, "sigma_rate": compiled_sigma_rate}


def _call(address, argp, resp, iw, w, x, out):
    argp[0] = x.ctypes.data
    resp[0] = out.ctypes.data
    return batch.c_call(address, argp.ctypes.data, resp.ctypes.data, iw.ctypes.data,
                        w.ctypes.data)


batch.jitable(_call, inline=True)


def _loop_law(qd, d_bound, i, pf, af, rf, argp, resp, iw, w, plant_in, ada_in, ref_in,
              p_row, s, sth, par, n, p, dz, saturate, certified, meas, rates, zd, sl):
    """One sample's (``i``) calcs at state ``s`` (4n: q1, q1', q2, q2') and ``sth`` (p), the
    module doc's list up to the sliding law: the measurement into ``meas`` (5n), theta_hat'
    into ``rates`` (p), the zd row into ``zd`` (4n) and the sliding port's [sigma, eta, eta',
    k_s, f0, u] into ``sl`` (6n). Returns False (the rest not formed) where the certified F
    is not finite."""
    for r in range(4 * n):
        plant_in[r] = s[r]
    for r in range(p_row.shape[0]):
        plant_in[4 * n + r] = p_row[r]
    _call(pf, argp, resp, iw, w, plant_in, meas)
    flag = 1.0
    if dz > 0.0:
        squares = 0.0
        rate_squares = 0.0
        for k in range(n):
            e1 = meas[k] - qd[k]
            e1dot = meas[n + k] - qd[n + k]
            squares += e1 * e1
            rate_squares += e1dot * e1dot
        flag = 1.0 if squares + rate_squares > dz * dz else 0.0
    for r in range(5 * n):
        ada_in[r] = meas[r]
        ada_in[5 * n + r] = qd[r]
        ref_in[r] = meas[r]
        ref_in[5 * n + r] = qd[r]
    _call(af, argp, resp, iw, w, ada_in, rates)
    if dz > 0.0 and flag == 0.0:
        for r in range(p):
            rates[r] = 0.0
    for r in range(p):
        ref_in[10 * n + r] = sth[r]
        ref_in[10 * n + p + r] = rates[r]
    ref_in[10 * n + 2 * p] = flag
    _call(rf, argp, resp, iw, w, ref_in, zd)
    if certified:
        for k in range(n):
            if not np.isfinite(zd[3 * n + k]):
                return False
    _sliding_rows(meas, zd, d_bound, i, par, n, saturate, sl)
    return True


batch.jitable(_loop_law, inline=True)


def _sliding_rows(meas, zd, d_bound, i, par, n, saturate, sl):
    """Sample ``i``'s sliding port [sigma, eta, eta', k_s, f0, u] into ``sl`` (6n) from its
    measurement (5n) and zd (4n) rows: the controller's kernel per joint."""
    for k in range(n):
        (sl[5 * n + k], sl[k], sl[n + k], sl[2 * n + k], sl[3 * n + k],
         sl[4 * n + k]) = _sliding_law(
            (meas[k], meas[n + k], meas[2 * n + k], meas[3 * n + k], meas[4 * n + k]),
            (zd[k], zd[n + k], zd[2 * n + k], zd[3 * n + k]), d_bound[i * n + k],
            par[k], par[n + k], par[2 * n + k], par[3 * n + k], par[4 * n + k],
            par[5 * n + k], par[6 * n + k], par[7 * n + k], saturate)


batch.jitable(_sliding_rows)


def _plant_rates(meas, sl, d, i, p_row, ms, n, kx):
    """Sample ``i``'s plant derivatives [q1', q1'', q2', q2''] * mask into ``kx`` (4n) from
    its measurement, sliding rows, the disturbance ``d`` (N n) and its parameter row
    [theta_r (p), J (n), K (n)]."""
    pr = p_row.shape[0] - 2 * n
    for k in range(n):
        J = p_row[pr + k]
        K = p_row[pr + n + k]
        q2ddot = (sl[5 * n + k] + d[i * n + k] - K * (meas[3 * n + k] - meas[k])) / J
        kx[k] = meas[n + k] * ms[0, i, k]
        kx[n + k] = meas[2 * n + k] * ms[1, i, k]
        kx[2 * n + k] = meas[4 * n + k] * ms[2, i, k]
        kx[3 * n + k] = q2ddot * ms[3, i, k]


batch.jitable(_plant_rates)


def _loop_rates(qd, d, d_bound, i, pf, af, rf, argp, resp, iw, w, plant_in, ada_in, ref_in,
                scratch, p_row, s, sth, ms, me, par, n, p, dz, saturate, certified, kx, kth):
    """One sample's (``i``) time derivatives at ``s``, ``sth`` (:func:`_loop_law`) into
    ``kx`` (4n), ``kth`` (p); False where the certified F is not finite (not formed)."""
    meas = scratch[:5 * n]
    rates = scratch[5 * n:5 * n + p]
    zd = scratch[5 * n + p:9 * n + p]
    sl = scratch[9 * n + p:15 * n + p]
    if not _loop_law(qd, d_bound, i, pf, af, rf, argp, resp, iw, w, plant_in, ada_in, ref_in,
                     p_row, s, sth, par, n, p, dz, saturate, certified, meas, rates, zd, sl):
        return False
    _plant_rates(meas, sl, d, i, p_row, ms, n, kx)
    for r in range(p):
        kth[r] = rates[r] * me[r, i]
    return True


batch.jitable(_loop_rates, inline=True)


@batch.kernel
def _loop_kernel(qds, ds, hs, d_bound, pf, af, rf, argp, resp, iw, w, plant_in, ada_in,
                 ref_in, scratch, p_rows, x, th, ms, me, par, n, p, dz, saturate, certified,
                 bound_x, bound_th, x_prev, th_prev):
    """``len(hs)`` RK3 steps of every sample in place on ``x`` (4, N, n) and ``th`` (p, N)
    (module doc): the number taken (fewer after a step out of bound, or before a step whose
    certified F is not finite)."""
    N = x.shape[1]
    m4 = 4 * n
    s = np.empty(m4)
    sth = np.empty(p)
    s2 = np.empty(m4)
    sth2 = np.empty(p)
    kx = np.empty((3, m4))
    kth = np.empty((3, p))
    for j in range(hs.shape[0]):
        h = hs[j]
        c1, c2, c3 = h / 2, -h, 2 * h
        h6 = h / 6.0
        h46 = 4 * h6
        ok = True
        x_prev[:] = x
        th_prev[:] = th
        for i in range(N):
            _sample_state(i, x, th, s, sth)
            p_row = p_rows[i]
            for stage in range(3):
                _stage_state(stage, s, sth, kx, kth, c1, c2, c3, s2, sth2)
                if not _loop_rates(qds[j, stage], ds[j, stage], d_bound, i, pf, af, rf, argp,
                                   resp, iw, w, plant_in, ada_in, ref_in, scratch, p_row, s2,
                                   sth2, ms, me, par, n, p, dz, saturate, certified, kx[stage],
                                   kth[stage]):
                    x[:] = x_prev
                    th[:] = th_prev
                    return j
            if not _step_end(i, s, sth, kx, kth, h6, h46, x, th, bound_x, bound_th):
                ok = False
        if not ok:
            return j + 1
    return hs.shape[0]


def _sample_state(i, x, th, s, sth):
    """Sample ``i``'s state into ``s`` (4n: q1, q1', q2, q2') and ``sth`` (its estimates)."""
    n = x.shape[2]
    for b in range(4):
        for k in range(n):
            s[b * n + k] = x[b, i, k]
    for r in range(th.shape[0]):
        sth[r] = th[r, i]


batch.jitable(_sample_state)


def _stage_state(stage, s, sth, kx, kth, c1, c2, c3, s2, sth2):
    """The state of RK3 stage ``stage`` (0, 1, 2) of one sample into ``s2``, ``sth2``, as
    _rk3_stage2 / _rk3_stage3 form it (c1 = h/2; c2 = -h, c3 = 2h)."""
    if stage == 0:
        for r in range(s.shape[0]):
            s2[r] = s[r]
        for r in range(sth.shape[0]):
            sth2[r] = sth[r]
    elif stage == 1:
        for r in range(s.shape[0]):
            s2[r] = s[r] + (0.0 + kx[0, r] * c1)
        for r in range(sth.shape[0]):
            sth2[r] = sth[r] + (0.0 + kth[0, r] * c1)
    else:
        for r in range(s.shape[0]):
            s2[r] = s[r] + ((0.0 + kx[0, r] * c2) + kx[1, r] * c3)
        for r in range(sth.shape[0]):
            sth2[r] = sth[r] + ((0.0 + kth[0, r] * c2) + kth[1, r] * c3)


batch.jitable(_stage_state)


def _step_end(i, s, sth, kx, kth, h6, h46, x, th, bound_x, bound_th):
    """The step's sum (_rk3_step) of sample ``i`` into ``x`` (4, N, n), ``th`` (., N); False
    where an entry left its bound."""
    n = x.shape[2]
    ok = True
    for b in range(4):
        for k in range(n):
            r = b * n + k
            v = s[r] + (((0.0 + kx[0, r] * h6) + kx[1, r] * h46) + kx[2, r] * h6)
            x[b, i, k] = v
            if not abs(v) <= bound_x[b, i, k]:
                ok = False
    for r in range(sth.shape[0]):
        v = sth[r] + (((0.0 + kth[0, r] * h6) + kth[1, r] * h46) + kth[2, r] * h6)
        th[r, i] = v
        if not abs(v) <= bound_th[r, i]:
            ok = False
    return ok


batch.jitable(_step_end)


def _loop_law3(qd, d_bound, i, pf, af, rf, mf, argp, resp, iw, w, plant_in, ada_in, ref_in,
               mass_in, Y, Tt, c_box, w_box, lower, upper, band, project, d1, p_row, s, sth,
               par, n, m, saturate, certified, meas, rows, zd, sl):
    """Case 3: one sample's (``i``) calcs at state ``s`` (4n) and ``sth`` (theta^, m), the
    module doc's Case 3 list up to the sliding law: the measurement into ``meas`` (5n), the
    estimator's row [theta^', raw rate, c, dc, w] into ``rows`` (4m + n), zd into ``zd``
    (4n), the sliding port's row into ``sl`` (6n). Returns False (the rest not formed) where
    D1^'s per-configuration test fails at this q (``d1``) or the certified F is not finite."""
    for r in range(4 * n):
        plant_in[r] = s[r]
    for r in range(p_row.shape[0]):
        plant_in[4 * n + r] = p_row[r]
    _call(pf, argp, resp, iw, w, plant_in, meas)
    if d1:              # RuntimeCheck at q = q1: T from mass_bias at (q1, 0), the box's test
        for k in range(n):
            mass_in[k] = meas[k]            # mass_in[n:] = q' = 0
        _call(mf, argp, resp, iw, w, mass_in, Y)
        P = Tt.shape[2]
        for k in range(n):                  # Tt[k, a] = Y[1 + k, a] - Y[0, a] (column k of D)
            for a in range(n):
                for j in range(P):
                    Tt[k, a, j] = Y[((1 + k) * n + a) * P + j] - Y[a * P + j]
        if not neumann_ratio(Tt, c_box, w_box) < 1.0:
            return False
    theta_at = ada_in.shape[0] - m - 1      # ada_in = [meas, q1d, values, theta^, band]
    for r in range(5 * n):
        ada_in[r] = meas[r]
        ada_in[5 * n + r] = qd[r]
        ref_in[r] = meas[r]
        ref_in[5 * n + r] = qd[r]
    for r in range(m):
        ada_in[theta_at + r] = sth[r]
    _call(af, argp, resp, iw, w, ada_in, rows)
    if project:
        project_row(sth, lower, upper, band, rows)
    for r in range(m):                      # the theta_hat row [theta^, rows]
        ref_in[10 * n + r] = sth[r]
    for r in range(rows.shape[0]):
        ref_in[10 * n + m + r] = rows[r]
    _call(rf, argp, resp, iw, w, ref_in, zd)
    if certified:
        for k in range(n):
            if not np.isfinite(zd[3 * n + k]):
                return False
    _sliding_rows(meas, zd, d_bound, i, par, n, saturate, sl)
    return True


batch.jitable(_loop_law3)


@batch.kernel
def _loop_kernel3(qds, ds, hs, d_bound, pf, af, rf, mf, argp, resp, iw, w, plant_in, ada_in,
                  ref_in, mass_in, Y, Tt, c_box, w_box, lower, upper, band, project, d1,
                  scratch, p_rows, x, th, ms, me, par, n, m, saturate, certified, bound_x,
                  bound_th, x_prev, th_prev):
    """Case 3: ``len(hs)`` RK3 steps of every sample in place on ``x`` (4, N, n) and ``th``
    (m, N), as :func:`_loop_kernel` (:func:`_loop_law3` per stage): the number taken (fewer
    after a step out of bound, or before a step where D1^'s test or the certified F fails)."""
    N = x.shape[1]
    m4 = 4 * n
    s = np.empty(m4)
    sth = np.empty(m)
    s2 = np.empty(m4)
    sth2 = np.empty(m)
    kx = np.empty((3, m4))
    kth = np.empty((3, m))
    meas = scratch[:5 * n]
    rows = scratch[5 * n:6 * n + 4 * m]
    zd = scratch[6 * n + 4 * m:10 * n + 4 * m]
    sl = scratch[10 * n + 4 * m:16 * n + 4 * m]
    for j in range(hs.shape[0]):
        h = hs[j]
        c1, c2, c3 = h / 2, -h, 2 * h
        h6 = h / 6.0
        h46 = 4 * h6
        ok = True
        x_prev[:] = x
        th_prev[:] = th
        for i in range(N):
            _sample_state(i, x, th, s, sth)
            p_row = p_rows[i]
            for stage in range(3):
                _stage_state(stage, s, sth, kx, kth, c1, c2, c3, s2, sth2)
                if not _loop_law3(qds[j, stage], d_bound, i, pf, af, rf, mf, argp, resp, iw,
                                  w, plant_in, ada_in, ref_in, mass_in, Y, Tt, c_box, w_box,
                                  lower, upper, band, project, d1, p_row, s2, sth2, par, n, m,
                                  saturate, certified, meas, rows, zd, sl):
                    x[:] = x_prev
                    th[:] = th_prev
                    return j
                _plant_rates(meas, sl, ds[j, stage], i, p_row, ms, n, kx[stage])
                for r in range(m):          # the estimator's theta^' * mask
                    kth[stage, r] = rows[r] * me[r, i]
            if not _step_end(i, s, sth, kx, kth, h6, h46, x, th, bound_x, bound_th):
                ok = False
        if not ok:
            return j + 1
    return hs.shape[0]


def _tracking_row(meas, qd, lam, n, out):
    """The ``tracking_error`` port's row [e1, e1', e1'', r, r', v, a, a'] (8n) of one sample,
    each entry as :func:`~flexjoint_drake.tracking.tracking_signals` forms it."""
    for k in range(n):
        e1 = meas[k] - qd[k]
        e1dot = meas[n + k] - qd[n + k]
        e1ddot = meas[2 * n + k] - qd[2 * n + k]
        out[k], out[n + k], out[2 * n + k] = e1, e1dot, e1ddot
        out[3 * n + k] = e1dot + lam[k] * e1
        out[4 * n + k] = e1ddot + lam[k] * e1dot
        out[5 * n + k] = qd[n + k] - lam[k] * e1
        out[6 * n + k] = qd[2 * n + k] - lam[k] * e1dot
        out[7 * n + k] = qd[3 * n + k] - lam[k] * e1ddot


batch.jitable(_tracking_row, inline=True)


@batch.kernel
def _signals_kernel(qd, d_bound, pf, af, rf, mf, argp, resp, iw, w, plant_in, ada_in, ref_in,
                    mon_in, scratch, p_rows, x, th, par, lam, n, p, dz, saturate, certified,
                    e1, sigma, u, V):
    """The logged signals at (t, x) per sample: e1, sigma, u (N n each, sample-major) and V
    (N): the ports' tracking_error[0], sliding[0], sliding[5] and lyapunov[0], the monitor's
    compiled law ``mf`` on [measurement, tracking_error, theta_hat, sliding, true_parameters]
    rows and its constants (already in ``mon_in``). False where a certified F is not finite."""
    N = x.shape[1]
    s = np.empty(4 * n)
    sth = np.empty(p)
    meas = scratch[:5 * n]
    rates = scratch[5 * n:5 * n + p]
    zd = scratch[5 * n + p:9 * n + p]
    sl = scratch[9 * n + p:15 * n + p]
    tr = np.empty(8 * n)
    out = np.empty(3)
    m = p_rows.shape[1]
    for i in range(N):
        _sample_state(i, x, th, s, sth)
        p_row = p_rows[i]
        if not _loop_law(qd, d_bound, i, pf, af, rf, argp, resp, iw, w, plant_in, ada_in,
                         ref_in, p_row, s, sth, par, n, p, dz, saturate, certified, meas, rates,
                         zd, sl):
            return False
        _tracking_row(meas, qd, lam, n, tr)
        at = 0
        for r in range(5 * n):
            mon_in[at + r] = meas[r]
        at += 5 * n
        for r in range(8 * n):
            mon_in[at + r] = tr[r]
        at += 8 * n
        for r in range(p):
            mon_in[at + r] = sth[r]
            mon_in[at + p + r] = rates[r]
        at += 2 * p
        for r in range(6 * n):
            mon_in[at + r] = sl[r]
        at += 6 * n
        for r in range(m):
            mon_in[at + r] = p_row[r]
        _call(mf, argp, resp, iw, w, mon_in, out)
        for k in range(n):
            e1[i * n + k] = tr[k]
            sigma[i * n + k] = sl[k]
            u[i * n + k] = sl[5 * n + k]
        V[i] = out[0]
    return True


@batch.kernel
def _sigma_rate_kernel(qd3, d, d_bound, pf, af, rf, argp, resp, iw, w, plant_in, ada_in, ref_in,
                       scratch, p_rows, x, th, ms, me, par, n, p, dz, saturate, certified, s1,
                       s2, out):
    """sigma' per sample and joint (N n) as :class:`~flexjoint_drake.ensemble.LoopRates`
    measures it: x' at (t, x) (q1d(t) in ``qd3[0]``, d(t)), sigma at (t, x) and at
    (t + s, x + s x') for s = s1, s2 (q1d in ``qd3[1]``, ``qd3[2]``), then
    (4 sigma(s1) - 3 sigma(0) - sigma(s2)) / (2 s1), each entry as the numpy route forms it.
    False where a certified F is not finite."""
    N = x.shape[1]
    m4 = 4 * n
    s = np.empty(m4)
    sth = np.empty(p)
    s_ = np.empty(m4)
    sth_ = np.empty(p)
    kx = np.empty(m4)
    kth = np.empty(p)
    sig = np.empty((3, n))
    sl = scratch[9 * n + p:15 * n + p]
    for i in range(N):
        _sample_state(i, x, th, s, sth)
        p_row = p_rows[i]
        if not _loop_rates(qd3[0], d, d_bound, i, pf, af, rf, argp, resp, iw, w, plant_in,
                           ada_in, ref_in, scratch, p_row, s, sth, ms, me, par, n, p, dz,
                           saturate, certified, kx, kth):
            return False
        for j in range(3):
            if j == 0:                    # at x itself, as the ports read it
                for r in range(m4):
                    s_[r] = s[r]
                for r in range(p):
                    sth_[r] = sth[r]
            else:
                h = s1 if j == 1 else s2
                for r in range(m4):
                    s_[r] = s[r] + h * kx[r]
                for r in range(p):
                    sth_[r] = sth[r] + h * kth[r]
            if not _loop_law(qd3[j], d_bound, i, pf, af, rf, argp, resp, iw, w, plant_in,
                             ada_in, ref_in, p_row, s_, sth_, par, n, p, dz, saturate,
                             certified, scratch[:5 * n], scratch[5 * n:5 * n + p],
                             scratch[5 * n + p:9 * n + p], sl):
                return False
            for k in range(n):
                sig[j, k] = sl[k]
        for k in range(n):
            out[i * n + k] = (4.0 * sig[1, k] - 3.0 * sig[0, k] - sig[2, k]) / (2.0 * s1)
    return True
