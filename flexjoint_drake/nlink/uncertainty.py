"""Uncertain n-link arms stated per physical quantity: sampling true arms, deriving the box.

A user knows the uncertainty of each link's mass, centre of mass and inertia, each
motor inertia J_i and each stiffness K_i; the controller needs a box on the base
parameters theta_r (Assumption 1) and on J and K. :class:`Uncertainty` holds the
relative half-widths (one value for all links or one per link); :func:`sample_arms`
draws true arms inside them; :func:`derive_box` computes, by machine, a box that
contains every arm they allow.

Sampling (per link b, nominal mass m, COM c (3), rotational inertia about the COM
I_c = R diag(l) R^T with principal moments l (3)), each draw u uniform on [-1, 1]:

    m' = m (1 + w_mass u),   c'_j = c_j (1 + w_com u_j),   l'_k = l_k (1 + w_inertia u_k)

(the principal axes R kept), then the inertia about the body origin
I_o' = R diag(l') R^T + m' (|c'|^2 E - c' c'^T) and the lumped vector
[m', m' c', I_o'] (:func:`~flexjoint_drake.rigid.chain.lumped_parameters`). A draw
whose principal moments break a triangle inequality (l_i + l_j >= l_k: a physically
realisable body) is re-drawn (the count is reported per sample); masses stay
positive because every half-width is < 1. J'_i = J_i (1 + w_J u_i); K' = K (1 + w_K u):
Case 2 one factor for all joints (K = k I), Case 3 one per joint, Case 1 none (K is known).

The box (:func:`derive_box`): every lumped entry is a polynomial in the independent
per-link ranges, bounded by interval arithmetic (products of intervals, squares as
squares); theta_r = P pi is linear in the lumped vector, so its range is bounded by
the centre and |P| times the radius. The result contains every sampled arm (each
factor of each entry ranges over its interval) and is conservative (entries that
share a draw are bounded as if independent).

The true arm of one run (:func:`choose_true_arm`, ``simulate --true-arm``): the nominal
arm, one drawn arm (:func:`sample_arms`), or the *worst corner* (:func:`worst_corner`):
every factor at an end of its range, chosen to use the largest fraction of the certified
jerk bound behind F at a set of states (:func:`jerk_states`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..config import ConfigError
from ..rigid.chain import N_LUMPED, lumped_parameters
from .craig import Case3Box
from .diagram import ArmParameters
from .model import NLinkBox

__all__ = ["Uncertainty", "QUANTITIES", "TRUE_ARM_CHOICES", "sample_arms", "derive_box",
           "body_parameters", "choose_true_arm", "fast_corner", "jerk_states", "nominal_factors",
           "worst_corner"]

#: The uncertain quantities, as ``--uncertainty`` names them.
QUANTITIES = ("mass", "com", "inertia", "J", "K")

#: Re-draws of one link's principal moments before a sample is given up as invalid.
MAX_REDRAWS = 1000


@dataclass(frozen=True)
class Uncertainty:
    """Relative half-widths (each in [0, 1)) of the physical quantities of an arm.

    ``mass``, ``com``, ``inertia``: per link (one value: every link); ``J``, ``K``: per
    joint (one value: every joint). Parse the command line's form with :meth:`parse`.
    """

    mass: tuple = (0.0,)
    com: tuple = (0.0,)
    inertia: tuple = (0.0,)
    J: tuple = (0.0,)
    K: tuple = (0.0,)

    def __post_init__(self):
        for name in QUANTITIES:
            value = getattr(self, name)
            values = (value,) if np.ndim(value) == 0 else tuple(value)
            try:
                values = tuple(float(v) for v in values)
            except (TypeError, ValueError):
                raise ConfigError(f"uncertainty {name} must be numbers, got {value!r}") from None
            if not values or not all(math.isfinite(v) and 0.0 <= v < 1.0 for v in values):
                raise ConfigError(f"uncertainty {name} must be relative half-widths in [0, 1) "
                                  f"(e.g. 0.05 for +/-5 %), got {list(values)}")
            object.__setattr__(self, name, values)

    @classmethod
    def parse(cls, text: str) -> "Uncertainty":
        """``mass=0.05,com=0.02,inertia=0.05,J=0.05,K=0.1``; per link ``mass=0.05:0.03:...``;
        a name left out is 0 (certain)."""
        values = {}
        for item in filter(None, (s.strip() for s in str(text).split(","))):
            name, sep, rhs = item.partition("=")
            name = name.strip()
            if not sep or name not in QUANTITIES:
                raise ConfigError(f"--uncertainty takes NAME=VALUE[:VALUE...] items with NAME in "
                                  f"{list(QUANTITIES)}, got {item!r}")
            if name in values:
                raise ConfigError(f"--uncertainty names {name} twice")
            try:
                values[name] = tuple(float(v) for v in rhs.split(":"))
            except ValueError:
                raise ConfigError(f"--uncertainty {name}: {rhs!r} is not a number or a "
                                  f"':'-separated list of numbers") from None
        return cls(**values)

    def per(self, name: str, count: int, what: str) -> np.ndarray:
        """The half-widths of ``name`` for ``count`` links or joints (``what`` names them)."""
        values = getattr(self, name)
        if len(values) == 1:
            return np.full(count, values[0])
        if len(values) != count:
            raise ConfigError(f"uncertainty {name} has {len(values)} values; the arm has {count} "
                              f"{what} (give one value, or one per {what[:-1]})")
        return np.array(values)

    def to_text(self) -> str:
        return ",".join(f"{k}={':'.join(f'{v:g}' for v in getattr(self, k))}" for k in QUANTITIES)

    def to_dict(self) -> dict:
        return {k: list(getattr(self, k)) for k in QUANTITIES}


def body_parameters(lumped) -> list[dict]:
    """Per body of a lumped vector: mass m, COM c (3), principal moments l (3) and axes R
    of the inertia about the COM (I_c = R diag(l) R^T)."""
    out = []
    for pi in np.asarray(lumped, float).reshape(-1, N_LUMPED):
        m = pi[0]
        c = pi[1:4] / m if m > 0.0 else np.zeros(3)
        Io = np.array([[pi[4], pi[7], pi[8]], [pi[7], pi[5], pi[9]], [pi[8], pi[9], pi[6]]])
        Ic = Io - m * (c @ c * np.eye(3) - np.outer(c, c))
        lam, R = np.linalg.eigh(0.5 * (Ic + Ic.T))
        out.append(dict(m=m, c=c, l=lam, R=R))
    return out


def _lumped(m, c, lam, R) -> np.ndarray:
    Io = R @ np.diag(lam) @ R.T + m * (c @ c * np.eye(3) - np.outer(c, c))
    return lumped_parameters(m, c, Io)


def _triangle(lam) -> bool:
    a, b, c = lam
    return a > 0.0 and b > 0.0 and c > 0.0 and a + b >= c and a + c >= b and b + c >= a


def sample_arms(nominal_arm, uncertainty: Uncertainty, case: int, seeds):
    """(ArmParameters of one true arm per seed, factors, redraws).

    Sample s draws from ``numpy.random.default_rng([seeds[s], 1])`` (its arm depends on
    its seed only, not on its batch). ``factors`` (S, q): the sampled physical values,
    named by :func:`factor_names`; ``redraws`` (S,): how many principal-moment draws
    were rejected by a triangle inequality. A sample whose moments fail
    :data:`MAX_REDRAWS` times raises :class:`ConfigError` (the uncertainty is too wide).
    """
    reg = nominal_arm.rigid.regressor_model
    bodies = body_parameters(nominal_arm.rigid.lumped_parameters())
    nb, n = len(bodies), nominal_arm.n
    w_m, w_c, w_i = (uncertainty.per(k, nb, "links") for k in ("mass", "com", "inertia"))
    w_J, w_K = (uncertainty.per(k, n, "joints") for k in ("J", "K"))
    J0 = np.broadcast_to(np.asarray(nominal_arm.J, float), (n,))
    K0 = np.broadcast_to(np.asarray(nominal_arm.K, float), (n,))
    thetas, Js, Ks, factors, redraws = [], [], [], [], []
    for seed in seeds:
        rng = np.random.default_rng([int(seed), 1])
        pis, row, tries = [], [], 0
        for b, w in zip(bodies, zip(w_m, w_c, w_i)):
            m = b["m"] * (1.0 + w[0] * rng.uniform(-1.0, 1.0))
            c = b["c"] * (1.0 + w[1] * rng.uniform(-1.0, 1.0, 3))
            for _ in range(MAX_REDRAWS):
                lam = b["l"] * (1.0 + w[2] * rng.uniform(-1.0, 1.0, 3))
                if _triangle(lam) or b["m"] == 0.0:
                    break
                tries += 1
            else:
                raise ConfigError(f"uncertainty inertia={w[2]:g}: {MAX_REDRAWS} draws of a "
                                  f"link's principal moments all broke a triangle inequality; "
                                  f"narrow it")
            pis.append(_lumped(m, c, lam, b["R"]) if b["m"] > 0.0 else np.zeros(N_LUMPED))
            row += [m, *c, *lam]
        J = J0 * (1.0 + w_J * rng.uniform(-1.0, 1.0, n))
        u = rng.uniform(-1.0, 1.0, n)
        K = {1: K0, 2: K0 * (1.0 + w_K[0] * u[0]), 3: K0 * (1.0 + w_K * u)}[case]
        thetas.append(reg.theta(np.concatenate(pis)))
        Js.append(J)
        Ks.append(K)
        factors.append(row + list(J) + list(K))
        redraws.append(tries)
    return (ArmParameters(np.array(thetas), np.array(Js), np.array(Ks)), np.array(factors),
            np.array(redraws))


def fast_corner(nominal_arm, uncertainty: Uncertainty, case: int) -> ArmParameters:
    """The corner of the arms ``uncertainty`` allows whose closed loop is expected fastest
    (:mod:`.step` evaluates it beside the nominal arm): every link's mass and principal
    moments at the low end of their ranges (the centre of mass kept), every motor inertia
    J_i at its low end and the stiffness at its high end (Cases 2 and 3; Case 1 keeps the
    nominal K, which it knows). Lighter links and motors and stiffer joints speed up the
    joint modes (~ sqrt(K / J)) and the sliding law's pole (J0 / J) k_s / delta. Measured on
    chain7 at K = 500 N m/rad, Case 2, the default uncertainty, at the state on the
    reference where the loop is fastest: |lambda| = 7730 1/s against the nominal 7243 and
    7112-7570 for the 8 sampled arms of seed 0; each factor alone moves it in the direction
    taken here (K high: 7422, J low: 7430, moments low: 7353; the masses barely: 7244).
    Scaling a link's three moments by one factor keeps its triangle inequalities (every
    corner is a valid arm). Returns the :class:`ArmParameters` of that one arm."""
    reg = nominal_arm.rigid.regressor_model
    bodies = body_parameters(nominal_arm.rigid.lumped_parameters())
    nb, n = len(bodies), nominal_arm.n
    w_m, w_i = (uncertainty.per(k, nb, "links") for k in ("mass", "inertia"))
    w_J, w_K = (uncertainty.per(k, n, "joints") for k in ("J", "K"))
    J0 = np.broadcast_to(np.asarray(nominal_arm.J, float), (n,))
    K0 = np.broadcast_to(np.asarray(nominal_arm.K, float), (n,))
    pis = [_lumped(b["m"] * (1.0 - wm), b["c"], b["l"] * (1.0 - wi), b["R"]) if b["m"] > 0.0
           else np.zeros(N_LUMPED) for b, wm, wi in zip(bodies, w_m, w_i)]
    K = {1: K0, 2: K0 * (1.0 + w_K[0]), 3: K0 * (1.0 + w_K)}[case]
    return ArmParameters(reg.theta(np.concatenate(pis))[None], (J0 * (1.0 - w_J))[None],
                         np.array(K, float)[None])


def factor_names(nominal_arm) -> list[str]:
    """Column names of :func:`sample_arms`'s factors: per link mass, COM, principal
    moments (``m_<link>``, ``cx_<link>``, ..., ``l1_<link>``, ...), then ``J_<i>``, ``K_<i>``."""
    names = []
    for body in nominal_arm.rigid.regressor_model.chain.body_names:
        names += [f"{q}_{body}" for q in ("m", "cx", "cy", "cz", "l1", "l2", "l3")]
    return names + [f"J_{i}" for i in range(nominal_arm.n)] + [f"K_{i}" for i in range(nominal_arm.n)]


def _mul(a, b):
    """Interval product [a] [b] (a, b: (lo, hi) arrays)."""
    p = np.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])
    return p.min(0), p.max(0)


def _sq(a):
    lo, hi = a
    inside = (lo <= 0.0) & (hi >= 0.0)
    return np.where(inside, 0.0, np.minimum(lo * lo, hi * hi)), np.maximum(lo * lo, hi * hi)


def _add(*xs):
    return sum(x[0] for x in xs), sum(x[1] for x in xs)


def _range(x, w):
    x = np.asarray(x, float)
    a, b = x * (1.0 - w), x * (1.0 + w)
    return np.minimum(a, b), np.maximum(a, b)


def lumped_interval(nominal_arm, uncertainty: Uncertainty):
    """(lo, hi) of every lumped entry over the arms ``uncertainty`` allows (module doc)."""
    bodies = body_parameters(nominal_arm.rigid.lumped_parameters())
    nb = len(bodies)
    w_m, w_c, w_i = (uncertainty.per(k, nb, "links") for k in ("mass", "com", "inertia"))
    lo, hi = [], []
    for b, wm, wc, wi in zip(bodies, w_m, w_c, w_i):
        if b["m"] == 0.0:
            lo.append(np.zeros(N_LUMPED))
            hi.append(np.zeros(N_LUMPED))
            continue
        m = _range(b["m"], wm)
        c = [_range(b["c"][j], wc) for j in range(3)]
        lam = [_range(b["l"][k], wi) for k in range(3)]
        R = b["R"]
        # I_c[i, j] = sum_k l_k R_ik R_jk (linear in l); then + m (|c|^2 d_ij - c_i c_j)
        Ic = {(i, j): _add(*[_mul(lam[k], (np.array(R[i, k] * R[j, k]),) * 2) for k in range(3)])
              for i in range(3) for j in range(3)}
        c2 = [_sq(c[j]) for j in range(3)]
        entries = [m] + [_mul(m, c[j]) for j in range(3)]
        for i in range(3):                                   # Ixx, Iyy, Izz
            others = _add(*[c2[j] for j in range(3) if j != i])
            entries.append(_add(Ic[(i, i)], _mul(m, others)))
        for i, j in ((0, 1), (0, 2), (1, 2)):                # Ixy, Ixz, Iyz
            cc = _mul(c[i], c[j])
            entries.append(_add(Ic[(i, j)], _mul(m, (-cc[1], -cc[0]))))
        lo.append(np.array([float(e[0]) for e in entries]))
        hi.append(np.array([float(e[1]) for e in entries]))
    return np.concatenate(lo), np.concatenate(hi)


def derive_box(nominal_arm, uncertainty: Uncertainty, case: int):
    """The controller's box containing every arm ``uncertainty`` allows, and how it was made.

    Returns (box, record): an :class:`~.model.NLinkBox` (Cases 1, 2) or a
    :class:`~.craig.Case3Box` (Case 3), and a JSON-ready description (method, bounds).
    """
    reg = nominal_arm.rigid.regressor_model
    lo, hi = lumped_interval(nominal_arm, uncertainty)
    pi0 = nominal_arm.rigid.lumped_parameters()
    P = np.stack([reg.theta(np.eye(len(pi0))[j]) for j in range(len(pi0))], 1)  # theta = P pi
    mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
    theta0 = reg.theta(pi0)
    t_mid, t_rad = P @ mid, np.abs(P) @ rad
    theta_lo = np.minimum(t_mid - t_rad, theta0)
    theta_hi = np.maximum(t_mid + t_rad, theta0)
    n = nominal_arm.n
    J0 = np.broadcast_to(np.asarray(nominal_arm.J, float), (n,))
    K0 = np.broadcast_to(np.asarray(nominal_arm.K, float), (n,))
    w_J, w_K = (uncertainty.per(k, n, "joints") for k in ("J", "K"))
    rigid = NLinkBox(theta0, theta_lo, theta_hi, J0, J0 * (1 - w_J), J0 * (1 + w_J),
                     float(K0[0]), float(K0[0] * (1 - w_K[0])), float(K0[0] * (1 + w_K[0])))
    if case == 3:
        box = Case3Box(rigid, K0, K0 * (1 - w_K), K0 * (1 + w_K))
    elif case == 2:
        if not np.all(K0 == K0[0]) or not np.all(w_K == w_K[0]):
            raise ConfigError("Case 2 needs K = k I and one K uncertainty for every joint")
        box = rigid
    else:
        box = dataclasses.replace(rigid, k_lower=rigid.k0, k_upper=rigid.k0)
    record = {
        "method": "interval arithmetic over the per-link ranges of mass, COM and principal "
                  "moments (conservative: contains every sampled arm), then theta_r = P pi",
        "uncertainty": uncertainty.to_dict(),
        "theta0": theta0.tolist(), "theta_lower": theta_lo.tolist(), "theta_upper": theta_hi.tolist(),
        "theta_relative_half_width": [None if t0 == 0.0 else float(0.5 * (b - a) / abs(t0))
                                      for a, b, t0 in zip(theta_lo, theta_hi, theta0)],
        "J_lower": (J0 * (1 - w_J)).tolist(), "J_upper": (J0 * (1 + w_J)).tolist(),
        "K_lower": (K0 * (1 - (w_K if case != 1 else 0))).tolist(),
        "K_upper": (K0 * (1 + (w_K if case != 1 else 0))).tolist(),
    }
    return box, record


# --- the true arm of a run, and the corner worst for the bound F (``--true-arm vertex``) ------

#: The named true arms of ``simulate --true-arm`` (:func:`choose_true_arm`); else a URDF/SDF file.
TRUE_ARM_CHOICES = ("nominal", "random", "vertex")
#: Corners up to which :func:`worst_corner` scores every corner (2^12: 12 active factors).
MAX_ENUMERATED = 4096
#: Random valid corners against which :func:`worst_corner` checks its local search.
VERIFY_CORNERS = 256
#: Random states (and as many reference states) at which :func:`worst_corner` scores corners.
SCORE_STATES = 64
#: Starting corners of :func:`worst_corner`'s local search.
SEARCH_STARTS = 8


def nominal_factors(nominal_arm) -> np.ndarray:
    """The nominal arm's physical values (q,), named and ordered by :func:`factor_names`."""
    n = nominal_arm.n
    row = []
    for b in body_parameters(nominal_arm.rigid.lumped_parameters()):
        row += [b["m"], *b["c"], *b["l"]]
    return np.array(row + list(np.broadcast_to(np.asarray(nominal_arm.J, float), (n,)))
                    + list(np.broadcast_to(np.asarray(nominal_arm.K, float), (n,))))


def choose_true_arm(nominal_arm, uncertainty: Uncertainty, case: int, choice: str = "nominal",
                    seed: int = 0, states=None, index: int = 0):
    """(true arm, record) of ``simulate --true-arm nominal|random|vertex`` (the Python twin).

    ``nominal``: ``nominal_arm`` itself; ``random``: :func:`sample_arms` with the seed of
    sample ``index`` of a study with seed ``seed`` (:func:`~flexjoint_drake._math.sample_seed`:
    that study row's arm); ``vertex``: :func:`worst_corner` at ``states`` (None: its
    random states). The arm is a FlexibleArm (nominal) or the :class:`ArmParameters` of one
    arm, for :class:`~.config.NLinkConfig`'s ``true_arm``. The record (JSON-ready):
    ``choice``, ``seed`` (random only, else None), ``factors`` (the true arm's physical
    values by :func:`factor_names`), and per choice ``redraws`` (random) or ``worst_corner``
    (vertex: its record).
    """
    from .._math import sample_seed
    names = factor_names(nominal_arm)
    record = {"choice": choice, "seed": int(seed) if choice == "random" else None}
    if choice == "random":
        record["sample_index"] = int(index)
    if choice == "nominal":
        arm, factors = nominal_arm, nominal_factors(nominal_arm)
    elif choice == "random":
        arm, f, redraws = sample_arms(nominal_arm, uncertainty, case, [sample_seed(seed, index)])
        factors, record["redraws"] = f[0], int(redraws[0])
    elif choice == "vertex":
        arm, factors, record["worst_corner"] = worst_corner(nominal_arm, uncertainty, case, states)
    else:
        raise ConfigError(f"the true arm is one of {list(TRUE_ARM_CHOICES)} (or, on the command "
                          f"line, a URDF/SDF file), got {choice!r}")
    record["factors"] = {k: float(v) for k, v in zip(names, factors)}
    return arm, record


def jerk_states(nominal_arm, trajectories=None, t_final: float | None = None,
                samples: int = SCORE_STATES, seed: int = 0) -> np.ndarray:
    """(q, q', q'', z') (4, S, n): the states at which :func:`worst_corner` scores corners.

    ``samples`` random states (from ``default_rng([seed, 2])``): q uniform in [-pi, pi]^n
    (the configurations the certified bound's build check samples), q', q'', z' standard
    normal. With ``trajectories`` (one TrajectoryConfig per joint) and ``t_final``,
    ``samples`` more on the reference, t evenly spaced on [0, t_final]: q, q', q'' = qd,
    qd', qd'' and the z' = K0^-1 (D0 qd''' + b0) at which the nominal arm's jerk is the
    reference's (rest states, z' = 0, have B = 0 and are left out by the score).
    """
    from ..trajectories import trajectory_derivatives
    from .model import jerk_bias_regressor, mass_and_bias_regressors
    n = nominal_arm.n
    rng = np.random.default_rng([int(seed), 2])
    q = rng.uniform(-np.pi, np.pi, (samples, n))
    qd1, qd2, zd1 = rng.standard_normal((3, samples, n))
    states = [np.stack([q, qd1, qd2, zd1])]
    if trajectories is not None:
        if len(trajectories) != n:
            raise ConfigError(f"jerk_states: {len(trajectories)} trajectories for {n} joints")
        if t_final is None or not t_final > 0.0:
            raise ConfigError(f"jerk_states: t_final must be > 0 with trajectories, got {t_final}")
        reg = nominal_arm.rigid.regressor_model
        theta0 = reg.theta(nominal_arm.rigid.lumped_parameters())
        K0 = np.broadcast_to(np.asarray(nominal_arm.K, float), (n,))
        ref = []
        for t in np.linspace(0.0, t_final, samples):
            d = np.array([trajectory_derivatives(c, float(t))[:4] for c in trajectories]).T
            T = mass_and_bias_regressors(reg, d[0], d[1])[0]
            b0 = jerk_bias_regressor(reg, d[0], d[1], d[2]) @ theta0
            ref.append([d[0], d[1], d[2], ((T @ theta0) @ d[3] + b0) / K0])
        states.append(np.transpose(np.array(ref), (1, 0, 2)))
    return np.concatenate(states, 1)


def _triangles(lam) -> np.ndarray:
    """:func:`_triangle` of principal moments lam (..., 3), vectorised."""
    a, b, c = np.moveaxis(np.asarray(lam, float), -1, 0)
    return (a > 0) & (b > 0) & (c > 0) & (a + b >= c) & (a + c >= b) & (b + c >= a)


def _lumped_rows(m, c, lam, R) -> np.ndarray:
    """:func:`_lumped` of M bodies of one link (m (M,), c (M, 3), lam (M, 3)): (M, 10)."""
    Io = np.einsum("ik,mk,jk->mij", R, lam, R) + m[:, None, None] * (
        np.einsum("mk,mk->m", c, c)[:, None, None] * np.eye(3) - c[:, :, None] * c[:, None, :])
    return np.concatenate([m[:, None], m[:, None] * c, Io[:, [0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]], 1)


class _CornerSpace:
    """The corners of :func:`worst_corner` and their score at fixed states.

    A corner is u in {-1, +1} per *group* of factor columns (:func:`factor_names` order:
    factor = nominal (1 + width u)); a group is one column, except Case 2's K (one group
    for every joint: K = k I). Columns with a nominal value of 0 (a COM coordinate on the
    joint axis) or no width form no group. A group is *active* when it changes theta_r or
    K (the jerk), else *inert* (J_i; moments and COM coordinates the base parameters do not
    see). :meth:`corners` completes active coordinates with the inert ones.
    """

    def __init__(self, nominal_arm, uncertainty, case, box, states):
        from . import certified
        from .model import jerk_bias_regressor, mass_and_bias_regressors
        reg = nominal_arm.rigid.regressor_model
        n = nominal_arm.n
        self.bodies = body_parameters(nominal_arm.rigid.lumped_parameters())
        self.nb = nb = len(self.bodies)
        self.n = n
        w = [uncertainty.per(k, nb, "links") for k in ("mass", "com", "inertia")]
        w_J, w_K = (uncertainty.per(k, n, "joints") for k in ("J", "K"))
        w_K = {1: np.zeros(n), 2: np.full(n, w_K[0]), 3: w_K}[case]
        width = []
        for b, wm, wc, wi in zip(self.bodies, *w):
            width += [0.0 if b["m"] == 0.0 else x for x in (wm, wc, wc, wc, wi, wi, wi)]
        self.x0 = nominal_factors(nominal_arm)
        self.width = np.array(width + list(w_J) + list(w_K))
        moving = (self.x0 != 0.0) & (self.width > 0.0)
        k_cols = 7 * nb + n + np.arange(n)
        groups = [[c] for c in np.flatnonzero(moving[:7 * nb + n])]
        if case == 2 and moving[k_cols].any():
            groups.append(list(k_cols))
        elif case == 3:
            groups += [[c] for c in k_cols if moving[c]]
        self.groups = groups
        self.P = np.stack([reg.theta(e) for e in np.eye(N_LUMPED * nb)], 1)   # theta = P pi
        self.theta0 = self.P @ nominal_arm.rigid.lumped_parameters()
        self.K0 = self.x0[7 * nb + n:]
        G = len(groups)
        theta, _, K, _ = self.arms(np.vstack([np.zeros(G), np.eye(G)]))
        dth = np.abs(theta[1:] - theta[0]).max(1)
        self.active = np.flatnonzero((dth > 1e-12 * np.abs(self.theta0).max())
                                     | (np.abs(K[1:] - K[0]).max(1) > 0.0))
        self.inert = np.setdiff1d(np.arange(G), self.active)
        # per link: its inert moment groups and its moment columns (made valid by corners())
        self.inert_moments = []
        for i in range(nb):
            cols = range(7 * i + 4, 7 * i + 7)
            g = [k for k in self.inert if groups[k][0] in cols]
            if g:
                self.inert_moments.append((g, list(cols)))
        # the states' regressors, the nominal jerk j0 and the certified jerk bound B of the box
        q, qd1, qd2, self.zdot = states
        self.T = np.array([mass_and_bias_regressors(reg, a, b)[0] for a, b in zip(q, qd1)])
        self.Yb = np.array([jerk_bias_regressor(reg, a, b, c) for a, b, c in zip(q, qd1, qd2)])
        rigid = box.rigid if case == 3 else box
        # the half-widths the reference laws use (nlink/systems.py, nlink/case3.py)
        dtheta = np.maximum(rigid.theta_upper - self.theta0, self.theta0 - rigid.theta_lower)
        if case == 3:
            dK = np.maximum(box.K_upper - self.K0, self.K0 - box.K_lower)
            B = [certified.jerk_deviation_certified(T, Yb, self.K0 * z, self.theta0, dtheta,
                                                    dKzdot=np.abs(z) * dK)
                 for T, Yb, z in zip(self.T, self.Yb, self.zdot)]
        else:
            dk = max(rigid.k_upper - rigid.k0, rigid.k0 - rigid.k_lower) / rigid.k0
            B = [certified.jerk_deviation_certified(T, Yb, self.K0 * z, self.theta0, dtheta, dk)
                 for T, Yb, z in zip(self.T, self.Yb, self.zdot)]
        B = np.array(B)
        finite = np.isfinite(B)
        self.uncertified = int(np.sum(~np.all(finite, 1)))
        self.ok = finite & (B > 1e-12 * np.max(B, initial=0.0, where=finite))
        if not finite.any():
            raise ConfigError("worst corner: the box cannot be certified at any scoring state "
                              "(rho(E_bar) >= 1): narrow the uncertainty")
        self.B = np.where(self.ok, B, 1.0)
        self.j0 = self.jerks(self.theta0[None], self.K0[None])[0]

    def rows(self, U):
        """Factor rows (m, q) of group coordinates U (m, groups) (u = 0: the nominal)."""
        u = np.zeros((len(U), len(self.x0)))
        for g, cols in enumerate(self.groups):
            u[:, cols] = U[:, g:g + 1]
        return self.x0 * (1.0 + self.width * u)

    def arms(self, U):
        """(theta_r (m, p), J (m, n), K (m, n), valid (m,)) of group coordinates U (m, groups);
        valid: every link's principal moments meet the triangle inequalities."""
        X = self.rows(np.atleast_2d(U))
        nb, n = self.nb, self.n
        pis, valid = [], np.ones(len(X), bool)
        for i, b in enumerate(self.bodies):
            x = X[:, 7 * i:7 * i + 7]
            if b["m"] == 0.0:
                pis.append(np.zeros((len(X), N_LUMPED)))
                continue
            valid &= _triangles(x[:, 4:7])
            pis.append(_lumped_rows(x[:, 0], x[:, 1:4], x[:, 4:7], b["R"]))
        return np.concatenate(pis, 1) @ self.P.T, X[:, 7 * nb:7 * nb + n], X[:, 7 * nb + n:], valid

    def corners(self, Ua):
        """Corners (m, groups) of active coordinates Ua (m, active): the inert groups at their
        high end, each link's inert moments at the first combination (high first) meeting the
        triangle inequalities with its active ones (all high when none does)."""
        Ua = np.atleast_2d(Ua)
        U = np.ones((len(Ua), len(self.groups)))
        U[:, self.active] = Ua
        import itertools
        for g, cols in self.inert_moments:
            done = _triangles(self.rows(U)[:, cols])
            for combo in itertools.product((1.0, -1.0), repeat=len(g)):
                if done.all():
                    break
                trial = U.copy()
                trial[:, g] = combo
                ok = ~done & _triangles(self.rows(trial)[:, cols])
                U[ok] = trial[ok]
                done |= ok
        return U

    def jerks(self, theta, K):
        """j (m, S, n) = D^-1 (K z' - b) of arms (theta (m, p), K (m, n)) at the states
        (model.nominal_jerk with a states axis)."""
        from .model import nominal_jerk
        return nominal_jerk(self.T, self.Yb, theta[:, None, :], 1.0, K[:, None, :] * self.zdot[None])

    def ratios(self, theta, K):
        """|j - j0| / B (m, S, n) of arms; 0 at the states and joints left out."""
        return np.where(self.ok, np.abs(self.jerks(theta, K) - self.j0) / self.B, 0.0)

    def score(self, Ua):
        """r (m,) of the corners of active coordinates Ua (m, active); -inf where invalid."""
        theta, _, K, valid = self.arms(self.corners(Ua))
        return np.where(valid, self.ratios(theta, K).max((1, 2)), -np.inf)


def worst_corner(nominal_arm, uncertainty: Uncertainty, case: int, states=None,
                 verify: int = VERIFY_CORNERS, seed: int = 0):
    """The corner of the physical ranges worst for the bound F: (ArmParameters of one arm,
    its physical values (q,) by :func:`factor_names`, record).

    A corner puts every per-link factor of :func:`sample_arms` (mass, each COM coordinate,
    each principal moment), every J_i and the K factor(s) of ``case`` (Case 1: none; Case 2:
    one, K = k I; Case 3: one per joint) at the low or the high end of its range. *Worst*
    is measured on the jerk deviation the switching bound must cover (F = |Psi| B,
    :mod:`.certified`): the corner maximises

        r = max over states s and joints i of |j_i(s) - j0_i(s)| / B_i(s),

    j = D^-1 (K z' - b) the corner arm's link jerk, j0 the nominal's, B the certified jerk
    bound (I - E_bar)^-1 L of the box :func:`derive_box` gives (with the half-widths the
    reference laws use), at the fixed ``states`` (:func:`jerk_states`; None: its random
    states). r is the largest fraction of F's jerk bound the arm uses: r <= 1 for every arm
    in the box. States and joints where B is 0 or not finite are left out (counted in the
    record as ``uncertified_states`` when not finite).

    Groups that change neither theta_r nor K (J_i: it does not enter the jerk; moments or
    COM coordinates the base parameters do not see) do not change r and are put at their
    high end (J_i high: the plant feels the least J0/J of the control), inert moments at
    the first combination, high first, that makes the link a body (below).

    Physical validity: a corner whose principal moments break a triangle inequality
    (l_a + l_b >= l_c) is no body and is excluded (score -inf). All-high moments (or
    all-low) scale the nominal ones, so a valid corner exists.

    Search: with 2^a <= :data:`MAX_ENUMERATED` (a active factors; 2-link arm: a <= 8) every
    corner is scored. Otherwise (chain7, a ~ 50) a local search: the first-order gradient
    d((j_i - j0_i) / B_i)/du at the nominal (central differences) gives, for each of the
    :data:`SEARCH_STARTS` (state, joint) pairs with the largest first-order ratio sum |grad|,
    the corner sign(grad), which is climbed by single-factor flips (the flip raising r most,
    while one raises it); then ``verify`` random corners (``default_rng([seed, 3])``) are
    scored, and if one beats the search it is climbed the same way and taken. The record
    says which (``search``, ``best_random_ratio``).

    With no active factor (only J uncertain, say) every corner is as bad for F (r = 0 for
    all) and the corner is the inert one (J high). Raises ConfigError when no scored corner
    is a body.
    """
    box, _ = derive_box(nominal_arm, uncertainty, case)
    states = jerk_states(nominal_arm) if states is None else np.asarray(states, float)
    space = _CornerSpace(nominal_arm, uncertainty, case, box, states)
    a = len(space.active)
    names = factor_names(nominal_arm)
    record = {"definition": "max over states and joints of |j - j0| / B (j: the corner arm's "
                            "link jerk, j0 the nominal's, B the certified jerk bound of the "
                            "derived box)",
              "states": int(states.shape[1]), "uncertified_states": space.uncertified,
              "active_factors": [names[space.groups[g][0]] if len(space.groups[g]) == 1 else
                                 "K (one factor)" for g in space.active]}
    if 2 ** a <= MAX_ENUMERATED:
        import itertools
        Ua = np.array(list(itertools.product((-1.0, 1.0), repeat=a)))
        scores = space.score(Ua)
        best, evaluated = Ua[int(np.argmax(scores))], len(Ua)
        record["search"] = "all corners"
    else:
        best, evaluated = _local_search(space)
        record["search"] = "local (first-order starts, single flips)"
        R = np.random.default_rng([int(seed), 3]).choice([-1.0, 1.0], (verify, a))
        scores = space.score(R)
        evaluated += verify
        record["random_corners"] = int(verify)
        record["best_random_ratio"] = float(scores.max())
        if best is None or scores.max() > space.score(best)[0]:
            best, more = _climb(space, R[int(np.argmax(scores))])
            evaluated += more
            record["search"] += "; a random corner beat it and was climbed instead"
    U = space.corners(best)
    theta, J, K, valid = space.arms(U)
    if not valid[0]:
        raise ConfigError(f"uncertainty {uncertainty.to_text()}: every corner scored breaks a "
                          f"link's triangle inequality; narrow inertia")
    r = space.ratios(theta, K)[0]
    record.update(ratio=float(r.max()), joint=int(np.argmax(r.max(0))),
                  corners_evaluated=int(evaluated))
    return ArmParameters(theta, J, K), space.rows(U)[0], record


def _climb(space, ua):
    """Single-factor flips of ua, the best one while it raises the score: (corner, corners scored)."""
    ua, best, evaluated = np.array(ua, float), space.score(ua)[0], 1
    for _ in range(4 * len(ua)):
        trial = np.repeat(ua[None], len(ua), 0)
        trial[np.arange(len(ua)), np.arange(len(ua))] *= -1.0
        s = space.score(trial)
        evaluated += len(ua)
        if not s.max() > best:
            break
        ua, best = trial[int(np.argmax(s))], s.max()
    return ua, evaluated


def _local_search(space, h=1e-4):
    """:func:`worst_corner`'s local search: (best corner or None if none is valid, corners scored)."""
    a = len(space.active)
    Ua = np.concatenate([h * np.eye(a), -h * np.eye(a)])
    theta, _, K, _ = space.arms(space.corners(Ua))
    dj = space.jerks(theta, K) / space.B                          # (2a, S, n)
    g = np.moveaxis((dj[:a] - dj[a:]) / (2 * h), 0, -1)           # (S, n, a)
    first_order = np.where(space.ok, np.abs(g).sum(-1), 0.0)
    picks = np.argsort(first_order, axis=None)[::-1][:SEARCH_STARTS]
    starts = np.unique([np.where(g[np.unravel_index(f, first_order.shape)] >= 0.0, 1.0, -1.0)
                        for f in picks], axis=0)
    best, best_score, evaluated = None, -np.inf, 2 * a
    for ua in starts:
        ua, more = _climb(space, ua)
        evaluated += more
        score = space.score(ua)[0]
        if score > best_score:
            best, best_score = ua, score
    return best, evaluated
