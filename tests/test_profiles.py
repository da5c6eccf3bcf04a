"""Rig profiles: the table in docs/architecture.md ("Rigs and profiles"), internal consistency, named errors."""

from __future__ import annotations

import dataclasses

import pytest

from common.profiles import PROFILES, MarkerSpec, Profile, ProfileError, get_profile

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
        assert p.arm == "panda"
        assert p.joints == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert get_profile("planar3").arm == "planar3"


def test_unknown_profile_lists_the_valid_names() -> None:
    with pytest.raises(ProfileError, match="unknown profile 'x'; choose one of planar3, panda-2j3kp"):
        get_profile("x")
    assert issubclass(ProfileError, ValueError)


def test_profiles_mapping_is_read_only() -> None:
    with pytest.raises(TypeError):
        PROFILES["mine"] = get_profile("planar3")  # type: ignore[index]
    with pytest.raises(dataclasses.FrozenInstanceError):
        get_profile("planar3").qdot_max = 9.0  # type: ignore[misc]


@pytest.mark.parametrize("change, message", [
    (dict(active=("planar_joint3", "planar_joint1")), "chain order"),
    (dict(active=("nope",)), "subset"),
    (dict(home=(0.0, 0.0)), "home has 2 values"),
    (dict(goal_low=(0.0,)), "one value per active joint"),
    (dict(goal_low=(1.0, 1.0, 1.0), goal_high=(0.0, 2.0, 2.0)), "below"),
    (dict(control=(0, 7)), "control"),
    (dict(markers=(MarkerSpec(1, "planar_link1", (0.0, 0.0, 0.0)),), control=(0,)), "marker ids"),
    (dict(qdot_max=0.0), "qdot_max"),
    (dict(markers=(MarkerSpec(0, "planar_link1", (0.0, 0.0, 0.0), name="a"),
                   MarkerSpec(1, "planar_link2", (0.0, 0.0, 0.0), name="a")), control=(0,)), "names"),
    (dict(arm="ur5"), "arm"),
])
def test_inconsistent_profile_raises(change: dict[str, object], message: str) -> None:
    fields = {f.name: getattr(get_profile("planar3"), f.name) for f in dataclasses.fields(Profile)}
    fields.update(change)
    with pytest.raises(ProfileError, match=message):
        Profile(**fields)  # type: ignore[arg-type]
