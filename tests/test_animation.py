"""flexjoint_drake.animation: Meshcat recordings, the static HTML page, strobe pictures."""

import base64
import re

import matplotlib
import numpy as np
import pytest
from pydrake.common.eigen_geometry import Quaternion
from pydrake.geometry import Meshcat, MeshcatParams
from pydrake.math import RotationMatrix

from flexjoint_drake.animation import animate_arm, arm_points, plot_arm_strobe
from flexjoint_drake.config import ConfigError
from flexjoint_drake.rigid import (
    MultibodyArm,
    PlanarTwoLinkParameters,
    planar_two_link_urdf,
)

matplotlib.use("Agg")
msgpack = pytest.importorskip("msgpack")     # comes with dask[distributed] (test extra)

P = PlanarTwoLinkParameters(l1=0.8, l2=0.6, lc1=0.4, lc2=0.3)
URDF = planar_two_link_urdf(P)
# Poses are computed in float64 from O(1) angles and lengths by a few products
# of rotations: they agree to rounding, a few 1e-16; 1e-12 leaves ample margin
# while any wrong joint, angle or frame would be off by O(0.1).
EXACT = 1e-12


@pytest.fixture(scope="module")
def meshcat():
    return Meshcat(MeshcatParams(host="localhost"))


def run(t_final=2.0, samples=201):
    t = np.linspace(0.0, t_final, samples)
    q = np.stack([0.8 * np.sin(1.3 * t), 0.5 * np.cos(2.1 * t) - 0.2], -1)
    return t, q


def animation_tracks(page):
    """{meshcat path: {".position"/".quaternion": (frames, k) array}} of the page's animation."""
    tracks = None
    for blob in re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", page):
        msg = msgpack.unpackb(base64.b64decode(blob))
        if msg.get("type") == "set_animation":
            tracks = {}
            for a in msg["animations"]:
                keys = {tr["name"]: tr["keys"] for tr in a["clip"]["tracks"]}
                tracks[a["path"]] = {
                    name: np.array([k["value"] for k in sorted(ks, key=lambda k: k["time"])])
                    for name, ks in keys.items()}
                for ks in keys.values():   # frame indices 0, 1, 2, ... with no gap
                    assert sorted(k["time"] for k in ks) == list(range(len(ks)))
    assert tracks is not None, "no animation in the page"
    return tracks


def track(tracks, prefix, body):
    (path,) = [p for p in tracks if p.startswith(f"/drake/{prefix}/") and p.endswith(f"/{body}")]
    return tracks[path]


def rotations(quaternions):
    # three.js stores quaternions as (x, y, z, w)
    unit = quaternions / np.linalg.norm(quaternions, axis=1)[:, None]
    return np.array([RotationMatrix(Quaternion(w, x, y, z)).matrix() for x, y, z, w in unit])


def closed_form_link2(q):
    """Pose of link 2's frame (at joint 2) for the URDF: x-z plane, axes -y."""
    q = np.atleast_2d(q)
    p = np.stack([P.l1 * np.cos(q[:, 0]), 0 * q[:, 0], P.l1 * np.sin(q[:, 0])], -1)
    R = np.array([RotationMatrix.MakeYRotation(-(a + b)).matrix() for a, b in q])
    return p, R


def test_static_html_is_self_contained_and_plays_the_run(meshcat, tmp_path):
    t, q = run()
    path = tmp_path / "run.html"
    anim = animate_arm(URDF, t, q, meshcat=meshcat, q_ghost=q + 0.1, html_path=path)
    page = path.read_text(encoding="utf-8")
    assert anim.html_path == str(path) and anim.geometry == "model"
    # The viewer's JavaScript alone is ~2.2 MB (measured 2.4 MB for this run).
    assert path.stat().st_size > 1_000_000
    assert not re.search(r"<script[^>]*\bsrc\s*=", page)          # scripts are inline
    assert not re.search(r"<link[^>]*\bhref\s*=\s*[\"']https?:", page)
    assert not re.search(r"import\s[^;]*from\s*[\"']https?:", page)
    tracks = animation_tracks(page)
    frames = len(anim.frame_times)
    assert frames == 61                       # 2 s at 30 frames/s, both ends
    for prefix, body in [("arm", "link1"), ("arm", "link2"), ("ghost", "link2")]:
        assert track(tracks, prefix, body)[".position"].shape == (frames, 3)
    # The file's <visual> geometry was sent (not the stick figure).
    assert "/drake/arm/planar_two_link/link2" in tracks


def test_recorded_poses_are_the_forward_kinematics_of_the_run(meshcat):
    t, q = run()
    qd = q[::-1].copy()
    anim = animate_arm(URDF, t, q, meshcat=meshcat, q_ghost=qd, realtime_rate=0.5, fps=20)
    # frames every realtime_rate / fps = 0.025 s of simulation time, to t[-1]
    np.testing.assert_allclose(np.diff(anim.frame_times), 0.025, rtol=1e-9)  # float steps
    assert anim.frame_times[0] == t[0] and anim.frame_times[-1] == t[-1]
    for j in range(2):           # linear interpolation of q1 at the frame times
        np.testing.assert_allclose(anim.q_frames[:, j], np.interp(anim.frame_times, t, q[:, j]),
                                   atol=EXACT)
    tracks = animation_tracks(anim.meshcat.StaticHtml())
    for prefix, qf in [("arm", anim.q_frames), ("ghost", anim.q_ghost_frames)]:
        tr = track(tracks, prefix, "link2")
        p, R = closed_form_link2(qf)
        np.testing.assert_allclose(tr[".position"], p, atol=EXACT)
        np.testing.assert_allclose(rotations(tr[".quaternion"]), R, atol=EXACT)
    assert not np.allclose(anim.q_frames, anim.q_ghost_frames)   # the ghost is its own run


def test_chain7_from_file_follows_the_plant_kinematics(meshcat):
    arm = MultibodyArm.chain7()
    t = np.linspace(0.0, 1.0, 11)
    q = 0.6 * np.sin(np.outer(t + 0.3, np.arange(1, 8)))
    anim = animate_arm(arm, t, q, meshcat=meshcat, fps=10)
    assert anim.geometry == "model"           # re-parsed from the file, with its <visual>s
    tracks = animation_tracks(anim.meshcat.StaticHtml())
    ctx = arm.plant.CreateDefaultContext()
    for body in ("link_3", "link_7", "tool"):
        tr = track(tracks, "arm", body)
        for k in (0, 4, 10):
            arm.plant.SetPositions(ctx, anim.q_frames[k])
            X = arm.plant.GetBodyByName(body).EvalPoseInWorld(ctx)
            np.testing.assert_allclose(tr[".position"][k], X.translation(), atol=EXACT)
            np.testing.assert_allclose(rotations(tr[".quaternion"][k:k + 1])[0],
                                       X.rotation().matrix(), atol=EXACT)


def test_arm_without_source_text_is_drawn_as_a_stick_figure(meshcat):
    t, q = run(1.0, 11)
    meshcat_out, html_path = animate_arm(MultibodyArm.from_string(URDF), t, q, meshcat=meshcat,
                                         fps=10)
    assert meshcat_out is meshcat and html_path is None
    tracks = animation_tracks(meshcat.StaticHtml())
    p, _ = closed_form_link2(np.array([np.interp(np.arange(11) / 10, t, q[:, j])
                                       for j in range(2)]).T)
    np.testing.assert_allclose(track(tracks, "arm", "link2")[".position"], p, atol=EXACT)


def test_new_meshcat_listens_on_localhost():
    anim = animate_arm(URDF, [0.0], [[0.1, 0.2]])
    assert anim.meshcat.web_url().startswith("http://localhost:")
    assert len(anim.frame_times) == 1


@pytest.mark.parametrize("change, name", [
    ({"q1": np.zeros((5, 2))}, "q1"),                     # wrong length
    ({"q1": np.zeros((11, 3))}, "q1"),                    # wrong joint count
    ({"q1": np.full((11, 2), np.nan)}, "q1"),
    ({"t": np.r_[0.0, np.linspace(0.0, 1.0, 10)]}, "t"),  # repeated time
    ({"t": np.r_[np.linspace(0.0, 1.0, 10), np.inf]}, "t"),
    ({"t": np.zeros((11, 1))}, "t"),
    ({"q_ghost": np.zeros((11, 1))}, "q_ghost"),
    ({"realtime_rate": 0.0}, "realtime_rate"),
    ({"fps": -1.0}, "fps"),
    ({"model": "/no/such/arm.urdf"}, "model"),
    ({"model": 42}, "model"),
    ({"meshcat": "localhost"}, "meshcat"),
])
def test_bad_inputs_name_the_parameter(change, name):
    t, q = run(1.0, 11)
    args = {"model": URDF, "t": t, "q1": q} | change
    with pytest.raises(ConfigError, match=rf"\b{name}\b"):
        animate_arm(args.pop("model"), args.pop("t"), args.pop("q1"), **args)


def test_strobe_draws_the_planar_arm_from_its_kinematics():
    t, q = run()
    times = [0.0, 0.7, 2.0]
    ax = plot_arm_strobe(URDF, t, q, times=times, tip=[P.l2, 0.0, 0.0])
    lines = [line for line in ax.get_lines()]
    assert len(lines) == len(times)
    for line, s in zip(lines, times):
        a, b = (np.interp(s, t, q[:, j]) for j in range(2))
        x = [0.0, P.l1 * np.cos(a), P.l1 * np.cos(a) + P.l2 * np.cos(a + b)]
        z = [0.0, P.l1 * np.sin(a), P.l1 * np.sin(a) + P.l2 * np.sin(a + b)]
        np.testing.assert_allclose(line.get_xdata(), x, atol=EXACT)
        np.testing.assert_allclose(line.get_ydata(), z, atol=EXACT)
    # default tip: twice the last link's centre of mass (lc2 = l2 / 2 here: the tip)
    np.testing.assert_allclose(arm_points(URDF, [0.0, 0.0])[-1], [P.l1 + P.l2, 0, 0],
                               atol=EXACT)
    with pytest.raises(ConfigError, match="planar"):
        plot_arm_strobe(MultibodyArm.chain7(), [0.0], np.zeros((1, 7)))
    with pytest.raises(ConfigError, match="times"):
        plot_arm_strobe(URDF, t, q, times=[3.0])
