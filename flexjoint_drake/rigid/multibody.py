"""Serial revolute arms from URDF or SDFormat, through Drake's Parser and MultibodyPlant.

:class:`MultibodyArm` checks the model (rules below), evaluates D, C v and G
numerically with Drake, extracts the chain's geometry into a
:class:`~.chain.SerialChain` and builds its :class:`~.regressor.Regressor`.

Rules (each broken rule raises :class:`~.base.ModelError` naming the joint or
link):

* every joint is revolute (URDF ``revolute``/``continuous``) or fixed;
* the base is welded to the world (a root link with no joint to ``world``
  would get a free 6-dof joint from Drake: rejected, or pass ``weld_base``);
* the revolute joints form one serial chain from the world to the tip
  (fixed joints may attach more bodies to any link);
* every group of links moved by a joint has mass > 0 (a URDF link without
  ``<inertial>`` gets mass 0), and D(q) is positive definite.

Rotor inertia declared in the file (``<transmission>``/``<actuator>``
rotor inertia and gear ratio) is kept out of D: the motor side of the
flexible-joint model carries its own J. The reflected values found are
reported in :attr:`MultibodyArm.reflected_rotor_inertia`.
"""

from __future__ import annotations

import os
from importlib import resources

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex, JointActuatorIndex

from .base import ModelError, joint_array, joint_arrays
from .chain import SerialChain, lumped_parameters
from .regressor import Regressor

_FLOATING = ("quaternion_floating", "rpy_floating")
#: Relative size of the smallest eigenvalue of D below which D counts as singular.
#: A real arm's D is far better conditioned (1e-6 would already be extreme).
_PD_RTOL = 1e-10


def chain7_urdf_path() -> str:
    """Path of the shipped 7-joint iiwa-like URDF (``data/chain7.urdf``)."""
    return str(resources.files(__package__).joinpath("data", "chain7.urdf"))


class MultibodyArm:
    """A serial revolute arm from a finalized MultibodyPlant (a :class:`~.base.RigidArm`).

    Use :meth:`from_string` or :meth:`from_file` to load URDF/SDFormat.

    Parameters
    ----------
    plant : MultibodyPlant
        A finalized plant holding the arm (and nothing else that moves).
    source : str
        Where the model came from (for error messages).

    Attributes
    ----------
    n : int
        Number of revolute joints.
    joint_names, link_names : tuple of str
        Revolute joints base to tip; the links each joint moves (its child).
    chain : SerialChain
        Geometry and lumped parameters, for the numpy regressor.
    reflected_rotor_inertia : array (n,)
        Rotor inertia times gear ratio squared declared in the file [kg m^2]
        (0 where none), kept out of D.
    """

    def __init__(self, plant: MultibodyPlant, source: str = "model"):
        if not plant.is_finalized():
            raise ModelError(f"{source}: the MultibodyPlant must be finalized")
        self.plant, self.source = plant, source
        joints, clusters = _serial_chain(plant, source)
        self._joints = joints
        self.n = len(joints)
        self.joint_names = tuple(j.name() for j in joints)
        self.link_names = tuple(j.child_body().name() for j in joints)
        self._index = np.array([j.position_start() for j in joints])
        self.context = plant.CreateDefaultContext()
        self.reflected_rotor_inertia = _drop_rotor_inertia(plant, self.context, joints)
        self.chain = _extract_chain(plant, self.context, joints, clusters)
        for i, j in enumerate(joints):
            mass = sum(plant.get_body(b).get_mass(self.context) for b in clusters[i])
            if not mass > 0.0:
                raise ModelError(
                    f"{source}: link '{j.child_body().name()}' (moved by joint '{j.name()}') has "
                    "no mass: every link a joint moves needs an <inertial> with mass > 0 "
                    "(a URDF link without <inertial> gets mass 0)")
        self._check_positive_definite()
        self._regressor = None

    # ---- loading ------------------------------------------------------------------------
    @classmethod
    def from_string(cls, text: str, file_type: str = "urdf", *, weld_base: str | None = None,
                    gravity=None) -> MultibodyArm:
        """Load a model from URDF (``file_type="urdf"``) or SDFormat (``"sdf"``) text.

        Parameters
        ----------
        weld_base : str, optional
            Name of a link to weld to the world (for files whose root link has
            no joint to ``world``).
        gravity : array (3,), optional
            Gravity in the world frame [m/s^2] (default Drake's [0, 0, -9.81]).
        """
        if file_type not in ("urdf", "sdf"):
            raise ModelError(f"file_type must be 'urdf' or 'sdf', got {file_type!r}")
        return cls._load(lambda p: p.AddModelsFromString(text, file_type),
                         f"{file_type.upper()} text", weld_base, gravity)

    @classmethod
    def from_file(cls, path, *, weld_base: str | None = None, gravity=None) -> MultibodyArm:
        """Load a ``.urdf`` or ``.sdf`` file (see :meth:`from_string` for the options)."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ModelError(f"no such model file: {path}")
        return cls._load(lambda p: p.AddModels(path), path, weld_base, gravity)

    @classmethod
    def chain7(cls) -> MultibodyArm:
        """The shipped 7-joint iiwa-like arm (see :func:`chain7_urdf_path`)."""
        return cls.from_file(chain7_urdf_path())

    @classmethod
    def _load(cls, add, source, weld_base, gravity):
        plant = MultibodyPlant(time_step=0.0)
        try:
            add(Parser(plant))
        except RuntimeError as e:
            raise ModelError(f"{source}: Drake could not parse it: {e}") from None
        if weld_base is not None:
            if not plant.HasBodyNamed(weld_base):
                raise ModelError(f"{source}: weld_base link '{weld_base}' does not exist")
            plant.WeldFrames(plant.world_frame(), plant.GetBodyByName(weld_base).body_frame())
        if gravity is not None:
            g = np.asarray(gravity, dtype=float)
            if g.shape != (3,) or not np.all(np.isfinite(g)):
                raise ModelError(f"gravity must be 3 finite numbers [m/s^2], got {gravity!r}")
            plant.mutable_gravity_field().set_gravity_vector(g)
        plant.Finalize()
        return cls(plant, source)

    # ---- parameters and regressor -------------------------------------------------------
    @property
    def regressor_model(self) -> Regressor:
        """The base-parameter :class:`~.regressor.Regressor` (built on first use)."""
        if self._regressor is None:
            self._regressor = Regressor(self.chain)
        return self._regressor

    @property
    def n_theta(self) -> int:
        return self.regressor_model.n_theta

    def lumped_parameters(self) -> np.ndarray:
        """The bodies' lumped parameters pi as in the plant's context (10 per body)."""
        return self.chain.lumped.copy()

    def theta(self, params=None) -> np.ndarray:
        """Base parameters of a lumped vector (None: the model's own)."""
        return self.regressor_model.theta(params)

    def regressor(self, q, qdot, v, a) -> np.ndarray:
        """Y(q, q', v, a), (..., n, n_theta); see :class:`~.regressor.Regressor`."""
        return self.regressor_model(q, qdot, v, a)

    # ---- Drake's numeric dynamics -------------------------------------------------------
    def _each(self, arrays, calc, shape):
        batch = arrays[0].shape[:-1]
        flat = [a.reshape(-1, self.n) for a in arrays]
        out = np.empty((flat[0].shape[0],) + shape)
        drake = np.empty(self.n)
        for k in range(out.shape[0]):
            rows = []
            for a in flat:
                drake[self._index] = a[k]
                rows.append(drake.copy())
            out[k] = calc(*rows)
        return out.reshape(batch + shape)

    def _set(self, q, w=None):
        self.plant.SetPositions(self.context, q)
        if w is not None:
            self.plant.SetVelocities(self.context, w)

    def mass_matrix(self, q) -> np.ndarray:
        """D(q) from Drake's CalcMassMatrix (rotor inertia excluded), (..., n, n)."""
        q = joint_array("q", q, self.n)
        ix = np.ix_(self._index, self._index)

        def calc(qd):
            self._set(qd)
            return self.plant.CalcMassMatrix(self.context)[ix]
        return self._each([q], calc, (self.n, self.n))

    def bias_term(self, q, qdot) -> np.ndarray:
        """c(q, q') = C(q, q') q' from Drake's CalcBiasTerm, (..., n)."""
        q, qdot = joint_arrays(self.n, q=q, qdot=qdot)

        def calc(qd, wd):
            self._set(qd, wd)
            return self.plant.CalcBiasTerm(self.context)[self._index]
        return self._each([q, qdot], calc, (self.n,))

    def coriolis_times(self, q, qdot, v) -> np.ndarray:
        """C(q, q') v in the Christoffel form: [c(q, q'+v) - c(q, q'-v)] / 4, (..., n).

        Exact: c(q, w) = Gamma(q)[w, w] with Gamma symmetric in its two slots,
        and C(q, q') v = Gamma(q)[q', v].
        """
        q, qdot, v = joint_arrays(self.n, q=q, qdot=qdot, v=v)
        return 0.25 * (self.bias_term(q, qdot + v) - self.bias_term(q, qdot - v))

    def coriolis_matrix(self, q, qdot) -> np.ndarray:
        """C(q, q') (Christoffel form), (..., n, n), column k = C e_k."""
        q, qdot = joint_arrays(self.n, q=q, qdot=qdot)
        eye = np.eye(self.n)
        cols = self.coriolis_times(q[..., None, :], qdot[..., None, :], eye)
        return np.swapaxes(cols, -1, -2)

    def gravity(self, q) -> np.ndarray:
        """G(q) = -(Drake's gravity generalized forces), (..., n)."""
        q = joint_array("q", q, self.n)

        def calc(qd):
            self._set(qd)
            return -self.plant.CalcGravityGeneralizedForces(self.context)[self._index]
        return self._each([q], calc, (self.n,))

    def _check_positive_definite(self):
        q = np.random.default_rng(0).uniform(-np.pi, np.pi, (4, self.n))
        for D in self.mass_matrix(q):
            eig = np.linalg.eigvalsh(D)
            if not eig[0] > _PD_RTOL * max(eig[-1], 1e-300):
                weakest = self.joint_names[int(np.argmin(np.diag(D)))]
                raise ModelError(
                    f"{self.source}: the mass matrix is not positive definite (eigenvalues "
                    f"{eig[0]:.3g} .. {eig[-1]:.3g}): the links outboard of joint '{weakest}' "
                    "have no inertia about its axis (check their <inertia>)")


def _serial_chain(plant, source):
    """The revolute joints base to tip, and the bodies each one moves.

    Bodies joined by fixed joints form a cluster (union-find); the revolute
    joints must then form a path of clusters starting at the world's.
    """
    world = plant.world_body().index()
    bodies = [plant.get_body(BodyIndex(i)) for i in range(plant.num_bodies())]
    parent = {b.index(): b.index() for b in bodies}

    def find(b):
        while parent[b] != b:
            b = parent[b]
        return b

    revolute = []
    for ji in plant.GetJointIndices():
        joint = plant.get_joint(ji)
        kind = joint.type_name()
        if kind in _FLOATING:
            raise ModelError(
                f"{source}: floating base: link '{joint.child_body().name()}' is not attached "
                "to the world, so Drake gives it a free 6-dof joint; a fixed base is required "
                f"(add a fixed joint from 'world' to '{joint.child_body().name()}', or pass "
                f"weld_base='{joint.child_body().name()}')")
        if kind == "weld":
            parent[find(joint.child_body().index())] = find(joint.parent_body().index())
        elif kind == "revolute":
            revolute.append(joint)
        else:
            raise ModelError(
                f"{source}: joint '{joint.name()}' is {kind}: only revolute (and fixed) "
                "joints are supported")
    if not revolute:
        raise ModelError(f"{source}: the model has no revolute joint")
    chain, current = [], find(world)
    while True:
        out = [j for j in revolute if find(j.parent_body().index()) == current]
        if len(out) > 1:
            raise ModelError(
                f"{source}: not a serial chain: joints {', '.join(repr(j.name()) for j in out)} "
                f"all start from link '{out[0].parent_body().name()}' (or links fixed to it)")
        if not out:
            break
        chain.append(out[0])
        current = find(out[0].child_body().index())
    missing = [j.name() for j in revolute if j not in chain]
    if missing:
        raise ModelError(f"{source}: not a serial chain: joints {missing} are not on the "
                         "chain from the world")
    clusters = [[b.index() for b in bodies if find(b.index()) == find(j.child_body().index())]
                for j in chain]
    return chain, clusters


def _drop_rotor_inertia(plant, context, joints):
    reflected = np.zeros(len(joints))
    position = {j.index(): i for i, j in enumerate(joints)}
    for k in range(plant.num_actuators()):
        act = plant.get_joint_actuator(JointActuatorIndex(k))
        i = position.get(act.joint().index())
        if i is not None:
            reflected[i] = act.default_rotor_inertia() * act.default_gear_ratio() ** 2
        act.SetRotorInertia(context, 0.0)
    return reflected


def _extract_chain(plant, context, joints, clusters) -> SerialChain:
    """Fixed poses of the chain at q = 0, where every joint frame M_i coincides with F_i."""
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, np.zeros(plant.num_positions()))
    n = len(joints)
    parent_R, parent_p, axes = np.zeros((n, 3, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    names, body_joint, body_R, body_p, lumped = [], [], [], [], []
    X_WMprev = RigidTransform()
    for i, joint in enumerate(joints):
        X_WF = joint.frame_on_parent().CalcPoseInWorld(ctx)
        X_WM = joint.frame_on_child().CalcPoseInWorld(ctx)
        C = X_WMprev.inverse() @ X_WF
        parent_R[i], parent_p[i] = C.rotation().matrix(), C.translation()
        axes[i] = joint.revolute_axis()
        for b in clusters[i]:
            body = plant.get_body(b)
            X_MB = X_WM.inverse() @ body.EvalPoseInWorld(ctx)
            M = body.CalcSpatialInertiaInBodyFrame(context)
            names.append(body.name())
            body_joint.append(i)
            body_R.append(X_MB.rotation().matrix())
            body_p.append(X_MB.translation())
            lumped.append(lumped_parameters(M.get_mass(), M.get_com(),
                                            M.CalcRotationalInertia().CopyToFullMatrix3()))
        X_WMprev = X_WM
    g = plant.gravity_field().gravity_vector()
    return SerialChain(tuple(j.name() for j in joints), tuple(names), parent_R, parent_p, axes,
                       np.array(body_joint, int), np.reshape(body_R, (-1, 3, 3)),
                       np.reshape(body_p, (-1, 3)), g, np.concatenate(lumped))
