"""services.servo.stage: hold when too few keypoints are measured, resume when they return, stale holds.

The stage runs in this process on a real Service (a Zenoh peer); a second session taps what it puts.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from common import keys
from common.messages import KP_MEASURED, KP_PREDICTED, JointCommand, Keypoints, RobotStatus, ServoStatus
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


# (2K, N) of a linear planar3 arm, p = HOME + J q: the base point does not move, so a sideways shift is unreachable
LINEAR_J = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-60.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-120.0, -60.0, 0.0],
                     [20.0, 0.0, 0.0], [-180.0, -120.0, -60.0], [40.0, 20.0, 0.0], [-220.0, -160.0, -100.0],
                     [60.0, 40.0, 20.0]])


def _command_spy(monkeypatch, service: Service) -> list[JointCommand]:
    """The servo commands the stage publishes on ``service``, collected as they are sent."""
    commands: list[JointCommand] = []
    publish = service.publish

    def spy(key: str, msg) -> None:
        if key == keys.SERVO_COMMAND:
            commands.append(msg)
        publish(key, msg)

    monkeypatch.setattr(service, "publish", spy)
    return commands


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


def test_holds_while_the_arm_s_driver_says_hold_and_resumes_when_it_is_ready(servo_and_tap) -> None:
    """A driver reconnecting (hold) or faulted: zero commands, no data pair learnt; ready again: servo again."""
    stage, service, tap = servo_and_tap
    measured = np.full(len(HOME), KP_MEASURED)
    stage.on_track(service, _track(1, measured))
    stage.on_robot_status(RobotStatus(state="hold", reason="lost the link to the arm; reconnecting in 0.5 s"))
    stage.on_track(service, _track(2, measured))
    stage.on_robot_status(RobotStatus(state="fault", reason="recovery failed"))
    stage.on_track(service, _track(3, measured))
    stage.on_robot_status(RobotStatus(state="ready", reason="commanded zero"))
    stage.on_track(service, _track(4, measured))
    st = _statuses(tap, 4)
    assert [s.phase == "hold" for s in st] == [False, True, True, False]
    assert "driver says hold: lost the link" in st[1].reason and "driver says fault" in st[2].reason
    cmds = [JointCommand.decode(p) for _, p in tap.get(keys.SERVO_COMMAND)]
    assert np.allclose(cmds[1].qdot, 0.0) and np.allclose(cmds[2].qdot, 0.0)


def test_a_stale_hold_answers_the_last_frame_seen(servo_and_tap) -> None:
    stage, service, tap = servo_and_tap
    stage.on_track(service, _track(7, np.full(len(HOME), KP_MEASURED)))
    time.sleep(stage.settings.stale_s + 0.1)
    stage.watch(service)
    st = _statuses(tap, 2)[-1]
    assert st.phase == "hold" and "older than" in st.reason
    assert st.seq == 7 and "capture" not in st.stamps and "servo" in st.stamps


def test_a_goal_the_arm_cannot_reach_ends_in_a_hold_with_the_reason(servo_and_tap, monkeypatch) -> None:
    """A linear arm, p = HOME + J q, and a goal 12 px sideways of every reachable pose: after at most
    max_reexcite re-excitations the servo publishes phase ``hold`` with the reason and zero commands for
    good; a new goal re-arms it."""
    _, service, tap = servo_and_tap
    settings = ServoServiceSettings(profile="planar3", excite_s=1.2, stall_s=1.0, max_reexcite=1)
    clock = {"ns": 1_700_000_000_000_000_000}     # the servo's clock: 20 ms after each frame's capture
    stage = ServoStage(settings, clock=lambda: clock["ns"])
    j = LINEAR_J
    reach = HOME + (j @ np.array([0.2, -0.1, 0.15])).reshape(-1, 2)
    stage.on_goal(service, Keypoints(seq=1, kind="goal", xy=reach + [12.0, 0.0]))
    commands = _command_spy(monkeypatch, service)
    q = np.zeros(3)
    measured = np.full(len(HOME), KP_MEASURED)
    n = 200
    for seq in range(1, n + 1):
        xy = HOME + (j @ q).reshape(-1, 2)
        capture = 1_700_000_000_000_000_000 + round(seq * settings.dt * 1e9)
        clock["ns"] = capture + 20_000_000
        stage.on_track(service, Keypoints(seq=seq, stamps={"capture": capture}, kind="track", xy=xy,
                                          visible=np.ones(len(HOME), bool), status=measured.astype(np.uint8)))
        q = q + settings.dt * commands[-1].qdot
    st = _statuses(tap, n)
    phases = [s.phase for s in st]
    kicks = sum(1 for a, b in zip(phases, phases[1:]) if b == "excite" and a != "excite")
    assert kicks <= settings.max_reexcite
    held = phases.index("hold")
    assert set(phases[held:]) == {"hold"}, "the hold must last until a new goal"
    assert all("goal not reached" in s.reason and "re-excitation" in s.reason for s in st[held:])
    assert all(s.reason == "" for s in st[:held])
    assert all(not c.qdot.any() for c in commands[held:])
    assert st[-1].error_px > settings.stall_px
    # the same goal again does not re-arm; a new one does
    stage.on_goal(service, Keypoints(seq=2, kind="goal", xy=reach + [12.0, 0.0]))
    assert stage.ibvs.phase == "hold"
    stage.on_goal(service, Keypoints(seq=3, kind="goal", xy=reach))
    assert stage.ibvs.phase != "hold" and stage.ibvs.reason == ""


def test_commands_carry_the_servo_clock_and_a_bad_capture_stamp_is_counted(servo_and_tap) -> None:
    """The servo stamps its commands with its own clock; frames without a capture stamp are timed by their
    receive time, counted and warned about, and the loop keeps commanding."""
    _, service, tap = servo_and_tap
    clock = {"ns": 5_000_000_000}
    stage = ServoStage(ServoServiceSettings(profile="planar3"), clock=lambda: clock["ns"])
    stage.on_goal(service, Keypoints(seq=1, kind="goal", xy=HOME + [30.0, 0.0]))
    measured = np.full(len(HOME), KP_MEASURED).astype(np.uint8)
    for seq in range(1, 6):
        clock["ns"] = 5_000_000_000 + seq * 100_000_000 + 20_000_000
        stamps = {} if seq == 4 else {"capture": 3_000_000_000 + seq * 100_000_000}  # another host's clock
        stage.on_track(service, Keypoints(seq=seq, stamps=stamps, kind="track", xy=HOME + 0.1 * seq,
                                          visible=np.ones(len(HOME), bool), status=measured))
    assert stage.ibvs.stamp_fallbacks == 1
    cmds = [JointCommand.decode(p) for _, p in tap.get(keys.SERVO_COMMAND)] if tap.wait_for(
        keys.SERVO_COMMAND, 5, timeout_s=10) else []
    assert [c.stamps["servo"] for c in cmds[-5:]] == [5_000_000_000 + s * 100_000_000 + 20_000_000
                                                      for s in range(1, 6)]
    assert stage.ibvs.kappa == pytest.approx(2.02, abs=1e-6)   # m = 2.02 s of offset + pipeline, L̂ = 0


@pytest.mark.parametrize("status", [KP_PREDICTED, KP_MEASURED])
def test_a_control_keypoint_the_tracker_predicts_is_not_learned(servo_and_tap, monkeypatch, status) -> None:
    """After the excitation, one control keypoint's position wanders 15 px a frame while the arm stands
    still: reported as predicted, Ĵ stays as the excitation left it; reported as measured, it is learned."""
    _, service, _ = servo_and_tap
    settings = ServoServiceSettings(profile="planar3", excite_s=1.2)
    clock = {"ns": 1_700_000_000_000_000_000}
    stage = ServoStage(settings, clock=lambda: clock["ns"])
    j = LINEAR_J
    stage.on_goal(service, Keypoints(seq=1, kind="goal", xy=HOME + (j @ [0.2, -0.1, 0.15]).reshape(-1, 2)))
    commands = _command_spy(monkeypatch, service)
    q, seq, fitted = np.zeros(3), 0, None
    wander = stage.profile.control[-1]
    for _ in range(60):
        seq += 1
        xy = HOME + (j @ q).reshape(-1, 2)
        st = np.full(len(HOME), KP_MEASURED)
        if fitted is not None:                      # the arm blocked, one keypoint's reading wandering
            xy[wander] += [15.0 * (seq % 3), 0.0]
            st[wander] = status
        capture = 1_700_000_000_000_000_000 + round(seq * settings.dt * 1e9)
        clock["ns"] = capture + 20_000_000
        stage.on_track(service, Keypoints(seq=seq, stamps={"capture": capture}, kind="track", xy=xy,
                                          visible=np.ones(len(HOME), bool), status=st.astype(np.uint8)))
        if fitted is None and stage.ibvs.phase != "excite":
            fitted = stage.ibvs.jhat.copy()
        elif fitted is None:
            q = q + settings.dt * commands[-1].qdot
    assert fitted is not None
    change = float(np.abs(stage.ibvs.jhat - fitted).max())
    assert (change == 0.0) if status == KP_PREDICTED else (change > 1.0), change
