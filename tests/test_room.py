"""sim.room and sim.envelope: the randomised scene is seeded, stays in its ranges and never hides the arm."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math  # noqa: E402
import re  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from sim.envelope import MARGIN_M  # noqa: E402
from sim.model import BACKGROUND_GROUP  # noqa: E402
from sim.room import DEFAULT_RANGES, HIDDEN_GEOM_GROUP, N_DISTRACTORS, RoomError, RoomRanges, kelvin_rgb  # noqa: E402
from sim.scene import Scene, SceneError, SceneSettings, sample_goal  # noqa: E402

ROOM = dict(profile="planar3", markers=False, background="room")


@pytest.fixture(scope="module")
def jittered() -> Scene:
    """planar3 in a room with every part of a draw on."""
    with Scene(SceneSettings(**ROOM, seed=3, camera_jitter=True, material_jitter=True)) as scene:
        yield scene


def test_same_seed_same_room_and_another_seed_another() -> None:
    renders = []
    for seed in (5, 5, 6):
        with Scene(SceneSettings(**ROOM, seed=seed)) as scene:
            renders.append(scene.render())
    a, b, c = renders
    np.testing.assert_array_equal(a, b)
    assert (np.abs(a.astype(int) - c).max(axis=2) > 0).mean() > 0.3
    assert (a.max(axis=2) > 0).mean() > 0.9                                 # walls and floor fill the frame


def test_a_redraw_is_a_function_of_its_generator_alone(jittered: Scene) -> None:
    jittered.set_q(jittered.profile.home)
    first = jittered.randomize(np.random.default_rng([1, 2]))
    img, truth = jittered.render().copy(), jittered.truth()
    other = jittered.randomize(np.random.default_rng([1, 3]))
    assert other != first and not np.allclose(jittered.truth(), truth)     # the camera moved: so did the truth
    assert jittered.randomize(np.random.default_rng([1, 2])) == first
    np.testing.assert_array_equal(jittered.render(), img)
    np.testing.assert_array_equal(jittered.truth(), truth)


def test_a_draw_renders_the_same_whatever_was_drawn_and_rendered_before() -> None:
    """In-place edits reach the renderer: textures are uploaded and the render context's copy of the
    materials' texture ids and tiling follows the model (a resumed dataset depends on it)."""
    settings = SceneSettings(**ROOM, width=160, height=160, camera_jitter=True, material_jitter=True)
    with Scene(settings) as used:
        used.render()
        for k in range(4):
            used.randomize(np.random.default_rng([0, k + 1]))
            used.render()
            used.randomize(np.random.default_rng([0, k]))
            with Scene(settings) as fresh:
                fresh.randomize(np.random.default_rng([0, k]))
                np.testing.assert_array_equal(used.render(), fresh.render())



class _NoRenderer:
    def __init__(self, *args: object, **kwargs: object) -> None:
        raise AssertionError("the scene made a mujoco.Renderer, whose GL and render contexts are private")


def test_the_scene_draws_and_uploads_through_its_own_contexts(monkeypatch) -> None:
    """The scene owns its GL and render contexts (public MuJoCo API), so that it can push edited textures to
    the GPU without reaching into ``mujoco.Renderer``'s private ``_mjr_context`` and ``_gl_context``: with
    ``mujoco.Renderer`` gone, a scene still renders, and an upload after a render shows as a fresh scene does."""
    monkeypatch.setattr(mujoco, "Renderer", _NoRenderer)
    settings = SceneSettings(**ROOM, width=96, height=96)
    with Scene(settings) as used:
        used.render()
        used.randomize(np.random.default_rng([0, 1]))
        used.render()
        used.randomize(np.random.default_rng([0, 0]))
        with Scene(settings) as fresh:
            fresh.randomize(np.random.default_rng([0, 0]))
            np.testing.assert_array_equal(used.render(), fresh.render())
    private = re.compile(r"\._(mjr|gl)_context\b")
    root = Path(__file__).resolve().parents[1]
    for path in sorted(p for top in ("common", "sim") for p in (root / top).glob("*.py")):
        assert not private.search(path.read_text()), f"{path.name} reaches into a mujoco.Renderer's private context"

def test_the_truth_follows_the_jittered_camera(jittered: Scene) -> None:
    """truth() = OpenCV's projection of the sites through the drawn pose and field of view."""
    import cv2

    rnd = jittered._randomizer
    for k in range(3):
        d = rnd.draw(np.random.default_rng([6, k]))
        rnd.apply(d)
        jittered.set_q(sample_goal(jittered, np.random.default_rng(k)))
        pos, (w, x, y, z), fovy = d.camera
        rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])   # right, up, back
        cv = rot @ np.diag([1.0, -1.0, -1.0])
        h, wd = jittered.settings.height, jittered.settings.width
        f = h / 2 / math.tan(math.radians(fovy) / 2)
        k_mat = np.array([[f, 0, (wd - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        sites = np.array([jittered.data.site(f"kp{m.id}").xpos for m in jittered.profile.markers])
        uv, _ = cv2.projectPoints(sites, cv2.Rodrigues(cv.T)[0], -cv.T @ pos, k_mat, None)
        np.testing.assert_allclose(jittered.truth(), uv.reshape(-1, 2), atol=1e-6)


def test_draws_stay_in_their_ranges(jittered: Scene) -> None:
    r, rnd = DEFAULT_RANGES, jittered._randomizer
    fovy0, shadows = rnd.fovy0, 0
    for k in range(60):
        d = rnd.draw(np.random.default_rng([9, k]))
        assert r.lights[0] <= len(d.lights) <= r.lights[1]
        assert r.light_scale[0] <= d.light_scale <= r.light_scale[1]
        total = sum(li.diffuse.mean() for li in d.lights)
        assert total == pytest.approx(0.85 * d.light_scale, rel=1e-6)      # today's key + fill, scaled
        assert all(r.kelvin[0] <= li.kelvin <= r.kelvin[1] for li in d.lights)
        assert sum(li.castshadow for li in d.lights) == int(d.shadows)
        shadows += d.shadows
        pos, quat, fovy = d.camera
        assert abs(fovy / fovy0 - 1) <= r.fov_share + 1e-9
        c0 = rnd.nominal.rot @ np.diag([1.0, -1.0, -1.0])
        assert np.abs(c0.T @ (pos - rnd.cam_pos0)).max() <= r.camera_pos_m + 1e-9   # per axis, camera axes
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        turn = math.degrees(math.acos(np.clip((np.trace(rnd.nominal.rot.T @ rot.reshape(3, 3)) - 1) / 2, -1, 1)))
        assert turn <= math.sqrt(3) * r.camera_rot_deg + 1e-6
        gain = d.arm_rgba[:, :3] / rnd.arm_rgba0[:, :3]
        assert np.abs(gain - 1).max() <= r.tint + 1e-6 or (d.arm_rgba[:, :3] == 1).any()
        assert r.specular[0] <= d.arm_specular[0] <= r.specular[1]
        assert r.shininess[0] <= d.arm_specular[1] <= r.shininess[1]
        assert r.distractors[0] >= 0 and len(d.distractors) <= N_DISTRACTORS
        assert all(r.distractor_m[0] <= min(x.size[x.size > 0]) for x in d.distractors)
    assert 8 <= shadows <= 30                                                # shadow_share 0.3 of 60


def test_each_part_has_its_own_generator(jittered: Scene) -> None:
    """Switching shadows always on changes only the shadows: the room, camera and material stay."""
    rnd = jittered._randomizer
    a = rnd.draw(np.random.default_rng(4))
    b = rnd.draw(np.random.default_rng(4), RoomRanges(shadow_share=1.0))
    assert b.shadows and a.summary()["surfaces"] == b.summary()["surfaces"]
    np.testing.assert_array_equal(a.camera[0], b.camera[0])
    assert [x.shape for x in a.distractors] == [x.shape for x in b.distractors]


def test_walls_stand_behind_the_whole_envelope_and_the_camera(jittered: Scene) -> None:
    rnd = jittered._randomizer
    pts = rnd.envelope.points
    for k in range(20):
        d = rnd.draw(np.random.default_rng([2, k]))
        cam = d.camera[0]
        for name, w in d.surfaces.items():
            if name.startswith("room_wall") and w is not None:
                assert (pts @ w.normal - w.offset).min() >= MARGIN_M and cam @ w.normal - w.offset > 0
        assert d.surfaces["room_floor"].pos[2] <= 0


@pytest.mark.parametrize("profile", ["planar3", "panda-4j6kp"])
def test_the_room_never_hides_a_marker(profile: str) -> None:
    """Rays from the (jittered) camera to every plate's centre and corners reach it past walls and distractors."""
    with Scene(SceneSettings(profile=profile, markers=False, background="room", seed=1, camera_jitter=True)) as scene:
        rng = np.random.default_rng(0)
        placed = 0
        for k in range(12):
            scene.randomize(np.random.default_rng([11, k]))
            placed += sum(scene.model.geom(f"room_distractor{i}").group[0] == BACKGROUND_GROUP
                          for i in range(N_DISTRACTORS))
            for _ in range(3):
                scene.set_q(sample_goal(scene, rng))
                assert not scene.marker_occluded(background=True).any(), (profile, k)
        assert placed >= 24                                                  # the distractors are really there


def test_hidden_slots_are_in_no_drawn_group(jittered: Scene) -> None:
    jittered.randomize(np.random.default_rng(0), RoomRanges(distractors=(0, 0), side_wall_p=0.0, table_p=0.0))
    m = jittered.model
    for name in ("room_wall_left", "room_wall_right", "room_table", *(f"room_distractor{i}" for i in range(3))):
        assert m.geom(name).group == HIDDEN_GEOM_GROUP


def test_bad_ranges_and_held_out_photographs_are_refused() -> None:
    with pytest.raises(RoomError, match="held out"):
        RoomRanges(photos=("rocket",))
    with pytest.raises(RoomError, match="lights"):
        RoomRanges(lights=(0, 2))
    with pytest.raises(RoomError, match="shadow_share"):
        RoomRanges(shadow_share=1.5)


def test_randomize_needs_something_to_draw() -> None:
    with Scene(SceneSettings(profile="planar3", markers=False)) as scene, pytest.raises(SceneError, match="randomise"):
        scene.randomize(np.random.default_rng(0))


def test_black_body_colours_go_from_warm_to_cool() -> None:
    warm, cool = kelvin_rgb(2700), kelvin_rgb(6500)
    assert warm[0] > warm[2] and cool[2] > warm[2] and cool.mean() == pytest.approx(1.0)
