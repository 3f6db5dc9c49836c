"""Geometry of a serial revolute chain and its Newton-Euler regressor, in numpy.

The dynamics of a rigid body are linear in its ten *lumped* inertial
parameters about the body origin Bo, expressed in the body frame B (Drake's
``SpatialInertia`` about Bo):

    pi_B = [m, m cx, m cy, m cz, Ixx, Iyy, Izz, Ixy, Ixz, Iyz]

(c = p_BoBcm, I = rotational inertia about Bo, matrix entries). The body
wrench about Bo, in B, is

    n = I alpha + omega x (I omega) + h x a_o,   f = m a_o + alpha x h + omega x (omega x h)

(h = m c, a_o the acceleration of Bo minus gravity). It is linear in the
fifteen motion *features* x = [alpha, a_o, vec(omega omega^T)], so the wrench
is ``T @ x`` with a constant tensor T (6 x 10 x 15), and the joint torques are

    tau = sum_j J_j(q)^T T x_j pi_j          (J_j: body Jacobian of body j, in B_j)

which makes the lumped regressor W (tau = W pi) one contraction. Spong's
Christoffel form of C(q, q') v comes out exactly by polarisation: the
velocity-quadratic part evaluated at q' + v and q' - v, differenced and
divided by four (see ``_spong_features``).

All functions take an ``ops`` back end (:mod:`.jet`): plain numpy on float
or AutoDiffXd arrays, or Taylor jets for exact time/direction derivatives.
Inputs have any leading batch shape and n joints in the last axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from .base import ModelError
from .jet import PLAIN

#: Names of the ten lumped parameters of one body, in the order of pi_B.
LUMPED_NAMES = ("m", "mcx", "mcy", "mcz", "Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz")
N_LUMPED = len(LUMPED_NAMES)
_N_FEATURES = 15

# Cyclic index permutations for the cross product a x b = a[P1] b[P2] - a[P2] b[P1].
_P1 = np.array([1, 2, 0])
_P2 = np.array([2, 0, 1])
# [a]x = (a @ _SKEW_BASIS).reshape(3, 3): _SKEW_BASIS[j, 3 i + k] = eps_ijk.
_SKEW_BASIS = np.zeros((3, 9))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _SKEW_BASIS[_j, 3 * _i + _k], _SKEW_BASIS[_k, 3 * _i + _j] = 1.0, -1.0


def cross(a, b, ops=PLAIN):
    """a x b over the last axis (works on float, AutoDiffXd and jet arrays).

    Small arrays (one sample): [a]x b with [a]x = a @ E, fewer numpy calls;
    batches: the component formula, which avoids numpy's slow stacks of tiny
    matrix products.
    """
    if a.size <= 256 and a.dtype != object:
        Sa = (a @ _SKEW_BASIS).reshape(a.shape + (3,))
        return ops.matmul(Sa, b[..., None])[..., 0]
    return ops.mul(a[..., _P1], b[..., _P2]) - ops.mul(a[..., _P2], b[..., _P1])


def cumsum_joints(x):
    """Inclusive cumulative sum over the joint axis (-2).

    On batches a loop of n slice additions: numpy's cumsum over a short
    strided axis is several times slower there (it wins on small arrays).
    """
    if x.size <= 2048:
        return np.cumsum(x, axis=-2)
    parts = [x[..., 0, :]]
    for i in range(1, x.shape[-2]):
        parts.append(parts[-1] + x[..., i, :])
    return np.stack(parts, axis=-2)


def skew(u) -> np.ndarray:
    """The matrix [u]x with [u]x b = u x b (u: (..., 3) floats)."""
    u = np.asarray(u, dtype=float)
    return (u @ _SKEW_BASIS).reshape(u.shape + (3,))


def lumped_parameters(mass, com, inertia_about_origin) -> np.ndarray:
    """pi_B of one body from its mass [kg], COM p_BoBcm [m] and 3x3 inertia about Bo [kg m^2]."""
    I = np.asarray(inertia_about_origin, dtype=float)
    return np.concatenate([[mass], mass * np.asarray(com, dtype=float),
                           [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]])


def _body_wrench(pi, x):
    # [n; f] about Bo in B for one body's lumped parameters pi and features x (floats).
    m, h = pi[0], pi[1:4]
    I = np.array([[pi[4], pi[7], pi[8]], [pi[7], pi[5], pi[9]], [pi[8], pi[9], pi[6]]])
    alpha, a, W = x[0:3], x[3:6], x[6:15].reshape(3, 3)
    eps = np.zeros((3, 3, 3))
    eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
    eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
    n = I @ alpha + np.einsum("abc,cd,bd->a", eps, I, W) + np.cross(h, a)
    f = m * a + np.cross(alpha, h) + (W - np.trace(W) * np.eye(3)) @ h
    return np.concatenate([n, f])


def _wrench_tensor() -> np.ndarray:
    # The wrench is bilinear in (pi, x): its tensor from the basis vectors.
    T = np.zeros((6, N_LUMPED, _N_FEATURES))
    for p in range(N_LUMPED):
        for f in range(_N_FEATURES):
            T[:, p, f] = _body_wrench(np.eye(N_LUMPED)[p], np.eye(_N_FEATURES)[f])
    return T


#: Wrench map: [n; f]_s = T[s, p, k] pi_p x_k.
WRENCH_TENSOR = _wrench_tensor()
# The same as a matrix: (x @ _WRENCH_MATRIX).reshape(6, 10) = T . x.
_WRENCH_MATRIX = WRENCH_TENSOR.transpose(2, 0, 1).reshape(_N_FEATURES, 6 * N_LUMPED)


def _frozen(x, shape, name) -> np.ndarray:
    a = np.array(x, dtype=float)
    if a.shape != shape:
        raise ModelError(f"SerialChain.{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"SerialChain.{name} must be finite")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SerialChain:
    """Geometry and inertial parameters of a serial chain of revolute joints.

    Frames follow Drake's joints: joint i rotates its child frame M_i about
    the unit axis ``axes[i]`` (the same in M_i and in the joint's parent frame
    F_i, which it coincides with at q_i = 0). F_i is fixed in the frame M_(i-1)
    of the previous joint (M_0: the world).

    Parameters
    ----------
    joint_names : tuple of str
        n joint names, base to tip.
    body_names : tuple of str
        Names of the nb moving bodies that carry parameters.
    parent_R, parent_p : arrays (n, 3, 3), (n, 3)
        Pose of F_i in M_(i-1): rotation R_{M(i-1) F(i)} and position [m].
    axes : array (n, 3)
        Unit joint axes in F_i (= M_i).
    body_joint : array (nb,) of int
        The joint whose frame M each body is fixed to.
    body_R, body_p : arrays (nb, 3, 3), (nb, 3)
        Pose of each body frame B in the M frame of its joint [m].
    gravity : array (3,)
        Gravity vector in the world frame [m/s^2].
    lumped : array (10 nb,)
        The bodies' lumped parameters pi (see :data:`LUMPED_NAMES`).
    """

    joint_names: tuple
    body_names: tuple
    parent_R: np.ndarray
    parent_p: np.ndarray
    axes: np.ndarray
    body_joint: np.ndarray
    body_R: np.ndarray
    body_p: np.ndarray
    gravity: np.ndarray
    lumped: np.ndarray

    def __post_init__(self):
        n, nb = len(self.joint_names), len(self.body_names)
        if n < 1:
            raise ModelError("SerialChain needs at least one joint")

        def set_(name, value):
            object.__setattr__(self, name, value)

        set_("joint_names", tuple(self.joint_names))
        set_("body_names", tuple(self.body_names))
        set_("parent_R", _frozen(self.parent_R, (n, 3, 3), "parent_R"))
        set_("parent_p", _frozen(self.parent_p, (n, 3), "parent_p"))
        axes = _frozen(self.axes, (n, 3), "axes")
        if not np.allclose(np.linalg.norm(axes, axis=1), 1.0, rtol=0, atol=1e-12):
            raise ModelError("SerialChain.axes must be unit vectors")
        set_("axes", axes)
        bj = np.array(self.body_joint, dtype=int)
        if bj.shape != (nb,) or np.any(bj < 0) or np.any(bj >= n):
            raise ModelError(f"SerialChain.body_joint must be {nb} joint indices in [0, {n})")
        bj.setflags(write=False)
        set_("body_joint", bj)
        set_("body_R", _frozen(self.body_R, (nb, 3, 3), "body_R"))
        set_("body_p", _frozen(self.body_p, (nb, 3), "body_p"))
        set_("gravity", _frozen(self.gravity, (3,), "gravity"))
        set_("lumped", _frozen(self.lumped, (N_LUMPED * nb,), "lumped"))
        K = skew(axes)
        K2 = K @ K
        set_("_K", K)
        set_("_K2", K2)
        set_("_I_K2", np.eye(3) + K2)
        # mask[j, i] = 1 where joint i moves body j (serial chain: i <= body_joint[j]).
        set_("_mask", (np.arange(n)[None, :] <= bj[:, None]).astype(float))

    @property
    def n(self) -> int:
        return len(self.joint_names)

    @property
    def n_bodies(self) -> int:
        return len(self.body_names)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """``body.name`` for every entry of the lumped vector."""
        return tuple(f"{b}.{p}" for b in self.body_names for p in LUMPED_NAMES)


def forward_kinematics(chain: SerialChain, q, ops=PLAIN) -> SimpleNamespace:
    """World poses of the joint frames and bodies, joint axes and origins.

    Returns a namespace with R_WM (..., n, 3, 3), o (..., n, 3) (joint
    origins), U (..., n, 3) (joint axes), R_WB (..., nb, 3, 3), p_WB (..., nb, 3).
    """
    s, c = ops.sin(q)[..., None, None], ops.cos(q)[..., None, None]
    # Rodrigues: Rot(u, q) = I + sin q [u]x + (1 - cos q) [u]x^2; then R_{M(i-1) M(i)}.
    rot = ops.add_const(s * chain._K - c * chain._K2, chain._I_K2)
    step = chain.parent_R @ rot
    Rs = [step[..., 0, :, :]]
    for i in range(1, chain.n):
        Rs.append(ops.matmul(Rs[-1], step[..., i, :, :]))
    R_WM = np.stack(Rs, axis=-3)
    # o_i = o_(i-1) + R_WM(i-1) p_{M(i-1) F(i)}, o_0 = p_{W F(1)}.
    d = (R_WM[..., :-1, :, :] @ chain.parent_p[1:, :, None])[..., 0]
    o = cumsum_joints(np.concatenate([0.0 * R_WM[..., :1, :, 0], d], axis=-2))
    o = ops.add_const(o, chain.parent_p[0])
    U = (R_WM @ chain.axes[:, :, None])[..., 0]
    R_WMb = R_WM[..., chain.body_joint, :, :]
    R_WB = R_WMb @ chain.body_R
    p_WB = o[..., chain.body_joint, :] + (R_WMb @ chain.body_p[:, :, None])[..., 0]
    return SimpleNamespace(R_WM=R_WM, o=o, U=U, R_WB=R_WB, p_WB=p_WB)


def body_features(chain: SerialChain, kin, w, wd, gravity_on, ops=PLAIN):
    """Motion features x = [alpha, a_o - g, vec(omega omega^T)] of every body, in B.

    ``w`` and ``wd`` (..., c, n) are joint rates and accelerations for c cases
    at once; ``gravity_on`` (c,) is the weight of gravity in each case.
    Returns (..., c, nb, 15).
    """
    U = kin.U[..., None, :, :]
    uw = ops.mul(U, w[..., None])
    omega = cumsum_joints(uw)                            # angular velocity of body i
    alpha = cumsum_joints(ops.mul(U, wd[..., None]) + cross(omega - uw, uw, ops))
    # Acceleration of each joint origin o_i: fixed in the previous body.
    d = (kin.o[..., 1:, :] - kin.o[..., :-1, :])[..., None, :, :]
    om = omega[..., :-1, :]
    # alpha x d and omega x d in one call (stacked on axis -3: the leading axes
    # belong to the batch, and to the coefficients of a jet).
    both = cross(np.stack([alpha[..., :-1, :], om], axis=-3), d[..., None, :, :], ops)
    inc = both[..., 0, :, :] + cross(om, both[..., 1, :, :], ops)
    a_o = cumsum_joints(np.concatenate([0.0 * omega[..., :1, :], inc], axis=-2))
    a_o = ops.add_const(a_o, -np.asarray(gravity_on, float)[:, None, None] * chain.gravity)
    j = chain.body_joint
    r = (kin.p_WB - kin.o[..., j, :])[..., None, :, :]
    om_b, al_b = omega[..., j, :], alpha[..., j, :]
    both = cross(np.stack([al_b, om_b], axis=-3), r[..., None, :, :], ops)
    acc_b = a_o[..., j, :] + both[..., 0, :, :] + cross(om_b, both[..., 1, :, :], ops)
    # Express omega, alpha, a in the body frames with one product: rows x^T R_WB = (R_WB^T x)^T.
    world = np.stack([om_b, al_b, acc_b], axis=-2)      # (..., c, nb, 3, 3)
    body = ops.matmul(world, kin.R_WB[..., None, :, :, :])
    om_B = body[..., 0, :]
    W = ops.mul(om_B[..., :, None], om_B[..., None, :])
    return np.concatenate([body[..., 1, :], body[..., 2, :], W.reshape(W.shape[:-2] + (9,))],
                          axis=-1)


def body_jacobians(chain: SerialChain, kin, ops=PLAIN):
    """Body Jacobians [angular; linear velocity of Bo] per joint, in B: (..., nb, n, 6)."""
    U = kin.U[..., None, :, :]
    lin = cross(U, kin.p_WB[..., :, None, :] - kin.o[..., None, :, :], ops)
    G = np.stack([np.broadcast_to(U, lin.shape), lin], axis=-2)   # (..., nb, n, 2, 3)
    G = G.reshape(G.shape[:-3] + (2 * chain.n, 3))
    JB = ops.matmul(G, kin.R_WB)                                  # rows (R_WB^T g)^T
    return JB.reshape(JB.shape[:-2] + (chain.n, 6)) * chain._mask[:, :, None]


def _spong_features(chain, kin, qdot, v, a, ops):
    # The features are L(wd) + Q(w) + gravity: linear in (wd, gravity), quadratic in w.
    # Two cases, (w, wd, gravity) = (q' + v, 2a, 2) and (q' - v, -2a, -2), give
    # (x_1 - x_2) / 4 = L(a) + [Q(q' + v) - Q(q' - v)] / 4 + gravity: the
    # polarisation that makes C(q, q') v Spong's Christoffel form.
    w = np.stack([qdot + v, qdot - v], axis=-2)
    wd = np.stack([2.0 * a, -2.0 * a], axis=-2)
    X = body_features(chain, kin, w, wd, (2.0, -2.0), ops)
    return 0.25 * (X[..., 0, :, :] - X[..., 1, :, :])


class _Terms:
    """Body Jacobians and wrench regressors at one batch of points (shared by the products)."""

    def __init__(self, chain, q, qdot, v, a, ops):
        kin = forward_kinematics(chain, q, ops)
        self.ops = ops
        self.JB = body_jacobians(chain, kin, ops)                          # (..., nb, n, 6)
        X = _spong_features(chain, kin, qdot, v, a, ops)                    # (..., nb, 15)
        TX = X @ _WRENCH_MATRIX                                            # (..., nb, 60)
        self.TX = TX.reshape(TX.shape[:-1] + (6, N_LUMPED))                # (..., nb, 6, 10)

    def regressor(self):
        Y = np.swapaxes(self.ops.matmul(self.JB, self.TX), -3, -2)        # (..., n, nb, 10)
        return Y.reshape(Y.shape[:-2] + (-1,))

    def times(self, pi):
        # pi: (..., 10 nb), its batch axes broadcast against the points'.
        wrench = self.TX @ pi.reshape(pi.shape[:-1] + (-1, N_LUMPED, 1))   # (..., nb, 6, 1)
        return self.ops.matmul(self.JB, wrench)[..., 0].sum(axis=-2)

    def times_jet(self, pi):
        # pi: a jet of lumped vectors (its leading axis the coefficients, as the points'):
        # the jet of W(t) pi(t), e.g. (W pi)'' = W'' pi + 2 W' pi' + W pi''.
        wrench = self.ops.matmul(self.TX, pi.reshape(pi.shape[:-1] + (-1, N_LUMPED, 1)))
        return self.ops.matmul(self.JB, wrench)[..., 0].sum(axis=-2)

    def transpose_times(self, r):
        Jr = self.ops.matmul(np.swapaxes(self.JB, -1, -2), r[..., None, :, None])
        out = self.ops.matmul(np.swapaxes(self.TX, -1, -2), Jr)[..., 0]   # (..., nb, 10)
        return out.reshape(out.shape[:-2] + (-1,))


def lumped_regressor(chain: SerialChain, q, qdot, v, a, ops=PLAIN):
    """W(q, q', v, a) with W pi = D a + C(q, q') v + G: shape (..., n, 10 nb)."""
    return _Terms(chain, q, qdot, v, a, ops).regressor()
