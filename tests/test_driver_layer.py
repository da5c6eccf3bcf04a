"""The driver layer's rules, on a scripted arm and a fake clock (no Zenoh, no processes): the command rules,
the start pose before any command, the watchdog (early for an arm that needs time to stop), faults (stop,
recover, hold, resume), a lost link (hold, bounded back-off, back to the last pose), the stop on exit."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from common.messages import JointCommand, RobotStatus
from common.profiles import get_profile
from common.service import RateLimitedLog
from services.driver.arm import Arm, ArmDisconnected, ArmFault, Reading
from services.driver.commands import CommandFilter
from services.driver.layer import Backoff, DriverLayer, DriverSettings

PROFILE = get_profile("panda-3j5kp")
ACTIVE = list(PROFILE.active)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class ScriptedArm(Arm):
    """Records every call; faults and lost links are raised when a test arms them."""

    def __init__(self, q0=None, stop_s: float = 0.0) -> None:
        self.q = np.array(PROFILE.home if q0 is None else q0, float)
        self.qdot = np.zeros(len(PROFILE.joints))
        self.calls: list[tuple] = []
        self.stop_s = stop_s
        self.homing_left = 0          # readings until a start_home motion is done
        self.fail_connect = 0         # connect() attempts that fail
        self.fail_recover = 0
        self.fault: ArmFault | None = None   # raised by the next send()

    def connect(self) -> None:
        self.calls.append(("connect",))
        if self.fail_connect:
            self.fail_connect -= 1
            raise ArmDisconnected("connection refused")

    def start_home(self, q) -> None:
        self.calls.append(("home", np.array(q)))
        self.homing_left = 2
        self.q = np.array(q, float)

    def homing(self) -> bool:
        return self.homing_left > 0

    def read(self) -> Reading:
        self.homing_left = max(0, self.homing_left - 1)
        return Reading(self.q.copy(), self.qdot.copy())

    def send(self, qdot) -> None:
        if self.fault is not None:
            fault, self.fault = self.fault, None
            raise fault
        self.calls.append(("send", np.array(qdot)))
        self.qdot[list(PROFILE.active_index)] = qdot

    def stop(self) -> None:
        self.calls.append(("stop",))
        self.qdot[:] = 0.0

    def recover(self) -> None:
        self.calls.append(("recover",))
        if self.fail_recover:
            self.fail_recover -= 1
            raise ArmFault("recovery refused: the user stop is engaged")

    def close(self) -> None:
        self.calls.append(("close",))

    def stop_time(self, qdot) -> float:
        return self.stop_s if np.asarray(qdot).any() else 0.0

    def sent(self) -> list[np.ndarray]:
        return [c[1] for c in self.calls if c[0] == "send"]


class FakeService:
    """What the layer uses of a Service: publish, count, the logs."""

    rig = "sim0"

    def __init__(self) -> None:
        self.published: list[tuple[str, object]] = []
        self.counts: dict[str, int] = {}
        self.log = logging.getLogger("test.driver")
        self.limited = RateLimitedLog(self.log)

    def publish(self, stream: str, msg) -> None:
        self.published.append((stream, msg))

    def count(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n

    def statuses(self) -> list[tuple[str, str]]:
        return [(m.state, m.reason) for s, m in self.published if isinstance(m, RobotStatus)]


def make(arm: ScriptedArm | None = None, **kw):
    clock, arm, svc = Clock(), arm or ScriptedArm(), FakeService()
    layer = DriverLayer(arm, DriverSettings(profile=PROFILE.name, **kw), clock=clock)
    layer._service = svc
    return layer, arm, svc, clock


def cmd(*v, names=None) -> JointCommand:
    return JointCommand(names=list(names or ACTIVE), qdot=np.array(v, float))


def ticks(layer, clock, seconds: float, dt: float = 0.01) -> None:
    for _ in range(round(seconds / dt)):
        clock.t += dt
        layer.tick()


def ready(layer, clock) -> None:
    ticks(layer, clock, 0.05)
    assert layer.status == "ready", layer.reason


def test_the_filter_refuses_nonfinite_and_unknown_joints_clips_and_zeroes_the_unnamed() -> None:
    f = CommandFilter(ACTIVE, 0.5)
    assert f.check(cmd(0.1, np.nan, 0.1)).refused == "nonfinite"
    assert f.check(cmd(0.1, 0.1, np.inf)).refused == "nonfinite"
    v = f.check(cmd(0.1, 0.2, names=[ACTIVE[0], "panda_joint1"]))       # an inactive joint is not drivable
    assert v.refused == "joint" and "panda_joint1" in v.reason and v.qdot is None
    assert f.check(cmd(0.1, 0.2, names=[ACTIVE[0], ACTIVE[0]])).refused == "joint"
    v = f.check(cmd(-2.0, 0.3, names=[ACTIVE[2], ACTIVE[0]]))            # by name, not position
    assert not v.refused and v.clipped
    np.testing.assert_allclose(v.qdot, [0.3, 0.0, -0.5])


def test_it_moves_home_before_it_takes_commands_and_says_when_it_is_ready() -> None:
    layer, arm, svc, clock = make(ScriptedArm(q0=np.zeros(7)))
    layer.tick()
    assert arm.calls[0] == ("connect",) and arm.calls[1][0] == "home"
    np.testing.assert_allclose(arm.calls[1][1], PROFILE.home)
    assert layer.status == "hold" and "home" in layer.reason
    layer.on_command(cmd(0.1, 0.1, 0.1))                                 # too early: dropped, counted
    assert not arm.sent() and svc.counts == {"refused_not_ready": 1}
    ticks(layer, clock, 0.05)
    assert layer.status == "ready"
    layer.on_command(cmd(0.1, -0.1, 0.1))
    assert layer.status == "moving" and len(arm.sent()) == 1
    states = [m for s, m in svc.published if s == "robot/state"]
    assert states and states[-1].names == list(PROFILE.joints) and "robot" in states[-1].stamps


def test_bad_commands_are_refused_counted_and_do_not_feed_the_watchdog() -> None:
    layer, arm, svc, clock = make()
    ready(layer, clock)
    layer.on_command(cmd(0.2, 0.2, 0.2))
    for _ in range(40):                                    # 0.4 s of NaN commands after the last valid one
        clock.t += 0.01
        layer.on_command(cmd(0.2, np.nan, 0.2))
        layer.tick()
    layer.on_command(cmd(0.1, 0.1, names=[ACTIVE[0], "no_such_joint"]))
    assert svc.counts["refused_nonfinite"] == 40 and svc.counts["refused_joint"] == 1
    assert len(arm.sent()) == 2 and not arm.sent()[-1].any()          # the command, then the watchdog's zero
    assert svc.counts["watchdog_stops"] == 1 and layer.status == "ready"


def test_the_watchdog_commands_zero_at_0_25_s_or_early_enough_for_a_slow_stop() -> None:
    for stop_s, want in ((0.0, 0.25), (0.12, 0.3 - 0.12 - 0.01)):
        layer, arm, svc, clock = make(ScriptedArm(stop_s=stop_s))
        ready(layer, clock)
        t_cmd = clock.t
        layer.on_command(cmd(0.5, 0.5, 0.5))
        while len(arm.sent()) < 2:
            clock.t += 0.001
            layer.tick()
        assert clock.t - t_cmd == pytest.approx(want, abs=0.0015), stop_s
        assert "watchdog" in layer.reason


def test_a_fault_stops_recovers_holds_and_the_next_valid_command_resumes() -> None:
    layer, arm, svc, clock = make()
    ready(layer, clock)
    layer.on_command(cmd(0.2, 0.2, 0.2))
    arm.fault = ArmFault("motion aborted by reflex: joint_velocity_violation")
    layer.on_command(cmd(0.3, 0.3, 0.3))
    assert [c[0] for c in arm.calls[-2:]] == ["stop", "recover"]
    assert layer.status == "hold" and "joint_velocity_violation" in layer.reason
    assert svc.counts["faults"] == 1 and svc.statuses()[-1][0] == "hold"
    layer.on_command(cmd(0.1, 0.1, 0.1))
    assert layer.status == "moving"


def test_a_failed_recovery_is_a_fault_and_is_tried_again_with_back_off() -> None:
    arm = ScriptedArm()
    layer, arm, svc, clock = make(arm)
    ready(layer, clock)
    arm.fail_recover = 2
    arm.fault = ArmFault("reflex")
    layer.on_command(cmd(0.2, 0.2, 0.2))
    assert layer.status == "fault" and "recovery failed" in layer.reason
    layer.on_command(cmd(0.1, 0.1, 0.1))                         # a fault takes no command
    assert svc.counts["refused_not_ready"] == 1
    ticks(layer, clock, 2.0)
    recovers = [c for c in arm.calls if c[0] == "recover"]
    assert len(recovers) == 3 and layer.status == "hold"


def test_a_lost_link_holds_reconnects_with_bounded_back_off_and_returns_to_the_last_pose() -> None:
    layer, arm, svc, clock = make(reconnect_min_s=0.5, reconnect_max_s=2.0)
    ready(layer, clock)
    layer.on_command(cmd(0.2, 0.2, 0.2))
    arm.q[list(PROFILE.active_index)] += [0.1, -0.2, 0.3]                # where it got to
    last = arm.q.copy()
    layer.tick()
    arm.fail_connect = 4
    arm.fault = ArmDisconnected("UDP receive: Timeout")
    layer.on_command(cmd(0.2, 0.2, 0.2))
    assert layer.status == "hold" and "lost the link" in layer.reason and ("close",) in arm.calls
    t_lost = clock.t
    arm.q = np.zeros(7)                                                   # a restarted arm starts elsewhere
    attempts = []
    while layer.phase != "homing":
        n = sum(c[0] == "connect" for c in arm.calls)
        clock.t += 0.01
        layer.tick()
        if sum(c[0] == "connect" for c in arm.calls) > n:
            attempts.append(round(clock.t - t_lost, 2))
    gaps = np.diff([0.0, *attempts])
    np.testing.assert_allclose(gaps, [0.5, 1.0, 2.0, 2.0, 2.0], atol=0.011)   # doubling, capped at 2 s
    home = [c[1] for c in arm.calls if c[0] == "home"][-1]
    np.testing.assert_allclose(home, last)                               # the last pose; inactive at home
    ticks(layer, clock, 0.05)
    assert layer.status == "hold" and "reconnected" in layer.reason and svc.counts["reconnects"] == 1
    layer.on_command(cmd(0.1, 0.1, 0.1))
    assert layer.status == "moving"


def test_on_exit_it_stops_the_arm_and_reports_hold() -> None:
    layer, arm, svc, clock = make()
    ready(layer, clock)
    layer.on_command(cmd(0.2, 0.2, 0.2))
    layer.shutdown()
    assert [c[0] for c in arm.calls[-2:]] == ["stop", "close"]
    assert svc.statuses()[-1] == ("hold", "stopped: the driver is exiting")


def test_backoff_doubles_up_to_its_bound_and_resets() -> None:
    b = Backoff(0.5, 5.0)
    assert [b.next_delay() for _ in range(6)] == [0.5, 1.0, 2.0, 4.0, 5.0, 5.0]
    b.reset()
    assert b.next_delay() == 0.5


def test_bad_settings_get_one_line() -> None:
    for kw, says in (({"watchdog_s": 0}, "--watchdog-s"), ({"rest_by_s": 0.1}, "--rest-by-s"),
                     ({"reconnect_max_s": 0.1}, "--reconnect-max-s"), ({"profile": "nope"}, "nope")):
        with pytest.raises(ValueError, match=says.replace("-", r"\-")):
            DriverSettings(**kw)
