"""Closed loops through the driver layer, every service a process (camera, learned detect, track, servo):

* through the real protocol: ``keyservo up --driver franky`` on a franky-sim server the test runs; the server is
  killed mid-motion and started again, and the loop converges without any other service restarted; the arm's
  measured accelerations and jerks stay within Franka's published limits (skips without the franka extra);
* through the position interface: ``keyservo up --driver-args "--interface position"``, robot_sim behind
  position servos, converges.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import pytest

from common import keys
from common.mcap_io import read_messages
from common.messages import RobotStatus
from common.zenoh_session import free_port
from keyservo.evaluate.arm_dynamics import arm_dynamics
from keyservo.rig.franky_sim import FrankySim, franky_available, free_host, restart_while_servoing
from keyservo.rig.pipeline import REPO_ROOT, child_env
from services.driver.franka_limits import FRANKA


def _up(run_dir, port: int, *args: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "keyservo.cli", "up", "--profile", "panda-3j5kp", "--detector", "learned",
           "--goal", "random", "--seed", "1", "--duration", "90", "--out", str(run_dir),
           "--listen", f"tcp/127.0.0.1:{port}", "--quiet", "--no-report", *args]
    return subprocess.Popen(cmd, env=child_env(), cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _statuses(mcap) -> list[RobotStatus]:
    return [RobotStatus.decode(m.payload) for m in read_messages(mcap)
            if m.topic == keys.key(keys.DEFAULT_RIG, keys.ROBOT_STATUS)]


@pytest.mark.skipif(bool(franky_available()), reason=franky_available() or "franky is installed")
def test_the_loop_through_franky_converges_again_after_franky_sim_restarts_mid_motion(tmp_path) -> None:
    port, run_dir = free_port(), tmp_path / "franky"
    with FrankySim(free_host(), tmp_path / "sim") as sim:
        up = _up(run_dir, port, "--driver", "franky", "--driver-args", f"--host {sim.host} --no-realtime")
        fault: dict = {}
        t = threading.Thread(target=lambda: fault.update(restart_while_servoing(
            sim, f"tcp/127.0.0.1:{port}", keys.DEFAULT_RIG, after_s=0.5, down_s=1.0)), daemon=True)
        t.start()
        out, err = up.communicate(timeout=400)
        t.join(timeout=60)
    assert up.returncode == 0, err[-3000:]
    assert fault and fault["error_px"] > 10.0, fault                        # killed well before the goal
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["converged"] and summary["final_truth_error_px"] <= 5.0, summary
    said = [(s.state, s.reason) for s in _statuses(run_dir / "session.mcap")]
    lost = next(i for i, (st, why) in enumerate(said) if st == "hold" and "lost the link" in why)
    assert any("reconnected" in why for _, why in said[lost:]), said
    assert said[-1] == ("hold", "stopped: the driver is exiting")
    dyn = arm_dynamics(run_dir / "session.mcap")
    acc_share, jerk_share = dyn.worst(FRANKA.acceleration, FRANKA.jerk)
    assert acc_share <= 1.0 and jerk_share <= 1.0, (dyn.max_acc, dyn.max_jerk)
    assert dyn.rate_hz >= 95.0, dyn.rate_hz


def test_the_loop_through_the_position_interface_converges(tmp_path) -> None:
    run_dir = tmp_path / "position"
    up = _up(run_dir, free_port(), "--driver-args", "--interface position")
    out, err = up.communicate(timeout=300)
    assert up.returncode == 0, err[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["converged"] and summary["final_truth_error_px"] <= 5.0, summary
