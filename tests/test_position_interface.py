"""The driver layer's position interface (services/driver/position.py), on a scripted position arm and a fake
clock: velocities integrate into targets, kept within the joint range and a lead of the measured position; a
stop holds where the joint will be when the target takes effect."""

from __future__ import annotations

import numpy as np

from services.driver.arm import Reading
from services.driver.position import PositionArm, PositionDriven


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


class FollowingServo(PositionArm):
    """Two joints (index 0 inactive, 1 active): the active one is where it was told to be, ``lag`` behind."""

    def __init__(self) -> None:
        self.q = np.array([0.3, 0.0])
        self.qdot = np.zeros(2)
        self.sent: list[np.ndarray] = []
        self.stuck = False

    def connect(self) -> None:
        return None

    def read(self) -> Reading:
        return Reading(self.q.copy(), self.qdot.copy())

    def send_position(self, q) -> None:
        self.sent.append(np.array(q))
        if not self.stuck:
            self.q[1] = q[0]


def make():
    clock, servo = Clock(), FollowingServo()
    arm = PositionDriven(servo, [1], np.array([-1.0]), np.array([0.25]), max_lead=0.05, latency_s=0.02,
                         settle_s=0.05, period_s=0.01, clock=clock)
    arm.connect()
    arm.read()
    return arm, servo, clock


def run(arm, clock, seconds: float) -> None:
    for _ in range(round(seconds / 0.01)):
        clock.t += 0.01
        arm.read()


def test_velocities_integrate_into_position_targets() -> None:
    arm, servo, clock = make()
    np.testing.assert_allclose(arm.target, [0.0])                  # starts at the measured position
    arm.send(np.array([0.2]))
    run(arm, clock, 0.5)
    np.testing.assert_allclose(arm.target, [0.1], atol=1e-9)
    arm.send(np.array([-0.1]))                                     # the old velocity up to now, then the new
    run(arm, clock, 1.0)
    np.testing.assert_allclose(arm.target, [0.0], atol=1e-9)
    assert servo.q[0] == 0.3                                       # an inactive joint is never commanded


def test_the_target_keeps_to_the_range_and_to_a_lead_of_the_measured_position() -> None:
    arm, servo, clock = make()
    arm.send(np.array([0.5]))
    run(arm, clock, 2.0)
    np.testing.assert_allclose(arm.target, [0.25])                  # the joint's upper bound
    servo.stuck = True                                              # blocked: the push stays bounded
    arm.send(np.array([-0.5]))
    run(arm, clock, 2.0)
    np.testing.assert_allclose(arm.target, [servo.q[1] - 0.05])


def test_a_zero_command_or_a_stop_holds_where_the_joint_will_be_when_it_takes_effect() -> None:
    arm, servo, clock = make()
    arm.send(np.array([0.2]))
    run(arm, clock, 0.3)
    servo.qdot[1] = 0.2
    arm.read()                                                      # the reading the stop is made from
    q = servo.q[1]
    arm.send(np.zeros(1))
    np.testing.assert_allclose(arm.target, [q + 0.2 * 0.02])
    n = len(servo.sent)
    run(arm, clock, 0.5)
    assert len(servo.sent) == n                                     # held: nothing more is sent
    arm.send(np.array([0.1]))
    servo.qdot[1] = 0.1
    arm.read()
    want = servo.q[1] + 0.1 * 0.02
    arm.stop()
    np.testing.assert_allclose(arm.target, [want])
    assert arm.stop_time(np.array([0.1])) == 0.02 + 0.05 + 0.01 and arm.stop_time(np.zeros(1)) == 0.0
