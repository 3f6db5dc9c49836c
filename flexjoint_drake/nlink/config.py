"""Configuration of one n-link closed-loop run: :class:`NLinkConfig`.

The n-link counterpart of :class:`~flexjoint_drake.config.KwanYeungConfig`: frozen,
validated when made (a bad value raises :class:`~flexjoint_drake.config.ConfigError`
naming the field and the rule), ``.replace()`` rejecting unknown names. Run it with
:func:`flexjoint_drake.simulate`, build it with :func:`flexjoint_drake.build_closed_loop`;
the lower-level route is :func:`~flexjoint_drake.nlink.build_nlink_diagram` +
:meth:`~flexjoint_drake.nlink.NLinkDiagram.create_context` +
:func:`~flexjoint_drake.nlink.simulate_nlink`.

Unlike the one-link configs it holds arms (:class:`~flexjoint_drake.rigid.FlexibleArm`,
which hold Drake plants), so it does not pickle: hand worker processes what builds the
arms instead.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..config import (ConfigError, DisturbanceConfig, SimulationOptions, TrajectoryConfig,
                      _Replaceable, check_values)
from ..results import arm_record
from ..rigid import FlexibleArm
from .craig import Case3Box
from .diagram import ArmParameters
from .model import NLinkBox, NLinkGains

__all__ = ["NLinkConfig", "STARTS", "outside_box"]

#: Initial states of :attr:`NLinkConfig.start`, as :meth:`NLinkDiagram.create_context` sets them:
#: ``rest``: q2 = q1 + zd(0) (springs pre-tensioned, eta(0) = 0), motors at rest
#: (``pretension=True``); ``surface``: also q2' = q1' + zd'(0), so sigma(0) = 0 (a motor
#: speed step: a torque spike at t = 0; ``on_surface=True``); ``unloaded``: q2 = q1, q2' = 0;
#: ``given``: the motors at :attr:`NLinkConfig.q2`, :attr:`NLinkConfig.q2dot` (defaults q1, 0).
STARTS = ("rest", "surface", "unloaded", "given")


def _default_simulation() -> SimulationOptions:
    # 2 s covers the default trajectories' 0 -> 0.5 rad move (2 s) and is affordable on
    # every shipped arm (the one-link default, 10 s, costs minutes on chain7). Accuracy
    # 1e-4 is simulate_nlink's measured default: RK3 at 1e-4 stays within 1.1e-9 rad of an
    # RK5 1e-10 reference on the 2-link run with 23 % fewer evaluations than at 1e-6, whose
    # steps are set by stability in the boundary layer, not by the accuracy.
    return SimulationOptions(t_final=2.0, accuracy=1e-4)


def _joint_configs(name: str, value, typ: type, n: int):
    if value is None:
        return None
    if isinstance(value, typ):
        raise ConfigError(f"{name} must be a sequence of {n} {typ.__name__} (one per joint), "
                          f"got a single {typ.__name__}")
    items = tuple(value)
    if len(items) != n:
        raise ConfigError(f"{name} must have one {typ.__name__} per joint ({n}), got {len(items)}")
    for i, x in enumerate(items):
        if not isinstance(x, typ):
            raise ConfigError(f"{name}[{i}] must be a {typ.__name__}, got {type(x).__name__}")
    return items


def _finite_vector(name: str, value, size: int | None):
    """None, or ``value`` as a tuple of finite floats (``size`` of them, one per joint;
    None: any number), checked by :func:`..config.check_values`."""
    if value is None:
        return None
    return tuple(float(x) for x in check_values(name, value, size, scalar=False))


@dataclass(frozen=True, eq=False)
class NLinkConfig(_Replaceable):
    """Everything one n-link Kwan-Yeung run needs (Cases 1, 2, 3: ``gains.case``).

    Parameters
    ----------
    true_arm, nominal_arm : FlexibleArm
        The simulated plant (or the :class:`~.diagram.ArmParameters` of one arm, e.g. a
        sampled one) and the controller's model, the same number n of joints
        (same geometry, other inertias allowed; Case 2: both K = k I; Case 1: the same K).
    gains : NLinkGains
        Design gains; ``gains.case`` selects the case.
    box : NLinkBox or Case3Box, optional
        Parameter bounds (Assumption 1); None: the builder's default around the nominal
        arm (:meth:`NLinkBox.around`, Case 3 :meth:`Case3Box.around`).
    trajectories : tuple of n TrajectoryConfig, optional
        q1d per joint [rad]; None: smooth 0 -> 0.5 rad moves over 2 s.
    disturbances : tuple of n DisturbanceConfig, optional
        d per motor [N m]; None: no disturbance.
    theta_hat0 : tuple of float, optional
        Initial estimates (Case 2: theta_r/k, Case 1: theta_r, Case 3: the active blocks
        of theta_r/K_i); None: the nominal arm's. Their number is checked by the builder.
    start : {"rest", "surface", "unloaded", "given"}
        The initial motor state (:data:`STARTS`): ``rest`` pre-tensions the springs,
        q2 = q1 + zd(0), motors at rest; ``surface`` also sets q2' so sigma(0) = 0;
        ``unloaded``: q2 = q1, q2' = 0; ``given``: q2 = ``q2``, q2' = ``q2dot``. The links
        start at ``q1`` with speeds ``q1dot``.
    q1, q1dot : tuple of n float, optional
        Initial link angles [rad] and speeds [rad/s]; None: zeros.
    q2, q2dot : tuple of n float, optional
        Initial motor angles [rad] and speeds [rad/s], with ``start="given"`` only (the
        other starts set them); None: q2 = q1, q2' = 0.
    simulation : SimulationOptions
        Integration and logging; default ``t_final=2.0`` s, ``accuracy=1e-4``.
    name : str, optional
        The run's name; None: the diagram's (``kwan_yeung_nlink_case<c>``).
    allow_outside_box : bool
        The true arm must lie in ``box`` (Assumption 1: the controller's bounds hold for the
        plant), or the config is refused naming the parameters outside; True runs such an
        arm anyway (e.g. to study what leaving the box does). Not checked when ``box`` is
        None (the builder's default box is around the nominal arm).
    """

    true_arm: FlexibleArm
    nominal_arm: FlexibleArm
    gains: NLinkGains = field(default_factory=NLinkGains)
    box: NLinkBox | Case3Box | None = None
    trajectories: tuple | None = None
    disturbances: tuple | None = None
    theta_hat0: tuple | None = None
    start: str = "rest"
    q1: tuple | None = None
    q1dot: tuple | None = None
    q2: tuple | None = None
    q2dot: tuple | None = None
    simulation: SimulationOptions = field(default_factory=_default_simulation)
    name: str | None = None
    allow_outside_box: bool = False

    def __post_init__(self):
        if not isinstance(self.nominal_arm, FlexibleArm):
            raise ConfigError(f"nominal_arm must be a FlexibleArm, got {type(self.nominal_arm).__name__}")
        if not isinstance(self.true_arm, (FlexibleArm, ArmParameters)) or (
                isinstance(self.true_arm, ArmParameters) and self.true_arm.batch_size != 1):
            raise ConfigError(f"true_arm must be a FlexibleArm or the ArmParameters of one arm, got "
                              f"{type(self.true_arm).__name__}")
        n = self.nominal_arm.n
        n_true = self.true_arm.n if isinstance(self.true_arm, FlexibleArm) else self.true_arm.J.shape[1]
        if n_true != n:
            raise ConfigError(f"true_arm has {n_true} joints, nominal_arm {n}: "
                              f"both arms must have the same joints")
        if not isinstance(self.gains, NLinkGains):
            raise ConfigError(f"gains must be an NLinkGains, got {type(self.gains).__name__}")
        if self.box is not None and not isinstance(self.box, (NLinkBox, Case3Box)):
            raise ConfigError(f"box must be an NLinkBox, a Case3Box or None, got "
                              f"{type(self.box).__name__}")
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        set_("trajectories", _joint_configs("trajectories", self.trajectories, TrajectoryConfig, n))
        set_("disturbances", _joint_configs("disturbances", self.disturbances, DisturbanceConfig, n))
        set_("theta_hat0", _finite_vector("theta_hat0", self.theta_hat0, None))
        if self.start not in STARTS:
            raise ConfigError(f"start must be one of {STARTS}, got {self.start!r}")
        for name in ("q1", "q1dot", "q2", "q2dot"):
            set_(name, _finite_vector(name, getattr(self, name), n))
        if self.start != "given":
            given = [name for name in ("q2", "q2dot") if getattr(self, name) is not None]
            if given:
                raise ConfigError(f"{' and '.join(given)} given with start={self.start!r}, which "
                                  f"sets the motor state itself: pass start='given'")
        if not isinstance(self.simulation, SimulationOptions):
            raise ConfigError(f"simulation must be a SimulationOptions, got "
                              f"{type(self.simulation).__name__}")
        if self.name is not None and not isinstance(self.name, str):
            raise ConfigError(f"name must be a str or None, got {type(self.name).__name__}")
        if not isinstance(self.allow_outside_box, bool):
            raise ConfigError(f"allow_outside_box must be True or False, got "
                              f"{self.allow_outside_box!r}")
        if self.box is not None and not self.allow_outside_box:
            outside = self.outside_box()
            if outside:
                raise ConfigError(
                    f"true_arm lies outside box (Assumption 1: the controller's bounds must "
                    f"hold for the plant): {'; '.join(outside[:3])}"
                    + (f"; and {len(outside) - 3} more" if len(outside) > 3 else "")
                    + "; widen the box or pass allow_outside_box=True")

    def initial_state(self) -> dict:
        """The keyword arguments of :meth:`.diagram.NLinkDiagram.create_context` (and
        ``set_initial_state``) for this config's start: the one place the start is read."""
        vector = lambda x: None if x is None else np.array(x)  # noqa: E731
        return dict(q1=vector(self.q1), q1dot=vector(self.q1dot), q2=vector(self.q2),
                    q2dot=vector(self.q2dot), on_surface=self.start == "surface",
                    pretension=self.start == "rest")

    def outside_box(self) -> list[str]:
        """The true arm's parameters outside ``box`` (theta_r in the nominal arm's basis, J,
        and the stiffness: Case 3 K per joint, Case 2 k = K[0], Case 1 none: K is known);
        empty inside or without box."""
        if self.box is None:
            return []
        arm = self.true_arm if isinstance(self.true_arm, ArmParameters) else \
            ArmParameters.of(self.nominal_arm.rigid.regressor_model, self.true_arm)
        return outside_box(self.box, *arm.law_arguments(), case=self.gains.case)

    @property
    def n(self) -> int:
        """The number of joints."""
        return self.nominal_arm.n

    def to_dict(self) -> dict:
        """A JSON-ready description (the arms as their theta_r, J, K; see :meth:`record`)."""
        return self.record()

    def record(self, dead_zone: float | None = None) -> dict:
        """The description of the run in its summary (``Result.record``).

        ``arm``: the true arm with the keys every arm's record has
        (:func:`~flexjoint_drake.results.arm_record`: ``theta_r`` with the regressor's
        ``theta_r_names``, ``J``, ``K``); ``model`` (the arm's source file, if it has one),
        ``case``, the true and nominal ``theta_r`` (in the nominal arm's base-parameter
        basis), ``J`` [kg m^2], ``K`` [N m/rad], ``gains`` (``gamma_inv`` "auto" as the
        number used, :func:`.model.default_gamma_inv`), the start, the trajectories and
        disturbances (None: the builder's defaults). ``dead_zone``: the radius the built estimator uses
        (resolves ``gains.dead_zone="auto"``).
        """
        reg = self.nominal_arm.rigid.regressor_model
        n = self.n

        def arm(a):
            if isinstance(a, ArmParameters):
                return {"theta_r": a.theta_r[0].tolist(), "J": a.J[0].tolist(), "K": a.K[0].tolist()}
            return {"theta_r": np.asarray(reg.theta(a.rigid.lumped_parameters()), float).tolist(),
                    "J": np.asarray(a.J, float).tolist(),
                    "K": np.broadcast_to(np.asarray(a.K, float), (n,)).tolist()}

        true = arm(self.true_arm)
        gains = {k: _plain(v) for k, v in dataclasses.asdict(self.gains).items()}
        # the number(s) the builder uses, not "auto" (Case 1: the known K, the nominal arm's)
        gains["gamma_inv"] = _plain(self.gains.resolved_gamma_inv(
            np.broadcast_to(np.asarray(self.nominal_arm.K, float), (n,))))
        if dead_zone is not None:
            gains["dead_zone"] = float(dead_zone)
        return {
            "model": getattr(self.nominal_arm.rigid, "source", type(self.nominal_arm.rigid).__name__),
            "case": int(self.gains.case),
            "arm": arm_record(true["theta_r"], reg.names(), true["J"], true["K"]),
            "true_parameters": true,
            "nominal_parameters": arm(self.nominal_arm),
            "gains": gains,
            "initial_state": {"start": self.start,
                              **{name: list(getattr(self, name) or [0.0] * n)
                                 for name in ("q1", "q1dot")},
                              **({name: list(getattr(self, name) or default)
                                  for name, default in (("q2", self.q1 or [0.0] * n),
                                                        ("q2dot", [0.0] * n))}
                                 if self.start == "given" else {})},
            "theta_hat0": list(self.theta_hat0) if self.theta_hat0 is not None else None,
            "allow_outside_box": self.allow_outside_box,
            "outside_box": self.outside_box(),        # the true parameters outside the box
            "trajectories": (None if self.trajectories is None else
                             [dataclasses.asdict(t) for t in self.trajectories]),
            "disturbances": (None if self.disturbances is None else
                             [dataclasses.asdict(d) for d in self.disturbances]),
        }


def outside_box(box, theta_r, J, K, case: int = 2) -> list[str]:
    """One arm's parameters outside ``box`` (theta_r in the box's basis, J and the stiffness:
    a Case3Box's K per joint, an NLinkBox's k = K[0]; Case 1, K known, none: the builder
    requires the true K to be the controller's, :func:`.diagram.case1_stiffness`, and the box's
    k interval is unused), named with their values and intervals; empty inside. The one test
    of Assumption 1 for configs and studies."""
    if isinstance(box, Case3Box):
        return box.contains(theta_r, J, K)
    return box.contains(theta_r, J, box.k0 if case == 1 else float(np.ravel(K)[0]))


def _plain(x):
    """A JSON-ready gain value: arrays as lists, numbers as float, strings and None kept."""
    if x is None or isinstance(x, (str, bool)):
        return x
    arr = np.asarray(x)
    if arr.ndim == 0:
        v = arr.item()
        return v if isinstance(v, (int, str)) else (float(v) if math.isfinite(v) else None)
    return arr.astype(float).tolist()
