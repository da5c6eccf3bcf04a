"""Rig profiles: the built-in rigs of docs/rig-files.md, the built-in rig files, the loader's
one-line errors, round trips."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from common.profiles import (
    PROFILES,
    ArmSpec,
    MarkerSpec,
    Profile,
    ProfileError,
    builtin_dir,
    check_model,
    dump_rig,
    get_profile,
    load_rig,
)
from common.rig_toml import dumps

FIXTURE = Path(__file__).parent / "fixtures" / "builtin_profiles.json"
DESIGN_TABLE = {   # profile: (active joints, markers, control features)
    "panda-2j3kp": (("panda_joint2", "panda_joint4"), 4, 3),
    "panda-3j5kp": (("panda_joint2", "panda_joint4", "panda_joint6"), 5, 5),
    "panda-4j6kp": (("panda_joint1", "panda_joint2", "panda_joint4", "panda_joint6"), 8, 6),
    "planar3": (("planar_joint1", "planar_joint2", "planar_joint3"), 5, 5),
}


def test_profiles_match_the_design_table() -> None:
    assert set(PROFILES) == set(DESIGN_TABLE)
    for name, (active, n_markers, n_control) in DESIGN_TABLE.items():
        p = get_profile(name)
        assert p.name == name
        assert p.active == active
        assert len(p.markers) == n_markers
        assert len(p.control) == n_control


def test_the_built_in_rig_files_hold_the_profiles_the_code_defined_before() -> None:
    """Field by field, the exact floats: renders, truth and every figure stay as they were."""
    before = json.loads(FIXTURE.read_text())["profiles"]
    assert set(before) == set(PROFILES)
    for name, old in before.items():
        new = json.loads(json.dumps(dataclasses.asdict(get_profile(name))))
        camera = {k: new["camera"].pop(k) for k in ("width", "height")}
        assert camera == {"width": 480, "height": 480}
        for key in ("name", "joints", "active", "markers", "control", "home", "goal_low", "goal_high", "qdot_max",
                    "camera"):
            assert new[key] == old[key], (name, key)
        assert Path(new["arm"]["mjcf"]).name == ("planar3.xml" if old["arm"] == "planar3" else "panda.xml")


def test_each_built_in_rig_file_is_named_as_its_profile() -> None:
    files = sorted(builtin_dir().glob("*.toml"))
    assert [f.stem for f in files] == sorted(PROFILES)
    for f in files:
        assert PROFILES[f.stem].source == str(f) and PROFILES[f.stem].ref == f.stem


@pytest.mark.parametrize("name", sorted(DESIGN_TABLE))
def test_profile_fields_agree(name: str) -> None:
    p = get_profile(name)
    assert [m.id for m in p.markers] == list(range(len(p.markers)))
    assert all(0 <= c < len(p.markers) for c in p.control)
    assert len(p.home) == len(p.joints)
    assert len(p.goal_low) == len(p.goal_high) == len(p.active)
    assert all(lo < hi for lo, hi in zip(p.goal_low, p.goal_high))
    assert [p.joints[i] for i in p.active_index] == list(p.active)
    assert p.qdot_max > 0


@pytest.mark.parametrize("name", sorted(DESIGN_TABLE))
def test_markers_are_named_by_their_link(name: str) -> None:
    p = get_profile(name)
    assert len(set(p.marker_names)) == len(p.markers)
    for m in p.markers:
        assert m.body.endswith("_" + m.name.split("_")[0]), (m.name, m.body)   # link4_elbow sits on *_link4
        assert p.marker_index(m.name) == m.id
    assert p.control_names == tuple(p.marker_names[c] for c in p.control)


def test_control_keypoints_by_name() -> None:
    assert get_profile("panda-2j3kp").control_names == ("link4_elbow", "link5_forearm62", "link7_hand")
    assert get_profile("panda-2j3kp").control == (1, 2, 3)
    assert get_profile("panda-4j6kp").control == (2, 3, 4, 5, 6, 7)
    assert get_profile("panda-4j6kp").control_names[0] == "link2_upper_arm"
    with pytest.raises(ProfileError, match="no marker called 'link9'"):
        get_profile("planar3").marker_index("link9")


def test_panda_profiles_report_all_seven_arm_joints() -> None:
    for name in ("panda-2j3kp", "panda-3j5kp", "panda-4j6kp"):
        p = get_profile(name)
        assert Path(p.arm.mjcf) == builtin_dir() / "panda.xml" and p.arm.base == "panda_link0"
        assert p.joints == tuple(f"panda_joint{i}" for i in range(1, 8))
        assert "panda_joint1" in p.out_of_plane and not set(p.out_of_plane) & {"panda_joint2", "panda_joint4"}
    assert Path(get_profile("planar3").arm.mjcf) == builtin_dir() / "planar3.xml"
    assert get_profile("planar3").out_of_plane == ()


def test_unknown_profile_lists_the_valid_names() -> None:
    with pytest.raises(ProfileError, match="unknown profile 'x'; choose one of panda-2j3kp, panda-3j5kp, "
                                           "panda-4j6kp, planar3, or give a rig file's path"):
        get_profile("x")
    with pytest.raises(ProfileError, match=r"rig file .*nope\.toml: no such file"):
        get_profile("nope.toml")
    assert issubclass(ProfileError, ValueError)


def test_profiles_mapping_is_read_only() -> None:
    with pytest.raises(TypeError):
        PROFILES["mine"] = get_profile("planar3")  # type: ignore[index]
    with pytest.raises(dataclasses.FrozenInstanceError):
        get_profile("planar3").qdot_max = 9.0  # type: ignore[misc]


@pytest.mark.parametrize("change, message", [
    (dict(active=("planar_joint3", "planar_joint1")), "chain order"),
    (dict(active=("nope",)), "joints.active .* subset"),
    (dict(home=(0.0, 0.0)), "joints.home has 2 values"),
    (dict(goal_low=(0.0,)), "goal needs one"),
    (dict(goal_low=(1.0, 1.0, 1.0), goal_high=(0.0, 2.0, 2.0)), "below"),
    (dict(control=(0, 7)), "control"),
    (dict(markers=(MarkerSpec(1, "planar_link1", (0.0, 0.0, 0.0)),), control=(0,)), "marker ids"),
    (dict(qdot_max=0.0), "qdot_max"),
    (dict(markers=(MarkerSpec(0, "planar_link1", (0.0, 0.0, 0.0), name="a"),
                   MarkerSpec(1, "planar_link2", (0.0, 0.0, 0.0), name="a")), control=(0,)), "names"),
    (dict(arm=ArmSpec("", "world")), "arm.mjcf"),
    (dict(name="my rig"), "name 'my rig'"),
    (dict(out_of_plane=("elbow",)), "out_of_plane"),
])
def test_inconsistent_profile_raises(change: dict[str, object], message: str) -> None:
    fields = {f.name: getattr(get_profile("planar3"), f.name) for f in dataclasses.fields(Profile)}
    fields.update(change, source="")
    with pytest.raises(ProfileError, match=f"^profile '[^']+': .*{message}"):
        Profile(**fields)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------- rig files


@pytest.mark.parametrize("name", sorted(DESIGN_TABLE))
def test_a_profile_written_as_a_rig_file_loads_back_equal(name: str, tmp_path: Path) -> None:
    p = get_profile(name)
    path = tmp_path / "rig.toml"
    path.write_text(dump_rig(p))
    back = load_rig(path)
    assert back == p and back.source == str(path) and back.ref == str(path)
    assert tomllib.loads(path.read_text())["name"] == name


def _planar3_doc() -> dict:
    return tomllib.loads((builtin_dir() / "planar3.toml").read_text())


def _edit(doc: dict, path: str, value: object) -> dict:
    """``doc`` with the dotted ``path`` set to ``value`` (``...`` deletes it); ``keypoints.1.size`` indexes a list."""
    *parents, last = path.split(".")
    node = doc
    for part in parents:
        node = node[int(part)] if isinstance(node, list) else node[part]
    if value is ...:
        del node[int(last) if isinstance(node, list) else last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return doc


@pytest.mark.parametrize("path, value, says", [
    ("name", ..., "name is missing; add it (a non-empty string)"),
    ("camera", ..., "camera is missing; add it (the [camera] table)"),
    ("camera.fovy", "wide", "camera.fovy must be a finite number, got 'wide'"),
    ("camera.fovy", 190.0, "camera.fovy 190.0 must be a vertical field of view in (0, 180) degrees"),
    ("camera.width", 480.5, "camera.width must be an integer, got 480.5"),
    ("camera.pos", [0.0, 1.0], "camera.pos must be a list of 3 finite numbers, got [0.0, 1.0]"),
    ("camera.zoom", 2.0, "camera.zoom is not a rig-file key; the keys of camera are fovy, height, pos, width, xyaxes"),
    ("arm.mjcf", 3, "arm.mjcf must be a non-empty string, got 3"),
    ("arm.rename", {"a": 1}, "arm.rename must be a table of strings"),
    ("joints.active", ["planar_joint1", "elbow"],
     "joints.active ['planar_joint1', 'elbow'] must be a non-empty subset"),
    ("joints.home", [0.3, 0.9], "joints.home has 2 values for 3 joints; give one per reported joint"),
    ("joints.qdot_max", True, "joints.qdot_max must be a finite number, got True"),
    ("goal.planar_joint2", ..., "goal needs one [low, high] per active joint (planar_joint1, planar_joint2, "
                                "planar_joint3); it has 2 lows"),
    ("goal.planar_joint9", [0.0, 1.0], "goal.planar_joint9 is not an active joint; remove it, or add it"),
    ("goal.planar_joint2", [0.4], "goal.planar_joint2 must be a list of 2 finite numbers, got [0.4]"),
    ("goal.planar_joint2", [1.4, 0.4], "goal.planar_joint2 [1.4, 0.4]: every goal low must be below its high"),
    ("keypoints.1.body", ..., "keypoints[1].body is missing; add it (a non-empty string)"),
    ("keypoints.1.quat", [1.0, 1.0, 0.0, 0.0], "keypoints[1].quat [1.0, 1.0, 0.0, 0.0] must be a unit quaternion"),
    ("keypoints.2.name", "link1_mid", "control 'link2_far' is not a keypoint; the keypoints are link1_mid, "
                                      "link2_near, link1_mid"),
    ("keypoints", [], "keypoints must be one or more [[keypoints]] tables, got []"),
    ("control", ["link1_mid", "hand"], "control 'hand' is not a keypoint; the keypoints are link1_mid, link2_near"),
])
def test_a_bad_rig_file_gets_one_line_naming_the_field(path: str, value: object, says: str, tmp_path: Path) -> None:
    rig = tmp_path / "bad.toml"
    rig.write_text(dumps(_edit(_planar3_doc(), path, value)))
    with pytest.raises(ProfileError) as err:
        load_rig(rig)
    message = str(err.value)
    assert message.startswith(f"rig file {rig}: ") and says in message, message
    assert "\n" not in message


def test_keypoint_names_repeating_in_a_rig_file_get_one_line(tmp_path: Path) -> None:
    doc = tomllib.loads((builtin_dir() / "panda-2j3kp.toml").read_text())     # keypoint 0 is no control keypoint
    rig = tmp_path / "twice.toml"
    rig.write_text(dumps(_edit(doc, "keypoints.0.name", "link4_elbow")))
    with pytest.raises(ProfileError, match=rf"^rig file {rig}: keypoints: names \['link4_elbow', 'link4_elbow', "
                                           r"'link5_forearm62', 'link7_hand'\] repeat; name each keypoint once$"):
        load_rig(rig)


def test_unreadable_rig_files_get_one_line(tmp_path: Path) -> None:
    (tmp_path / "broken.toml").write_text("name = \n")
    for path, says in ((tmp_path / "broken.toml", "not a TOML file"), (tmp_path / "absent.toml", "cannot read it")):
        with pytest.raises(ProfileError, match=f"^rig file {path}: {says}") as err:
            load_rig(path)
        assert "\n" not in str(err.value)


def test_a_rig_file_by_path_reads_its_mjcf_beside_it_and_again_when_it_changes(tmp_path: Path) -> None:
    (tmp_path / "arm").mkdir()
    shutil.copy(builtin_dir() / "planar3.xml", tmp_path / "arm" / "capsules.xml")
    doc = _edit(_edit(_planar3_doc(), "arm.mjcf", "arm/capsules.xml"), "name", "tiny")
    rig = tmp_path / "tiny.toml"
    rig.write_text(dumps(doc))
    p = get_profile(str(rig))
    assert p.name == "tiny" and p.arm.mjcf == str(tmp_path / "arm" / "capsules.xml") and p.ref == str(rig)
    assert get_profile(str(rig)) is p                     # read once while the file stays as it is
    rig.write_text(dumps(_edit(doc, "joints.qdot_max", 0.25)))
    assert get_profile(str(rig)).qdot_max == 0.25


def test_check_model_names_what_the_mjcf_lacks() -> None:
    p = get_profile("planar3")
    joints = {"planar_joint1": (-1.6, 1.6), "planar_joint2": (-2.6, 2.6), "planar_joint3": None}
    bodies = {"world", "planar_link1", "planar_link2", "planar_link3"}
    check_model(p, "arm.xml", joints, bodies)
    cases = (({"planar_joint1": None}, bodies, "joints.reported 'planar_joint2' is not a hinge or slide joint of "
                                               "arm.xml; its joints are planar_joint1"),
             (joints, bodies - {"world"}, "arm.base 'world' is not a body of arm.xml"),
             (joints, bodies - {"planar_link2"}, "keypoints[1].body 'planar_link2' is not a body of arm.xml"),
             ({**joints, "planar_joint2": (0.5, 2.6)}, bodies, "goal.planar_joint2 [0.4, 1.4] leaves the joint's "
                                                                "range [0.5, 2.6]; narrow it"))
    for j, b, says in cases:
        with pytest.raises(ProfileError, match=f"^rig file {p.source}: ") as err:
            check_model(p, "arm.xml", j, b)
        assert says in str(err.value), str(err.value)


def test_reading_rigs_needs_no_mujoco(tiny_rig: Path) -> None:
    """detect, track and servo read rigs on hosts without MuJoCo: the loader imports none of it."""
    code = ("import sys; from common.profiles import get_profile; "
            f"p = get_profile({str(tiny_rig)!r}); get_profile('panda-4j6kp'); "
            "assert 'mujoco' not in sys.modules, 'mujoco imported'; print(p.name)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "tiny", out.stderr
