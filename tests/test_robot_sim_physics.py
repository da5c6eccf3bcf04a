"""The arm's physics: velocity tracking, holding, watchdog stop, saturation, limits, bad commands."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from services.robot_sim.sim import ArmSim, CommandError, SimError, SimSettings  # noqa: E402

PUBLISH_DT = 0.01          # robot_sim publishes robot/state at 100 Hz


def _run(sim: ArmSim, t0: float, seconds: float, every: float = PUBLISH_DT) -> float:
    """Advance like the service does (a tick every 10 ms); returns the end time."""
    t = t0
    for _ in range(round(seconds / every)):
        t += every
        sim.advance(t)
    return t


@pytest.mark.parametrize("profile", ["planar3", "panda-3j5kp"])
def test_constant_command_moves_at_that_velocity_and_holds_the_rest(profile: str) -> None:
    sim = ArmSim(profile)
    p = sim.profile
    start = sim.q
    sim.advance(10.0)
    v = np.array([0.3, -0.4, 0.2][:len(p.active)])
    sim.command(list(p.active), v, 10.0)
    t = _run(sim, 10.0, 0.1)                                            # let it get up to speed
    q1 = sim.q
    t = _run(sim, t, 0.1)
    act = list(p.active_index)
    np.testing.assert_allclose(sim.qdot[act], v, atol=1e-6)
    np.testing.assert_allclose((sim.q - q1)[act] / 0.1, v, atol=1e-4)   # a real displacement, not just qdot
    held = [i for i in range(len(p.joints)) if i not in act]
    np.testing.assert_allclose(sim.q[held], start[held], atol=1e-5)
    assert sim.names == list(p.joints) and len(sim.q) == len(sim.qdot) == len(p.joints)


def test_watchdog_stops_the_arm_within_0_3_s() -> None:
    sim = ArmSim("panda-4j6kp")
    p = sim.profile
    sim.advance(0.0)
    for k in range(10):                                                 # a servo sending at 10 Hz
        sim.command(list(p.active), [0.5, -0.5, 0.5, -0.5], 0.1 * k)
        _run(sim, 0.1 * k, 0.1)
    t_last = 0.9
    assert np.abs(sim.qdot).max() > 0.4
    speeds = []
    t = 1.0
    while t < t_last + 0.6:
        t += PUBLISH_DT
        sim.advance(t)
        speeds.append((t - t_last, np.abs(sim.qdot).max()))
    assert all(v > 0.4 for dt, v in speeds if dt < 0.24)                # still commanded motion until 0.25 s
    assert all(v < 1e-3 for dt, v in speeds if dt >= 0.3 - 1e-9)      # stopped 0.3 s after the last command
    q_stop = sim.q
    _run(sim, t, 0.5)
    np.testing.assert_allclose(sim.q, q_stop, atol=1e-6)                # and it stays put


def test_commands_saturate_at_qdot_max() -> None:
    sim = ArmSim("planar3", SimSettings(qdot_max=0.4))
    sim.advance(0.0)
    sim.command(["planar_joint1", "planar_joint3"], [5.0, -0.1], 0.0)
    _run(sim, 0.0, 0.2)
    np.testing.assert_allclose(sim.qdot, [0.4, 0.0, -0.1], atol=1e-6)    # unnamed active joint: zero


def test_default_saturation_is_the_profiles() -> None:
    sim = ArmSim("planar3")
    assert sim.qdot_max == sim.profile.qdot_max


def test_joint_limits_hold() -> None:
    sim = ArmSim("planar3", SimSettings(qdot_max=2.0))
    sim.advance(0.0)
    limit = float(sim.model.joint("planar_joint1").range[1])
    t, peak = 0.0, -np.inf
    for _ in range(20):                                                 # 2 s at 2 rad/s: far past the limit
        sim.command(["planar_joint1"], [2.0], t)
        for _ in range(10):
            t += PUBLISH_DT
            sim.advance(t)
            peak = max(peak, sim.q[0])
    assert peak <= limit
    assert sim.q[0] > limit - 0.05                                       # it got there
    assert abs(sim.qdot[0]) < 1e-3                                       # and is not pushing on
    assert sim.q_ref[0] <= limit - sim.settings.limit_margin + 1e-12


@pytest.mark.parametrize("names, qdot, message", [
    (["planar_joint9"], [0.1], "cannot drive 'planar_joint9'"),
    (["planar_joint1", "planar_joint1"], [0.1, 0.1], "twice"),
    (["planar_joint1"], [0.1, 0.2], "one finite velocity per name"),
    (["planar_joint1"], [np.nan], "finite"),
])
def test_bad_commands_raise(names: list[str], qdot: list[float], message: str) -> None:
    sim = ArmSim("planar3")
    with pytest.raises(CommandError, match=message):
        sim.command(names, np.array(qdot), 0.0)
    assert issubclass(CommandError, ValueError)


def test_inactive_joint_cannot_be_commanded() -> None:
    sim = ArmSim("panda-2j3kp")
    with pytest.raises(CommandError, match="drives only panda_joint2, panda_joint4"):
        sim.command(["panda_joint6"], [0.1], 0.0)


@pytest.mark.parametrize("kwargs", [dict(physics_hz=200.0), dict(watchdog_s=0.0), dict(qdot_max=-1.0),
                                    dict(physics_hz=float("nan"))])
def test_bad_settings_raise(kwargs: dict[str, float]) -> None:
    with pytest.raises(SimError):
        SimSettings(**kwargs)


def test_start_configuration_is_checked_and_used() -> None:
    sim = ArmSim("planar3", q0=(0.1, 0.2, 0.3))
    np.testing.assert_allclose(sim.q, [0.1, 0.2, 0.3])
    with pytest.raises(SimError, match="3 finite values"):
        ArmSim("planar3", q0=(0.1, 0.2))
    with pytest.raises(SimError, match="outside the joint range"):
        ArmSim("planar3", q0=(5.0, 0.0, 0.0))


def test_time_keeps_up_with_the_clock_and_skips_a_stall() -> None:
    sim = ArmSim("planar3", SimSettings(physics_hz=1000.0))
    sim.advance(100.0)                                                   # sets the clock only
    assert sim.sim_time == 0.0
    sim.advance(100.25)
    assert sim.sim_time == pytest.approx(0.25)
    sim.advance(100.2)                                                   # time never runs backwards
    assert sim.sim_time == pytest.approx(0.25)
    sim.advance(130.0)                                                   # a 30 s stall: at most max_catchup_s
    assert sim.sim_time == pytest.approx(0.25 + sim.settings.max_catchup_s)
    sim.advance(130.1)
    assert sim.sim_time == pytest.approx(0.35 + sim.settings.max_catchup_s)


def test_arm_folded_into_itself_stays_finite() -> None:
    """A blocked joint meets a bounded push: contact does not blow the simulation up."""
    sim = ArmSim("planar3", SimSettings(qdot_max=2.0))
    t = 0.0
    sim.advance(t)
    for _ in range(15):
        sim.command(["planar_joint2", "planar_joint3"], [2.0, 2.0], t)
        t = _run(sim, t, 0.1)
    assert np.isfinite(sim.q).all() and np.abs(sim.qdot).max() < 5.0
    assert sim.q[1] < sim.model.joint("planar_joint2").range[1] - 0.1   # blocked by contact, not the limit
    assert (np.abs(sim.q_ref - sim.q) <= sim.settings.max_lead + 1e-3).all()   # the reference is leashed
