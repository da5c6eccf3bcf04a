"""Kill the servo mid-motion: robot_sim's watchdog stops the arm, well within 2 s of the last command.

The bound is generous on purpose (a loaded machine delays processes, not the rule); the watchdog's real
latency (watchdog_s = 0.25 s plus a state period) is measured by ``bench/watchdog.py``."""

import signal
import time

import numpy as np

from common import keys
from common.messages import JointState, Keypoints
from tests.conftest import Tap

RIG = keys.DEFAULT_RIG
STOP_BOUND_S = 2.0  # generous: the measured latency is ~0.25-0.3 s (bench/watchdog.py)


def test_servo_killed_mid_motion_stops_the_arm(rig_net):
    session, pipe, _ = rig_net
    prof = ["--profile", "planar3"]
    pipe.start("robot_sim", prof)
    pipe.start("camera", prof)
    pipe.start("detect", prof)
    pipe.start("track", prof)
    servo = pipe.start("servo", prof)
    pipe.wait_ready(session)
    tap = Tap(session, RIG, [keys.TRACK_KEYPOINTS, keys.SERVO_COMMAND, keys.ROBOT_STATE])
    assert tap.wait_for(keys.TRACK_KEYPOINTS, 2)
    current = Keypoints.decode(tap.get(keys.TRACK_KEYPOINTS)[-1][1])
    goal = Keypoints(kind="goal", xy=current.xy + np.array([60.0, -40.0]), visible=current.visible)
    session.put(keys.key(RIG, keys.SERVO_GOAL), goal.encode())

    def moving() -> bool:
        states = tap.get(keys.ROBOT_STATE)
        return bool(states) and np.abs(JointState.decode(states[-1][1]).qdot).max() > 0.02

    deadline = time.monotonic() + 20
    while not moving() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert moving(), "the arm never moved under the servo"
    time.sleep(0.5)
    servo.proc.send_signal(signal.SIGKILL)
    servo.proc.wait()
    t_kill = time.time_ns()
    time.sleep(STOP_BOUND_S + 0.5)

    t_last_cmd = max(t for t, _ in tap.get(keys.SERVO_COMMAND))
    assert t_last_cmd <= t_kill
    states = [(t, JointState.decode(p)) for t, p in tap.get(keys.ROBOT_STATE) if t > t_last_cmd]
    speeds = [(t, float(np.abs(s.qdot).max())) for t, s in states]
    still = [t for t, v in speeds if v < 1e-3]
    assert still, f"joints never stopped: last speeds {speeds[-5:]}"
    t_zero = still[0]
    assert all(v < 1e-3 for t, v in speeds if t >= t_zero), "the arm moved again without commands"
    assert (t_zero - t_last_cmd) / 1e9 <= STOP_BOUND_S, \
        f"stopped {(t_zero - t_last_cmd) / 1e9:.3f} s after the last command"
    assert speeds[0][1] > 1e-3, "the arm was already still when the servo died"
