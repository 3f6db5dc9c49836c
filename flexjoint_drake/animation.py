"""Animations of n-link arm runs: Drake's Meshcat (3-D, self-contained HTML) and matplotlib.

:func:`animate_arm` plays link angles q1(t) (e.g. ``Result.t`` and
``Result.q1`` from :func:`flexjoint_drake.nlink.diagram.simulate_nlink`) on
the arm in Drake's Meshcat, optionally with a translucent "ghost" arm following
another trajectory (the desired one), and can save the animation as one HTML
file that needs no server and no network (``Meshcat.StaticHtml()`` inlines the
viewer's JavaScript and the scene). :func:`plot_arm_strobe` draws a planar arm
at a few times with matplotlib only (for READMEs, papers and headless machines).

What is drawn
-------------
* If the model's source (URDF/SDF text or file) is known and has ``<visual>``
  geometry, the arm is parsed again into a MultibodyPlant *with* a SceneGraph
  and drawn by a MeshcatVisualizer (the shipped ``chain7.urdf`` and
  :func:`~flexjoint_drake.rigid.planar_two_link_urdf` have visuals).
* Otherwise (no ``<visual>`` in the file, or a :class:`MultibodyArm` loaded
  with ``from_string``, whose text it does not keep) a stick figure is drawn
  from the model's own kinematics: a cylinder from each joint to the next, the
  last link to twice its centre of mass (or ``tip``). Pass the URDF text itself
  to get the file's geometry.
* The ghost is always a translucent stick figure.

Example (notebook)::

    from flexjoint_drake.animation import animate_arm
    from flexjoint_drake.rigid import planar_two_link_urdf
    anim = animate_arm(planar_two_link_urdf(), result.t, result.q1,
                       q_ghost=qd_of_t, html_path="run.html")
    anim.meshcat.web_url()   # live viewer (same machine, while the kernel runs)
    anim.iframe()            # or: the saved page inline in the notebook (offline)

The live viewer listens on ``localhost`` only. Frames are sampled at ``fps``
per second of *playback*; ``realtime_rate`` is simulated seconds per playback
second (2.0 plays twice as fast). The animation's time slider shows playback
time; :attr:`ArmAnimation.frame_times` maps frames to simulation time.
"""

from __future__ import annotations

import html as _html
import math
import os
from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import (
    Box,
    Cylinder,
    Meshcat,
    MeshcatParams,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Rgba,
    Role,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import DiagramBuilder

from .config import ConfigError, _positive
from .rigid.multibody import MultibodyArm

__all__ = ["ArmAnimation", "animate_arm", "arm_points", "plot_arm_strobe"]

#: Meshcat paths (under Meshcat's "/drake" root) of the arm and of the ghost.
ARM_PREFIX = "arm"
GHOST_PREFIX = "ghost"
#: Refuse animations with more frames than this (the HTML grows ~100 bytes per
#: body per frame; 20,000 frames of a 9-body arm is ~20 MB).
MAX_FRAMES = 20_000
_GHOST_RGBA = Rgba(0.2, 0.8, 0.3, 0.35)
_STICK_RGBA = Rgba(0.95, 0.5, 0.1, 1.0)


@dataclass
class ArmAnimation:
    """What :func:`animate_arm` made. Unpacks as ``meshcat, html_path = animate_arm(...)``.

    Attributes
    ----------
    meshcat : pydrake.geometry.Meshcat
        The viewer holding the scene and the animation (``meshcat.web_url()``).
    html_path : str or None
        The self-contained HTML file written, if any.
    frame_times : array (frames,)
        Simulation time of each animation frame [s]; frame k plays at k / fps.
    q_frames : array (frames, n)
        Link angles drawn at each frame (q1 interpolated linearly) [rad].
    q_ghost_frames : array (frames, n) or None
        The ghost's angles at each frame.
    fps : float
        Frames per second of playback.
    geometry : str
        ``"model"`` (the file's ``<visual>`` geometry) or ``"stick"``.
    """

    meshcat: Meshcat
    html_path: str | None
    frame_times: np.ndarray
    q_frames: np.ndarray
    q_ghost_frames: np.ndarray | None
    fps: float
    geometry: str
    html: str | None = field(default=None, repr=False)

    def __iter__(self):
        return iter((self.meshcat, self.html_path))

    def iframe(self, width: int | str = "100%", height: int = 500):
        """The static page as an IPython HTML ``<iframe srcdoc=...>`` (works offline)."""
        from IPython.display import HTML
        page = self.html if self.html is not None else self.meshcat.StaticHtml()
        return HTML(f'<iframe srcdoc="{_html.escape(page, quote=True)}" width="{width}" '
                    f'height="{height}" style="border:0"></iframe>')


# ---- inputs ---------------------------------------------------------------------------------

def _resolve_model(model):
    """(MultibodyArm, source) with source None, ("file", path) or ("text", text, type)."""
    if isinstance(model, MultibodyArm):
        src = model.source
        return model, (("file", src) if isinstance(src, str) and os.path.isfile(src) else None)
    if isinstance(model, (str, os.PathLike)):
        s = os.fspath(model)
        if s.lstrip().startswith("<"):
            kind = "sdf" if "<sdf" in s else "urdf"
            return MultibodyArm.from_string(s, kind), ("text", s, kind)
        if os.path.isfile(s):
            return MultibodyArm.from_file(s), ("file", s)
        raise ConfigError(f"model: no such model file {s!r} (pass a MultibodyArm, URDF/SDF "
                          "text, or the path of a .urdf/.sdf file)")
    raise ConfigError(f"model must be a MultibodyArm, URDF/SDF text or a file path, "
                      f"got {type(model).__name__}")


def _times(t) -> np.ndarray:
    try:
        t = np.asarray(t, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError("t must be an array of sample times [s]") from None
    if t.ndim != 1 or t.size < 1:
        raise ConfigError(f"t must be a 1-D array of sample times [s], got shape {t.shape}")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise ConfigError(f"t must be finite: t[{bad[0]}] = {t[bad[0]]}")
    back = np.flatnonzero(np.diff(t) <= 0.0)
    if back.size:
        k = back[0]
        raise ConfigError(f"t must be strictly increasing: t[{k + 1}] = {t[k + 1]} "
                          f"<= t[{k}] = {t[k]}")
    return t


def _angles(name: str, q, t: np.ndarray, n: int) -> np.ndarray:
    try:
        q = np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be an array of link angles [rad], shape (len(t), n)") \
            from None
    if q.shape != (t.size, n):
        raise ConfigError(f"{name} must have shape (len(t), n) = ({t.size}, {n}) for this "
                          f"{n}-joint model, got {q.shape}")
    bad = np.argwhere(~np.isfinite(q))
    if bad.size:
        k, j = bad[0]
        raise ConfigError(f"{name} must be finite: {name}[{k}, {j}] = {q[k, j]} "
                          f"(at t = {t[k]})")
    return q


def _frames(t, q, q_ghost, fps, realtime_rate):
    dt = realtime_rate / fps                      # simulated seconds per frame
    span = t[-1] - t[0]
    # - 1e-9: a span that is a whole number of frames up to rounding gets no extra frame
    count = math.ceil(span / dt - 1e-9) + 1 if span > 0 else 1
    if count > MAX_FRAMES:
        raise ConfigError(f"{count} frames (span {span:g} s at fps {fps:g} and realtime_rate "
                          f"{realtime_rate:g}) exceed {MAX_FRAMES}: raise realtime_rate or "
                          "lower fps")
    times = np.minimum(t[0] + dt * np.arange(count), t[-1])

    def sample(qq):
        if qq is None:
            return None
        return np.stack([np.interp(times, t, qq[:, j]) for j in range(qq.shape[1])], -1)
    return times, sample(q), sample(q_ghost)


# ---- kinematics -----------------------------------------------------------------------------

class _Kinematics:
    """Body poses of a MultibodyArm's own plant, and its stick-figure segments."""

    def __init__(self, arm: MultibodyArm, tip=None):
        self.arm, self.plant = arm, arm.plant
        self.context = self.plant.CreateDefaultContext()
        self._q = np.zeros(self.plant.num_positions())
        self.joints = [self.plant.GetJointByName(name) for name in arm.joint_names]
        self.bodies = [j.child_body() for j in self.joints]
        self.set(np.zeros(arm.n))
        X = [b.EvalPoseInWorld(self.context) for b in self.bodies]
        self.segments = []                 # (a, b) in the moving body's frame, q = 0
        for i, j in enumerate(self.joints):
            a = j.frame_on_child().CalcPose(self.context, self.bodies[i].body_frame()) \
                .translation()
            if i + 1 < len(self.joints):
                p_W = self.joints[i + 1].frame_on_parent().CalcPoseInWorld(self.context) \
                    .translation()
                b = X[i].inverse() @ p_W
            elif tip is not None:
                b = _point("tip", tip)
            else:
                b = X[i].inverse() @ (2.0 * self._cluster_com(i) - X[i].translation())
            self.segments.append((np.asarray(a, float), np.asarray(b, float)))
        self.base = self.joints[0].frame_on_parent().CalcPoseInWorld(self.context)

    def _cluster_com(self, i):
        """Centre of mass (world, q = 0) of the bodies that joint i moves rigidly."""
        chain = self.arm.chain
        mass, moment = 0.0, np.zeros(3)
        for name, joint in zip(chain.body_names, chain.body_joint):
            if joint == i:
                body = self.plant.GetBodyByName(name)
                m = body.get_mass(self.context)
                X = body.EvalPoseInWorld(self.context)
                mass += m
                moment += m * (X @ body.CalcCenterOfMassInBodyFrame(self.context))
        return moment / mass

    def set(self, q):
        for j, qj in zip(self.joints, q):
            self._q[j.position_start()] = qj
        self.plant.SetPositions(self.context, self._q)

    def poses(self, q) -> list[RigidTransform]:
        self.set(q)
        return [b.EvalPoseInWorld(self.context) for b in self.bodies]

    def points(self, q) -> np.ndarray:
        """World positions of joints 1 .. n and of the tip, (n + 1, 3)."""
        X = self.poses(q)
        pts = [X[0] @ self.segments[0][0]]
        pts += [X[i] @ self.segments[i][1] for i in range(len(X))]
        return np.array(pts)

    @property
    def reach(self) -> float:
        return float(sum(np.linalg.norm(b - a) for a, b in self.segments)) or 1.0


def _point(name, p):
    p = np.asarray(p, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ConfigError(f"{name} must be 3 finite numbers (a point in the last link's "
                          f"frame) [m], got {p!r}")
    return p


class _StickFigure:
    """Cylinders and spheres drawn straight into Meshcat at the model's body poses."""

    def __init__(self, kin: _Kinematics, meshcat: Meshcat, prefix: str, rgba: Rgba):
        self.kin, self.meshcat = kin, meshcat
        self.paths = [f"/drake/{prefix}/{b.name()}" for b in kin.bodies]
        r = 0.02 * kin.reach
        for path, (a, b) in zip(self.paths, kin.segments):
            d = b - a
            length = float(np.linalg.norm(d))
            if length > 1e-9:
                R = RotationMatrix.MakeFromOneVector(d / length, 2)
                meshcat.SetObject(f"{path}/link", Cylinder(r, length), rgba)
                meshcat.SetTransform(f"{path}/link", RigidTransform(R, 0.5 * (a + b)))
            meshcat.SetObject(f"{path}/joint", Sphere(1.6 * r), rgba)
            meshcat.SetTransform(f"{path}/joint", RigidTransform(a))
        meshcat.SetObject(f"/drake/{prefix}/base", Box(6 * r, 6 * r, 2 * r), rgba)
        meshcat.SetTransform(f"/drake/{prefix}/base",
                             kin.base @ RigidTransform([0.0, 0.0, -r]))

    def draw(self, q, time=None):
        for path, X in zip(self.paths, self.kin.poses(q)):
            self.meshcat.SetTransform(path, X, time)


class _ModelScene:
    """The model's own geometry: plant + SceneGraph + MeshcatVisualizer, or None."""

    def __init__(self, kin: _Kinematics, source, meshcat: Meshcat, prefix: str):
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        parser = Parser(plant)
        if source[0] == "file":
            parser.AddModels(source[1])
        else:
            parser.AddModelsFromString(source[1], source[2])
        _copy_world_welds(kin.plant, plant)
        plant.Finalize()
        self.ok = any(plant.GetVisualGeometriesForBody(plant.GetBodyByName(b.name()))
                      for b in kin.bodies)
        if not self.ok:
            return
        params = MeshcatVisualizerParams()
        params.prefix, params.role = prefix, Role.kIllustration
        params.delete_on_initialization_event = False
        self.visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, params)
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.plant = plant
        self.plant_context = plant.GetMyMutableContextFromRoot(self.context)
        self.vis_context = self.visualizer.GetMyContextFromRoot(self.context)
        self.index = [plant.GetJointByName(name).position_start() for name in kin.arm.joint_names]
        self._q = np.zeros(plant.num_positions())

    def draw(self, q, time=None):
        self._q[self.index] = q
        self.plant.SetPositions(self.plant_context, self._q)
        self.context.SetTime(0.0 if time is None else time)
        self.visualizer.ForcedPublish(self.vis_context)


def _copy_world_welds(arm_plant, plant):
    """Weld to the world the root links that the arm's plant welded (``base_link``)."""
    children = {plant.get_joint(j).child_body().index() for j in plant.GetJointIndices()}
    ctx = arm_plant.CreateDefaultContext()
    for i in range(1, plant.num_bodies()):
        body = plant.get_body(BodyIndex(i))
        if body.index() in children or not arm_plant.HasBodyNamed(body.name()):
            continue
        X_WB = arm_plant.GetBodyByName(body.name()).EvalPoseInWorld(ctx)
        plant.WeldFrames(plant.world_frame(), body.body_frame(), X_WB)


# ---- public API -----------------------------------------------------------------------------

def animate_arm(model, t, q1, *, meshcat: Meshcat | None = None, q_ghost=None,
                html_path=None, realtime_rate: float = 1.0, fps: float = 30.0,
                tip=None) -> ArmAnimation:
    """Animate link angles ``q1(t)`` on an arm in Meshcat; optionally save a static HTML page.

    Parameters
    ----------
    model : MultibodyArm, str or path-like
        The arm: a :class:`~flexjoint_drake.rigid.MultibodyArm`, URDF/SDFormat
        text (a string starting with ``<``; SDFormat if it contains ``<sdf``),
        or the path of a ``.urdf``/``.sdf`` file. Its file's ``<visual>``
        geometry is drawn when the source is known (text, path, or an arm
        loaded ``from_file``); otherwise a stick figure (module docstring).
    t : array (N,)
        Sample times [s], finite and strictly increasing.
    q1 : array (N, n)
        Link angles [rad] at ``t``, joints in the model's order
        (``MultibodyArm.joint_names``), e.g. ``Result.q1``.
    meshcat : Meshcat, optional
        Viewer to draw in (its "/drake/arm", "/drake/ghost" paths and its
        recording are replaced). None: a new one listening on localhost.
    q_ghost : array (N, n), optional
        A second trajectory at the same ``t`` (e.g. the desired q_d), drawn as
        a translucent stick figure.
    html_path : str or path-like, optional
        Write ``meshcat.StaticHtml()`` there (a self-contained page, ~2-3 MB).
    realtime_rate : float
        Simulated seconds per second of playback (> 0).
    fps : float
        Frames per second of playback (> 0); q1 is interpolated linearly.
    tip : array (3,), optional
        End of the stick figure's last link, in that link's frame [m]
        (default twice its centre of mass). Only used by stick figures.

    Returns
    -------
    ArmAnimation
        ``meshcat``, ``html_path``, the frames' times and angles; unpacks as
        ``meshcat, html_path``.

    Raises
    ------
    ConfigError
        A bad input; the message names the parameter (``ModelError``, a
        subclass, for a model Drake cannot load or that breaks its rules).
    """
    arm, source = _resolve_model(model)
    t = _times(t)
    q1 = _angles("q1", q1, t, arm.n)
    q_ghost = None if q_ghost is None else _angles("q_ghost", q_ghost, t, arm.n)
    realtime_rate = _positive("realtime_rate", realtime_rate)
    fps = _positive("fps", fps)
    if meshcat is not None and not isinstance(meshcat, Meshcat):
        raise ConfigError(f"meshcat must be a pydrake.geometry.Meshcat, got "
                          f"{type(meshcat).__name__}")
    times, q_frames, g_frames = _frames(t, q1, q_ghost, fps, realtime_rate)
    if meshcat is None:
        meshcat = Meshcat(MeshcatParams(host="localhost"))

    kin = _Kinematics(arm, tip)
    meshcat.DeleteRecording()
    meshcat.Delete(f"/drake/{ARM_PREFIX}")
    meshcat.Delete(f"/drake/{GHOST_PREFIX}")
    scene = _ModelScene(kin, source, meshcat, ARM_PREFIX) if source is not None else None
    if scene is not None and scene.ok:
        drawers, geometry = [scene], "model"
    else:
        drawers, geometry = [_StickFigure(kin, meshcat, ARM_PREFIX, _STICK_RGBA)], "stick"
    frames = [q_frames]
    if g_frames is not None:
        ghost_kin = _Kinematics(arm, tip)
        drawers.append(_StickFigure(ghost_kin, meshcat, GHOST_PREFIX, _GHOST_RGBA))
        frames.append(g_frames)

    for d, qf in zip(drawers, frames):           # the still scene: the first frame
        d.draw(qf[0])
    meshcat.StartRecording(fps, False)
    for k in range(times.size):
        when = (k + 0.5) / fps                   # frame k = floor(when * fps), safe of rounding
        for d, qf in zip(drawers, frames):
            d.draw(qf[k], when)
    meshcat.StopRecording()
    meshcat.PublishRecording()

    page = None
    if html_path is not None:
        html_path = os.fspath(html_path)
        page = meshcat.StaticHtml()
        with open(html_path, "w", encoding="utf-8") as f:
            f.write(page)
    return ArmAnimation(meshcat, html_path, times, q_frames, g_frames, fps, geometry, page)


def arm_points(model, q, *, tip=None) -> np.ndarray:
    """World positions of joints 1 .. n and of the tip, (..., n + 1, 3) [m].

    From the model's own MultibodyPlant (forward kinematics); ``tip`` as in
    :func:`animate_arm` (default: twice the last link's centre of mass).
    """
    arm, _ = _resolve_model(model)
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (arm.n,) or not np.all(np.isfinite(q)):
        raise ConfigError(f"q must be finite link angles with last axis n = {arm.n}, "
                          f"got shape {q.shape}")
    kin = _Kinematics(arm, tip)
    flat = q.reshape(-1, arm.n)
    out = np.array([kin.points(qk) for qk in flat])
    return out.reshape(q.shape[:-1] + (arm.n + 1, 3))


def _plane(kin: _Kinematics):
    """Two orthonormal in-plane axes (world) of a planar arm, the second pointing up-ish."""
    axes = []
    for j in kin.joints:
        R = j.frame_on_parent().CalcPoseInWorld(kin.context).rotation()
        axes.append(R @ np.asarray(j.revolute_axis(), float))
    a = axes[0] / np.linalg.norm(axes[0])
    for j, ax in zip(kin.joints, axes):
        # 1e-9: axes written as parallel in a file agree to rounding (~1e-16).
        if np.linalg.norm(np.cross(a, ax / np.linalg.norm(ax))) > 1e-9:
            raise ConfigError(f"model: plot_arm_strobe draws planar arms only, but joint "
                              f"'{j.name()}' is not parallel to '{kin.joints[0].name()}'")
    e1 = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = e1 - a * (a @ e1)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    if e2 @ [0.0, 0.0, 1.0] < 0 or (abs(e2[2]) < 1e-12 and e2 @ [0.0, 1.0, 0.0] < 0):
        e2 = -e2
    return e1, e2


def plot_arm_strobe(model, t, q1, times=None, ax=None, *, count: int = 6, q_ghost=None,
                    tip=None):
    """Draw a planar arm at a few times (a strobe picture), matplotlib only.

    Parameters
    ----------
    model, t, q1, q_ghost, tip
        As in :func:`animate_arm`; all joint axes must be parallel.
    times : array, optional
        Times to draw [s] (within ``t``; q1 interpolated). Default ``count``
        evenly spaced times from t[0] to t[-1].
    ax : matplotlib Axes, optional
        Where to draw (default a new figure).

    Returns
    -------
    matplotlib.axes.Axes
        Later times are drawn darker; the ghost (if given) dashed. The plane's
        axes are world axes where possible (x horizontal, z up for the
        planar 2-link URDF).
    """
    import matplotlib.pyplot as plt

    arm, _ = _resolve_model(model)
    t = _times(t)
    q1 = _angles("q1", q1, t, arm.n)
    q_ghost = None if q_ghost is None else _angles("q_ghost", q_ghost, t, arm.n)
    if times is None:
        times = np.linspace(t[0], t[-1], max(int(count), 1))
    times = np.atleast_1d(np.asarray(times, dtype=float))
    if times.ndim != 1 or not np.all(np.isfinite(times)) or \
            np.any(times < t[0]) or np.any(times > t[-1]):
        raise ConfigError(f"times must be finite times within [t[0], t[-1]] = "
                          f"[{t[0]}, {t[-1]}], got {times!r}")
    kin = _Kinematics(arm, tip)
    e1, e2 = _plane(kin)
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 4))

    def interp(q, s):
        return np.array([np.interp(s, t, q[:, j]) for j in range(arm.n)])

    for k, s in enumerate(times):
        shade = 0.25 + 0.75 * (k + 1) / len(times)
        if q_ghost is not None:
            P = kin.points(interp(q_ghost, s))
            ax.plot(P @ e1, P @ e2, "--", color=(0.2, 0.7, 0.3), alpha=shade, lw=1.2,
                    label="ghost" if k == len(times) - 1 else None)
        P = kin.points(interp(q1, s))
        ax.plot(P @ e1, P @ e2, "o-", color=(0.1, 0.2, 0.5), alpha=shade, lw=2, ms=4,
                label=f"t = {s:.3g} s")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("in-plane axis 1 [m]")
    ax.set_ylabel("in-plane axis 2 [m]")
    ax.legend(fontsize="small", loc="best")
    return ax
