"""services.servo.stage: hold when too few keypoints are measured, resume when they return, stale holds.

The stage runs in this process on a real Service (a Zenoh peer); a second session taps what it puts.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from common import keys
from common.messages import KP_MEASURED, KP_PREDICTED, JointCommand, Keypoints, ServoStatus
from common.service import Service, ServiceOptions
from common.zenoh_session import ZenohSettings, free_port, loopback, open_session
from services.servo.stage import ServoServiceSettings, ServoStage
from tests.conftest import Tap

HOME = np.array([[240.0, 400.0], [240.0, 300.0], [240.0, 200.0], [240.0, 120.0], [240.0, 60.0]])


@pytest.fixture
def servo_and_tap():
    port = free_port()
    options = ServiceOptions(zenoh=ZenohSettings(listen=(loopback(port),)))
    with Service("servo", options) as service, \
            open_session(ZenohSettings(connect=(loopback(port),))) as session:
        tap = Tap(session, keys.DEFAULT_RIG, [keys.SERVO_STATUS, keys.SERVO_COMMAND])
        time.sleep(0.5)
        stage = ServoStage(ServoServiceSettings(profile="planar3"))
        stage.on_goal(service, Keypoints(seq=1, kind="goal", xy=HOME + [30.0, 0.0]))
        yield stage, service, tap


def _track(seq: int, status: np.ndarray) -> Keypoints:
    return Keypoints(seq=seq, stamps={"capture": time.time_ns()}, kind="track", xy=HOME + 0.1 * seq,
                     visible=np.ones(len(HOME), bool), status=status.astype(np.uint8))


def _statuses(tap: Tap, n: int) -> list[ServoStatus]:
    assert tap.wait_for(keys.SERVO_STATUS, n, timeout_s=10)
    return [ServoStatus.decode(p) for _, p in tap.get(keys.SERVO_STATUS)]


def test_default_needs_half_the_active_joints_measured() -> None:
    assert ServoServiceSettings(profile="planar3").min_measured == 2          # 3 joints → ⌈3/2⌉
    assert ServoServiceSettings(profile="panda-2j3kp").min_measured == 1      # 2 joints
    with pytest.raises(ValueError, match="--min-measured"):
        ServoServiceSettings(profile="planar3", min_measured=9)


def test_holds_on_predictions_only_and_resumes_when_measurements_return(servo_and_tap) -> None:
    stage, service, tap = servo_and_tap
    measured = np.full(len(HOME), KP_MEASURED)
    predicted = np.full(len(HOME), KP_PREDICTED)
    one = predicted.copy()
    one[stage.profile.control[0]] = KP_MEASURED
    for seq in range(1, 4):
        stage.on_track(service, _track(seq, measured))
    time.sleep(0.6)                                   # > measured_within_s: the measurements are old now
    stage.on_track(service, _track(4, one))           # one of the control keypoints: too few
    stage.on_track(service, _track(5, predicted))
    stage.on_track(service, _track(6, measured))      # back: servo again
    st = _statuses(tap, 6)
    assert [s.phase != "hold" for s in st[:3]] == [True] * 3
    assert [s.phase for s in st[3:5]] == ["hold", "hold"]
    assert all("1 of 5 control keypoints measured" in s.reason for s in st[3:5])   # seq 4's is still recent
    assert st[5].phase != "hold" and st[5].reason == ""
    cmds = [JointCommand.decode(p) for _, p in tap.get(keys.SERVO_COMMAND)]
    assert np.allclose(cmds[3].qdot, 0.0) and np.allclose(cmds[4].qdot, 0.0)


def test_a_stale_hold_answers_the_last_frame_seen(servo_and_tap) -> None:
    stage, service, tap = servo_and_tap
    stage.on_track(service, _track(7, np.full(len(HOME), KP_MEASURED)))
    time.sleep(stage.settings.stale_s + 0.1)
    stage.watch(service)
    st = _statuses(tap, 2)[-1]
    assert st.phase == "hold" and "older than" in st.reason
    assert st.seq == 7 and "capture" not in st.stamps and "servo" in st.stamps
