"""Rigid-link dynamics of n-joint revolute arms and their linear parametrisation.

The library layer under the n-link controllers (Kwan & Yeung 1993, Cases 1-3
on n links): D(q1), C(q1, q1') (Christoffel form, D' - 2C skew), G(q1) and

    D a + C(q1, q1') v + G = Y(q1, q1', v, a) theta          (Sec. 2.1)

derived by machine from the model, with no per-robot typing.

====================================  =============================================
what                                  where
====================================  =============================================
interface (n, D, C v, G, Y, theta)    base.RigidArm
closed-form planar 2-link (reference) planar.PlanarTwoLink, planar.planar_two_link_urdf
the paper's one-link arm (URDF, p=2)  pendulum.one_link_arm, pendulum.one_link_urdf
URDF / SDFormat arm via Drake         multibody.MultibodyArm (from_string, from_file)
7-joint iiwa-like arm (package data)  multibody.chain7_urdf_path, MultibodyArm.chain7
geometry + lumped parameters          chain.SerialChain
lumped regressor W (numpy, batched)   chain.lumped_regressor
base parameters, Y, theta             regressor.Regressor, regressor.base_parameters
Y', Y'' (exact), dY/dq                Regressor.jet, Regressor.dq (jet.JetOps)
Y theta and Y^T r without forming Y   Regressor.times, Regressor.transpose_times
D, C v, G of an estimate theta_hat    Regressor.mass_matrix/coriolis_times/gravity
motor inertia J, stiffness K (2.1)    flexible.FlexibleArm
one-sample fast path (optional       fast (CasADi SX virtual machine; numpy fallback;
CasADi)                               ``backend=Backend(...)``), Regressor.at_configuration
timings                               ``python -m flexjoint_drake.rigid.benchmark``
====================================  =============================================

Quick use::

    from flexjoint_drake.rigid import MultibodyArm
    arm = MultibodyArm.chain7()               # or MultibodyArm.from_file("arm.urdf")
    Y = arm.regressor(q, qdot, v, a)          # (..., 7, p), any batch shape
    tau = Y @ arm.theta()                     # = D a + C(q, q') v + G
"""

from .base import ModelError, RigidArm, inverse_dynamics
from .chain import LUMPED_NAMES, SerialChain, lumped_regressor
from .flexible import FlexibleArm
from .jet import JetOps
from .multibody import MultibodyArm, chain7_urdf_path
from .pendulum import one_link_arm, one_link_urdf
from .planar import PlanarTwoLink, PlanarTwoLinkParameters, planar_two_link_urdf
from .regressor import Regressor, base_parameters

__all__ = [
    "LUMPED_NAMES",
    "FlexibleArm",
    "JetOps",
    "ModelError",
    "MultibodyArm",
    "PlanarTwoLink",
    "PlanarTwoLinkParameters",
    "Regressor",
    "RigidArm",
    "SerialChain",
    "base_parameters",
    "chain7_urdf_path",
    "inverse_dynamics",
    "lumped_regressor",
    "one_link_arm",
    "one_link_urdf",
    "planar_two_link_urdf",
]
