"""The simulated rig: rendering, markers, truth against OpenCV, the truth Jacobian, goal sampling."""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from common.profiles import ProfileError, builtin_dir, get_profile  # noqa: E402
from common.rig_toml import dumps  # noqa: E402
from sim.scene import (  # noqa: E402
    BackgroundError,
    CameraOffsetError,
    Scene,
    SceneError,
    SceneSettings,
    check_background,
    marker_texture,
    parse_camera_offset,
    sample_goal,
)

PANDA = ("panda-2j3kp", "panda-3j5kp", "panda-4j6kp")
SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)


def _detector() -> cv2.aruco.ArucoDetector:
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                   cv2.aruco.DetectorParameters())


def _aruco_centres(image: np.ndarray) -> dict[int, np.ndarray]:
    """id -> intersection of the quad's diagonals, corners refined with cornerSubPix."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids, _ = _detector().detectMarkers(gray)
    out: dict[int, np.ndarray] = {}
    for quad, i in zip(corners, [] if ids is None else ids.ravel()):   # OpenCV 5: empty, not None
        c = cv2.cornerSubPix(gray, quad.reshape(4, 1, 2).astype(np.float32), (2, 2), (-1, -1), SUBPIX)
        p0, p1, p2, p3 = c.reshape(4, 2).astype(float)
        t = np.linalg.solve(np.column_stack([p2 - p0, p1 - p3]), p1 - p0)
        out[int(i)] = p0 + t[0] * (p2 - p0)
    return out


@pytest.fixture(scope="module")
def planar() -> Scene:
    with Scene(SceneSettings(profile="planar3")) as scene:
        yield scene


@pytest.fixture(scope="module")
def panda() -> Scene:
    with Scene(SceneSettings(profile="panda-3j5kp")) as scene:
        yield scene


# ---- settings

@pytest.mark.parametrize("kwargs, message", [
    (dict(background="white"), "choose one of"),
    (dict(occluder="huge"), "choose one of"),
    (dict(occluder_pool=17), "occluder_pool"),
    (dict(occluder_pool=-1), "occluder_pool"),
    (dict(occluder_pool=2.0), "occluder_pool"),
    (dict(light_scale=-1.0), "light_scale"),
    (dict(width=4), "width and height"),
])
def test_bad_settings_raise_scene_error(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(SceneError, match=message):
        SceneSettings(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("kwargs", [
    dict(background="clutter"),
    dict(occluder="small"),
    dict(occluder="large"),
    dict(occluder="moving"),
    dict(occluder_pool=0),
    dict(occluder_pool=16),
    dict(background="clutter", occluder="large", occluder_pool=3, seed=5),
])
def test_clutter_occluders_and_pool_are_valid_settings(kwargs: dict[str, object]) -> None:
    s = SceneSettings(**kwargs)  # type: ignore[arg-type]
    for k, v in kwargs.items():
        assert getattr(s, k) == v


def test_unknown_profile_raises_profile_error() -> None:
    with pytest.raises(ProfileError, match="choose one of"):
        SceneSettings(profile="nope")


# ---- the rig's MJCF

FIXTURE = Path(__file__).parent / "fixtures" / "builtin_profiles.json"


@pytest.mark.parametrize("name", ["planar3", *PANDA])
def test_each_built_in_rig_projects_the_truth_its_code_constants_did(name: str) -> None:
    """The truth at home and at home + 0.1 rad on every active joint, as captured before rig files."""
    before = json.loads(FIXTURE.read_text())["truth"][name]
    with Scene(SceneSettings(profile=name)) as scene:
        np.testing.assert_allclose(scene.truth(), before["home"], rtol=0, atol=1e-9)
        q = scene.q
        q[list(scene.profile.active_index)] += 0.1
        scene.set_q(q)
        np.testing.assert_allclose(scene.truth(), before["home+0.1"], rtol=0, atol=1e-9)


CAPSULES_RENAMED = """<mujoco model="renamed">
  <worldbody>
    <body name="arm0_base">
      <geom type="box" size="0.07 0.07 0.04" pos="0 0 0.04"/>
      <body name="arm0_link1" pos="0 0 0.13">
        <joint name="robot:j1" axis="0 1 0" range="-1.6 1.6"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.4" size="0.04"/>
        <body name="arm0_link2" pos="0 0 0.4">
          <joint name="robot:j2" axis="0 1 0" range="-2.6 2.6"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.32" size="0.04"/>
          <body name="arm0_finger" pos="0 0 0.32">
            <joint name="robot:finger" type="slide" axis="1 0 0" range="0 0.04"/>
            <geom type="box" size="0.01 0.01 0.04" pos="0 0 0.04"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _rig(tmp_path: Path, mjcf_text: str, **edits: object) -> str:
    """A two-joint rig on ``mjcf_text`` (renamed by prefix), with ``edits`` (dotted path -> value) applied."""
    (tmp_path / "arm.xml").write_text(mjcf_text)
    doc: dict = {"name": "renamed", "control": ["upper", "fore"],
                 "arm": {"mjcf": "arm.xml", "base": "base", "rename": {"robot:": "", "arm0_": ""}},
                 "joints": {"reported": ["j1", "j2"], "active": ["j1", "j2"], "home": [0.3, 0.9], "qdot_max": 0.5},
                 "goal": {"j1": [0.0, 0.7], "j2": [0.4, 1.4]},
                 "camera": {"pos": [0.38, -1.55, 0.52], "xyaxes": [1.0, 0.0, 0.0, 0.0, 0.0, 1.0], "fovy": 42.0,
                            "width": 320, "height": 240},
                 "keypoints": [{"name": "upper", "body": "link1", "pos": [0.0, -0.044, 0.22],
                                "quat": [0.7071067811865476, 0.7071067811865476, 0.0, 0.0], "size": 0.08},
                               {"name": "fore", "body": "link2", "pos": [0.0, -0.044, 0.2],
                                "quat": [0.7071067811865476, 0.7071067811865476, 0.0, 0.0], "size": 0.08}]}
    for path, value in edits.items():
        *parents, last = path.split("__")
        node = doc
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node[part]
        node[last] = value
    (tmp_path / "rig.toml").write_text(dumps(doc))
    return str(tmp_path / "rig.toml")


def test_a_rig_file_builds_its_own_mjcf_renamed_with_unreported_joints_removed(tmp_path: Path) -> None:
    with Scene(SceneSettings(profile=_rig(tmp_path, CAPSULES_RENAMED))) as scene:
        assert scene.model.nq == 2 and scene.model.joint(0).name == "j1" and scene.model.body("finger").id > 0
        img = scene.render()
        assert img.shape == (240, 320, 3) and img.max() > 0          # the rig camera's image size
        assert sorted(_aruco_centres(img)) == [0, 1]
        np.testing.assert_allclose(np.array([_aruco_centres(img)[i] for i in (0, 1)]), scene.truth(), atol=1.5)


@pytest.mark.parametrize("edits, says", [
    ({"keypoints__1__body": "link9"}, "keypoints[1].body 'link9' is not a body of arm.xml; its bodies are base, "
                                      "finger, link1, link2, world"),
    ({"joints__reported": ["j1", "j3"], "joints__home": [0.3, 0.9], "joints__active": ["j1"], "goal": {"j1": [0, 1]}},
     "joints.reported 'j3' is not a hinge or slide joint of arm.xml; its joints are finger, j1, j2 (after arm.rename)"),
    ({"arm__base": "arm0_base"}, "arm.base 'arm0_base' is not a body of arm.xml"),
    ({"goal__j2": [0.4, 2.7]}, "goal.j2 [0.4, 2.7] leaves the joint's range [-2.6, 2.6]; narrow it"),
    ({"arm__mjcf": "missing.xml"}, "missing.xml does not load"),
    ({"arm__mjcf": "pkg:no_such_package/arm.xml"}, "names the package 'no_such_package', which is not installed"),
])
def test_a_rig_its_mjcf_disagrees_with_gets_one_line(tmp_path: Path, edits: dict, says: str) -> None:
    rig = _rig(tmp_path, CAPSULES_RENAMED, **edits)
    with pytest.raises(ProfileError) as err:
        Scene(SceneSettings(profile=rig, markers=False))
    assert str(err.value).startswith(f"rig file {rig}: ") and says in str(err.value), str(err.value)
    assert "\n" not in str(err.value)


def test_an_mjcf_that_does_not_parse_gets_one_line(tmp_path: Path) -> None:
    rig = _rig(tmp_path, CAPSULES_RENAMED.replace('type="slide"', 'type="bogus"'))
    with pytest.raises(ProfileError, match=r"arm\.mjcf .*arm\.xml does not load \(XML Error: .*bogus.*\); fix"):
        Scene(SceneSettings(profile=rig))


def test_the_panda_mjcf_comes_from_the_installed_wheel() -> None:
    text = (builtin_dir() / "panda.xml").read_text()
    assert 'file="pkg:gymnasium_robotics/envs/assets/kitchen_franka/franka_assets/chain.xml"' in text
    assert get_profile("panda-3j5kp").arm.decimate == ("visual/*",)


# ---- rendering

def test_render_is_bgr_uint8_on_black(planar: Scene) -> None:
    img = planar.render()
    assert img.shape == (480, 480, 3) and img.dtype == np.uint8
    assert img[:8, :8].max() == 0 and img[:8, -8:].max() == 0         # black backdrop
    arm = img[img.sum(axis=2) > 150].astype(float)
    assert len(arm) > 500
    # the capsules are (0.85, 0.85, 0.82) RGB: blue is the weakest, so it must come first in BGR
    assert arm[:, 0].mean() < arm[:, 2].mean()


def test_render_into_out_and_check_its_shape(planar: Scene) -> None:
    out = np.zeros((480, 480, 3), np.uint8)
    assert planar.render(out) is out
    assert out.max() > 0
    with pytest.raises(SceneError, match="shape"):
        planar.render(np.zeros((480, 479, 3), np.uint8))


def test_light_scale_dims_the_arm() -> None:
    means = []
    for scale in (0.4, 1.0):
        with Scene(SceneSettings(profile="planar3", light_scale=scale)) as scene:
            means.append(scene.render(markers=False).mean())
    assert means[0] < 0.8 * means[1]


def test_marker_texture_has_white_ring_and_decodes() -> None:
    tex = marker_texture(7)
    cell = tex.shape[0] // 8
    ring = np.concatenate([tex[:cell].ravel(), tex[-cell:].ravel(), tex[:, :cell].ravel(), tex[:, -cell:].ravel()])
    assert (ring == 255).all()
    assert (tex[cell:2 * cell, cell:-cell] == 0).all()                # the marker's own black border
    padded = cv2.copyMakeBorder(tex, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=0)
    _, ids, _ = _detector().detectMarkers(padded)
    assert ids is not None and ids.ravel().tolist() == [7]


# ---- markers and truth

@pytest.mark.parametrize("profile", ["planar3", *PANDA])
def test_every_marker_is_detected_at_home(profile: str) -> None:
    with Scene(SceneSettings(profile=profile)) as scene:
        found = _aruco_centres(scene.render())
        assert sorted(found) == list(range(len(scene.profile.markers)))
        truth = scene.truth()
        err = [np.linalg.norm(found[i] - truth[i]) for i in found]
        assert np.mean(err) < 0.5


# panda-4j6kp's 6 cm plates: the hand plate, the smallest in the image, is missed now and then at a slant,
# and a slanted small quad's centre can be off by up to ~2 px; the 9 cm plates of planar3 never are
@pytest.mark.parametrize(("profile", "misses", "max_px"), [("planar3", 0, 1.5), ("panda-4j6kp", 1, 2.0)])
def test_truth_matches_aruco_centres_over_random_goals(profile: str, misses: int, max_px: float) -> None:
    with Scene(SceneSettings(profile=profile)) as scene:
        rng = np.random.default_rng(7)
        errors, k = [], len(scene.profile.markers)
        for _ in range(6):
            scene.set_q(sample_goal(scene, rng))
            found = _aruco_centres(scene.render())
            assert set(found) <= set(range(k))
            truth = scene.truth()
            errors += [np.linalg.norm(found[i] - truth[i]) for i in found]
        assert len(errors) >= 6 * k - misses
        assert np.mean(errors) < 0.5
        assert np.max(errors) < max_px


def test_markers_off_hides_plates_but_keeps_truth(planar: Scene) -> None:
    with Scene(SceneSettings(profile="planar3", markers=False)) as bare:
        q = np.array([0.5, 0.7, 0.4])
        bare.set_q(q)
        planar.set_q(q)
        assert _aruco_centres(bare.render()) == {}
        np.testing.assert_allclose(bare.truth(), planar.truth())
        clean = planar.render(markers=False)                             # a marker scene's clean twin
        assert _aruco_centres(clean) == {}
        assert np.abs(clean.astype(int) - bare.render().astype(int)).mean() < 0.5
        with pytest.raises(SceneError, match="markers=False"):
            bare.render(markers=True)
    planar.set_q(planar.profile.home)


def test_truth_agrees_with_opencv_projection(panda: Scene) -> None:
    """truth() = OpenCV's pinhole model with K and the camera pose (MuJoCo's projection - 0.5 px)."""
    d, cam = panda.data, panda.model.camera("cam").id
    rot_cv = np.diag([1.0, -1.0, -1.0]) @ d.cam_xmat[cam].reshape(3, 3).T
    rvec, _ = cv2.Rodrigues(rot_cv)
    tvec = -rot_cv @ d.cam_xpos[cam]
    sites = np.array([d.site(f"kp{m.id}").xpos for m in panda.profile.markers])
    uv, _ = cv2.projectPoints(sites, rvec, tvec, panda.intrinsics, None)
    np.testing.assert_allclose(panda.truth(), uv.reshape(-1, 2), atol=1e-9)
    f = 240 / np.tan(np.radians(panda.model.cam_fovy[cam]) / 2)
    np.testing.assert_allclose(panda.intrinsics, [[f, 0, 239.5], [0, f, 239.5], [0, 0, 1]])


@pytest.mark.parametrize("profile", ["planar3", "panda-2j3kp", "panda-4j6kp"])
def test_jacobian_matches_finite_differences(profile: str) -> None:
    with Scene(SceneSettings(profile=profile, markers=False)) as scene:
        p = scene.profile
        q = sample_goal(scene, np.random.default_rng(11))
        scene.set_q(q)
        jac = scene.jacobian()
        assert jac.shape == (2 * len(p.markers), len(p.active))
        numeric = np.zeros_like(jac)
        h = 1e-6
        for col, idx in enumerate(p.active_index):
            dq = np.zeros_like(q)
            dq[idx] = h
            scene.set_q(q + dq)
            plus = scene.truth().ravel()
            scene.set_q(q - dq)
            numeric[:, col] = (plus - scene.truth().ravel()) / (2 * h)
        np.testing.assert_allclose(jac, numeric, atol=1e-5 * np.abs(numeric).max())


def test_marker_facing_drops_out_of_plane() -> None:
    with Scene(SceneSettings(profile="panda-4j6kp", markers=False)) as scene:
        assert (scene.marker_facing() > 0.95).all()                    # home: plates face the camera
        q = np.array(scene.profile.home)
        q[0] = 1.2                                                     # joint 1 turns the arm away
        scene.set_q(q)
        assert scene.marker_facing().max() < 0.6


def test_collision_and_occlusion_checks(planar: Scene) -> None:
    planar.set_q(planar.profile.home)
    assert not planar.in_collision()
    assert not planar.marker_occluded().any()
    planar.set_q([0.0, 2.6, 2.6])                                       # folded back onto itself
    assert planar.in_collision()
    planar.set_q(planar.profile.home)


def test_set_q_checks_its_input(planar: Scene) -> None:
    with pytest.raises(SceneError, match="3 finite values"):
        planar.set_q([0.1, 0.2])
    with pytest.raises(SceneError, match="3 finite values"):
        planar.set_q([0.1, np.nan, 0.2])


# ---- goals

@pytest.mark.parametrize("profile", ["planar3", "panda-2j3kp", "panda-4j6kp"])
def test_sample_goal_is_valid_and_deterministic(profile: str) -> None:
    with Scene(SceneSettings(profile=profile, markers=False)) as scene:
        p = scene.profile
        home = np.array(p.home)
        scene.set_q(home)
        p_home = scene.truth()[list(p.control)].ravel()
        goals = [sample_goal(scene, np.random.default_rng(3)) for _ in range(2)]
        np.testing.assert_array_equal(goals[0], goals[1])
        np.testing.assert_array_equal(scene.q, home)                   # the scene is left as it was
        rng = np.random.default_rng(4)
        for _ in range(3):
            q = sample_goal(scene, rng)
            act = list(p.active_index)
            inactive = [i for i in range(len(q)) if i not in act]
            np.testing.assert_array_equal(q[inactive], home[inactive])
            assert (q[act] >= p.goal_low).all() and (q[act] <= p.goal_high).all()
            scene.set_q(q)
            uv = scene.truth()
            assert (uv >= 40).all() and (uv <= 479 - 40).all()
            assert 40 <= np.linalg.norm(uv[list(p.control)].ravel() - p_home) <= 200
            assert (scene.marker_facing() >= 0.6).all() and not scene.in_collision()


def test_sample_goal_gives_up_with_advice(planar: Scene) -> None:
    with pytest.raises(SceneError, match="no goal"):
        sample_goal(planar, np.random.default_rng(0), min_step_px=5000, max_step_px=6000, tries=20)


# ---- occluders and clutter (160 x 160, planar3, no plates: fast)

SMALL = dict(profile="planar3", width=160, height=160, markers=False)


def _changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels where two BGR images differ in any channel."""
    return (a != b).any(axis=2)


@pytest.fixture(scope="module")
def plain_small() -> Scene:
    with Scene(SceneSettings(**SMALL)) as scene:
        yield scene


@pytest.mark.parametrize("occluder", ["small", "large"])
def test_static_occluders_show_in_the_image_but_not_in_the_truth(occluder: str, plain_small: Scene) -> None:
    q = np.array([0.3, 0.5, -0.4])
    plain_small.set_q(q)
    with Scene(SceneSettings(**SMALL, occluder=occluder)) as scene:
        scene.set_q(q)
        on, off = scene.render(), scene.render(occluders=False)
        assert _changed(on, off).mean() > 0.005                         # the occluders are drawn
        np.testing.assert_array_equal(scene.truth(), plain_small.truth())   # the truth ignores them
        np.testing.assert_array_equal(scene.jacobian(), plain_small.jacobian())
        np.testing.assert_array_equal(off, plain_small.render())         # hidden: the occluder-free scene
        assert not scene.in_collision()                                   # visual-only: no contacts
        np.testing.assert_array_equal(scene.render(), on)                 # occluders=False was for one frame
    plain_small.set_q(plain_small.profile.home)


def test_large_occluders_hide_more_than_small_ones() -> None:
    share = {}
    for occluder in ("small", "large"):
        with Scene(SceneSettings(**SMALL, occluder=occluder)) as scene:
            share[occluder] = _changed(scene.render(), scene.render(occluders=False)).mean()
    assert share["large"] > 2 * share["small"] > 0


def test_moving_occluder_moves_with_time_and_static_sets_do_not() -> None:
    with Scene(SceneSettings(**SMALL, occluder="moving")) as scene:
        at0 = scene.render()
        scene.set_time(2.0)                                              # a quarter period: the far end
        at2 = scene.render()
        assert _changed(at0, at2).mean() > 0.01
        off = scene.render(occluders=False)
        assert _changed(at2, off).any()                                  # still drawn at t = 2
        scene.set_time(0.0)
        np.testing.assert_array_equal(scene.render(), at0)               # a pure function of t
    with Scene(SceneSettings(**SMALL, occluder="small")) as scene:
        before, pos = scene.render(), scene.model.geom_pos.copy()
        scene.set_time(2.0)
        np.testing.assert_array_equal(scene.model.geom_pos, pos)
        np.testing.assert_array_equal(scene.render(), before)


def test_randomize_occluders_needs_a_pool(plain_small: Scene) -> None:
    with pytest.raises(SceneError, match="occluder_pool"):
        plain_small.randomize_occluders(np.random.default_rng(0), np.array([[80.0, 80.0]]))


def test_randomize_occluders_is_deterministic_and_lands_on_the_anchors() -> None:
    with Scene(SceneSettings(**SMALL, occluder_pool=4)) as scene:
        clean = scene.render()
        np.testing.assert_array_equal(clean, scene.render(occluders=False))    # the pool starts hidden
        truth = scene.truth()
        images = {}
        for seed in (3, 4, 3):
            n = scene.randomize_occluders(np.random.default_rng(seed), truth)
            assert 1 <= n <= 4
            img = scene.render()
            if seed in images:
                np.testing.assert_array_equal(img, images[seed][1])       # same rng state, same image
                assert n == images[seed][0]
            images[seed] = (n, img)
            np.testing.assert_array_equal(scene.render(occluders=False), clean)
            np.testing.assert_array_equal(scene.truth(), truth)
        assert _changed(images[3][1], images[4][1]).any()
        for anchor in ((30.0, 30.0), (130.0, 120.0)):
            for seed in (0, 1, 2):
                n = scene.randomize_occluders(np.random.default_rng(seed), np.array([anchor]))
                pool = [scene.model.geom(f"pool{k}").id for k in range(4)]
                hidden = scene.model.geom_pos[pool[n:]]
                np.testing.assert_array_equal(hidden, np.tile([0.0, 0.0, -50.0], (4 - n, 1)))
                ys, xs = np.nonzero(_changed(scene.render(), clean))
                d = np.hypot(xs - anchor[0], ys - anchor[1])
                assert len(d) and d.min() <= 16 and d.max() <= 0.6 * 160, (anchor, seed)


def test_clutter_background_fills_the_frame_and_follows_the_seed(plain_small: Scene) -> None:
    plain_small.set_q(plain_small.profile.home)
    black = plain_small.render()
    assert (black.max(axis=2) == 0).mean() > 0.5                          # the black backdrop, for contrast
    renders = []
    for seed in (1, 1, 2):
        with Scene(SceneSettings(**SMALL, background="clutter", seed=seed)) as scene:
            renders.append(scene.render())
            np.testing.assert_array_equal(scene.truth(), plain_small.truth())
            np.testing.assert_array_equal(scene.render(occluders=False), renders[-1])   # clutter is no occluder
    a, b, c = renders
    assert (a.max(axis=2) > 0).mean() > 0.5
    assert len(np.unique(a.reshape(-1, 3), axis=0)) > 50                 # textured, not one flat colour
    np.testing.assert_array_equal(a, b)
    assert _changed(a, c).mean() > 0.2


@pytest.mark.parametrize("profile", ["panda-3j5kp", "panda-4j6kp"])
def test_clutter_stands_behind_every_pose_of_the_arm(profile: str) -> None:
    """Every clutter shape's centre and the backdrop lie behind the farthest point of the arm's envelope (the
    4j6kp arm reaches past the layout's nominal 1.15 Z0, so its layout is pushed back); a rig the nominal
    layout already clears keeps it exactly (its clutter figures stand)."""
    from sim.envelope import MARGIN_M, camera_coords
    from sim.scene import CLUTTER_NEAR, camera_frame

    settings = SceneSettings(profile, width=160, height=160, markers=False, background="clutter", seed=3)
    cam = camera_frame(settings)
    with Scene(settings) as scene:
        far = camera_coords(cam, scene.arm_envelope().points)[:, 2].max()
        names = ["backdrop", *(f"distractor{i}" for i in range(8))]
        depth = camera_coords(cam, np.array([scene.model.geom(n).pos for n in names]))[:, 2]
    assert depth.min() >= far + MARGIN_M - 1e-9, (depth.min(), far)
    if far + MARGIN_M <= CLUTTER_NEAR * cam.base_depth:
        assert depth.min() >= CLUTTER_NEAR * cam.base_depth - 1e-9 and depth.max() <= 1.6 * cam.base_depth + 1e-9


# ---- camera offset, image backdrops, the one background check

def _rodrigues(axis: int, deg: float) -> np.ndarray:
    v = np.zeros(3)
    v[axis] = np.radians(deg)
    return cv2.Rodrigues(v)[0]


@pytest.mark.parametrize("offset", [(0.05, 0.0, 0.0, 0.0, 0.0, 3.0), (0.01, -0.03, 0.05, 2.0, -3.0, 1.5)])
def test_camera_offset_moves_the_truth_as_an_independent_projection_does(offset: tuple[float, ...]) -> None:
    """truth() through the moved camera = OpenCV's projection of the sites through a pose composed here:
    o' = o + C t and C' = C R_y(yaw) R_x(pitch) R_z(roll), C the profile camera's OpenCV axes."""
    with Scene(SceneSettings(profile="panda-3j5kp", markers=False)) as base, \
            Scene(SceneSettings(profile="panda-3j5kp", markers=False, camera_offset=offset)) as moved:
        q = sample_goal(base, np.random.default_rng(4))
        base.set_q(q)
        moved.set_q(q)
        spec = moved.profile.camera
        right, up = np.array(spec.xyaxes[:3]), np.array(spec.xyaxes[3:])
        c0 = np.column_stack([right, -up, np.cross(right, -up)])          # right, down, forward
        dx, dy, dz, roll, pitch, yaw = offset
        c1 = c0 @ _rodrigues(1, yaw) @ _rodrigues(0, pitch) @ _rodrigues(2, roll)
        o1 = np.asarray(spec.pos) + c0 @ np.array([dx, dy, dz])
        sites = np.array([moved.data.site(f"kp{m.id}").xpos for m in moved.profile.markers])
        uv, _ = cv2.projectPoints(sites, cv2.Rodrigues(c1.T)[0], -c1.T @ o1, moved.intrinsics, None)
        np.testing.assert_allclose(moved.truth(), uv.reshape(-1, 2), atol=1e-6)
        np.testing.assert_array_equal(moved.data.site_xpos, base.data.site_xpos)       # the world stays
        shift = moved.truth() - base.truth()
        if offset == (0.05, 0.0, 0.0, 0.0, 0.0, 3.0):                  # right and panned right: all move left
            assert (shift[:, 0] < -20).all() and np.abs(shift[:, 1]).max() < 5
        img = moved.render()
        assert _changed(img, base.render()).mean() > 0.01


def test_jacobian_follows_the_moved_camera() -> None:
    with Scene(SceneSettings(profile="planar3", markers=False, camera_offset=(0.02, 0.03, -0.04, 2, -2, 3))) as scene:
        q = sample_goal(scene, np.random.default_rng(2))
        scene.set_q(q)
        jac, numeric, h = scene.jacobian(), np.zeros((2 * len(scene.profile.markers), 3)), 1e-6
        for col in range(3):
            dq = np.zeros(3)
            dq[col] = h
            scene.set_q(q + dq)
            plus = scene.truth().ravel()
            scene.set_q(q - dq)
            numeric[:, col] = (plus - scene.truth().ravel()) / (2 * h)
        np.testing.assert_allclose(jac, numeric, atol=1e-5 * np.abs(numeric).max())


def test_a_zero_offset_is_today_s_camera(planar: Scene) -> None:
    with Scene(SceneSettings(profile="planar3", camera_offset=(0, 0, 0, 0, 0, 0))) as same:
        same.set_q(planar.q)
        np.testing.assert_array_equal(same.render(), planar.render())
        np.testing.assert_array_equal(same.truth(), planar.truth())


@pytest.mark.parametrize("text", ["1,2,3", "a,b,c,d,e,f", "0,0,0,0,0,90", "2,0,0,0,0,0", "nan,0,0,0,0,0"])
def test_bad_camera_offsets_say_the_format(text: str) -> None:
    with pytest.raises(CameraOffsetError, match="camera-offset") as e:
        parse_camera_offset(text)
    assert "\n" not in str(e.value)


def test_an_image_file_is_the_backdrop_behind_the_arm_and_darker_on_the_floor(tmp_path, planar: Scene) -> None:
    path = tmp_path / "green.png"
    cv2.imwrite(str(path), np.full((60, 90, 3), (40, 200, 60), np.uint8))     # BGR
    planar.set_q(planar.profile.home)
    with Scene(SceneSettings(profile="planar3", background=str(path))) as scene:
        scene.set_q(planar.profile.home)
        img = scene.render()
        np.testing.assert_array_equal(scene.truth(), planar.truth())
        black = planar.render()
        bg = black.max(axis=2) == 0                                         # where black shows no arm
        wall, floor = img[:120][bg[:120]].astype(float), img[-30:][bg[-30:]].astype(float)
        assert bg[:120].mean() > 0.5 and (wall[:, 1] > 2 * wall[:, 0]).all() and (wall[:, 1] > 2 * wall[:, 2]).all()
        assert wall[:, 1].mean() > 150 and 20 < floor[:, 1].mean() < 0.7 * wall[:, 1].mean()
        arm = ~bg & (np.abs(img.astype(int) - black).max(axis=2) == 0)
        assert arm.sum() > 0.8 * (~bg).sum()                                # the arm itself looks as on black


def test_a_held_out_skimage_photograph_is_a_backdrop() -> None:
    with Scene(SceneSettings(profile="planar3", markers=False, background="skimage:rocket", width=160,
                             height=160)) as scene:
        img = scene.render()
    assert (img.max(axis=2) > 0).mean() > 0.9 and len(np.unique(img.reshape(-1, 3), axis=0)) > 500


def test_check_background_is_one_line(tmp_path) -> None:
    assert check_background("room") == "room"
    for value, words in ((str(tmp_path / "none.png"), "no such file"), ("skimage:eagle", "choose one of"),
                         ("", "choose one of")):
        with pytest.raises(BackgroundError, match=words) as e:
            check_background(value)
        assert "\n" not in str(e.value)
    (tmp_path / "bad.jpg").write_bytes(b"\x00" * 10)
    with pytest.raises(BackgroundError, match="cannot read it as an image"):
        SceneSettings(profile="planar3", background=str(tmp_path / "bad.jpg"))


def _cli_mains():
    from keyservo import cli
    from keyservo.data import datagen
    from keyservo.evaluate import ablation
    from keyservo.evaluate import detector as eval_detector
    from keyservo.rig import bench, goal
    from services.camera import __main__ as camera

    return {"up": lambda a: cli.main(["up", *a]), "datagen": lambda a: datagen.main(["--out", "x", *a]),
            "eval detector": eval_detector.main, "ablation": ablation.main, "bench": bench.main,
            "run camera": camera.main, "goal": lambda a: goal.main(["--random", "1", *a])}


@pytest.mark.parametrize("command", ["up", "datagen", "eval detector", "ablation", "bench", "run camera", "goal"])
def test_every_cli_says_a_missing_backdrop_and_a_bad_offset_in_one_line(command: str, tmp_path, capsys) -> None:
    main = _cli_mains()[command]
    for argv, words in ((["--background", str(tmp_path / "lab.png")], "no such file"),
                        (["--camera-offset", "5,cm"], "DX,DY,DZ,ROLL,PITCH,YAW")):
        try:
            rc = main(["--profile", "planar3", *argv])
        except SystemExit as exc:
            rc = exc.code
        err = capsys.readouterr().err
        assert rc == 2 and words in err and err.strip().count("\n") == 0, (command, err)
