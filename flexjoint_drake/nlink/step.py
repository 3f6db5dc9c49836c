"""The fixed step of an n-link ensemble, derived from its own closed loop's fastest poles.

Fixed-step RK3 (Drake's ``RungeKutta3Integrator``, which the ensembles' numpy stepper
repeats) advances a linear mode x' = lambda x by x <- R(h lambda) x with

    R(z) = 1 + z + z^2 / 2 + z^3 / 6,

so the mode stays bounded while h lambda lies in the stability region |R(z)| <= 1. Along
the ray of lambda the region ends at z = s(lambda) lambda / |lambda|: s = 2.5127 on the
negative real axis (R(-s) = -1), s = sqrt(3) = 1.7321 on the imaginary axis
(|R(i y)|^2 = 1 - y^4 / 12 + y^6 / 36 = 1 at y^2 = 3), between 1.73 and 2.54 elsewhere in
the left half-plane (:func:`rk3_reach`). A mode with Re lambda > 0 grows in the continuous
loop as well; it is measured as if it were on the imaginary axis (the step must still
resolve its oscillation, not damp its growth). A step h keeps every mode lambda_i bounded
while h <= min_i s(lambda_i) / |lambda_i| (:func:`rk3_step_limit`).

:func:`derive_fixed_step` takes the modes from the loop itself: the eigenvalues of the
finite-difference Jacobian of the time derivatives the ensembles integrate (plant,
estimator, reference and sliding controller: every leaf's ``EvalTimeDerivatives``, as
:func:`~flexjoint_drake.ensemble.advance_numpy` evaluates them;
:func:`closed_loop_eigenvalues`) at

- the start state of the run (t = 0; ``config.initial_state()``), and
- :data:`STEP_STATES` - 1 states on the reference, t = t_final k / (STEP_STATES - 1),
  k = 1 .. STEP_STATES - 1: q1 = qd(t), q1' = qd'(t) and the motors on the sliding surface
  (q2, q2' with eta = eta' = 0, so sigma = 0: inside the boundary layer, where the sliding
  law's pole -(J0/J) k_s / delta acts), estimates at their initial values, all of the
  nominal arm,

for two arms: the nominal one and, given the study's uncertainty, its *fast corner*
(:func:`~.uncertainty.fast_corner`: stiffness at the high end of its range, motor
inertias, link masses and principal moments at the low end), each at the nominal arm's
states. The loop tracks its reference closely, so these are the states a run passes
through: on chain7 (K = 500 N m/rad, Case 2) the fastest mode along a 2e-4 s run of the
nominal arm and at the reference state of the same time agree to the digits printed
(|lambda| from 2213 at t = 0 to 7243 at t = 1.4 s; the run's states within 4e-7 of the
reference's). A sampled arm's own on-surface state would not do: with a model error
eta' = 0 asks for a motor-speed step (the 2-link fast corner's pole there is -1.0e4 1/s,
against -460 at most along its run), while its run stays near the nominal reference.

The fastest mode of chain7 at K = 500 is a lightly damped oscillation of the motor speeds
(-26 + 7243i 1/s on the nominal arm at t = 1.4 s), so its limit is RK3's imaginary reach,
sqrt(3) / 7243 = 2.39e-4 s (the fast corner, -32 + 7730i: 2.28e-4 s). This predicts what
was measured before (benchmarks/nlink_study.py, and 8 sampled arms of seed 0 here):
1 ms, 5e-4 and 4e-4 s diverge (at 4e-4 s from where |lambda| passes sqrt(3) / 4e-4 = 4330,
t ~ 0.85 s on the nominal arm), 2.5e-4 s lies past the limit of most sampled arms (|lambda|
up to 7570: |R| = 1.08 per step around t = 1.4 s, torque peaks of 2e4-1e5 N m in 6 of the
8), 2.38e-4 s and below agree with each other (max |u| 38.0-39.1 N m, max |e1| to 1e-6)
and with 2e-4 s, which matches the error-controlled single run.

The step is then ``safety`` (:data:`STEP_SAFETY`) times the limit, rounded down to
log_period / k (the largest step at most that which divides the log period, so that the
log times fall on steps) and capped at ``cap`` (the studies' per-case defaults, so an arm
whose loop allows more keeps them). The criterion is linear stability, not accuracy: it
is what a user's own arm needs first; the caps keep the shipped arms' accuracy. A loop
that leaves the linear regime is not covered: chain7 at K = 500 under Case 3's default
gains chatters (tv_u grows as 1/h: 1205, 2996, 6070 at 5e-5, 2e-5, 1e-5 s in 0.1 s runs), and a
sampled arm of a 0.2 s study diverges at 9.3e-5 s (the derived step) and at 5e-5 s,
where the Jacobian along its own fine run (2e-5 s) allows 1.2e-4 s throughout.

The sliding law's real pole inside the boundary layer limits itself: past RK3's reach
sigma leaves the layer, where sat() is flat and the pole absent (the 2-link arm's
``surface`` start: a pole of -1e4 1/s at its start state for the fast corner's own state,
yet 1 ms runs agree with 2e-5 s ones to 1e-4). The oscillatory joint modes do not: they
diverge (chain7 above). The derivation does not tell them apart; evaluating every arm at
the nominal arm's states keeps such start transients of mismatched arms out of it.

Cost (chain7): the Jacobians of one ensemble of 2 (4 n + 2) copies of the loop, two
evaluations per state (:func:`closed_loop_eigenvalues`), and building that ensemble's
diagram: ~0.5 s for Case 2 with its laws loaded, a few seconds for Case 3 (its build
certifies D1_hat over the box).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from typing import TYPE_CHECKING

from ..config import ConfigError, check_real
from ..ensemble import state_parts
from .samples import Layout, joint_signals

if TYPE_CHECKING:
    from .config import NLinkConfig
    from .diagram import ArmParameters

# The n-link config, arm parameters and ensembles (Drake's multibody parser, the laws) are
# imported where a step is derived, not with this module: the command line reads the
# constants below for its help text, also for a one-link study.

__all__ = ["DerivedStep", "CASE_FIXED_STEPS", "STEP_SAFETY", "STEP_STATES", "derive_fixed_step",
           "rk3_reach", "rk3_step_limit", "closed_loop_eigenvalues"]

#: The largest default fixed step [s] per case. Without ``fixed_step`` a study derives its
#: step from its own closed loop (:func:`derive_fixed_step`: :data:`STEP_SAFETY` of RK3's
#: stability limit at its fastest mode, on the nominal arm and the fast corner of the
#: uncertainty), capped at these: the planar 2-link arm's loop would allow
#: 3.3e-3 / 3.3e-3 / 1e-2 s, so it keeps these steps (and its studies their samples.csv);
#: they also keep its results accurate, which stability alone does not (Case 3's tv_u
#: changes by 1.3 % from 1 ms to 2 ms, by 0.14 % from 0.5 ms to 1 ms).
CASE_FIXED_STEPS = {1: 1e-3, 2: 1e-3, 3: 5e-4}

#: The derived step is this fraction of RK3's stability limit over the evaluated states:
#: the margin for the states between them and the runs' departures from the reference (the
#: estimates adapt, the samples are neither of the two arms evaluated). Measured on chain7
#: (K = 500, Case 2, 2 s, the 8 sampled arms of seed 0): their own limits lie 2-8 % above
#: the fast corner's 2.277e-4 s; 2.5e-4 s (1.10 of it) lets 6 of them reach 2e4-1e5 N m,
#: 2.38e-4 s (1.05) and below run as 2e-4 s, which matches the error-controlled run
#: (benchmarks/README.md). 0.85 gives 1.923e-4 s there, 0.81 of the arms' empirical edge.
STEP_SAFETY = 0.85

#: States on the reference at which the loop is linearized (the start state is one more).
STEP_STATES = 21

#: Relative size of the finite-difference moves: h_k = STEP_FD * max(1, |x_k|).
STEP_FD = 1e-6


def rk3_reach(eigenvalues) -> np.ndarray:
    """s(lambda) for each eigenvalue: how far (in |h lambda|) RK3's stability region
    reaches along the ray of lambda, Re lambda > 0 taken as 0 (module notes).

    The smallest s > 0 with |R(s u)| > 1, u = lambda / |lambda| (R the RK3 amplification
    polynomial), found on a grid of step 1e-3 over (0, 3] (the region lies inside
    |z| < 2.6) and refined by 50 bisections; ``inf`` for lambda = 0 (after the projection),
    whose mode does not limit the step. Returns an array of the eigenvalues' shape.
    """
    lam = np.asarray(eigenvalues, complex)
    z = np.minimum(lam.real, 0.0) + 1j * lam.imag
    mod = np.abs(z)
    u = np.where(mod > 0.0, z / np.where(mod > 0.0, mod, 1.0), -1.0).ravel()

    def outside(s):                # |R(s u)| > 1, with room for rounding near z = 0
        w = s * u if np.ndim(s) == 1 else s * u[:, None]
        return np.abs(1.0 + w + w * w / 2.0 + w ** 3 / 6.0) > 1.0 + 1e-12

    grid = np.arange(1, 3001) * 1e-3
    first = np.argmax(outside(grid[None, :]), axis=1)       # every ray leaves before 3
    hi, lo = grid[first], grid[first] - 1e-3
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        out = outside(mid)
        hi, lo = np.where(out, mid, hi), np.where(out, lo, mid)
    return np.where(mod.ravel() > 0.0, lo, np.inf).reshape(lam.shape)


def rk3_step_limit(eigenvalues) -> tuple[float, int]:
    """(h_max, i): the largest fixed RK3 step for which h lambda_j lies in the stability
    region for every eigenvalue lambda_j (min_j s(lambda_j) / |lambda_j|, :func:`rk3_reach`),
    and the index of the eigenvalue that sets it (``inf``, -1 when none does)."""
    lam = np.ravel(np.asarray(eigenvalues, complex))
    mod = np.abs(np.minimum(lam.real, 0.0) + 1j * lam.imag)
    if not len(mod) or not mod.max() > 0.0:
        return math.inf, -1
    # s lies in [sqrt(3), 2.54] over the closed left half-plane (on the imaginary axis and at
    # ~115 degrees), so only the modes with |lambda| >= (sqrt(3) / 2.54) max |lambda| = 0.68 max
    # can set the limit: the others are skipped (0.6: room to spare)
    near = np.flatnonzero(mod >= 0.6 * mod.max())
    h = rk3_reach(lam[near]) / mod[near]
    j = int(np.argmin(h))
    return float(h[j]), int(near[j])


@dataclass(frozen=True)
class DerivedStep:
    """A fixed step derived by :func:`derive_fixed_step`, and where it comes from.

    ``step`` [s]: the step to use; ``limit`` [s]: RK3's stability limit over the states
    and arms evaluated; ``rho``: the largest |lambda| met [1/s]; ``eigenvalue``: the mode
    that sets the limit (of a conjugate pair, the one with Im >= 0), met at time ``time`` [s]
    of arm ``arm`` (``"nominal"`` or
    ``"fast corner"``); ``safety``; ``divided``: safety x limit rounded down to
    log_period / k; ``cap``: the cap (None: none) and ``capped``: whether it was taken.
    """

    step: float
    limit: float
    rho: float
    eigenvalue: complex
    time: float
    arm: str
    safety: float
    divided: float
    cap: float | None
    capped: bool

    def to_dict(self, digits: int = 4) -> dict:
        """JSON-ready: the step exactly, the measured values to ``digits`` significant
        digits (what summary.json records; eigenvalues can differ in their last bits
        between machines, the step, a rounded quotient, does not)."""
        r = lambda x: float(f"{x:.{digits}g}")     # noqa: E731
        return {"step": self.step, "source": "derived", "rho": r(self.rho),
                "eigenvalue": [r(self.eigenvalue.real), r(self.eigenvalue.imag)],
                "time": r(self.time), "arm": self.arm, "rk3_limit": r(self.limit),
                "safety": self.safety, "divided": self.divided, "cap": self.cap,
                "capped": self.capped}

    def describe(self) -> str:
        """One line: the step and where it comes from, e.g. ``1.923e-04 s (derived from the
        closed loop's poles: 0.85 of RK3's stability limit 2.277e-04 s, which the pole
        lambda = -32.3+7730i 1/s sets, |lambda| = 7730 1/s, fast corner arm at t = 1.4 s)``."""
        lam = self.eigenvalue
        why = (f"derived from the closed loop's poles: {self.safety:g} of RK3's stability limit "
               f"{_seconds(self.limit)} s, which the pole lambda = {lam.real:.3g}"
               f"{lam.imag:+.4g}i 1/s sets, |lambda| = {abs(lam):.4g} 1/s, {self.arm} arm at "
               f"t = {self.time:.3g} s")
        if self.rho > 1.001 * abs(lam):
            why += f"; the fastest |lambda| = {self.rho:.4g} 1/s"
        if self.capped:
            why += f"; capped at {_seconds(self.cap)} s"
        return f"{_seconds(self.step)} s ({why})"


def _seconds(x: float) -> str:
    """``x`` to 4 significant digits, in exponent form below 1e-3 (``1.923e-04``, ``5e-04``,
    ``0.001``)."""
    if x >= 1e-3:
        return f"{x:.4g}"
    mantissa, exponent = f"{x:.3e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{exponent}"


def _layouts(system):
    """(leaves, plant and estimator state layouts) of an ensemble diagram (:mod:`.samples`)."""
    leaves, parts = state_parts(system.diagram)
    if [id(s) for s in leaves] != [id(system.plant), id(system.estimator)]:
        raise ValueError("the loop's state is not [plant, estimator]")
    N, n = system.batch_size, system.n
    rows = (parts[1].stop - parts[1].start) // N
    return leaves, (joint_signals(4, n, N), Layout([(rows, False)], N))


def _sample_states(config: NLinkConfig) -> int:
    """States of one sample of ``config``'s loop: 4 n (plant) + the estimates (theta_hat0's
    length: as given, else the Case's default, build_nlink_diagram)."""
    reg = config.nominal_arm.rigid.regressor_model
    if config.theta_hat0 is not None:
        e = len(config.theta_hat0)
    elif config.gains.case == 3:
        from .craig import active_columns
        e = int(np.sum(active_columns(reg)))
    else:
        e = reg.n_theta
    return 4 * config.nominal_arm.n + e


class _Copies:
    """An ensemble of A M copies of the loop (M per arm), evaluated at chosen states: each
    copy's time derivatives, as (A, M, d), from its state (A, M, d) (every leaf's
    ``EvalTimeDerivatives``, what the ensembles' numpy stepper integrates)."""

    def __init__(self, config: NLinkConfig, arms: ArmParameters, M: int):
        from .diagram import ArmParameters
        from .ensemble import build_nlink_ensemble
        self.A, self.M = arms.batch_size, M
        copies = ArmParameters(*(np.repeat(a, M, axis=0) for a in (arms.theta_r, arms.J, arms.K)))
        self.system = system = build_nlink_ensemble(config, copies)
        self.context = context = system.diagram.CreateDefaultContext()
        system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context),
                                    *copies.law_arguments())
        self.leaves, self.layouts = _layouts(system)
        self.contexts = [s.GetMyMutableContextFromRoot(context) for s in self.leaves]
        self.edges = np.cumsum([0] + [lay.width for lay in self.layouts])
        self.d = int(self.edges[-1])

    def state(self) -> np.ndarray:
        """The context's state as (A, M, d)."""
        rows = [lay.rows(c.get_continuous_state_vector().CopyToVector())
                for lay, c in zip(self.layouts, self.contexts)]
        return np.concatenate(rows, axis=1).reshape(self.A, self.M, self.d)

    def derivatives(self, x) -> np.ndarray:
        """The time derivatives (A, M, d) at the states ``x`` (A, M, d), the context's time."""
        x = x.reshape(self.A * self.M, self.d)
        for lay, c, a, b in zip(self.layouts, self.contexts, self.edges[:-1], self.edges[1:]):
            c.SetContinuousState(lay.vector(x[:, a:b]))
        f = [lay.rows(s.EvalTimeDerivatives(c).get_vector().get_value())
             for lay, s, c in zip(self.layouts, self.leaves, self.contexts)]
        return np.concatenate(f, axis=1).reshape(self.A, self.M, self.d)


def _moves(x, fd):
    """Finite-difference moves h_k = fd max(1, |x_k|) of states x (..., k)."""
    return fd * np.maximum(1.0, np.abs(x))


def closed_loop_eigenvalues(config: NLinkConfig, arms: ArmParameters, times, fd: float = STEP_FD):
    """The nonzero eigenvalues of the loop's Jacobian at the start state (``times[k] == 0``)
    and the reference states at the other ``times`` (module notes), every arm of ``arms``
    at the first arm's state: (A, len(times), K), padded with zeros (a mode at 0 does not
    limit the step). The loop is ``config``'s (nominal arm, gains, box, trajectories,
    disturbances, start).

    The Jacobian J = [[J_pp, J_pe], [J_ep, J_ee]] (plant states p, 4 n of them, and
    estimates e) by forward differences, every column of a state at once: copy k of an
    arm moves entry k (:class:`_Copies`; the samples of an ensemble do not interact, so
    copy k minus the unmoved copy, over the move, is column k). The estimates' rates do
    not depend on the estimates where they are evaluated here (J_ee = 0: Case 1 / 2's
    -Gamma^-1 Y^T r never does; Case 3's projection only near the edge of its box, and
    the estimates start inside), which one more copy, moving every estimate at once,
    checks. Then, for lambda != 0, J [x; y] = lambda [x; y] means J_pp x + J_pe y =
    lambda x and J_ep x = lambda y, so with w = J_pe y = J_pe J_ep x / lambda:

        [[J_pp, I], [J_pe J_ep, 0]] [x; w] = lambda [x; w],

    and conversely (x = 0 would give w = 0): the nonzero eigenvalues of J are those of this
    8 n x 8 n matrix, whatever the number of estimates (chain7 Case 3: 56 instead of 215,
    and 2 (4 n + 1) copies instead of 2 (d + 1)). Column k of J_pe J_ep is the derivative
    of the plant's rates along the estimates' direction J_ep e_k: a second evaluation of
    the copies. Where the check fails, J is taken whole (its estimate columns in chunks
    of 4 n copies) and its eigenvalues returned.
    """
    n = config.nominal_arm.n
    P = 4 * n
    d = _sample_states(config)
    M = P + 2             # per arm: the unmoved copy, one per plant state, one moving the estimates
    loop = _Copies(config, arms, M)
    if loop.d != d:
        raise ValueError(f"the loop has {loop.d} states a sample, expected {d}")
    A, system, context = loop.A, loop.system, loop.context
    qd_port = system.trajectory.get_output_port(0)
    qd_context = system.trajectory.GetMyContextFromRoot(context)
    probe = np.random.default_rng(7).uniform(0.5, 1.5, d - P)    # the estimates' joint move
    eye = np.eye(P)
    out = np.zeros((A, len(times), max(2 * P, d)), complex)
    for k, t in enumerate(times):
        context.SetTime(float(t))
        if t == 0.0:
            system.set_initial_state(context, **config.initial_state())
        else:
            qd = qd_port.Eval(qd_context)
            system.set_initial_state(context, q1=qd[:n], q1dot=qd[n:2 * n], on_surface=True)
        x = np.repeat(loop.state()[:1, :1], A, axis=0)               # (A, 1, d): the first arm's
        h = _moves(x[:, 0], fd)                                      # (A, d)
        moved = np.repeat(x, M, axis=1)
        moved[:, 1:P + 1, :P] += h[:, None, :P] * eye
        moved[:, P + 1, P:] += h[:, P:] * probe
        f = loop.derivatives(moved)
        df = f[:, 1:P + 1] - f[:, :1]                                # (A, P, d): rows = columns k
        J_pp = np.swapaxes(df[..., :P], 1, 2) / h[:, None, :P]      # (A, P, P)
        J_ep = np.swapaxes(df[..., P:], 1, 2) / h[:, None, :P]      # (A, e, P)
        if np.any(f[:, P + 1, P:] != f[:, 0, P:]):                   # J_ee != 0: J whole
            out[:, k, :d] = np.linalg.eigvals(_whole(loop, x, h, f[:, :1], J_pp, J_ep, P))
            continue
        w = np.swapaxes(J_ep, 1, 2)                                  # (A, P, e): w_k = J_ep e_k
        size = np.max(np.abs(w), axis=2, keepdims=True)              # moved by fd max(1, |x_e|)
        scale = np.where(size > 0.0, fd * np.maximum(1.0, np.abs(x[:, :, P:]).max(2, keepdims=True))
                         / np.where(size > 0.0, size, 1.0), 0.0)     # (A, P, 1)
        moved = np.repeat(x, M, axis=1)
        moved[:, 1:P + 1, P:] += scale * w
        g = loop.derivatives(moved)
        JJ = np.where(scale > 0.0, (g[:, 1:P + 1, :P] - f[:, :1, :P])
                      / np.where(scale > 0.0, scale, 1.0), 0.0)      # (A, P (k), P): J_pe J_ep e_k
        reduced = np.zeros((A, 2 * P, 2 * P))
        reduced[:, :P, :P], reduced[:, :P, P:] = J_pp, eye
        reduced[:, P:, :P] = np.swapaxes(JJ, 1, 2)
        out[:, k, :2 * P] = np.linalg.eigvals(reduced)
    return out


def _whole(loop: _Copies, x, h, f0, J_pp, J_ep, P):
    """The whole Jacobian (A, d, d) at ``x`` (A, 1, d), its estimate columns P .. d - 1
    in chunks of the M - 1 moving copies (``f0``: the unmoved copies' rates)."""
    A, M, d = loop.A, loop.M, loop.d
    J = np.zeros((A, d, d))
    J[:, :P, :P], J[:, P:, :P] = J_pp, J_ep
    for a in range(P, d, M - 1):
        cols = np.arange(a, min(a + M - 1, d))
        moved = np.repeat(x, M, axis=1)
        moved[:, 1 + np.arange(len(cols)), cols] += h[:, cols]
        f = loop.derivatives(moved)
        J[:, :, cols] = np.swapaxes(f[:, 1:len(cols) + 1] - f0, 1, 2) / h[:, None, cols]
    return J


def derive_fixed_step(config: NLinkConfig, uncertainty=None, cap: float | None = None,
                      safety: float = STEP_SAFETY, states: int = STEP_STATES) -> DerivedStep:
    """The fixed RK3 step of ``config``'s loop from its fastest modes (module notes).

    ``uncertainty`` (:class:`~.uncertainty.Uncertainty`, optional): also evaluate the fast
    corner of the arms it allows (Case ``config.gains.case``); without it only the nominal
    arm is, and another true arm may be faster (the planar 2-link test arm of
    tests/test_nlink_ensemble.py, masses +2 %, I1 0.085, J +3 %, K +5 %, has a 25 % smaller limit
    under Case 3). ``cap`` [s]: the largest step returned; ``safety`` in (0, 1];
    ``states`` (>= 2): the states evaluated, at t = t_final k / (states - 1), k = 0 (the
    start) .. states - 1 (on the reference). The step divides
    ``config.simulation.log_period`` unless capped (the cap is returned as it is).
    Returns a :class:`DerivedStep`; raises ConfigError for a bad argument or a loop whose
    Jacobian is not finite there.
    """
    from .config import NLinkConfig
    from .diagram import ArmParameters
    if not isinstance(config, NLinkConfig):
        raise ConfigError(f"config must be an NLinkConfig, got {type(config).__name__}")
    if not (isinstance(safety, (int, float)) and 0.0 < safety <= 1.0):
        raise ConfigError(f"safety must lie in (0, 1], got {safety!r}")
    if cap is not None:
        check_real("cap", cap, "positive")
    if isinstance(states, bool) or not isinstance(states, int) or states < 2:
        raise ConfigError(f"states must be an integer >= 2, got {states!r}")
    opts = config.simulation
    reg = config.nominal_arm.rigid.regressor_model
    arms, names = ArmParameters.of(reg, config.nominal_arm), ["nominal"]
    if uncertainty is not None:
        from .uncertainty import fast_corner
        corner = fast_corner(config.nominal_arm, uncertainty, config.gains.case)
        arms = ArmParameters(*(np.concatenate([a, b]) for a, b in zip(
            (arms.theta_r, arms.J, arms.K), (corner.theta_r, corner.J, corner.K))))
        names.append("fast corner")
    times = np.linspace(0.0, opts.t_final, states)
    lam = closed_loop_eigenvalues(config, arms, times)
    if not np.all(np.isfinite(lam)):
        raise ConfigError("the closed loop's Jacobian is not finite at its start or reference "
                          "states: no fixed step can be derived; give one (--fixed-step)")
    limit, i = rk3_step_limit(lam)
    if i < 0:
        raise ConfigError("the closed loop has no mode that limits RK3's step (every "
                          "eigenvalue 0): give a fixed step (--fixed-step)")
    a, k, _ = np.unravel_index(i, lam.shape)
    L = opts.log_period
    # the largest L / k <= safety x limit (the 1e-9: a quotient that is an integer but for
    # rounding is not pushed to the next one)
    divided = L / max(1, math.ceil(L / (safety * limit) - 1e-9))
    capped = cap is not None and cap <= divided
    return DerivedStep(step=float(cap if capped else divided), limit=limit,
                       rho=float(np.max(np.abs(lam))), eigenvalue=complex(lam.ravel()[i].real,
                                                                     abs(lam.ravel()[i].imag)),
                       time=float(times[k]), arm=names[a], safety=float(safety),
                       divided=float(divided), cap=None if cap is None else float(cap),
                       capped=bool(capped))
