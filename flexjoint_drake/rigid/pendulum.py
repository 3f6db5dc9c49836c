"""The paper's one-link arm (Section 3) as an n = 1 arm of the n-link path.

Kwan & Yeung's example (3.1a) is a pendulum, I q1'' + MgL sin q1 = k (q2 - q1):
D = I, C = 0, G = MgL sin q1, q1 = 0 hanging down. Here it is a one-link URDF loaded
by :class:`~.multibody.MultibodyArm`, so the generic regressor, jets, F bounds and the
n-link systems run on it unchanged:

* the link's frame is pitched so that its x axis points down at q1 = 0 and its centre
  of mass lies on that axis at distance L: lumped m cx = m L, m cz = 0;
* gravity is 1 m/s^2 (``MultibodyArm.from_string(..., gravity=[0, 0, -1])``), so
  m L *is* the paper's MgL (mass m = MgL / L) and the gravity column of Y is sin q1;
* ``link1.mcz`` is declared known zero (:meth:`MultibodyArm.assume_zero`), which
  leaves p = 2 base parameters, in the regressor's order (m c before I)

      theta_r = [MgL, I],   Y(q1, q1', v, a) = [sin q1, a],

  the paper's theta = [I/k, MgL/k] and Y = [a, sin q1] with the two entries swapped
  (:data:`PAPER_ORDER` maps one onto the other). Without the known zero a URDF link
  has three base parameters (m cx, m cz, Iyy): a centre of mass off the link's axis
  would also act through cos q1.

The inertia about the joint is I = Icm + m L^2; L (default 0.05 m) only has to keep
Icm > 0 (m L^2 = MgL L <= I), it does not enter D, C, G.
"""

from __future__ import annotations

import numpy as np

from ..config import PlantParameters, ConfigError
from .flexible import FlexibleArm
from .multibody import MultibodyArm

__all__ = ["one_link_urdf", "one_link_arm", "PAPER_ORDER"]

#: theta_paper = theta_r[PAPER_ORDER] / k: the base parameters [MgL, I] of
#: :func:`one_link_arm` in the paper's order [I, MgL] (an involution: also the way back).
PAPER_ORDER = np.array([1, 0])


def one_link_urdf(I: float, MgL: float, L: float = 0.05, name: str = "kwan_yeung_one_link") -> str:
    """URDF text of the pendulum with inertia ``I`` about the joint [kg m^2] and
    gravity moment ``MgL`` [N m] at 1 m/s^2 gravity (module doc)."""
    if not (L > 0.0 and MgL >= 0.0 and I > 0.0):
        raise ConfigError(f"need I > 0, MgL >= 0, L > 0, got I={I}, MgL={MgL}, L={L}")
    m = MgL / L if MgL > 0.0 else 1.0
    lc = L if MgL > 0.0 else 0.0
    Icm = I - m * lc ** 2
    if not Icm > 0.0:
        raise ConfigError(f"L = {L} is too long for I = {I}, MgL = {MgL}: the inertia about the "
                          f"centre of mass I - MgL L would be {Icm} (take L < I / MgL)")
    # Rotation about the link's own x axis (the pendulum's long axis) is never excited;
    # ixx = Icm / 10 keeps the rotational inertia physically valid (triangle inequality).
    return f"""<?xml version="1.0"?>
<robot name="{name}">
  <link name="base"/>
  <joint name="base_weld" type="fixed">
    <parent link="world"/>
    <child link="base"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="{lc!r} 0 0"/>
      <mass value="{m!r}"/>
      <inertia ixx="{0.1 * Icm!r}" iyy="{Icm!r}" izz="{Icm!r}" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <joint name="joint1" type="continuous">
    <parent link="base"/>
    <child link="link1"/>
    <origin rpy="0 1.5707963267948966 0"/>
    <axis xyz="0 1 0"/>
  </joint>
</robot>
"""


def one_link_arm(plant: PlantParameters, L: float = 0.05) -> FlexibleArm:
    """The one-link flexible arm of ``plant`` (I, J, MgL, k) as a :class:`FlexibleArm`
    whose rigid part is the :func:`one_link_urdf` pendulum with p = 2 (module doc)."""
    if not isinstance(plant, PlantParameters):
        raise ConfigError(f"plant must be a PlantParameters, got {type(plant).__name__}")
    rigid = MultibodyArm.from_string(one_link_urdf(plant.I, plant.MgL, L), gravity=[0.0, 0.0, -1.0])
    rigid.assume_zero(["link1.mcz"])
    return FlexibleArm(rigid, J=[plant.J], K=plant.k)
