"""The arm's measured dynamics from robot/state: accelerations and jerks by finite differences of q̇."""

from __future__ import annotations

import numpy as np
import pytest

from keyservo.evaluate.arm_dynamics import from_states
from services.driver.franka_limits import FR3, FRANKA, PANDA, stop_time


def test_a_velocity_ramp_gives_its_acceleration_and_a_bend_its_jerk() -> None:
    t = np.arange(0.0, 1.0, 0.01)
    qdot = np.stack([np.clip(2.0 * t, 0, 1.0), np.zeros_like(t)], axis=1)     # 2 rad/s² until 0.5 s, then flat
    d = from_states(t, qdot, ("a", "b"))
    np.testing.assert_allclose(d.max_acc, [2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(d.max_jerk, [200.0, 0.0], atol=1e-6)          # 2 rad/s² gone within 10 ms
    assert d.rate_hz == pytest.approx(100.0) and d.states == 100
    assert d.worst([4.0, 1.0], [400.0, 1.0]) == pytest.approx((0.5, 0.5))


def test_repeated_stamps_add_no_interval() -> None:
    t = np.array([0.0, 0.01, 0.01, 0.02, 0.03, 0.04])
    qdot = np.array([[0.0], [0.1], [0.1], [0.2], [0.3], [0.4]])
    np.testing.assert_allclose(from_states(t, qdot, ("a",)).max_acc, [10.0])


def test_franka_limits_are_the_smaller_of_the_panda_and_fr3_and_stops_take_v_over_a_plus_a_over_j() -> None:
    assert FRANKA.acceleration == (10.0, 7.5, 10.0, 10.0, 10.0, 10.0, 10.0)
    assert FRANKA.jerk == (5000.0, 3750.0, 5000.0, 5000.0, 5000.0, 5000.0, 5000.0)
    assert FRANKA.velocity == PANDA.velocity and FR3.velocity[4] == 5.26
    lim = FRANKA.scaled(0.5, 0.8)
    assert lim.velocity == (0.5,) * 7 and lim.acceleration[1] == pytest.approx(6.0)
    assert stop_time(np.array([0.5, 0.0]), np.array([6.0, 8.0]), np.array([3000.0, 4000.0])) == \
        pytest.approx(0.5 / 6.0 + 6.0 / 3000.0)
    assert stop_time(np.zeros(2), np.ones(2), np.ones(2)) == 0.0


def test_the_arms_own_clock_removes_the_arrival_jitter_and_each_clock_restart_is_its_own_stretch(tmp_path) -> None:
    """A 6 rad/s² ramp read every 10 ms of the arm's clock, each reading arriving 0-4 ms late (a loaded host):
    over arrival stamps the accelerations alternate high and low about the true one; over the arm's clock
    (``arm_time_ns`` on robot/state) they are the true one, across a restart of the arm's clock too."""
    from common import keys
    from common.mcap_io import McapRecorder
    from common.messages import JointState
    from keyservo.evaluate.arm_dynamics import arm_dynamics

    rng = np.random.default_rng(0)
    arm_t = np.concatenate([np.arange(0.0, 0.5, 0.01), np.arange(0.0, 0.5, 0.01)])   # the arm restarts at 0.5 s
    wall = np.concatenate([np.arange(0.0, 0.5, 0.01), 2.0 + np.arange(0.0, 0.5, 0.01)]) + rng.uniform(0, 0.004, 100)
    qdot = np.clip(6.0 * (arm_t - 0.1), 0.0, 1.5)[:, None]
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as rec:
        for i, (a, w) in enumerate(zip(arm_t, wall)):
            st = JointState(seq=i + 1, names=["j"], q=np.zeros(1), qdot=qdot[i], arm_time_ns=round(a * 1e9))
            st.stamp("robot", round((1.7e9 + w) * 1e9))
            rec.write(keys.key(keys.DEFAULT_RIG, keys.ROBOT_STATE), st.encode(), round((1.7e9 + w) * 1e9))
    by_arm = arm_dynamics(path)
    assert by_arm.clock == "arm" and by_arm.max_acc[0] == pytest.approx(6.0, abs=1e-6)
    by_arrival = from_states(wall, qdot, ("j",))
    assert by_arrival.max_acc[0] > 7.0                       # the jitter reads as 20 % and more above the limit
