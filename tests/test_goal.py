"""Goals as a user gets them: render or photograph the goal pose, detect, publish on servo/goal."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from common import keys
from common.messages import Keypoints
from common.profiles import get_profile
from common.scene import Scene, SceneSettings
from keyservo.rig.goal import GoalError, image_goal, random_goal
from keyservo.rig.pipeline import REPO_ROOT, child_env
from services.detect.aruco import ArucoBackend
from tests.conftest import Tap


def test_random_goal_is_detected_not_taken_from_truth():
    with Scene(SceneSettings(profile="planar3")) as scene:
        goal = random_goal(scene, ArucoBackend(5), seed=3)
        again = random_goal(scene, ArucoBackend(5), seed=3)
    np.testing.assert_array_equal(goal.keypoints.xy, again.keypoints.xy)  # deterministic in the seed
    err = np.linalg.norm(goal.keypoints.xy - goal.truth, axis=1)
    assert err.max() < 1.0 and err.max() > 0.0  # detector output, close to but not equal to truth


def test_image_goal_needs_every_control_keypoint(tmp_path):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((64, 64, 3), np.uint8))
    with pytest.raises(GoalError, match="not detected"):
        image_goal(blank, ArucoBackend(5), get_profile("planar3"))
    with pytest.raises(GoalError, match="cannot read"):
        image_goal(tmp_path / "missing.png", ArucoBackend(5), get_profile("planar3"))


def test_goal_cli_publishes_the_detected_keypoints(rig_net, tmp_path):
    session, _, network = rig_net
    with Scene(SceneSettings(profile="planar3")) as scene:
        goal = random_goal(scene, ArucoBackend(5), seed=4)
    path = tmp_path / "goal.png"
    cv2.imwrite(str(path), goal.image)
    tap = Tap(session, keys.DEFAULT_RIG, [keys.SERVO_GOAL])
    out = subprocess.run([sys.executable, "-m", "keyservo.cli", "goal", "--image", str(path), "--profile", "planar3",
                          "--connect", network.hub()], env=child_env(), cwd=REPO_ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert tap.wait_for(keys.SERVO_GOAL, 1, timeout_s=5)
    got = Keypoints.decode(tap.get(keys.SERVO_GOAL)[0][1])
    assert got.kind == "goal"
    np.testing.assert_allclose(got.xy, goal.keypoints.xy, atol=1e-9)
