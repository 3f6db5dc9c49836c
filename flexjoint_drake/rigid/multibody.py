"""Serial revolute arms from URDF or SDFormat, through Drake's Parser and MultibodyPlant.

:class:`MultibodyArm` checks the model (rules below), evaluates D, C v and G
numerically with Drake, extracts the chain's geometry into a
:class:`~.chain.SerialChain` and builds its :class:`~.regressor.Regressor`.

Rules (each broken rule raises :class:`~.base.ModelError` naming the joint or
link):

* every joint is revolute (URDF ``revolute``/``continuous``) or fixed;
* the base is fixed to the world. A model whose links are not attached to
  the world (most robot descriptions: Drake would give their root link a
  free 6-dof joint) gets its root link welded to the world at its pose in
  the file (for URDF the world origin), reported in
  :attr:`MultibodyArm.welded_base`; ``base_link=NAME`` welds the root link
  so that NAME's frame (the root's or a link fixed to it) is the world's.
  Several root links, or a free body beside an arm fixed to the world, are
  rejected (which one is the base would be a guess);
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

import difflib
import os
import warnings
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
    welded_base : str or None
        The link the loader welded to the world (its frame is the world
        frame), or None when the model was already attached to the world
        (or the plant was given as built).
    base_note : str or None
        One sentence saying what was welded, for a log or the command line
        (e.g. ``"welded root link 'iiwa_link_0' to the world"``), or None.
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
        self.zero_parameters: tuple[str, ...] = ()
        self.welded_base: str | None = None
        self.base_note: str | None = None

    # ---- loading ------------------------------------------------------------------------
    @classmethod
    def from_string(cls, text: str, file_type: str = "urdf", *, base_link: str | None = None,
                    gravity=None, weld_base: str | None = None) -> MultibodyArm:
        """Load a model from URDF (``file_type="urdf"``) or SDFormat (``"sdf"``) text.

        Parameters
        ----------
        base_link : str, optional
            The link fixed to the world, for a model not attached to the world
            (no joint from ``world``). None (the default): the model's root
            link (the one link without a parent joint) is welded to the world
            at its pose in the file (URDF: the origin; SDFormat: its
            ``<pose>``), and several root links are an error. A name: that
            link's frame becomes the world frame; it must be a root link or a
            link joined to one by fixed joints only. Either way
            :attr:`welded_base` says which link was welded. A model already
            attached to the world is loaded as it is (``base_link`` must then
            be None).
        gravity : array (3,), optional
            Gravity in the world frame [m/s^2] (default Drake's [0, 0, -9.81]).
        weld_base : str, optional
            Deprecated name of ``base_link``.
        """
        if file_type not in ("urdf", "sdf"):
            raise ModelError(f"file_type must be 'urdf' or 'sdf', got {file_type!r}")
        return cls._load(lambda p: p.AddModelsFromString(text, file_type),
                         f"{file_type.upper()} text", _base_link(base_link, weld_base), gravity)

    @classmethod
    def from_file(cls, path, *, base_link: str | None = None, gravity=None,
                  weld_base: str | None = None) -> MultibodyArm:
        """Load a ``.urdf`` or ``.sdf`` file (see :meth:`from_string` for the options)."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ModelError(f"no such model file: {path}")
        return cls._load(lambda p: p.AddModels(path), path, _base_link(base_link, weld_base),
                         gravity)

    @classmethod
    def chain7(cls) -> MultibodyArm:
        """The shipped 7-joint iiwa-like arm (see :func:`chain7_urdf_path`)."""
        return cls.from_file(chain7_urdf_path())

    @classmethod
    def _load(cls, add, source, base_link, gravity):
        plant = MultibodyPlant(time_step=0.0)
        try:
            add(Parser(plant))
        except RuntimeError as e:
            raise ModelError(f"{source}: Drake could not parse it: {e}") from None
        welded, note = _weld_base(plant, source, base_link)
        if gravity is not None:
            g = np.asarray(gravity, dtype=float)
            if g.shape != (3,) or not np.all(np.isfinite(g)):
                raise ModelError(f"gravity must be 3 finite numbers [m/s^2], got {gravity!r}")
            plant.mutable_gravity_field().set_gravity_vector(g)
        plant.Finalize()
        arm = cls(plant, source)
        arm.welded_base, arm.base_note = welded, note
        return arm

    # ---- parameters and regressor -------------------------------------------------------
    @property
    def regressor_model(self) -> Regressor:
        """The base-parameter :class:`~.regressor.Regressor` (built on first use)."""
        if self._regressor is None:
            self._regressor = Regressor(self.chain, zero=self.zero_parameters)
        return self._regressor

    def assume_zero(self, names) -> MultibodyArm:
        """Build the regressor with these lumped parameters (e.g. ``"link1.mcz"``) known to be
        0 (:class:`~.regressor.Regressor`'s ``zero``: fewer base parameters); returns self.
        Call it before the regressor is first used (it is rebuilt, so an earlier one and
        thetas computed with it belong to another basis)."""
        names = (names,) if isinstance(names, str) else tuple(names)
        unknown = [z for z in names if z not in self.chain.parameter_names]
        if unknown:
            raise ModelError(f"{self.source}: no lumped parameter {', '.join(map(repr, unknown))}; "
                             f"valid: {', '.join(self.chain.parameter_names)}")
        self.zero_parameters, self._regressor = names, None
        return self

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


def _base_link(base_link, weld_base):
    """``base_link``, or the deprecated ``weld_base`` (not both)."""
    if weld_base is None:
        return base_link
    if base_link is not None:
        raise ModelError("give base_link or weld_base (its old name), not both")
    warnings.warn("weld_base is deprecated: use base_link", DeprecationWarning, stacklevel=3)
    return weld_base


def _names(names) -> str:
    return ", ".join(f"'{x}'" for x in names)


def _weld_base(plant, source, base_link):
    """Weld the model's base to the world (before Finalize): ``(link, note)`` or ``(None, None)``.

    Root links are the links without a parent joint (Drake would give each a
    free 6-dof joint). The candidates for ``base_link`` are the root links
    and the links joined to one by fixed joints only.
    """
    world = plant.world_body().index()
    inboard = {}
    for ji in plant.GetJointIndices():
        joint = plant.get_joint(ji)
        inboard[joint.child_body().index()] = joint
    bodies = [plant.get_body(BodyIndex(i)) for i in range(plant.num_bodies()) if i != int(world)]
    roots = [b for b in bodies if b.index() not in inboard]
    attached = [j for j in inboard.values() if j.parent_body().index() == world]

    def fixed_to_root(body):
        """``(root, X_RB)`` for a body fixed to a root link; ``(None, joint)`` otherwise
        (the first non-fixed joint above it, or the joint attaching it to the world)."""
        X_RB = RigidTransform()
        while body.index() in inboard:
            joint = inboard[body.index()]
            if joint.type_name() != "weld" or joint.parent_body().index() == world:
                return None, joint
            X_PC = (joint.frame_on_parent().GetFixedPoseInBodyFrame() @ joint.X_FM()
                    @ joint.frame_on_child().GetFixedPoseInBodyFrame().inverse())
            X_RB, body = X_PC @ X_RB, joint.parent_body()
        return body, X_RB

    candidates = [b.name() for b in bodies if fixed_to_root(b)[0] is not None]
    option = "base_link=NAME (command line: --base-link NAME)"
    if base_link is None:
        if not roots:
            return None, None
        if len(roots) == 1 and not attached:
            root = roots[0]
            X_WR = plant.GetDefaultFloatingBaseBodyPose(root)     # URDF: the identity
            plant.WeldFrames(plant.world_frame(), root.body_frame(), X_WR)
            where = "" if X_WR.IsExactlyIdentity() else " at its pose in the file"
            return root.name(), f"welded root link '{root.name()}' to the world{where}"
        names, one = _names(b.name() for b in roots), len(roots) == 1
        if attached:
            also = (f", or weld it to the world too with base_link='{roots[0].name()}' "
                    f"(command line: --base-link {roots[0].name()})" if one else "")
            raise ModelError(
                f"{source}: floating body: {names} {'has' if one else 'have'} no joint to the "
                f"world or to the arm (which joint '{attached[0].name()}' attaches to the "
                f"world), so Drake would give {'it' if one else 'each'} a free 6-dof joint: "
                f"join {'it' if one else 'them'} to the arm with fixed joints in the file{also}")
        raise ModelError(
            f"{source}: floating base: {len(roots)} links have no parent joint ({names}), so "
            "which one to weld to the world is ambiguous: an arm has one root link. Join the "
            f"others to it with fixed joints in the file; then {option} may choose the link "
            "welded to the world among it and the links fixed to it")
    matches = [b for b in bodies if b.name() == base_link]
    if not matches:
        close = difflib.get_close_matches(base_link, [b.name() for b in bodies], n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        where = (f"it must be a root link or a link fixed to one: {_names(candidates)}"
                 if candidates else "the model is attached to the world already: leave it unset")
        raise ModelError(f"{source}: base_link (--base-link) '{base_link}' is not a link of "
                         f"the model{hint}; {where}")
    if len(matches) > 1:
        models = _names(plant.GetModelInstanceName(b.model_instance()) for b in matches)
        raise ModelError(f"{source}: base_link (--base-link) '{base_link}' names a link of "
                         f"several models ({models}); a serial arm is one model")
    body = matches[0]
    root, X_RB = fixed_to_root(body)
    if root is None:
        joint = X_RB
        if not candidates:
            raise ModelError(
                f"{source}: base_link (--base-link) '{base_link}': the model is attached to "
                f"the world already (joint '{attached[0].name()}'); base_link is for a model "
                "whose root link has no joint to the world: leave it unset")
        how = ("is fixed to the world already by joint" if joint.type_name() == "weld" else
               f"is moved by {joint.type_name()} joint")
        raise ModelError(
            f"{source}: base_link (--base-link) '{base_link}' {how} '{joint.name()}'; "
            f"the base must be a root link or a link fixed to one: {_names(candidates)}")
    plant.WeldFrames(plant.world_frame(), root.body_frame(), X_RB.inverse())
    others = [b.name() for b in roots if b.index() != root.index()]
    if others:
        one = len(others) == 1
        raise ModelError(
            f"{source}: floating body: {_names(others)} still {'has' if one else 'have'} no "
            f"joint to the world or to the arm after welding '{base_link}', so Drake would "
            f"give {'it' if one else 'each'} a free 6-dof joint: an arm has one root link; "
            f"join {'it' if one else 'them'} to the arm with fixed joints in the file")
    extra = "" if root.name() == base_link else f" (root link '{root.name()}' is fixed to it)"
    return base_link, f"welded link '{base_link}' to the world, as asked{extra}"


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
            name = joint.child_body().name()
            raise ModelError(
                f"{source}: floating base: link '{name}' is not attached to the world, so "
                "Drake gave it a free 6-dof joint; a fixed base is required (weld it with "
                f"plant.WeldFrames before Finalize, add a fixed joint from 'world' to '{name}' "
                "in the file, or load the file with MultibodyArm.from_file, which welds a "
                "single root link)")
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
