"""Rigid-link dynamics and the machine-derived regressor (flexjoint_drake.rigid).

Tolerances: unless a test says otherwise, two double-precision evaluations of
the same O(1..100) quantity by different formulas agree to ~1e-14 relative
(tens of rounding errors of 1.1e-16); RTOL = 1e-11 leaves three orders of
margin and is still ten orders below any real modelling error (a wrong term
here is >= 1e-3 relative).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd

from flexjoint_drake.rigid import (
    FlexibleArm,
    ModelError,
    MultibodyArm,
    PlanarTwoLink,
    PlanarTwoLinkParameters,
    RigidArm,
    inverse_dynamics,
    planar_two_link_urdf,
)
from flexjoint_drake.rigid.chain import lumped_regressor

RTOL = 1e-11

PARAMS = PlanarTwoLinkParameters(m1=1.3, m2=0.8, l1=0.9, l2=0.7, lc1=0.4, lc2=0.35,
                                 I1=0.11, I2=0.07)


def close(actual, expected, rtol=RTOL):
    """|actual - expected| <= rtol * max(1, max|expected|) elementwise (see module docstring)."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    scale = max(1.0, float(np.max(np.abs(expected))))
    err = float(np.max(np.abs(actual - expected)))
    assert err <= rtol * scale, f"max error {err:.3g} > {rtol:.1g} * {scale:.3g}"


def points(n, count=20, seed=0):
    """Random (q, q', v, a), each (count, n)."""
    rng = np.random.default_rng(seed)
    return (rng.uniform(-math.pi, math.pi, (count, n)),) + tuple(rng.standard_normal((3, count, n)))


@pytest.fixture(scope="module")
def closed_form():
    return PlanarTwoLink(PARAMS)


@pytest.fixture(scope="module")
def urdf2():
    return MultibodyArm.from_string(planar_two_link_urdf(PARAMS))


@pytest.fixture(scope="module")
def chain7():
    return MultibodyArm.chain7()


def planar_two_link_sdf(p: PlanarTwoLinkParameters) -> str:
    """The planar arm as SDFormat, with link 2's frame deliberately *not* at its joint.

    Link 2's frame is offset 0.1 m along z and turned 0.5 rad about z from the
    joint; joint and inertial poses compensate, so the dynamics is the planar
    model's. This exercises a joint child frame M different from the body frame B.
    """
    t = 0.5
    cx, cy = p.lc2 * math.cos(t), -p.lc2 * math.sin(t)

    def inertial(pose, m, I):
        return (f"<inertial><pose>{pose}</pose><mass>{m!r}</mass><inertia>"
                f"<ixx>{0.1 * I!r}</ixx><iyy>{I!r}</iyy><izz>{I!r}</izz>"
                "<ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia></inertial>")

    return f"""<?xml version="1.0"?>
<sdf version="1.9">
  <model name="planar_sdf">
    <link name="base"/>
    <joint name="base_weld" type="fixed"><parent>world</parent><child>base</child></joint>
    <link name="link1">{inertial(f"{p.lc1!r} 0 0 0 0 0", p.m1, p.I1)}</link>
    <link name="link2">
      <pose>{p.l1!r} 0 0.1 0 0 {t}</pose>
      {inertial(f"{cx!r} {cy!r} -0.1 0 0 {-t}", p.m2, p.I2)}
    </link>
    <joint name="joint1" type="revolute">
      <parent>base</parent><child>link1</child>
      <axis><xyz>0 -1 0</xyz></axis>
    </joint>
    <joint name="joint2" type="revolute">
      <parent>link1</parent><child>link2</child>
      <pose>0 0 -0.1 0 0 {-t}</pose>
      <axis><xyz>0 -1 0</xyz></axis>
    </joint>
  </model>
</sdf>
"""


# ---- the closed form is self-consistent --------------------------------------------------

def test_closed_form_regressor_matches_its_dynamics(closed_form):
    q, qd, v, a = points(2)
    close(closed_form.regressor(q, qd, v, a) @ closed_form.theta(),
          inverse_dynamics(closed_form, q, qd, v, a))


def test_closed_form_skew_symmetry_by_finite_differences(closed_form):
    # D' along q' by a central difference (step h = 1e-5: truncation h^2 |D'''| ~ 1e-10,
    # rounding eps |D| / h ~ 1e-11, so 1e-8 bounds the error with margin).
    q, qd, _, _ = points(2, seed=1)
    h = 1e-5
    Ddot = (closed_form.mass_matrix(q + h * qd) - closed_form.mass_matrix(q - h * qd)) / (2 * h)
    N = Ddot - 2 * closed_form.coriolis_matrix(q, qd)
    close(N + np.swapaxes(N, -1, -2), 0 * N, rtol=1e-8)


# ---- URDF / SDFormat through Drake against the closed form -------------------------------

@pytest.mark.parametrize("fmt", ["urdf", "sdf"])
def test_drake_two_link_matches_closed_form(closed_form, urdf2, fmt):
    arm = urdf2 if fmt == "urdf" else MultibodyArm.from_string(planar_two_link_sdf(PARAMS), "sdf")
    assert arm.joint_names == ("joint1", "joint2")
    q, qd, v, _ = points(2, seed=2)
    close(arm.mass_matrix(q), closed_form.mass_matrix(q))
    close(arm.coriolis_times(q, qd, v), closed_form.coriolis_times(q, qd, v))
    close(arm.coriolis_matrix(q, qd), closed_form.coriolis_matrix(q, qd))
    close(arm.gravity(q), closed_form.gravity(q))
    close(arm.bias_term(q, qd), closed_form.coriolis_times(q, qd, qd))


def test_rotor_inertia_in_the_file_is_kept_out_of_D(closed_form):
    urdf = planar_two_link_urdf(PARAMS).replace(
        "<robot ", '<robot xmlns:drake="http://drake.mit.edu" ').replace("</robot>", """
  <transmission type="SimpleTransmission" name="t1">
    <actuator name="motor1">
      <drake:rotor_inertia value="0.01"/><drake:gear_ratio value="10"/>
    </actuator>
    <joint name="joint1"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
</robot>""")
    arm = MultibodyArm.from_string(urdf)
    close(arm.reflected_rotor_inertia, [0.01 * 10**2, 0.0])   # J_r N^2, reported
    q = points(2)[0]
    close(arm.mass_matrix(q), closed_form.mass_matrix(q))


# ---- the machine-derived regressor -------------------------------------------------------

@pytest.mark.parametrize("which", ["urdf2", "sdf2", "chain7"])
def test_machine_regressor_matches_drake_dynamics(which, urdf2, chain7, closed_form):
    arm = {"urdf2": urdf2, "chain7": chain7}.get(which) or MultibodyArm.from_string(
        planar_two_link_sdf(PARAMS), "sdf")
    q, qd, v, a = points(arm.n, seed=3)
    expected = inverse_dynamics(arm, q, qd, v, a)        # Drake: D a + C v + G
    close(arm.regressor(q, qd, v, a) @ arm.theta(), expected)
    if arm.n == 2:
        close(expected, inverse_dynamics(closed_form, q, qd, v, a))


def test_machine_regressor_matches_closed_form_regressor_values(urdf2, closed_form):
    # Different parametrisations (6 machine base parameters vs the textbook 5,
    # which assume the COM on the link line), same torques.
    q, qd, v, a = points(2, seed=4)
    close(urdf2.regressor(q, qd, v, a) @ urdf2.theta(),
          closed_form.regressor(q, qd, v, a) @ closed_form.theta())


@pytest.mark.parametrize("which, expected_p", [("urdf2", 6), ("chain7", 43)])
def test_base_parameter_reduction_rank(which, expected_p, urdf2, chain7):
    """p equals the rank of the lumped regressor; Y has full column rank p.

    Planar 2R: 6 = {Izz1 + m2 l1^2, Izz2, (m c)2 in the plane x2, m1 c1 + m2 l1, (m c)1 normal
    to the link}. chain7: 43 (7 per link minus the ones a vertical first axis and the
    chain's geometry remove), checked here against an SVD of fresh samples.
    """
    arm = {"urdf2": urdf2, "chain7": chain7}[which]
    R = arm.regressor_model
    assert R.n_theta == expected_p
    W = R.lumped(*points(arm.n, count=300, seed=5)).reshape(-1, 10 * arm.chain.n_bodies)
    # Columns of parameters that never act are 0 or rounding noise (~1e-15 of the largest
    # column): drop them before unit scaling, which would blow the noise up.
    norms = np.linalg.norm(W, axis=0)
    W = W[:, norms > 1e-10 * norms.max()]
    s = np.linalg.svd(W / np.linalg.norm(W, axis=0), compute_uv=False)
    # Unit-scaled columns: independent directions give singular values >= ~1e-3 for this
    # geometry; dependent ones are at rounding level (~1e-15 * sqrt(rows)). 1e-9 splits them.
    assert int(np.sum(s > 1e-9 * s[0])) == expected_p
    Y = R(*points(arm.n, count=300, seed=6)).reshape(-1, expected_p)
    sy = np.linalg.svd(Y / np.linalg.norm(Y, axis=0), compute_uv=False)
    assert sy[-1] > 1e-9 * sy[0]


def test_theta_groups_any_parameters_exactly(chain7):
    # Y theta(pi) = W pi for arbitrary (even unphysical) lumped vectors pi.
    R = chain7.regressor_model
    pi = np.random.default_rng(7).standard_normal(10 * chain7.chain.n_bodies)
    q, qd, v, a = points(7, seed=8)
    close(R(q, qd, v, a) @ R.theta(pi), lumped_regressor(R.chain, q, qd, v, a) @ pi)


def test_products_and_dynamics_from_theta(chain7):
    R = chain7.regressor_model
    q, qd, v, a = points(7, seed=9)
    r = np.random.default_rng(10).standard_normal((20, 7))
    th = R.theta()
    Y = R(q, qd, v, a)
    close(R.times(q, qd, v, a, th), Y @ th)
    close(R.transpose_times(q, qd, v, a, r), np.einsum("...np,...n->...p", Y, r))
    close(R.mass_matrix(q), chain7.mass_matrix(q))
    close(R.coriolis_times(q, qd, v), chain7.coriolis_times(q, qd, v))
    close(R.gravity(q), chain7.gravity(q))


def test_one_estimate_per_sample(chain7):
    # An ensemble: N points, each with its own theta_hat (batch axes broadcast).
    R = chain7.regressor_model
    q, qd, v, a = points(7, count=4, seed=18)
    th = R.theta() * (1.0 + 0.1 * np.random.default_rng(19).standard_normal((4, R.n_theta)))
    close(R.times(q, qd, v, a, th), np.einsum("knp,kp->kn", R(q, qd, v, a), th))
    close(R.mass_matrix(q, th)[2], R.mass_matrix(q[2], th[2]))


def test_christoffel_form_from_the_bias_term(chain7):
    # C(q, q') v is symmetric in (q', v) for the Christoffel form, and C(q, q') q' = c(q, q').
    q, qd, v, _ = points(7, seed=11)
    close(chain7.coriolis_times(q, qd, v), chain7.coriolis_times(q, v, qd))
    close(chain7.coriolis_times(q, qd, qd), chain7.bias_term(q, qd))


@pytest.mark.parametrize("which", ["urdf2", "chain7"])
def test_skew_symmetry_of_D_dot_minus_2C(which, urdf2, chain7):
    # Central difference of D along q' (h = 1e-5): truncation h^2 |D'''| <~ 1e-9 for these
    # arms, rounding eps |D| / h ~ 1e-11; 1e-7 relative bounds both with margin.
    arm = {"urdf2": urdf2, "chain7": chain7}[which]
    q, qd, _, _ = points(arm.n, count=5, seed=12)
    h = 1e-5
    Ddot = (arm.mass_matrix(q + h * qd) - arm.mass_matrix(q - h * qd)) / (2 * h)
    N = Ddot - 2 * arm.coriolis_matrix(q, qd)
    close(N + np.swapaxes(N, -1, -2), 0 * N, rtol=1e-7)


# ---- derivatives of Y ---------------------------------------------------------------------

def test_dY_dq_matches_autodiff(chain7):
    # Two exact derivatives (Taylor jets vs Drake's AutoDiffXd): agreement to rounding.
    R = chain7.regressor_model
    q, qd, v, a = (x[0] for x in points(7, seed=13))
    q_ad = np.array([AutoDiffXd(q[i], np.eye(7)[i]) for i in range(7)])
    Y_ad = R(q_ad, qd.astype(object), v.astype(object), a.astype(object))
    values = np.array([[y.value() for y in row] for row in Y_ad])
    grads = np.array([[y.derivatives() for y in row] for row in Y_ad])
    close(values, R(q, qd, v, a))
    close(R.dq(q, qd, v, a), grads)


def test_time_derivatives_of_Y_match_finite_differences(chain7):
    """Y', Y'' from jets along a polynomial trajectory vs central differences.

    Step h = 1e-3: the truncation error is h^2/6 |Y'''| (first) and h^2/12 |Y''''|
    (second) with |Y'''|, |Y''''| of order 1e3 here, i.e. <~ 1e-3; rounding adds
    eps |Y| / h^2 ~ 1e-8. rtol 1e-4 of max|Y''| ~ 1e2 covers both.
    """
    R = chain7.regressor_model
    rng = np.random.default_rng(14)
    cq, cv, ca = rng.standard_normal((3, 4, 7))       # cubic q(t); quadratic v(t), a(t)

    def at(t):
        q = cq[0] + cq[1] * t + cq[2] * t**2 / 2 + cq[3] * t**3 / 6
        qd = cq[1] + cq[2] * t + cq[3] * t**2 / 2
        return q, qd, cv[0] + cv[1] * t + cv[2] * t**2 / 2, ca[0] + ca[1] * t + ca[2] * t**2 / 2

    jet = R.jet(cq[:3], cq[1:], cv[:3], ca[:3])
    h = 1e-3
    Ym, Y0, Yp = (R(*at(s)) for s in (-h, 0.0, h))
    close(jet[0], Y0)
    close(jet[1], (Yp - Ym) / (2 * h), rtol=1e-4)
    close(jet[2], (Yp - 2 * Y0 + Ym) / h**2, rtol=1e-4)
    # Y'' is affine in the jerk q''' (row 2 of qdot's jet): its coefficient is the
    # bilinear part of Y with q' replaced by q''' (exact, so RTOL).
    no_jerk = R.jet(cq[:3], np.vstack([cq[1:3], 0 * cq[3]]), cv[:3], ca[:3])
    zero = np.zeros(7)
    jerk_part = R(cq[0], cq[3], cv[0], zero) - R(cq[0], zero, zero, zero)
    close(jet[2] - no_jerk[2], jerk_part)


def test_batched_jets_match_single_samples(chain7):
    # A batch takes the large-array path of the jet products; one sample the small one.
    R = chain7.regressor_model
    rows = np.random.default_rng(20).standard_normal((4, 3, 40, 7))
    batch = R.jet(*rows)
    for k in (0, 39):
        close(batch[:, k], R.jet(*rows[:, :, k]))
    close(R.dq(*rows[:, 0])[5], R.dq(*rows[:, 0, 5]))


def test_regressor_accepts_autodiff_scalars(urdf2):
    R = urdf2.regressor_model
    q, qd, v, a = (x[0] for x in points(2, seed=15))

    def ad(x):
        return np.array([AutoDiffXd(xi, [1.0]) for xi in x])

    Y = R(ad(q), ad(qd), ad(v), ad(a))
    assert Y.dtype == object and isinstance(Y[0, 0], AutoDiffXd)
    close(np.vectorize(lambda y: y.value())(Y), R(q, qd, v, a))


def test_batch_shapes_broadcast(chain7):
    R = chain7.regressor_model
    q, qd, v, a = points(7, count=6, seed=16)
    Y = R(q.reshape(2, 3, 7), qd[0], v.reshape(2, 3, 7), a.reshape(2, 3, 7))
    assert Y.shape == (2, 3, 7, R.n_theta)
    close(Y[1, 2], R(q[5], qd[0], v[5], a[5]))
    assert chain7.mass_matrix(q.reshape(2, 3, 7)).shape == (2, 3, 7, 7)


def test_arms_satisfy_the_protocol(closed_form, urdf2):
    assert isinstance(closed_form, RigidArm) and isinstance(urdf2, RigidArm)


# ---- flexible joints ----------------------------------------------------------------------

def test_flexible_arm_accelerations_satisfy_the_model(chain7):
    arm = FlexibleArm(chain7, J=np.full(7, 0.5), K=np.diag(np.arange(1.0, 8.0) * 100))
    q1, q1d, q2, u = points(7, seed=17)
    q1dd = arm.link_acceleration(q1, q1d, q2)
    close(inverse_dynamics(chain7, q1, q1d, q1d, q1dd), arm.K * (q2 - q1))      # (2.1)
    q2dd = arm.motor_acceleration(q1, q2, u, d=0.1)
    close(arm.J * q2dd + arm.K * (q2 - q1), u + 0.1)                           # (2.2)
    assert np.array_equal(FlexibleArm(chain7, J=np.ones(7), K=7.5).K, np.full(7, 7.5))


# ---- bad input: clear errors --------------------------------------------------------------

BASE_WELD = """  <joint name="base_weld" type="fixed">
    <parent link="world"/>
    <child link="base"/>
  </joint>
"""


def _urdf_variant(kind):
    u = planar_two_link_urdf(PARAMS)
    if kind == "floating":                    # root link 'base', no joint to the world
        return u.replace(BASE_WELD, "")
    if kind == "prismatic":
        u = u.replace('name="joint2" type="continuous"', 'name="joint2" type="prismatic"')
        return u.replace(
            '<axis xyz="0 -1 0"/>\n  </joint>\n</robot>',
            '<axis xyz="0 -1 0"/>\n    <limit lower="-1" upper="1" effort="1" velocity="1"/>\n'
            '  </joint>\n</robot>')
    if kind == "no_inertial":
        start = u.index('  <link name="link2">')
        end = u.index("</link>", start) + len("</link>")
        return u[:start] + '  <link name="link2"/>' + u[end:]
    if kind == "branch":
        return u.replace("</robot>", """  <link name="link3">
    <inertial>
      <mass value="1"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <joint name="joint3" type="continuous">
    <parent link="link1"/><child link="link3"/><axis xyz="0 0 1"/>
  </joint>
</robot>""")
    raise AssertionError(kind)


@pytest.mark.parametrize("kind, words", [
    ("prismatic", ["joint 'joint2'", "prismatic", "only revolute"]),
    ("no_inertial", ["link 'link2'", "joint 'joint2'", "mass > 0"]),
    ("branch", ["not a serial chain", "'joint2'", "'joint3'"]),
])
def test_bad_models_are_rejected_clearly(kind, words):
    with pytest.raises(ModelError) as err:
        MultibodyArm.from_string(_urdf_variant(kind))
    for w in words:
        assert w in str(err.value)


# ---- robot descriptions as they come: the root link welded to the world ------------------

def _chain7_as_shipped_by_vendors():
    """chain7 without its joint from 'world': root link 'link_0', as Drake's iiwa URDFs
    (drake_models, not available offline) have 'iiwa_link_0'."""
    from flexjoint_drake.rigid.multibody import chain7_urdf_path
    with open(chain7_urdf_path()) as f:
        text = f.read()
    weld = text[text.index('  <joint name="base_weld"'):text.index("</joint>") + len("</joint>\n")]
    assert '<parent link="world"/>' in weld and '<child link="link_0"/>' in weld
    return text.replace(weld, "")


def _mounted(weld_mount: bool = False):
    """The planar arm's 'base' fixed to a root link 'mount' through a fixed 'adapter', both
    fixed joints rotated and offset (so the two compose in one order only): which link is
    welded to the world decides how gravity falls on the arm."""
    to_world = ('  <joint name="mount_weld" type="fixed">\n    <parent link="world"/>\n'
                '    <child link="mount"/>\n  </joint>\n') if weld_mount else ""
    return _urdf_variant("floating").replace('  <link name="base"/>', f"""  <link name="mount"/>
  <link name="adapter"/>
  <link name="base"/>
{to_world}  <joint name="mount_adapter" type="fixed">
    <parent link="mount"/><child link="adapter"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.3 0.5 -0.2"/>
  </joint>
  <joint name="adapter_base" type="fixed">
    <parent link="adapter"/><child link="base"/>
    <origin xyz="0.05 0.4 -0.1" rpy="-0.4 0.2 0.7"/>
  </joint>""")


def _same_dynamics(arm, ref, n, rtol=RTOL):
    """D, C v and G of two RigidArms agree at random points (rtol: see each caller)."""
    q, qd, v, _ = points(n, count=6)
    close(arm.mass_matrix(q), ref.mass_matrix(q), rtol)
    close(arm.coriolis_times(q, qd, v), ref.coriolis_times(q, qd, v), rtol)
    close(arm.gravity(q), ref.gravity(q), rtol)


def test_a_root_link_without_world_joint_is_welded_by_default(chain7, closed_form):
    """An iiwa-style description (root link, no joint to 'world') loads with its root link
    welded at the world origin, reported, and has the dynamics of the explicitly welded file.

    Tolerance RTOL (module docstring): against the explicitly welded file, the same tree
    built from the same numbers (measured bitwise equal; RTOL only allows Drake to order the
    weld's arithmetic differently); against the closed form, different formulas."""
    arm = MultibodyArm.from_string(_chain7_as_shipped_by_vendors())
    assert arm.welded_base == "link_0" and arm.n == 7
    assert arm.base_note == "welded root link 'link_0' to the world"
    _same_dynamics(arm, chain7, 7)
    close(arm.theta(), chain7.theta())
    planar = MultibodyArm.from_string(_urdf_variant("floating"))
    assert planar.welded_base == "base"
    _same_dynamics(planar, closed_form, 2)
    assert chain7.welded_base is None and chain7.base_note is None    # attached: left as it is


def test_base_link_chooses_the_link_whose_frame_is_the_world_frame(closed_form):
    """Default: the root 'mount' is welded (the arm as a file welding 'mount' to 'world');
    base_link='base': the arm's 'base' frame is the world frame (the closed-form planar arm),
    through both rotated fixed joints.

    Tolerance RTOL (module docstring): Drake's numbers against the same plant or the closed
    form by different formulas; the composed fixed poses add a few roundings of O(1) numbers.
    The two choices differ by O(1) (gravity falls on the arm at another angle)."""
    default = MultibodyArm.from_string(_mounted())
    assert default.welded_base == "mount"
    _same_dynamics(default, MultibodyArm.from_string(_mounted(weld_mount=True)), 2)
    chosen = MultibodyArm.from_string(_mounted(), base_link="base")
    assert chosen.welded_base == "base"
    assert chosen.base_note == ("welded link 'base' to the world, as asked (root link 'mount' "
                                "is fixed to it)")
    _same_dynamics(chosen, closed_form, 2)
    q = points(2, count=6)[0]
    # G is O(10) N m here and the two bases are tilted ~0.5 rad apart: measured difference
    # 3.5 N m; 0.1 is well below it and ten orders above rounding.
    assert np.max(np.abs(default.gravity(q) - chosen.gravity(q))) > 0.1
    root = MultibodyArm.from_string(_mounted(), base_link="mount")      # the default, by name
    _same_dynamics(root, default, 2)


def test_an_sdformat_root_link_is_welded_at_its_pose_in_the_file(closed_form):
    """SDFormat places every link in the model frame: the default weld keeps the root link's
    <pose>, so the arm is the one authored (the closed form, as the file welding 'base' to
    'world'; a weld at the origin would tilt it by 0.4 rad); base_link='base' puts that
    link's frame at the world's instead.

    Tolerance RTOL (module docstring): the same plant, or the closed form by other formulas;
    the tilt the identity weld would give changes G by 4.5 N m (measured)."""
    weld = '<joint name="base_weld" type="fixed"><parent>world</parent><child>base</child></joint>'
    posed = planar_two_link_sdf(PARAMS).replace(
        '<link name="base"/>', '<link name="base"><pose>0.1 0 0.5 0 0.4 0</pose></link>')
    assert weld in posed
    arm = MultibodyArm.from_string(posed.replace(weld, ""), "sdf")
    assert arm.base_note == "welded root link 'base' to the world at its pose in the file"
    _same_dynamics(arm, MultibodyArm.from_string(posed, "sdf"), 2)
    _same_dynamics(arm, closed_form, 2)
    chosen = MultibodyArm.from_string(posed.replace(weld, ""), "sdf", base_link="base")
    X_WB = chosen.plant.GetBodyByName("base").EvalPoseInWorld(chosen.context)
    assert X_WB.IsExactlyIdentity()          # a weld at the identity: no arithmetic, exact


def test_weld_base_is_the_deprecated_name_of_base_link(closed_form):
    with pytest.warns(DeprecationWarning, match="base_link"):
        arm = MultibodyArm.from_string(_urdf_variant("floating"), weld_base="base")
    _same_dynamics(arm, closed_form, 2)
    with pytest.raises(ModelError, match="base_link or weld_base"):
        MultibodyArm.from_string(_urdf_variant("floating"), base_link="base", weld_base="base")


CART = """  <link name="cart">
    <inertial>
      <mass value="1"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
</robot>"""


@pytest.mark.parametrize("text, base_link, words", [
    # a mistyped name: did you mean, and the links that can be the base
    (_mounted(), "bsae", ["base_link (--base-link) 'bsae' is not a link", "did you mean 'base'",
                          "'mount', 'adapter', 'base'"]),
    # a link that a revolute joint moves cannot be welded (it would close a loop)
    (_mounted(), "link1", ["'link1' is moved by revolute joint 'joint1'", "'mount'"]),
    # two root links: which is the base is a guess
    (_urdf_variant("floating").replace("</robot>", CART), None,
     ["floating base", "2 links have no parent joint", "'base', 'cart'", "--base-link NAME"]),
    # naming one of them leaves the other free
    (_urdf_variant("floating").replace("</robot>", CART), "base",
     ["floating body", "'cart' still has no joint", "fixed joints"]),
    # a free body beside an arm attached to the world
    (planar_two_link_urdf(PARAMS).replace("</robot>", CART), None,
     ["floating body", "'cart'", "'base_weld'", "--base-link cart"]),
    # a file attached to the world already
    (planar_two_link_urdf(PARAMS), "base", ["attached to the world already", "'base_weld'",
                                            "leave it unset"]),
    (planar_two_link_urdf(PARAMS), "nope", ["'nope' is not a link", "attached to the world"]),
])
def test_a_base_that_cannot_be_welded_unambiguously_is_an_error(text, base_link, words):
    with pytest.raises(ModelError) as err:
        MultibodyArm.from_string(text, base_link=base_link)
    for w in words:
        assert w in str(err.value), str(err.value)


def test_a_built_plant_with_a_floating_base_is_rejected():
    """A plant given as built is not welded (the loader's job): its free joint is an error
    saying how to weld it."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModelsFromString(_urdf_variant("floating"), "urdf")
    plant.Finalize()
    with pytest.raises(ModelError, match="floating base: link 'base'.*WeldFrames"):
        MultibodyArm(plant)


def test_singular_mass_matrix_is_rejected():
    # Link 1 mass on the joint-1 axis with zero inertia and link 2 absent would be
    # singular; here: link 2 a point mass on joint 2's axis -> joint 2 moves no inertia.
    u = planar_two_link_urdf(PARAMS.replace(lc2=0.0))
    u = u.replace(f'ixx="{0.1 * PARAMS.I2!r}" iyy="{PARAMS.I2!r}" izz="{PARAMS.I2!r}"',
                  'ixx="0" iyy="0" izz="0"')
    with pytest.raises(ModelError, match="not positive definite.*'joint2'"):
        MultibodyArm.from_string(u)


@pytest.mark.parametrize("text, kw, words", [
    ("<robot", {}, ["could not parse"]),
    (planar_two_link_urdf(PARAMS), {"base_link": "nope"}, ["base_link", "'nope'"]),
    (planar_two_link_urdf(PARAMS), {"gravity": [0, -9.81]}, ["gravity", "3 finite"]),
])
def test_bad_load_arguments(text, kw, words):
    with pytest.raises(ModelError) as err:
        MultibodyArm.from_string(text, **kw)
    for w in words:
        assert w in str(err.value)


def test_missing_file():
    with pytest.raises(ModelError, match="no such model file"):
        MultibodyArm.from_file("/nonexistent/arm.urdf")


@pytest.mark.parametrize("call", [
    lambda arm: arm.mass_matrix(np.zeros(3)),
    lambda arm: arm.coriolis_times(np.zeros(2), np.zeros(2), np.zeros((4, 3))),
    lambda arm: arm.regressor(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(1)),
    lambda arm: arm.regressor_model.theta(np.zeros(5)),
])
def test_wrong_vector_lengths(urdf2, call):
    with pytest.raises(ModelError, match="entries"):
        call(urdf2)


def test_closed_form_wrong_length_and_bad_parameters(closed_form):
    with pytest.raises(ModelError, match="q must have 2 entries"):
        closed_form.mass_matrix([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="m2 must be > 0"):
        PlanarTwoLinkParameters(m2=-1.0)


@pytest.mark.parametrize("J, K, words", [
    (np.ones(6), np.ones(7), ["J (motor inertia)", "7 entries"]),
    (np.ones(7), np.ones(8), ["K (joint stiffness)", "7 entries"]),
    (np.ones(7), np.ones((7, 7)), ["K (joint stiffness)", "diagonal", "[0, 1]"]),
    (np.ones(7), np.ones((6, 6)), ["K (joint stiffness)", "7 x 7"]),
    (np.ones(7), -np.ones(7), ["K (joint stiffness)", "> 0", "entry 0"]),
    (np.ones(7), 0.0, ["K (joint stiffness)", "> 0"]),
    (np.r_[np.ones(6), 0.0], np.ones(7), ["J (motor inertia)", "> 0", "entry 6"]),
    (np.ones(7), np.r_[np.ones(6), np.nan], ["K (joint stiffness)", "finite"]),
    (1.0, np.ones(7), ["J (motor inertia)", "7 entries"]),
])
def test_flexible_parameters_are_validated(chain7, J, K, words):
    with pytest.raises(ModelError) as err:
        FlexibleArm(chain7, J=J, K=K)
    for w in words:
        assert w in str(err.value)


def test_flexible_arm_needs_a_rigid_arm():
    with pytest.raises(ModelError, match="RigidArm"):
        FlexibleArm(object(), J=[1.0], K=[1.0])


# ---- fast paths: one configuration for a batch, and the optional CasADi back end -----------
def test_at_configuration_equals_per_point_evaluation(chain7, urdf2):
    """Shared-q batches (kinematics once) give each point's Y and jet.

    The operations are the same, only broadcast, so the values agree to rounding:
    RTOL (module docstring).
    """
    from flexjoint_drake import Backend
    numpy = Backend("numpy")
    for arm in (urdf2, chain7):
        R, n = arm.regressor_model, arm.n
        rng = np.random.default_rng(30)
        qj = rng.standard_normal((3, n))
        rows = rng.standard_normal((3, 3, 5, n))
        Yj = R.at_configuration(qj, *rows, order=2)
        Y0 = R.at_configuration(qj[0], *rows[:, 0])
        th = R.theta()
        tau = R.times_at_configuration(qj[0], *rows[:, 0], th)
        for b in range(5):
            close(Yj[:, b], R.jet(qj, *rows[:, :, b], backend=numpy))
            close(Y0[b], R(qj[0], *rows[:, 0, b], backend=numpy))
            close(tau[b], R(qj[0], *rows[:, 0, b], backend=numpy) @ th)


def test_backend_selection():
    from flexjoint_drake import Backend
    from flexjoint_drake.rigid import fast
    with pytest.raises(ValueError, match="laws"):
        Backend("fortran")
    assert fast.for_regressor(MultibodyArm.from_string(planar_two_link_urdf()).regressor_model,
                              Backend("numpy")) is None


@pytest.mark.parametrize("which", ["urdf2", "chain7"])
def test_casadi_back_end_equals_numpy(which, urdf2, chain7):
    """The CasADi SX functions record the numpy code itself, so only the order of the
    floating-point sums differs: measured <= 3e-15 relative to the largest entry
    (2.4e-15 on chain7's mass-matrix regressor T, a difference of two Y evaluations);
    1e-12 (RTOL's 1e-11 would do too) leaves over two orders of margin and is far below
    any wrong term (>= 1e-3 relative).
    """
    from conftest import casadi_backend
    from flexjoint_drake import Backend
    from flexjoint_drake.nlink import model
    from flexjoint_drake.rigid import fast
    casadi = casadi_backend()
    arm = {"urdf2": urdf2, "chain7": chain7}[which]
    R, n = arm.regressor_model, arm.n
    x = np.random.default_rng(31).standard_normal((7, n))
    th = R.theta()
    calls = {"Y": lambda b: R(*x[:4], backend=b),
             "Y^T r": lambda b: R.transpose_times(*x[:5], backend=b),
             "jet": lambda b: R.jet(x[:3], x[1:4], x[2:5], x[3:6], backend=b),
             "mass_and_bias_regressors": lambda b: model.mass_and_bias_regressors(R, x[0], x[1], b),
             "mass_and_bias": lambda b: model.mass_and_bias(R, x[0], x[1], th, b),
             "reference_regressors": lambda b: model.reference_regressors(R, *x, backend=b)}
    for name, call in calls.items():
        ref = call(Backend("numpy"))
        got = call(casadi)
        ref, got = (ref if isinstance(ref, tuple) else (ref,)), (got if isinstance(got, tuple) else (got,))
        assert len(ref) == len(got), name
        for a, b in zip(ref, got):
            assert a.shape == b.shape, name
            close(b, a, rtol=1e-12)
    assert fast.for_regressor(R, casadi) is not None
