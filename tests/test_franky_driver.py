"""The franky driver against franky-sim, with real processes: ``keyservo run driver franky`` connected to a
franky-sim server the test starts as its own process, over the libfranka protocol.

* ``keyservo check driver`` passes on panda-3j5kp and panda-4j6kp;
* faults: a NaN command and one naming an unknown joint move nothing and are counted; the servo's stand-in
  killed mid-motion leaves the arm at rest within 0.3 s; a reflex stops the arm, the driver recovers and
  holds with the reason, and the next command moves it again; franky-sim killed and restarted: the driver
  holds with the reason, reconnects, returns the arm to where it was and moves on the next command; SIGTERM to
  the driver mid-motion: the arm is at rest when the driver has exited.

They skip when the franka extra (franky-control, franky-sim) is not installed.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from common import keys
from common.messages import JointState, RobotStatus
from common.profiles import get_profile
from common.zenoh_session import LocalNetwork, ZenohSettings, free_port, open_session
from keyservo.rig.franky_sim import FrankySim, franky_available, free_host
from keyservo.rig.pipeline import REPO_ROOT, child_env, query_stats
from services.driver.franky import PANDA_MODEL_OFFSET
from tests.conftest import Tap

pytestmark = pytest.mark.skipif(bool(franky_available()), reason=franky_available() or "franky is installed")

RIG = keys.DEFAULT_RIG
STILL = 0.01              # rad/s: at rest, the conformance check's threshold


class Driver:
    """``keyservo run driver franky`` as its own process."""

    def __init__(self, network: LocalNetwork, host: str, profile: str, log_dir) -> None:
        self.log = log_dir / "driver.log"
        cmd = [sys.executable, "-m", "keyservo.cli", "run", "driver", "franky", "--rig", RIG,
               *network.for_service("robot_sim").to_args(), "--profile", profile, "--host", host, "--no-realtime"]
        self.proc = subprocess.Popen(cmd, stdout=open(self.log, "wb"), stderr=subprocess.STDOUT, env=child_env(),
                                     cwd=REPO_ROOT)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Rig:
    def __init__(self, session, network, sim, driver, tap) -> None:
        self.session, self.network, self.sim, self.driver, self.tap = session, network, sim, driver, tap

    def states(self, since_ns: int = 0) -> list[tuple[float, JointState]]:
        """(driver stamp s, state) of every robot/state since ``since_ns`` (wall clock)."""
        out = []
        for _, payload in self.tap.get(keys.ROBOT_STATE):
            st = JointState.decode(payload)
            if st.stamps["robot"] >= since_ns:
                out.append((st.stamps["robot"] / 1e9, st))
        return out

    def statuses(self, since_ns: int = 0) -> list[RobotStatus]:
        return [st for t, p in self.tap.get(keys.ROBOT_STATUS) if t >= since_ns
                for st in [RobotStatus.decode(p)]]

    def wait_status(self, pred, since_ns: int, timeout_s: float, what: str) -> RobotStatus:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for st in self.statuses(since_ns):
                if pred(st):
                    return st
            assert self.driver.proc.poll() is None, self.driver.text()[-3000:]
            time.sleep(0.05)
        seen = [(s.state, s.reason) for s in self.statuses(since_ns)]
        raise AssertionError(f"no robot/status {what} within {timeout_s} s; saw {seen[-6:]}\n"
                             f"{self.driver.text()[-3000:]}")

    def wait_moving(self, timeout_s: float = 10.0, speed: float = 0.2) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self.states(time.time_ns() - int(0.1e9))
            if got and np.abs(got[-1][1].qdot).max() > speed:
                return
            time.sleep(0.02)
        raise AssertionError(f"the arm did not move faster than {speed} rad/s\n{self.driver.text()[-3000:]}")

    def wait_settled(self, timeout_s: float = 20.0, window_s: float = 0.3, tol: float = 5e-4) -> None:
        """Until q has changed by at most ``tol`` over ``window_s`` (franky-sim's position hold settles slowly)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self.states(time.time_ns() - int(window_s * 1e9))
            if len(got) > 10 and np.ptp([st.q for _, st in got], axis=0).max() <= tol:
                return
            time.sleep(0.1)
        raise AssertionError("the arm did not settle")

    def commander(self, profile: str, qdot) -> subprocess.Popen:
        prof = get_profile(profile)
        cmd = [sys.executable, "-m", "tests.drivers.commander", "--connect", self.network.hub(), "--rig", RIG,
               "--names", *prof.active, "--qdot", *map(str, qdot)]
        return subprocess.Popen(cmd, env=child_env(), cwd=REPO_ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)

    def stats(self) -> dict:
        return query_stats(self.session, RIG, "robot_sim") or {}


def rest_after(states: list[tuple[float, JointState]], t: float) -> float:
    """Seconds after ``t`` until the arm is at rest for good (inf if it is still moving at the end)."""
    after = [(ts, st) for ts, st in states if ts >= t]
    moving = [i for i, (_, st) in enumerate(after) if np.abs(st.qdot).max() > STILL]
    if not after or (moving and moving[-1] == len(after) - 1):
        return float("inf")
    return (after[moving[-1] + 1][0] if moving else after[0][0]) - t


def _check(hub: str, profile: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "keyservo.cli", "check", "driver", "--connect", hub, "--profile",
                           profile], env=child_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=240)


@pytest.mark.parametrize("profile", ["panda-3j5kp", "panda-4j6kp"])
def test_the_check_passes_against_franky_sim(tmp_path, profile: str) -> None:
    network = LocalNetwork(hub_port=free_port())
    with FrankySim(free_host(), tmp_path) as sim, open_session(ZenohSettings(listen=(network.hub(),))):
        driver = Driver(network, sim.host, profile, tmp_path)
        try:
            out = _check(network.hub(), profile)
        finally:
            driver.stop()
    assert out.returncode == 0, out.stdout + out.stderr[-2000:] + driver.text()[-3000:]
    assert "PASS: all" in out.stdout and "robot/status" in out.stdout, out.stdout
    assert driver.proc.returncode == 0, driver.text()[-3000:]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """franky-sim (the reflex-injecting server) + the franky driver on panda-3j5kp, ready."""
    tmp = tmp_path_factory.mktemp("franky")
    network = LocalNetwork(hub_port=free_port())
    host = free_host()
    sim = FrankySim(host, tmp, command=[sys.executable, "-m", "tests.drivers.franky_sim_faults", "--hostname", host])
    sim.start()
    with open_session(ZenohSettings(listen=(network.hub(),))) as session:
        tap = Tap(session, RIG, (keys.ROBOT_STATE, keys.ROBOT_STATUS))
        driver = Driver(network, sim.host, "panda-3j5kp", tmp)
        r = Rig(session, network, sim, driver, tap)
        try:
            r.wait_status(lambda st: st.state == "ready", 0, 120, "ready")
            yield r
        finally:
            driver.stop()
            sim.kill()


def test_nan_and_unknown_joint_commands_move_nothing_and_are_counted(rig) -> None:
    from common.messages import JointCommand

    rig.wait_settled()
    before, t0 = rig.stats(), time.time_ns()
    pub = rig.session.declare_publisher(keys.key(RIG, keys.SERVO_COMMAND))
    active = list(get_profile("panda-3j5kp").active)
    for k in range(20):
        qdot = np.array([0.3, np.nan if k % 2 else np.inf, 0.3])
        pub.put(JointCommand(seq=k, names=active, qdot=qdot).encode())
        time.sleep(0.03)                                  # apart: servo/command's inbox keeps the newest only
        pub.put(JointCommand(seq=k, names=[*active[:2], "panda_joint9"], qdot=np.full(3, 0.3)).encode())
        time.sleep(0.03)
    time.sleep(0.5)
    pub.undeclare()
    got = rig.states(t0)
    q = np.array([st.q for _, st in got])
    assert len(got) > 50 and np.abs(q - q[0]).max() <= 2e-3, np.abs(q - q[0]).max()
    arm_ms = np.array([st.arm_time_ns for _, st in got], float) / 1e6    # libfranka's robot time, whole ms
    assert (np.diff(arm_ms) >= 1).all() and (arm_ms == np.round(arm_ms)).all(), arm_ms[:10]
    after = rig.stats()
    dropped = after["dropped"] - before.get("dropped", 0)        # replaced in the inbox before it was read
    refused = [after.get(k, 0) - before.get(k, 0) for k in ("refused_nonfinite", "refused_joint")]
    assert sum(refused) + dropped == 40 and min(refused) >= 15, after


def test_the_servo_killed_mid_motion_leaves_the_arm_at_rest_within_0_3_s(rig) -> None:
    cmd = rig.commander("panda-3j5kp", [0.3, -0.3, 0.3])
    try:
        rig.wait_moving()
        time.sleep(0.33)                                      # between two of its commands
    finally:
        t_kill = time.time()
        cmd.kill()
        cmd.wait()
    time.sleep(1.0)
    took = rest_after(rig.states(int((t_kill - 1.0) * 1e9)), t_kill)
    print(f"at rest {took:.3f} s after the servo's stand-in was killed")
    assert took <= 0.3, f"at rest {took:.3f} s after the kill"
    st = rig.wait_status(lambda s: "watchdog" in s.reason, int((t_kill - 0.5) * 1e9), 5, "watchdog")
    assert st.state == "ready"
    # back, so that the next test starts near home
    back = rig.commander("panda-3j5kp", [-0.3, 0.3, -0.3])
    time.sleep(0.5)
    back.kill()
    back.wait()


def test_a_reflex_stops_recovers_holds_with_the_reason_and_the_next_command_resumes(rig) -> None:
    cmd = rig.commander("panda-3j5kp", [0.15, -0.15, 0.15])
    try:
        rig.wait_moving(speed=0.1)
        t0 = time.time_ns()
        rig.sim.signal()                                    # SIGUSR1: a reflex
        hold = rig.wait_status(lambda s: s.state == "hold" and "reflex" in s.reason, t0, 10, "hold: reflex")
        assert "recovered" in hold.reason, hold.reason
        rig.wait_status(lambda s: s.state == "moving", t0 + 1, 10, "moving again")
        rig.wait_moving(speed=0.1)
    finally:
        cmd.kill()
        cmd.wait()
    assert rig.stats().get("faults", 0) >= 1


def test_franky_sim_killed_and_restarted_the_driver_holds_reconnects_and_moves_on(rig) -> None:
    cmd = rig.commander("panda-3j5kp", [0.1, -0.1, 0.1])
    try:
        rig.wait_moving(speed=0.05)
        t0 = time.time_ns()
        rig.sim.kill()
        lost = rig.wait_status(lambda s: s.state == "hold" and "lost the link" in s.reason, t0, 20, "hold: lost")
        q_lost = rig.states(t0 - int(1e9))[-1][1].q
        deadline = time.monotonic() + 20
        while "connecting to the arm, attempt 2:" not in rig.driver.text():   # two attempts fail, each logged
            assert time.monotonic() < deadline, rig.driver.text()[-3000:]
            time.sleep(0.1)
        rig.sim.start()                                      # a restarted arm: at franky-sim's own start pose
        t1 = time.time_ns()
        rig.wait_status(lambda s: "reconnected" in s.reason, t1, 60, "hold: reconnected")
        q_back = rig.states(t1)[-1][1].q
        np.testing.assert_allclose(q_back, q_lost, atol=0.02)   # back where it was when the link broke
        rig.wait_status(lambda s: s.state == "moving", t1, 10, "moving again")
        rig.wait_moving(speed=0.05)
    finally:
        cmd.kill()
        cmd.wait()
    assert "lost the link" in lost.reason and rig.stats().get("reconnects", 0) == 1
    assert rig.driver.text().count("connected to the arm (attempt") == 2


def test_sigterm_mid_motion_stops_the_arm_before_the_driver_exits(rig) -> None:
    import franky

    cmd = rig.commander("panda-3j5kp", [-0.3, 0.3, -0.3])
    try:
        rig.wait_moving()
        rig.driver.proc.send_signal(signal.SIGTERM)
        assert rig.driver.proc.wait(timeout=20) == 0, rig.driver.text()[-3000:]
    finally:
        cmd.kill()
        cmd.wait()
    last = rig.states()[-1][1]
    assert np.abs(last.qdot).max() <= STILL, last.qdot                # its last word: at rest
    assert rig.statuses()[-1].reason == "stopped: the driver is exiting"
    robot = franky.Robot(rig.sim.host, realtime_config=franky.RealtimeConfig.Ignore)   # the arm itself, after
    q0 = robot.current_joint_positions
    time.sleep(0.3)
    assert np.abs(robot.current_joint_velocities).max() <= STILL
    assert np.abs(robot.current_joint_positions - q0).max() <= 1e-3
    np.testing.assert_allclose(q0 - last.q, PANDA_MODEL_OFFSET, atol=2e-3)   # in the profile's angles
