"""Shared runs and numerical helpers for the tests.

Simulations are the expensive part of the suite; each distinct run is made
once per session here and reused by every test that reads it.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from flexjoint_drake import (InitialState, KwanYeungConfig, NOMINAL, Gains,  # noqa: E402
                             SimulationOptions, simulate)


def numpy_backend():
    """The numpy route of the laws (the reference), kernels as the default backend's."""
    from flexjoint_drake import Backend
    return Backend("numpy", kernels=Backend.default().kernels)


def casadi_backend():
    """The CasADi route the tests compare with numpy: compiled where a C compiler exists,
    else the virtual machine (kernels as the default's); skips without casadi."""
    pytest.importorskip("casadi")
    from flexjoint_drake.backend import Backend, find_compiler
    return Backend("compiled" if find_compiler() else "casadi-vm",
                   kernels=Backend.default().kernels)


def mirrored_context(system, context):
    """A context of ``system`` (a diagram built like the one of ``context``, e.g. on another
    backend) with ``context``'s time and continuous state (parameters: the defaults)."""
    ctx = system.diagram.CreateDefaultContext()
    ctx.SetTime(context.get_time())
    ctx.SetContinuousState(context.get_continuous_state_vector().CopyToVector())
    return ctx


def central_difference(t, x):
    """Central difference of x(t) at the interior samples (t[1:-1])."""
    return (x[2:] - x[:-2]) / (t[2:] - t[:-2])


def central_difference_error_bound(t, x, safety=4.0):
    """Pointwise bound on the truncation error of :func:`central_difference`.

    For a central difference with step h the error is h^2/6 |x'''(xi)| for some
    xi within one step. x''' is estimated from the samples themselves (third
    differences) and its largest magnitude within two samples either side is
    taken; ``safety`` covers the estimate's own error.
    """
    h = np.diff(t).mean()
    x3 = np.abs(np.diff(x, 3)) / h**3           # ~ |x'''| at t[1.5 .. n-2.5]
    x3 = np.concatenate(([x3[0]], x3, [x3[-1]]))  # align with the interior samples
    x3 = x3[: len(t) - 2]
    local = np.max(np.stack([np.roll(x3, s) for s in (-2, -1, 0, 1, 2)]), axis=0)
    return safety * h**2 / 6.0 * local


@pytest.fixture(scope="session")
def paper_run():
    """The paper's example from the all-zero state (the default configuration)."""
    return simulate(KwanYeungConfig())


@pytest.fixture(scope="session")
def surface_run():
    """Started on the sliding surface with the link on the trajectory (sat switching)."""
    return simulate(KwanYeungConfig(initial=InitialState(q1dot=1.0, on_surface=True)),
                    name="on_surface")


@pytest.fixture(scope="session")
def fine_reaching_run():
    """First 4 s of the paper's run, logged every 1 ms (for finite differences)."""
    cfg = KwanYeungConfig(simulation=SimulationOptions(t_final=4.0, log_period=1e-3, accuracy=1e-8))
    return simulate(cfg, name="fine")


@pytest.fixture(scope="session")
def nominal_fine_run():
    """As fine_reaching_run, with the true plant equal to the nominal model."""
    cfg = KwanYeungConfig(plant=NOMINAL,
                          simulation=SimulationOptions(t_final=4.0, log_period=1e-3, accuracy=1e-8))
    return simulate(cfg, name="nominal")


def sign_surface_config(h: float, t_final: float = 2.0) -> KwanYeungConfig:
    """Ideal sgn switching, started on the surface 0.2 rad off the trajectory, fixed step h."""
    return KwanYeungConfig(
        gains=Gains(switching="sign"),
        initial=InitialState(q1=0.2, q1dot=1.0, on_surface=True),
        simulation=SimulationOptions(t_final=t_final, log_period=0.01, fixed_step=h))


def planar_two_link_arms():
    """(nominal, true, box) of the planar 2-link tests: nominal K = 20 I, true arm with link
    masses +2 %, link-1 inertia 0.085, J +3 %, K = 21 I; a +/-3 % base-parameter box.

    +/-3 % on the base parameters: at q2 = 0 the planar D is poorly conditioned, and
    +/-10 % vertices give det D 3x smaller than nominal, i.e. a far larger (but valid) F.
    """
    from flexjoint_drake.nlink import NLinkBox
    from flexjoint_drake.rigid import (FlexibleArm, MultibodyArm, PlanarTwoLinkParameters,
                                       planar_two_link_urdf)
    nom = PlanarTwoLinkParameters()
    true = nom.replace(m1=1.02, m2=1.02, I1=0.085)
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(nom)), J=[1.0, 1.0], K=20.0)
    true = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(true)), J=[1.03, 1.03], K=21.0)
    box = NLinkBox.around(nominal.rigid.theta(), nominal.J, 20.0, theta_rel=0.03, J_rel=0.05,
                          k_rel=0.1)
    return nominal, true, box
