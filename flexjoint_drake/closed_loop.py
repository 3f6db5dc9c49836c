"""One builder and one ``simulate`` for every closed loop.

=====================================  ===========================================  ==========================
config                                 diagram (:func:`build_closed_loop`)          run (:func:`simulate`)
=====================================  ===========================================  ==========================
:class:`~.config.KwanYeungConfig`      :func:`~.diagram.build_kwan_yeung_diagram`   :func:`~.simulation.simulate_kwan_yeung`
:class:`~.spong.SpongConfig`           :func:`~.spong.build_spong_diagram`          :func:`~.spong.simulate_spong`
:class:`~.nlink.NLinkConfig`           :func:`~.nlink.build_nlink_diagram`          :func:`~.nlink.simulate_nlink`
=====================================  ===========================================  ==========================

Every run returns the one :class:`~flexjoint_drake.results.Result`. This module is
the layer above the builders and runners (diagram, spong, simulation, nlink.diagram)
and below their users (cli, study, analysis, comparison); the functions in the table
stay the lower-level API.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .backend import Backend
from .config import ConfigError, KwanYeungConfig, chatter_step_of
from .diagram import KwanYeungDiagram, build_kwan_yeung_diagram
from .results import Result
from .simulation import simulate_kwan_yeung
from .spong import SpongConfig, SpongDiagram, build_spong_diagram, simulate_spong

if TYPE_CHECKING:
    from .nlink.config import NLinkConfig
    from .nlink.diagram import NLinkDiagram

__all__ = ["build_closed_loop", "simulate"]



def __getattr__(name: str):
    # CONFIG_TYPES, the configs build_closed_loop and simulate accept: NLinkConfig's module
    # (the n-link laws, Drake's multibody parser) is imported when first needed, not here
    if name == "CONFIG_TYPES":
        from .nlink.config import NLinkConfig
        return (KwanYeungConfig, SpongConfig, NLinkConfig)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _check_config(config) -> None:
    if isinstance(config, (KwanYeungConfig, SpongConfig)):
        return
    from .nlink.config import NLinkConfig
    if not isinstance(config, NLinkConfig):
        raise ConfigError(f"config must be a KwanYeungConfig, a SpongConfig or an NLinkConfig, "
                          f"got {type(config).__name__}")


def build_closed_loop(config, *, log_period: float | None = None,
                      backend: Backend | None = None
                      ) -> KwanYeungDiagram | SpongDiagram | NLinkDiagram:
    """Build the closed loop ``config`` describes; the diagram and handles to its systems.

    Parameters
    ----------
    config : KwanYeungConfig, SpongConfig or NLinkConfig
        The run. Anything else raises :class:`~flexjoint_drake.config.ConfigError`.
    log_period : float, optional
        Log the ports at this period [s]; None: no loggers, as the builders below
        (pass ``config.simulation.log_period`` for a diagram to hand to
        :func:`simulate` as ``system``).
    backend : Backend, optional
        The numeric route of the Kwan-Yeung laws (one link and n links); None:
        :meth:`Backend.default`. Spong's systems have one route: a backend for a
        SpongConfig raises ConfigError.

    Returns
    -------
    KwanYeungDiagram, SpongDiagram or NLinkDiagram
        ``diagram`` and the systems by role (``plant``, ``controller``,
        ``estimator``, ...), ``logs`` when ``log_period`` is given; a ``sign`` run
        logged more coarsely than its fixed step also logs its sliding port at every step
        (``step_log``: the min/max band of its chattering per log interval,
        :func:`~flexjoint_drake.config.chatter_step_of`).
    """
    _check_config(config)
    switching = getattr(getattr(config, "gains", None), "switching", "sat")
    step = None if log_period is None else chatter_step_of(config.simulation, switching, log_period)
    if isinstance(config, KwanYeungConfig):
        return build_kwan_yeung_diagram(config, log_period=log_period, backend=backend,
                                        chatter_step=step)
    if isinstance(config, SpongConfig):
        if backend is not None:
            raise ConfigError("backend: Spong's closed loop has one numeric route; pass "
                              "backend=None for a SpongConfig")
        return build_spong_diagram(config, log_period=log_period)
    from .nlink.diagram import build_nlink_diagram
    return build_nlink_diagram(config.true_arm, config.nominal_arm, box=config.box,
                               gains=config.gains, trajectories=config.trajectories,
                               disturbances=config.disturbances, theta_hat0=config.theta_hat0,
                               log_period=log_period, backend=backend, chatter_step=step)


def simulate(config=KwanYeungConfig(), *, name: str | None = None, system=None,
             backend: Backend | None = None, progress=None) -> Result:
    """Simulate one closed-loop run described by ``config``.

    Parameters
    ----------
    config : KwanYeungConfig, SpongConfig or NLinkConfig
        The run (default: the paper's one-link example). The integration and
        logging are ``config.simulation`` (t_final [s], integrator, accuracy,
        max_step [s], fixed_step [s], log_period [s], divergence bounds). Anything
        else raises :class:`~flexjoint_drake.config.ConfigError`.
    name : str, optional
        The run's name; default ``"kwan_yeung"``, ``"spong"``, or for n links
        ``config.name`` and else the diagram's (``kwan_yeung_nlink_case<c>``).
    system : diagram handles, optional
        A diagram from :func:`build_closed_loop` of this ``config`` with
        ``log_period=config.simulation.log_period``, reused (pydrake never frees a
        diagram of Python systems, so repeated runs should reuse one).
    backend : Backend, optional
        The numeric route (see :func:`build_closed_loop`) of the diagram built
        here; give ``system`` or ``backend``, not both.
    progress : callable, optional
        Called (e.g. ``print``) with a progress line every 5 s of wall time.

    Returns
    -------
    Result
        Logged signals ((T,) for one joint, (T, n) for n), the reaching time from
        the controller's witness function (n links: each joint's; the run's is the
        last), the divergence report, and ``summary()`` with the run contract.

    Notes
    -----
    N links: the initial state is ``config.initial_state()`` (``config.start`` from the
    links at ``config.q1`` with speeds ``config.q1dot``;
    :meth:`~flexjoint_drake.nlink.NLinkDiagram.create_context`); the
    ideal ``sign`` switching without a ``fixed_step`` runs at
    :data:`~flexjoint_drake.simulation.SIGN_FIXED_STEP`, as one link does. The
    summary's record is :meth:`~flexjoint_drake.nlink.NLinkConfig.record` (arm, model,
    case, true and nominal theta_r, J, K, gains with the dead-zone radius used).
    """
    _check_config(config)
    if system is not None and backend is not None:
        raise ConfigError("give system (already built) or backend (for the diagram built "
                          "here), not both")
    opts = config.simulation
    if system is None:
        system = build_closed_loop(config, log_period=opts.log_period, backend=backend)
    elif not system.logs:
        raise ConfigError("system has no loggers: build it with "
                          "build_closed_loop(config, log_period=config.simulation.log_period)")
    if isinstance(config, KwanYeungConfig):
        return simulate_kwan_yeung(config, name=name, system=system, progress=progress)
    if isinstance(config, SpongConfig):
        return simulate_spong(config, name=name or "spong", system=system, progress=progress)
    return _simulate_nlink(config, system, name, progress)


def _simulate_nlink(config: NLinkConfig, system: NLinkDiagram, name, progress) -> Result:
    from .nlink.diagram import simulate_nlink
    opts = config.simulation
    context = system.create_context(**config.initial_state())
    record = config.record(dead_zone=getattr(system.estimator, "dead_zone", None))
    record.update(system.controller_record())   # F's bound, Case 3's layer and D1 certificate
    result = simulate_nlink(system, opts.t_final, context, accuracy=opts.accuracy,
                            max_step=opts.max_step, integrator=opts.integrator,
                            bounds=opts.divergence, progress=progress, name=name or config.name,
                            record=record, fixed_step=opts.fixed_step)
    result.config = config
    return result
