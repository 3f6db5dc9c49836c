"""The paper's one-link example (Section 3, Case 2) as an :class:`NLinkConfig`: n = 1, p = 2.

:func:`one_link_nlink_config` translates a :class:`~flexjoint_drake.config.KwanYeungConfig`
into the n-link run of the same plant, box, gains, trajectory, disturbance, start and
integration, on the pendulum of :mod:`flexjoint_drake.rigid.pendulum` (a 1-link URDF
with theta_r = [MgL, I], Y = [sin q1, a]). Run it with :func:`flexjoint_drake.simulate`:
the generic regressor laws then do what the one-link closed forms do.

What the translation maps, and where the two paths differ
---------------------------------------------------------
* theta: the one-link theta = [I/k, MgL/k] is theta_r[PAPER_ORDER] / k of the n-link
  estimate (the regressor orders m c before I); ``gamma_inv`` and ``theta_hat`` are
  permuted accordingly.
* box: PAPER_BOX (I, MgL, J, k intervals) is the NLinkBox theta_r x J x k; its
  nominal is the nominal arm's.
* F >= |f - f0|: the one-link F is |Psi| (A_z |z'| + A_g |cos q1 q1'|), the sum of the
  two parts' maxima over the box's vertices (model.jerk_deviation_coefficients);
  ``f_bound="vertices"`` is that formula (the n-link vertex bound for n = 1), and is the
  default here. The n-link default, ``"certified"``, is |Psi| L / (1 - dI/I0): another
  valid bound, never larger than the vertex one for n = 1 and smaller where z' and
  cos q1 q1' have the same sign, so k_s is smaller and the reaching phase longer
  (tests/test_one_link_as_nlink.py measures both).
* k_s, u, sigma, the disturbance bound, V: the same functions (sliding.SlidingController
  with per-joint values, the same DisturbanceSource; the monitor's V is the one-link V).
* start: the one-link InitialState (q1, q1', q2, q2', on_surface) is NLinkConfig's q1,
  q1dot and start "unloaded" (q2 = q1, q2' = 0, the paper's), "surface" (``on_surface``)
  or "given" (any other q2, q2').
* allow_outside_box: the same flag (a true plant outside the box is refused otherwise).
"""

from __future__ import annotations

import numpy as np

from ..config import ConfigError, KwanYeungConfig
from ..rigid.pendulum import PAPER_ORDER, one_link_arm
from .config import NLinkConfig
from .model import NLinkBox, NLinkGains

__all__ = ["one_link_nlink_config", "one_link_box", "PAPER_ORDER"]


def one_link_box(box) -> NLinkBox:
    """The one-link :class:`~flexjoint_drake.config.ParameterBox` as an NLinkBox on
    theta_r = [MgL, I] (same nominal, same intervals)."""
    nom, lo, hi = box.nominal, box.lower, box.upper
    return NLinkBox(theta0=[nom.MgL, nom.I], theta_lower=[lo.MgL, lo.I],
                    theta_upper=[hi.MgL, hi.I], J0=[nom.J], J_lower=[lo.J], J_upper=[hi.J],
                    k0=nom.k, k_lower=lo.k, k_upper=hi.k)


def _start(initial) -> dict:
    """The one-link InitialState as NLinkConfig's start fields (q1 and q1' are the links')."""
    links = dict(q1=(initial.q1,), q1dot=(initial.q1dot,))
    if initial.on_surface:
        return dict(links, start="surface")
    if initial.q2 == initial.q1 and initial.q2dot == 0.0:
        return dict(links, start="unloaded")
    return dict(links, start="given", q2=(initial.q2,), q2dot=(initial.q2dot,))


def one_link_nlink_config(config: KwanYeungConfig = KwanYeungConfig(), *,
                          f_bound: str = "vertices", L: float = 0.05) -> NLinkConfig:
    """The n-link (n = 1, p = 2) run of the one-link ``config`` (module doc).

    Parameters
    ----------
    config : KwanYeungConfig
        The one-link run (default: the paper's).
    f_bound : str
        NLinkGains.f_bound; default "vertices", the one-link example's F (module doc);
        "certified" is the n-link default.
    L : float
        Centre-of-mass distance of the pendulum URDF [m] (does not enter the dynamics).
    """
    if not isinstance(config, KwanYeungConfig):
        raise ConfigError(f"config must be a KwanYeungConfig, got {type(config).__name__}")
    g, box = config.gains, config.box
    theta_hat0 = None
    if config.initial.theta_hat is not None:
        theta_hat0 = tuple(np.asarray(config.initial.theta_hat, float)[PAPER_ORDER])
    gains = NLinkGains(lam=g.lam, k_D=g.k_D, gamma_inv=np.asarray(g.gamma_inv, float)[PAPER_ORDER],
                       phi=g.phi, delta=g.delta, eps=g.eps, switching=g.switching, case=2,
                       dead_zone=g.dead_zone, f_bound=f_bound)
    return NLinkConfig(true_arm=one_link_arm(config.plant, L), nominal_arm=one_link_arm(box.nominal, L),
                       gains=gains, box=one_link_box(box), trajectories=(config.trajectory,),
                       disturbances=(config.disturbance,), theta_hat0=theta_hat0,
                       simulation=config.simulation, allow_outside_box=config.allow_outside_box,
                       **_start(config.initial))

