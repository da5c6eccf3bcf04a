"""``keyservo check driver`` against real driver processes: robot_sim passes on every profile, and behind
position servos; a driver without a watchdog and one that accepts NaN each fail with their own row; bad
arguments get one line."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from common.profiles import get_profile
from keyservo.deploy.driver_check import DriverCheck, DriverCheckSettings, Row, format_table
from keyservo.rig.pipeline import child_env, query_stats

PROFILES = ("planar3", "panda-2j3kp", "panda-3j5kp", "panda-4j6kp")


def _check(hub: str, *args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "keyservo.cli", "check", "driver", "--connect", hub, *args],
                          env=child_env(), capture_output=True, text=True, timeout=timeout_s)


def _run_against(rig_net, module: str | None, profile: str, *extra: str) -> tuple[subprocess.CompletedProcess, dict]:
    session, pipe, network = rig_net
    pipe.start("robot_sim", ["--profile", profile, *extra], module=module)
    pipe.wait_ready(session)
    out = _check(network.hub(), "--profile", profile, "--json")
    pipe.check_alive()
    assert out.stdout.strip(), f"no output (rc {out.returncode}): {out.stderr[-2000:]}"
    return out, json.loads(out.stdout)


def _failed(report: dict) -> dict[str, str]:
    return {r["check"]: r["measured"] for r in report["rows"] if not r["passed"]}


@pytest.mark.parametrize("profile", PROFILES)
def test_robot_sim_passes_on_every_profile(rig_net, profile: str) -> None:
    out, report = _run_against(rig_net, None, profile)
    assert out.returncode == 0 and report["passed"] and not _failed(report), _failed(report)
    checks = [r["check"] for r in report["rows"]]
    for want in ("robot/state rate", "robot/state joint names", "robot/status", "clip above the limit", "watchdog",
                 "refuse NaN", "refuse inf", "refuse unknown joint", "refuse wrong length",
                 *(f"follow {j}" for j in get_profile(profile).active)):
        assert want in checks, f"no row {want!r} in {checks}"


def test_robot_sim_behind_position_servos_passes_through_the_position_interface(rig_net) -> None:
    """robot_sim's position-servo arm (20 ms latency, 50 ms lag) driven through the driver layer's position
    interface keeps every rule a velocity driver keeps, the watchdog's 0.3 s included."""
    out, report = _run_against(rig_net, None, "panda-3j5kp", "--interface", "position")
    assert out.returncode == 0 and report["passed"], _failed(report)


def test_robot_sim_and_the_check_take_a_rig_files_path(rig_net, tiny_rig) -> None:
    out, report = _run_against(rig_net, None, str(tiny_rig))
    assert out.returncode == 0 and report["passed"] and report["profile"] == "tiny", _failed(report)
    checks = [r["check"] for r in report["rows"]]
    assert "follow planar_joint2" in checks and "follow planar_joint1" not in checks   # tiny drives joints 2, 3


def test_a_driver_without_a_watchdog_fails_the_watchdog_rows(rig_net) -> None:
    out, report = _run_against(rig_net, "tests.drivers.no_watchdog", "planar3")
    failed = _failed(report)
    assert out.returncode == 1 and not report["passed"]
    assert set(failed) == {"watchdog", "watchdog, refused commands after"}, failed
    assert failed["watchdog"].startswith("still "), failed


def test_a_driver_that_accepts_nan_fails_the_nan_row(rig_net) -> None:
    out, report = _run_against(rig_net, "tests.drivers.accepts_nan", "panda-3j5kp")
    failed = _failed(report)
    assert out.returncode == 1 and not report["passed"]
    assert set(failed) == {"refuse NaN"}, failed
    assert failed["refuse NaN"].startswith("moved "), failed


def test_a_driver_still_moving_to_its_start_pose_is_not_commanded(rig_net) -> None:
    """A driver that says hold on robot/status (homing) past --ready-s fails the robot/status row, and the check
    sends it no command: its stats count none refused for not being ready."""
    session, pipe, network = rig_net
    pipe.start("robot_sim", ["--profile", "planar3"], module="tests.drivers.slow_home")
    pipe.wait_ready(session)
    out = _check(network.hub(), "--profile", "planar3", "--json", "--ready-s", "1")
    report = json.loads(out.stdout)
    assert out.returncode == 1 and [r["check"] for r in report["rows"]] == ["robot/status"], report
    assert report["rows"][0]["measured"].startswith("hold: moving to the profile's home"), report
    assert query_stats(session, "sim0", "robot_sim")["received"] == 0


def test_the_table_has_one_row_per_check_and_names_what_failed() -> None:
    rows = [Row("watchdog", False, "still 0.150 rad/s 0.60 s after the last command", "zero within 0.3 s"),
            Row("follow planar_joint1", True, "+0.100→+0.100 rad/s", "same sign")]
    lines = format_table(rows, "title").splitlines()
    assert lines[0] == "title" and lines[1].split()[:3] == ["check", "result", "measured"]
    assert lines[2].split()[:2] == ["watchdog", "FAIL"] and "still 0.150 rad/s" in lines[2]
    assert lines[3].split()[:3] == ["follow", "planar_joint1", "PASS"]
    assert lines[-1] == "FAIL: 1 of 2 checks failed (watchdog)"
    assert format_table(rows[1:], "t").splitlines()[-1] == "PASS: all 1 checks"


def test_no_driver_and_bad_arguments_get_one_line(rig_net) -> None:
    _, _, network = rig_net
    out = _check(network.hub(), "--profile", "planar3", "--wait-s", "1")
    assert out.returncode == 1 and "no robot/state" in out.stderr and out.stderr.count("\n") == 1, out.stderr
    for args, says in ((["--profile", "nope"], "nope"), (["--speed", "-1"], "--speed"), (["--bogus"], "--bogus"),
                       (["--move-s", "0.1"], "--move-s")):
        out = _check(network.hub(), *args)
        assert out.returncode == 2 and says in out.stderr and out.stderr.count("\n") == 1, (args, out.stderr)
    out = subprocess.run([sys.executable, "-m", "keyservo.cli", "check"], env=child_env(), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "driver" in out.stderr and out.stderr.count("\n") == 1, out.stderr


def test_a_late_arm_is_measured_from_when_it_moves(rig_net) -> None:
    """An arm that starts 0.2 s after each command (the laggy arm's latency, or a loaded machine's late route)
    follows at the commanded speeds: the follow rows fit from when it moved and pass, and the responds row
    quotes the delay. (Its watchdog rows fail: it also stops 0.2 s late.)"""
    out, report = _run_against(rig_net, "tests.drivers.laggy", "panda-3j5kp", "--latency-s", "0.2")
    rows = {r["check"]: r for r in report["rows"]}
    follow = {k: r for k, r in rows.items() if k.startswith("follow ") or k in ("responds", "clip above the limit")}
    assert all(r["passed"] for r in follow.values()), follow
    slowest = float(rows["responds"]["measured"].split("..")[1].split()[0])
    assert slowest >= 200, rows["responds"]


def test_an_arm_that_does_not_move_fails_the_responds_row(rig_net) -> None:
    out, report = _run_against(rig_net, "tests.drivers.laggy", "planar3", "--latency-s", "0.9")
    failed = _failed(report)
    assert out.returncode == 1 and failed["responds"].endswith("no motion within 0.5 s"), failed
    assert all("no motion" in failed[f"follow {j}"] for j in get_profile("planar3").active), failed


def test_a_motion_in_which_the_check_paused_is_run_again(rig_net) -> None:
    """A 0.35 s pause of the check's own commands inside a follow motion lets the driver's watchdog stop the arm:
    that motion measured the check's machine, so it is undone and run again, and every row still passes."""
    session, pipe, network = rig_net
    pipe.start("robot_sim", ["--profile", "planar3"])
    pipe.wait_ready(session)
    check = DriverCheck(session, DriverCheckSettings(profile="planar3"))
    put, calls = check._put, []

    def pausing_put(names, qdot):                 # fault injection: the check's machine stalls once
        calls.append(1)
        if len(calls) == 10:
            time.sleep(0.35)
        return put(names, qdot)

    check._put = pausing_put
    try:
        rows = {r.check: r for r in check.run()}
    finally:
        check.close()
    assert all(r.passed for r in rows.values()), [r for r in rows.values() if not r.passed]
    assert "1 motions run again" in rows["responds"].measured, rows["responds"]
