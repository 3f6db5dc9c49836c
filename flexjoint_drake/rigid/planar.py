"""Closed-form planar 2-link arm: the reference model for the machine-derived ones.

Link i has mass m_i, length l_i, centre of mass at distance lc_i along the
link and inertia I_i about its centre of mass (axis normal to the plane).
q1 is measured from the horizontal, q2 relative to link 1, gravity g points
down in the plane. With c_i = cos q_i, c12 = cos(q1 + q2), s2 = sin q2
(Spong, Hutchinson & Vidyasagar, *Robot Modeling and Control*, Sec. 7.4):

    D = [[t1 + 2 t2 c2, t3 + t2 c2],
         [t3 + t2 c2,   t3        ]]
    C = t2 s2 [[-q2', -(q1' + q2')],      (Christoffel form: D' - 2C skew)
               [ q1',  0          ]]
    G = g [t4 c1 + t5 c12, t5 c12]

with the base parameters

    t1 = m1 lc1^2 + m2 (l1^2 + lc2^2) + I1 + I2,   t2 = m2 l1 lc2,
    t3 = m2 lc2^2 + I2,   t4 = m1 lc1 + m2 l1,   t5 = m2 lc2,

so D a + C v + G = Y(q, q', v, a) theta with theta = (t1 .. t5) and

    Y = [[a1, c2 (2 a1 + a2) - s2 (q2' v1 + (q1' + q2') v2), a2,      g c1, g c12],
         [0,  c2 a1 + s2 q1' v1,                           a1 + a2, 0,    g c12]].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import _finite, _positive, _Replaceable
from .base import joint_array, joint_arrays


@dataclass(frozen=True)
class PlanarTwoLinkParameters(_Replaceable):
    """Physical parameters of the planar 2-link arm (SI units).

    Parameters
    ----------
    m1, m2 : float
        Link masses [kg], > 0.
    l1, l2 : float
        Link lengths [m], > 0 (l2 only places the tip; it does not enter D, C, G).
    lc1, lc2 : float
        Distance of each link's centre of mass from its joint, along the link [m].
    I1, I2 : float
        Link inertias about their centres of mass, normal to the plane [kg m^2], > 0.
    g : float
        Gravitational acceleration [m/s^2] (0: horizontal plane).
    """

    m1: float = 1.0
    m2: float = 1.0
    l1: float = 1.0
    l2: float = 1.0
    lc1: float = 0.5
    lc2: float = 0.5
    I1: float = 1.0 / 12.0
    I2: float = 1.0 / 12.0
    g: float = 9.81

    def __post_init__(self):
        for name in ("m1", "m2", "l1", "l2", "I1", "I2"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        for name in ("lc1", "lc2", "g"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))


class PlanarTwoLink:
    """The closed-form planar 2-link arm as a :class:`~.base.RigidArm` (5 base parameters).

    Parameters
    ----------
    params : PlanarTwoLinkParameters
        The arm's physical parameters.
    """

    n = 2
    n_theta = 5
    joint_names = ("joint1", "joint2")
    theta_names = ("m1 lc1^2 + m2 (l1^2 + lc2^2) + I1 + I2", "m2 l1 lc2",
                   "m2 lc2^2 + I2", "m1 lc1 + m2 l1", "m2 lc2")

    def __init__(self, params: PlanarTwoLinkParameters | None = None):
        self.params = params if params is not None else PlanarTwoLinkParameters()

    def theta(self, params: PlanarTwoLinkParameters | None = None) -> np.ndarray:
        """(t1 .. t5) of ``params`` (None: this arm's)."""
        p = self.params if params is None else params
        return np.array([p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2) + p.I1 + p.I2,
                         p.m2 * p.l1 * p.lc2,
                         p.m2 * p.lc2**2 + p.I2,
                         p.m1 * p.lc1 + p.m2 * p.l1,
                         p.m2 * p.lc2])

    def mass_matrix(self, q) -> np.ndarray:
        q = joint_array("q", q, 2)
        t1, t2, t3, _, _ = self.theta()
        c2 = np.cos(q[..., 1])
        d12 = t3 + t2 * c2
        return np.stack([np.stack([t1 + 2 * t2 * c2, d12], -1),
                         np.stack([d12, np.full_like(c2, t3)], -1)], -2)

    def coriolis_matrix(self, q, qdot) -> np.ndarray:
        """C(q, q') in the Christoffel form, (..., 2, 2)."""
        q, qdot = joint_arrays(2, q=q, qdot=qdot)
        h = self.theta()[1] * np.sin(q[..., 1])
        w1, w2 = qdot[..., 0], qdot[..., 1]
        return np.stack([np.stack([-h * w2, -h * (w1 + w2)], -1),
                         np.stack([h * w1, 0.0 * h], -1)], -2)

    def coriolis_times(self, q, qdot, v) -> np.ndarray:
        v = joint_array("v", v, 2)
        return (self.coriolis_matrix(q, qdot) @ v[..., None])[..., 0]

    def gravity(self, q) -> np.ndarray:
        q = joint_array("q", q, 2)
        _, _, _, t4, t5 = self.theta()
        g = self.params.g
        c12 = np.cos(q[..., 0] + q[..., 1])
        return np.stack([g * (t4 * np.cos(q[..., 0]) + t5 * c12), g * t5 * c12], -1)

    def regressor(self, q, qdot, v, a) -> np.ndarray:
        """The hand-derived Y of the module docstring, (..., 2, 5)."""
        q, qdot, v, a = joint_arrays(2, q=q, qdot=qdot, v=v, a=a)
        g = self.params.g
        c1, c2, s2 = np.cos(q[..., 0]), np.cos(q[..., 1]), np.sin(q[..., 1])
        c12 = np.cos(q[..., 0] + q[..., 1])
        w1, w2 = qdot[..., 0], qdot[..., 1]
        v1, v2 = v[..., 0], v[..., 1]
        a1, a2 = a[..., 0], a[..., 1]
        zero = 0.0 * a1
        row1 = [a1, c2 * (2 * a1 + a2) - s2 * (w2 * v1 + (w1 + w2) * v2), a2, g * c1, g * c12]
        row2 = [zero, c2 * a1 + s2 * w1 * v1, a1 + a2, zero, g * c12]
        return np.stack([np.stack(row1, -1), np.stack(row2, -1)], -2)


def planar_two_link_urdf(params: PlanarTwoLinkParameters | None = None,
                         name: str = "planar_two_link") -> str:
    """URDF text of the planar 2-link arm, for Drake's parser.

    Drake's gravity is -z, so the arm moves in the world x-z plane: both
    joints turn about -y (positive q lifts the arm), links point along their
    x axis, and at q = 0 the arm is horizontal along +x. The link frames sit
    at the joints. The inertia normal to the plane (here about y) is I_i;
    the two in-plane ones (never excited) are set to plausible values that
    keep the inertia physically valid. Drake's default gravity is 9.81 m/s^2;
    for another ``params.g`` load with ``MultibodyArm.from_string(...,
    gravity=[0, 0, -g])``.
    """
    p = params if params is not None else PlanarTwoLinkParameters()

    def link(label, m, lc, I, length, rgba):
        # The <visual> elements only draw the link (a bar from its joint along
        # x, and a disc on the joint axis); they do not enter the dynamics.
        r = 0.04 * max(p.l1, p.l2)
        return f"""  <link name="{label}">
    <inertial>
      <origin xyz="{lc!r} 0 0"/>
      <mass value="{m!r}"/>
      <inertia ixx="{0.1 * I!r}" iyy="{I!r}" izz="{I!r}" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="{0.5 * length!r} 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="{r!r}" length="{length!r}"/></geometry>
      <material name="{label}_color"><color rgba="{rgba}"/></material>
    </visual>
    <visual>
      <origin rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="{1.6 * r!r}" length="{3.0 * r!r}"/></geometry>
      <material name="{label}_joint_color"><color rgba="0.25 0.25 0.3 1"/></material>
    </visual>
  </link>"""

    def joint(label, parent, child, x):
        return f"""  <joint name="{label}" type="continuous">
    <parent link="{parent}"/>
    <child link="{child}"/>
    <origin xyz="{x!r} 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>"""

    return "\n".join([
        '<?xml version="1.0"?>',
        f'<robot name="{name}">',
        '  <link name="base"/>',
        '  <joint name="base_weld" type="fixed">',
        '    <parent link="world"/>',
        '    <child link="base"/>',
        '  </joint>',
        link("link1", p.m1, p.lc1, p.I1, p.l1, "0.95 0.5 0.1 1"),
        link("link2", p.m2, p.lc2, p.I2, p.l2, "0.2 0.5 0.9 1"),
        joint("joint1", "base", "link1", 0.0),
        joint("joint2", "link1", "link2", p.l1),
        '</robot>',
        ''])
