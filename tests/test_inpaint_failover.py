"""Inpainter failover over Zenoh with real processes: kill the inpainter mid-run, then restart it.

detect reads ``inpaint/image``; when it has been silent for 0.5 s detect must fall back to the raw
``camera/image`` frames (its keypoints then carry no ``inpaint`` stamp), the loop must still
converge, and a restarted inpainter must be picked up again.
"""

import signal
import time

import numpy as np

from common import keys
from common.messages import Keypoints, ServoStatus
from common.profiles import get_profile
from keyservo.rig.goal import GoalClient, random_goals, resolve_goal
from sim.scene import Scene, SceneSettings
from tests.conftest import Tap

PROFILE = "panda-3j5kp"


def _detections(tap: Tap) -> list[tuple[int, Keypoints]]:
    return [(t, Keypoints.decode(p)) for t, p in tap.get(keys.DETECT_KEYPOINTS)]


def _converged(tap: Tap, after_ns: int) -> bool:
    return any(ServoStatus.decode(p).phase == "converged" for t, p in tap.get(keys.SERVO_STATUS) if t > after_ns)


def test_detect_falls_back_when_the_inpainter_dies_and_picks_it_up_again(rig_net):
    session, pipe, network = rig_net
    prof = ["--profile", PROFILE]
    inpaint = pipe.start("inpaint", ["--policy", "always"])
    pipe.start("robot_sim", prof)
    pipe.start("detect", [*prof, "--backend", "learned", "--input", "inpaint"])
    pipe.start("track", prof)
    pipe.start("servo", prof)
    pipe.wait_ready(session)
    with Scene(SceneSettings(profile=PROFILE, markers=False)) as scene:  # the goal, as the running chain sees it
        goal = resolve_goal(GoalClient(session, keys.DEFAULT_RIG), get_profile(PROFILE), random_goals(scene, 3))
    pipe.start("camera", [*prof, "--no-markers"])
    pipe.wait_ready(session)
    tap = Tap(session, keys.DEFAULT_RIG, [keys.DETECT_KEYPOINTS, keys.SERVO_STATUS])
    session.put(keys.key(keys.DEFAULT_RIG, keys.SERVO_GOAL), goal.keypoints.encode())
    assert tap.wait_for(keys.DETECT_KEYPOINTS, 15, timeout_s=60)
    assert all("inpaint" in kp.stamps for _, kp in _detections(tap)[-10:]), "detect is not on inpaint/image"

    # mid-run: the servo is still moving the arm
    t_kill = time.time_ns()
    inpaint.proc.send_signal(signal.SIGKILL)
    inpaint.proc.wait()
    pipe.children.remove(inpaint)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not _converged(tap, t_kill):
        time.sleep(0.1)
        session.put(keys.key(keys.DEFAULT_RIG, keys.SERVO_GOAL), goal.keypoints.encode())
    after = [(t, kp) for t, kp in _detections(tap) if kp.stamps["detect"] > t_kill]
    raw = [kp for _, kp in after if "inpaint" not in kp.stamps]
    assert raw, "detect never fell back to camera/image"
    fallback_s = (raw[0].stamps["detect"] - t_kill) / 1e9
    print(f"first raw detection {fallback_s:.3f} s after the kill")
    assert fallback_s <= 0.5 + 0.1, f"first raw detection {fallback_s:.3f} s after the kill"
    assert _converged(tap, t_kill), "the loop did not converge on raw frames"

    # restart: detect goes back to inpainted frames
    network.ports.pop("inpaint", None)
    t_restart = time.time_ns()
    pipe.start("inpaint", ["--policy", "always"])
    deadline = time.monotonic() + 60
    back: list[Keypoints] = []
    while time.monotonic() < deadline and len(back) < 5:
        time.sleep(0.2)
        back = [kp for _, kp in _detections(tap) if kp.stamps["detect"] > t_restart and "inpaint" in kp.stamps]
    assert len(back) >= 5, "the restarted inpainter was not picked up"
    print(f"inpainted detections again {(back[0].stamps['detect'] - t_restart) / 1e9:.1f} s after the restart")
    later = [kp for _, kp in _detections(tap) if kp.stamps["detect"] > back[0].stamps["detect"]]
    assert later and np.mean(["inpaint" in kp.stamps for kp in later]) >= 0.9
    seqs = [kp.seq for _, kp in _detections(tap)]
    assert all(b > a for a, b in zip(seqs, seqs[1:])), "detect/keypoints ran backwards in seq"
