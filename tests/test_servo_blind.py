"""Never servo blind: real processes; the camera's markers vanish mid-run under the ArUco detector.

From that frame on every detection is missing. The tracker coasts for at most its bound and then
reports the keypoints missing, and the servo holds (zero velocity, phase ``hold``, the reason on
``servo/status``); the arm stays where the hold found it.
"""

from __future__ import annotations

import time

import numpy as np

from common import keys
from common.messages import JointState, Keypoints, ServoStatus
from sim.scene import Scene, SceneSettings, sample_goal
from tests.conftest import Tap

PROFILE = ["--profile", "planar3"]


def _goal() -> Keypoints:
    """The true keypoints of a random reachable planar3 pose: a goal the servo has to move for."""
    with Scene(SceneSettings(profile="planar3")) as scene:
        scene.set_q(sample_goal(scene, np.random.default_rng(3)))
        return Keypoints(kind="goal", xy=scene.truth().copy())


def _states_after(tap: Tap, t_ns: int) -> np.ndarray:
    return np.array([JointState.decode(p).q for t, p in tap.get(keys.ROBOT_STATE) if t >= t_ns])


def test_the_servo_holds_and_the_arm_stays_when_every_detection_is_lost(rig_net):
    session, pipe, _ = rig_net
    pipe.start("robot_sim", PROFILE)
    pipe.start("detect", [*PROFILE, "--backend", "aruco"])
    pipe.start("track", PROFILE)
    pipe.start("servo", PROFILE)
    pipe.wait_ready(session)
    tap = Tap(session, keys.DEFAULT_RIG, [keys.ROBOT_STATE, keys.SERVO_STATUS, keys.TRACK_KEYPOINTS])
    pipe.start("camera", [*PROFILE, "--markers"])
    pipe.wait_ready(session)
    goal_pub = session.declare_publisher(keys.key(keys.DEFAULT_RIG, keys.SERVO_GOAL))
    goal = _goal()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:       # servoing (not only exciting) on measured keypoints
        goal_pub.put(goal.encode())
        phases = [ServoStatus.decode(p).phase for _, p in tap.get(keys.SERVO_STATUS)]
        if phases.count("servo") >= 5:
            break
        time.sleep(0.2)
    assert phases.count("servo") >= 5, phases[-20:]

    pipe.stop("camera")                       # the same camera, now without markers: nothing to detect
    switched_ns = time.time_ns()
    pipe.start("camera", [*PROFILE, "--no-markers"])
    time.sleep(8.0)                           # > the detector's stale-frame window + coast + hold

    statuses = [(t, ServoStatus.decode(p)) for t, p in tap.get(keys.SERVO_STATUS) if t >= switched_ns]
    holds = [(t, st) for t, st in statuses if st.phase == "hold"]
    assert holds, "the servo never held"
    assert all(st.phase == "hold" for _, st in statuses[statuses.index(holds[0]):]), "resumed while blind"
    blind = [st.reason for _, st in holds if "measured" in st.reason or "not visible" in st.reason]
    assert blind, {st.reason for _, st in holds}
    assert all(np.allclose(st.dq, 0.0) for _, st in holds)

    q = _states_after(tap, holds[0][0] + 300_000_000)   # the watchdog's 0.25 s stop, plus margin
    assert len(q) > 20
    moved = float(np.abs(np.diff(q, axis=0)).sum())
    print(f"blind: first hold {(holds[0][0] - switched_ns) / 1e9:.2f} s after the switch; moved {moved:.2e} rad "
          f"over {len(q)} states; reason: {blind[-1]!r}")
    assert moved < 0.01, f"the arm moved {moved:.4f} rad in total while the servo held"

    tracked = [Keypoints.decode(p) for t, p in tap.get(keys.TRACK_KEYPOINTS) if t >= switched_ns]
    last = tracked[-1]
    assert not last.visible.any() and np.isnan(last.xy).all(), "a lost keypoint is still reported"
    coasted = np.concatenate([kp.xy[kp.visible] for kp in tracked] or [np.zeros((0, 2))])
    assert ((coasted >= 0) & (coasted < 480)).all(), "a track estimate left the image"
