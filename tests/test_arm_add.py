"""keyservo arm add on a tiny arm written here (never seen by the code), and the one-line refusals of bad arms and
bad rigs (keyservo/arm/)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.profiles import ProfileError, get_profile

# Four hinges (a yaw, then three pitches about parallel axes), two slide fingers, an actuator on a finger (which
# the scene must drop with the finger's joint), box visuals in group 1 over capsule collision geoms in group 3;
# the links' colour comes from a material (as in many arms' models), the rest from each geom's rgba.
TINY = """<mujoco model="tiny">
  <compiler angle="radian"/>
  <asset><material name="paint" rgba=".9 .6 .2 1"/></asset>
  <worldbody>
    <body name="base">
      <geom type="cylinder" size="0.06 0.03" pos="0 0 0.03" rgba=".3 .3 .3 1"/>
      <body name="turret" pos="0 0 0.06">
        <joint name="yaw" axis="0 0 1" range="-2 2"/>
        <geom type="cylinder" size="0.045 0.03" pos="0 0 0.03" rgba=".6 .6 .6 1"/>
        <body name="upper" pos="0 0 0.06">
          <joint name="lift" axis="0 1 0" range="-1.5 1.5"/>
          <geom type="box" size="0.03 0.035 0.12" pos="0 0 0.12" contype="0" conaffinity="0" group="1"
                material="paint"/>
          <geom type="capsule" size="0.025" fromto="0 0 0.03 0 0 0.21" group="3"/>
          <body name="fore" pos="0 0 0.24">
            <joint name="elbow" axis="0 1 0" range="-2.2 2.2"/>
            <geom type="box" size="0.025 0.03 0.1" pos="0 0 0.1" contype="0" conaffinity="0" group="1"
                  material="paint"/>
            <geom type="capsule" size="0.02" fromto="0 0 0.03 0 0 0.17" group="3"/>
            <body name="hand" pos="0 0 0.2">
              <joint name="wrist" axis="0 1 0" range="-2 2"/>
              <geom type="box" size="0.045 0.03 0.03" pos="0 0 0.03" rgba=".5 .5 .8 1"/>
              <body name="finger_l" pos="0.025 0 0.06">
                <joint name="finger_l_joint" type="slide" axis="1 0 0" range="0 0.02"/>
                <geom type="box" size="0.006 0.012 0.025" pos="0 0 0.025" rgba=".4 .4 .4 1"/>
              </body>
              <body name="finger_r" pos="-0.025 0 0.06">
                <joint name="finger_r_joint" type="slide" axis="-1 0 0" range="0 0.02"/>
                <geom type="box" size="0.006 0.012 0.025" pos="0 0 0.025" rgba=".4 .4 .4 1"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator><position joint="lift"/><position joint="finger_l_joint"/></actuator>
</mujoco>
"""


def _write(tmp_path: Path, text: str, name: str = "tiny.xml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "keyservo.cli", *args], capture_output=True, text=True,
                          timeout=600, env={**__import__("os").environ, "MUJOCO_GL": "egl"})


@pytest.fixture(scope="module")
def planar_rig(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("arm")
    mjcf = _write(tmp, TINY)
    out = _cli("arm", "add", "tiny", "--mjcf", str(mjcf), "--out", str(tmp / "rig"), "--planar")
    assert out.returncode == 0, out.stderr
    assert "held still: finger_l_joint, finger_r_joint" in out.stdout
    return tmp / "rig" / "tiny.toml"


def test_planar_rig_loads_and_drives_the_parallel_joints(planar_rig: Path) -> None:
    p = get_profile(str(planar_rig))
    assert p.joints == ("yaw", "lift", "elbow", "wrist")              # the fingers are held still
    assert p.active == ("lift", "elbow", "wrist")                     # the parallel axes
    assert p.out_of_plane == ("yaw",)
    assert len(p.markers) >= len(p.active) + 1 and p.control == tuple(range(len(p.markers)))
    assert p.markers[-1].body in ("hand", "finger_l", "finger_r")     # it ends at the end effector
    assert (planar_rig.parent / "tiny_home.png").is_file()
    text = planar_rig.read_text()
    mjcf = planar_rig.parent.parent / "tiny.xml"                     # outside the rig's folder: absolute
    assert re.search(rf'^mjcf = "{re.escape(str(mjcf))}"$', text, re.M)
    for lo, hi, h in zip(p.goal_low, p.goal_high, p.home_active):
        assert lo <= h <= hi                                          # home inside the box


def test_planar_rig_keeps_its_keypoints_seen_over_the_goal_box(planar_rig: Path) -> None:
    from keyservo.arm.add import check_rig
    from sim.scene import Scene, SceneSettings, sample_goal

    p = get_profile(str(planar_rig))
    report = check_rig(p, samples=60, seeds=(1, 2))
    assert min(report["fractions"]) >= 0.8, report["lines"]
    assert "seeds [1, 2] of [1, 2]" in report["lines"][1]
    with Scene(SceneSettings(profile=str(planar_rig))) as scene:
        assert scene.model.nu == 0                                    # the MJCF's actuators are dropped
        scene.set_q(p.home)
        assert not scene.in_collision()
        uv = scene.truth()
        d = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(len(uv)) * 1e3
        assert d.min() >= 15                                          # two detector cells apart
        sample_goal(scene, np.random.default_rng(3))
    assert "ArUco finds" in report["lines"][2] and " 0 of" not in report["lines"][2]


def test_3d_rig_drives_the_out_of_plane_joint_or_says_why(tmp_path: Path) -> None:
    mjcf = _write(tmp_path, TINY)
    out = _cli("arm", "add", "tiny3d", "--mjcf", str(mjcf), "--out", str(tmp_path / "rig"))
    assert out.returncode == 0, out.stderr
    p = get_profile(str(tmp_path / "rig" / "tiny3d.toml"))
    held = [j for j in ("yaw", "lift", "elbow", "wrist") if j not in p.active]
    for j in held:                                                    # every joint left out is said why
        assert f"{j}: held at home" in out.stdout
    assert set(p.active) >= {"lift", "elbow"}


def test_3d_joint_no_keypoint_sees_is_held(tmp_path: Path) -> None:
    # the fingers replaced by a last joint whose link is a small sphere: no plate fits on it, so no keypoint
    # sees that joint
    # a last joint whose link is a small sphere: no plate fits on it, so no keypoint sees that joint
    flange = ('<body name="flange" pos="0 0 0.06"><joint name="flange_joint" axis="0 1 0" range="-1 1"/>'
              '<geom type="sphere" size="0.004" rgba=".2 .2 .2 1"/></body>')
    start, end = TINY.index('<body name="finger_l"'), TINY.index("</body>\n            </body>\n          </body>")
    text = (TINY[:start] + flange + "\n" + TINY[end + len("</body>\n"):]).replace(
        '<position joint="finger_l_joint"/>', "")
    out = _cli("arm", "add", "flange", "--mjcf", str(_write(tmp_path, text)), "--out", str(tmp_path / "rig"))
    assert out.returncode == 0, out.stderr
    assert "flange_joint: held at home" in out.stdout
    p = get_profile(str(tmp_path / "rig" / "flange.toml"))
    assert "flange_joint" in p.joints and "flange_joint" not in p.active


def test_unlimited_joint_gets_a_working_range_and_the_sim_takes_it(tmp_path: Path) -> None:
    from services.robot_sim.sim import ArmSim

    text = TINY.replace('<joint name="yaw" axis="0 0 1" range="-2 2"/>', '<joint name="yaw" axis="0 0 1"/>')
    out = _cli("arm", "add", "free-yaw", "--mjcf", str(_write(tmp_path, text)), "--out", str(tmp_path / "rig"),
               "--active", "yaw", "lift", "elbow")
    assert out.returncode == 0, out.stderr
    assert "yaw: not limited in the model; working range [-3.14, 3.14]" in out.stdout
    p = get_profile(str(tmp_path / "rig" / "free-yaw.toml"))
    assert p.active == ("yaw", "lift", "elbow")
    sim = ArmSim(p)                                                   # an unlimited joint has no limit there
    q0 = sim.q
    sim.command(list(p.active), [0.2, 0.0, 0.0], 0.0)
    sim.advance(0.5)
    assert sim.q[0] - q0[0] > 0.02 and np.isfinite(sim.q).all()


def test_active_override_and_its_refusal(tmp_path: Path) -> None:
    mjcf = _write(tmp_path, TINY)
    out = _cli("arm", "add", "t", "--mjcf", str(mjcf), "--out", str(tmp_path / "a"), "--active", "lift", "nope")
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    assert "--active 'nope' is not a joint of the chain (yaw, lift, elbow, wrist)" in out.stderr


@pytest.mark.parametrize("text, message", [
    ("<mujoco><worldbody><body><geom size='0.1'", "does not load"),
    ("<mujoco><worldbody><body><freejoint/><geom size='0.1'/></body></worldbody></mujoco>",
     "has no hinge or slide joint"),
])
def test_bad_models_refused_in_one_line(tmp_path: Path, text: str, message: str) -> None:
    out = _cli("arm", "add", "bad", "--mjcf", str(_write(tmp_path, text)), "--out", str(tmp_path / "o"))
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert message in out.stderr
    assert not (tmp_path / "o" / "bad.toml").exists()


def test_planar_needs_parallel_axes(tmp_path: Path) -> None:
    text = TINY.replace('name="elbow" axis="0 1 0"', 'name="elbow" axis="1 0 0"').replace(
        'name="wrist" axis="0 1 0"', 'name="wrist" axis="0 0 1"')
    out = _cli("arm", "add", "p", "--mjcf", str(_write(tmp_path, text)), "--out", str(tmp_path / "o"), "--planar")
    assert out.returncode == 2 and "--planar: no two of the chain's joints" in out.stderr


def _edited(rig: Path, tmp_path: Path, old: str, new: str) -> Path:
    text = rig.read_text()
    assert old in text
    out = tmp_path / "edited" / rig.name
    out.parent.mkdir(exist_ok=True)
    mjcf = re.search(r'^mjcf = "(.*)"$', text, re.M).group(1)
    text = text.replace(f'mjcf = "{mjcf}"', f'mjcf = "{(rig.parent / mjcf).resolve()}"')
    out.write_text(text.replace(old, new, 1))
    return out


def test_rig_file_with_a_missing_field_is_refused(planar_rig: Path, tmp_path: Path) -> None:
    bad = _edited(planar_rig, tmp_path, "fovy = 42.0\n", "")
    with pytest.raises(ProfileError, match=r"camera\.fovy is missing"):
        get_profile(str(bad))
    out = _cli("arm", "check", str(bad))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "camera.fovy is missing" in out.stderr


def test_camera_that_sees_none_of_the_arm_is_refused(planar_rig: Path, tmp_path: Path) -> None:
    text = planar_rig.read_text()
    xy = re.search(r"^xyaxes = \[(.*)\]$", text, re.M).group(1)
    v = [float(x) for x in xy.split(",")]
    turned = [-v[0], -v[1], -v[2], v[3], v[4], v[5]]                 # the camera turned half about its up axis
    bad = _edited(planar_rig, tmp_path, f"xyaxes = [{xy}]", f"xyaxes = {turned}")
    out = _cli("arm", "check", str(bad))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "the camera sees none of the arm" in out.stderr


def test_keypoint_never_visible_is_refused(planar_rig: Path, tmp_path: Path) -> None:
    import mujoco

    p = get_profile(str(planar_rig))
    m = p.markers[0]
    flipped = np.zeros(4)
    mujoco.mju_mulQuat(flipped, np.asarray(m.quat), np.array([0.0, 1.0, 0.0, 0.0]))   # its face turned away
    bad = _edited(planar_rig, tmp_path, f"quat = {list(m.quat)}", f"quat = {flipped.tolist()}")
    out = _cli("arm", "check", str(bad))
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert f"keypoint {p.marker_names[0]} is never visible" in out.stderr


def test_existing_rig_file_is_kept(planar_rig: Path) -> None:
    before = planar_rig.read_text()
    out = _cli("arm", "add", "tiny", "--mjcf", str(planar_rig.parent.parent / "tiny.xml"), "--out",
               str(planar_rig.parent), "--planar")
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    assert out.stderr.startswith(f"keyservo arm add: error: {planar_rig} exists; give another NAME")
    assert planar_rig.read_text() == before


def test_rig_file_names_its_model_relative_only_from_inside_its_folder(tmp_path: Path) -> None:
    from keyservo.arm.add import mjcf_entry

    rig = tmp_path / "rigs" / "arm"
    assert mjcf_entry(str(rig / "model" / "arm.xml"), rig) == "model/arm.xml"      # they move together
    outside = str(tmp_path / "site-packages" / "arm.xml")
    assert mjcf_entry(outside, rig) == outside                                     # never ../../..
    assert mjcf_entry("pkg:robosuite/models/arm.xml", rig) == "pkg:robosuite/models/arm.xml"


def test_material_jitter_keeps_the_colours_an_arm_gets_from_its_materials(planar_rig: Path) -> None:
    """The tint starts from the colour each geom is drawn in: a link coloured by its material stays that colour
    (tinting MuJoCo's default geom rgba would draw it grey, and a detector trained on those frames misses the
    arm as it really looks)."""
    from sim.scene import Scene, SceneSettings

    p = get_profile(str(planar_rig))
    frames = []
    for jitter in (False, True):
        with Scene(SceneSettings(profile=str(planar_rig), markers=False, background="room",
                                 material_jitter=jitter)) as scene:
            scene.randomize(np.random.default_rng(4))
            scene.set_q(p.home)
            frames.append(scene.render())
    plain, tinted = frames
    arm = np.abs(plain.astype(int) - tinted.astype(int)).max(axis=2) > 0       # only the arm's look may change
    assert arm.mean() < 0.2
    links = (plain[..., 2] > 120) & (plain[..., 0] < 90)                       # the orange links (BGR)
    assert links.sum() > 200
    b, g, r = (tinted[links].astype(float).mean(0))
    assert r > 1.5 * b and g > 1.2 * b, (b, g, r)                              # still orange, not grey
