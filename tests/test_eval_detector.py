"""keyservo.evaluate.detector: one row per condition, and the shift suite in one command (planar3, few frames)."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from keyservo.evaluate import detector as eval_detector  # noqa: E402
from keyservo.evaluate.detector import EVAL_SEED, SHIFT_SUITE, render_frames  # noqa: E402
from sim.scene import Scene, SceneSettings, sample_goal  # noqa: E402
from sim.textures import HELD_OUT_PHOTOS  # noqa: E402

PLANAR = ["--profile", "planar3", "--threads", "1"]


def test_shift_suite_runs_every_condition_in_one_command(capsys):
    assert eval_detector.main([*PLANAR, "--frames", "1", "--suite", "shift", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    rows = {r["condition"]: r for r in result["rows"]}
    assert result["suite"] == "shift" and result["seed"] == EVAL_SEED and result["frames"] == 1
    assert list(rows) == [c.name for c in SHIFT_SUITE] and len(rows) == 11
    by = {(r["background"], r["light_scale"], r["camera_offset"], r["occluder"]) for r in result["rows"]}
    for cond in [("black", 1.0, "", "none"), ("clutter", 1.0, "", "none"), ("room", 1.0, "", "none"),
                 (f"skimage:{HELD_OUT_PHOTOS[0]}", 1.0, "", "none"), ("black", 0.5, "", "none"),
                 ("black", 1.5, "", "none"), ("black", 1.0, "0.05,0,0,0,0,3", "none"),
                 ("clutter", 1.0, "", "small"), ("clutter", 1.0, "", "large")]:
        assert cond in by
    for r in result["rows"]:
        assert set(r) >= {"within5_pct", "within10_pct", "mean_px", "detection_pct", "failure_pct", "ms_p50"}
    assert rows["black"]["detection_pct"] == 100.0                          # the planar3 model works on black


def test_one_condition_reports_its_shift(capsys):
    argv = [*PLANAR, "--frames", "2", "--camera-offset", "0.05,0,0,0,0,3", "--light-scale", "1.5", "--json"]
    assert eval_detector.main(argv) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["camera_offset"] == "0.05,0,0,0,0,3" and figures["light_scale"] == 1.5
    assert eval_detector.main([*PLANAR, "--frames", "1", "--background", "room"]) == 0
    assert "room" in capsys.readouterr().out


@pytest.mark.parametrize("argv, words", [
    (["--suite", "shift", "--background", "clutter"], "own conditions"),
    (["--suite", "drift"], "'shift'"),
    (["--occluder", "huge"], "choose one of"),
])
def test_bad_conditions_are_one_line(argv, words, capsys):
    assert eval_detector.main([*PLANAR, "--frames", "1", *argv]) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.splitlines()) == 1


def test_the_eval_room_is_drawn_from_the_eval_seed():
    """The evaluated room is the room of the eval's own seed (never a training seed), at its own poses."""
    image, truth = next(render_frames("planar3", 1, EVAL_SEED, background="room"))
    with Scene(SceneSettings(profile="planar3", markers=False, background="room", seed=EVAL_SEED)) as scene:
        scene.set_q(sample_goal(scene, np.random.default_rng(EVAL_SEED)))
        np.testing.assert_array_equal(scene.render(), image)
        np.testing.assert_array_equal(scene.truth(), truth)
