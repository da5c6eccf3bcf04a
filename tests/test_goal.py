"""Goals as a user sets them: a picture on goal/image, answered on servo/goal by the running chain."""

import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from common import keys
from common.messages import Keypoints
from common.profiles import get_profile
from keyservo.rig.goal import Goal, GoalClient, GoalError, image_goal, random_goals, resolve_goal
from keyservo.rig.pipeline import child_env
from services.detect.aruco import ArucoBackend
from sim.scene import Scene, SceneSettings
from tests.conftest import Tap

PLANAR = get_profile("planar3")


@pytest.fixture(scope="module")
def planar_goal() -> Goal:
    with Scene(SceneSettings(profile="planar3")) as scene:
        return next(random_goals(scene, seed=4))


def test_random_goals_are_deterministic_in_the_seed():
    with Scene(SceneSettings(profile="planar3")) as scene:
        a = list(random_goals(scene, seed=3, tries=2))
        b = list(random_goals(scene, seed=3, tries=2))
    assert len(a) == 2 and not np.array_equal(a[0].q, a[1].q)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.q, y.q)
        np.testing.assert_array_equal(x.image, y.image)
        assert x.truth.shape == (5, 2) and x.keypoints is None
    assert len({g.seq for g in a + b}) == 4                              # every goal frame has its own seq


def test_an_unreadable_picture_is_refused(tmp_path):
    with pytest.raises(GoalError, match="cannot read"):
        image_goal(tmp_path / "missing.png")


def test_the_running_detect_answers_a_goal_image_with_what_it_saw(rig_net, planar_goal):
    session, pipe, _ = rig_net
    pipe.start("detect", ["--profile", "planar3"])
    pipe.wait_ready(session)
    tap = Tap(session, keys.DEFAULT_RIG, [keys.DETECT_KEYPOINTS])
    client = GoalClient(session, keys.DEFAULT_RIG)
    goal = resolve_goal(client, PLANAR, [planar_goal])
    kp = goal.keypoints
    assert kp.kind == "goal" and kp.seq == planar_goal.seq and {"goal", "detect"} <= set(kp.stamps)
    err = np.linalg.norm(kp.xy - planar_goal.truth, axis=1)
    assert err.max() < 1.0 and err.max() > 0.0                          # detector output, not the truth
    np.testing.assert_allclose(kp.xy, ArucoBackend(5).detect(planar_goal.image).xy, atol=1e-9)
    blank = Goal(image=np.zeros((64, 64, 3), np.uint8), seq=planar_goal.seq + 1)
    with pytest.raises(GoalError, match="not detected"):
        resolve_goal(client, PLANAR, [blank])
    assert tap.count(keys.DETECT_KEYPOINTS) == 0                         # goal frames are not live frames
    client.close()


def test_goal_cli_puts_the_picture_and_reports_a_goal_it_cannot_use(rig_net, planar_goal, tmp_path):
    session, pipe, network = rig_net
    pipe.start("detect", ["--profile", "planar3"])
    pipe.wait_ready(session)
    path, blank = tmp_path / "goal.png", tmp_path / "blank.png"
    cv2.imwrite(str(path), planar_goal.image)
    cv2.imwrite(str(blank), np.zeros((64, 64, 3), np.uint8))
    tap = Tap(session, keys.DEFAULT_RIG, [keys.GOAL_IMAGE, keys.SERVO_GOAL])

    def goal_cli(image):
        return subprocess.run([sys.executable, "-m", "keyservo.cli", "goal", "--image", str(image), "--profile",
                               "planar3", "--repeat", "1", "--connect", network.hub()], env=child_env(),
                              cwd=tmp_path, capture_output=True, text=True, timeout=60)

    out = goal_cli(path)
    assert out.returncode == 0, out.stderr
    assert tap.wait_for(keys.SERVO_GOAL, 1, timeout_s=5) and tap.count(keys.GOAL_IMAGE) >= 1
    got = Keypoints.decode(tap.get(keys.SERVO_GOAL)[0][1])
    assert got.kind == "goal" and f"seq {got.seq}" in out.stdout
    np.testing.assert_allclose(got.xy, ArucoBackend(5).detect(planar_goal.image).xy, atol=1e-9)
    out = goal_cli(blank)
    assert out.returncode == 1
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "not detected" in lines[0], out.stderr


def test_goal_frames_go_through_the_inpainter_when_it_runs(rig_net, planar_goal):
    """detect --input inpaint: the inpainter's version answers; without an inpainter the goal frame itself does."""
    session, pipe, _ = rig_net
    pipe.start("detect", ["--profile", "planar3", "--backend", "learned", "--input", "inpaint",
                          "--goal-wait-s", "0.5"])
    pipe.wait_ready(session)
    tap = Tap(session, keys.DEFAULT_RIG, [keys.DETECT_GOAL, keys.INPAINT_GOAL, keys.SERVO_GOAL])
    client = GoalClient(session, keys.DEFAULT_RIG)
    t0 = time.monotonic()
    alone = resolve_goal(client, PLANAR, [planar_goal]).keypoints
    assert "inpaint" not in alone.stamps and time.monotonic() - t0 >= 0.5  # waited for the inpainter, then alone

    pipe.start("inpaint", ["--backend", "copy", "--policy", "auto"])
    pipe.wait_ready(session)
    # The routes to a newly started peer form in the background (its links to the others come by gossip), so
    # the first goal frames after its start may find no route yet, and are answered from the frame itself.
    # Once one goes through the inpainter, every later one must.
    seq, deadline = planar_goal.seq, time.monotonic() + 20
    while time.monotonic() < deadline:
        seq += 1
        if "inpaint" in resolve_goal(client, PLANAR, [Goal(image=planar_goal.image, seq=seq)]).keypoints.stamps:
            break
    again = Goal(image=planar_goal.image, seq=seq + 1)
    through = resolve_goal(client, PLANAR, [again]).keypoints
    assert through.seq == again.seq and "inpaint" in through.stamps
    np.testing.assert_allclose(through.xy, alone.xy, atol=1e-6)          # the copy backend changes nothing
    assert tap.wait_for(keys.INPAINT_GOAL, 1, timeout_s=5)
    seqs = {Keypoints.decode(p).seq for _, p in tap.get(keys.DETECT_GOAL)}
    assert again.seq in seqs                                             # the auto policy read detect's reading
    client.close()
