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

__all__ = ["Uncertainty", "QUANTITIES", "sample_arms", "derive_box", "body_parameters"]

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
