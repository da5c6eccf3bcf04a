"""keyservo keep-awake: SCHED_IDLE spinners, one per CPU, that never take time from a normal task and never
outlive the process that started them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from keyservo.rig.keep_awake import KeepAwake, KeepAwakeSettings, main


def _policy(pid: int, timeout_s: float = 10.0) -> int:
    """The scheduling policy of ``pid`` once the spinner has set it (it starts as SCHED_OTHER)."""
    deadline = time.monotonic() + timeout_s
    while True:
        policy = os.sched_getscheduler(pid)
        if policy == os.SCHED_IDLE or time.monotonic() > deadline:
            return policy
        time.sleep(0.05)


def _alive(pid: int) -> bool:
    """Running or sleeping: not gone, and not a zombie waiting for a reaper."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_one_idle_policy_spinner_pinned_to_each_cpu_for_the_block_only():
    cpus = sorted(os.sched_getaffinity(0))
    with KeepAwake() as keeper:
        assert keeper.cpus == cpus and len(keeper.spinners) == len(cpus)
        for cpu, p in zip(cpus, keeper.spinners):
            assert _policy(p.pid) == os.SCHED_IDLE
            assert os.sched_getaffinity(p.pid) == {cpu}
            assert p.poll() is None
        spinners = list(keeper.spinners)
    assert all(p.poll() is not None for p in spinners)
    assert not keeper.spinners


def test_spinners_die_with_a_killed_parent():
    code = textwrap.dedent("""
        import sys, time
        from keyservo.rig.keep_awake import KeepAwake
        keeper = KeepAwake().__enter__()
        print(" ".join(str(p.pid) for p in keeper.spinners), flush=True)
        time.sleep(120)
    """)
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert pids
        for pid in pids:
            assert _policy(pid) == os.SCHED_IDLE          # armed: the death signal is set before the policy
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in pids)


def _work_s() -> float:
    """A fixed pure-Python workload's wall time (median of 3)."""
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        sum(i * i for i in range(1_500_000))
        times.append(time.perf_counter() - t0)
    return sorted(times)[1]


def test_a_normal_task_keeps_its_cpu_while_the_spinners_run():
    alone = _work_s()
    with KeepAwake():
        time.sleep(0.5)
        beside = _work_s()
    alone_again = _work_s()
    # SCHED_IDLE weighs 3 against a normal task's 1024, and a waking normal task preempts it at once
    assert beside <= 1.3 * max(alone, alone_again), (alone, beside, alone_again)


@pytest.mark.parametrize("cpus,say", [("99", "may run on CPUs"), ("0,x", "separated by commas"), (",", "choose")])
def test_a_bad_cpu_list_is_one_line_that_says_what_to_give(cpus, say, capsys):
    with pytest.raises(ValueError, match=say):
        KeepAwakeSettings(cpus=cpus).cpu_set()
    assert main(["--cpus", cpus]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("keyservo keep-awake: error:") and say in err and "\n" not in err


def test_a_spinner_that_cannot_start_is_one_error_and_leaves_none_behind(monkeypatch):
    monkeypatch.setattr(sys, "executable", "/bin/false")          # every spinner exits at once
    keeper = KeepAwake()
    with pytest.raises(RuntimeError, match="exited at start"):
        keeper.__enter__()
    assert not keeper.spinners


def test_the_command_runs_until_sigterm_and_takes_its_spinners_along():
    cli = subprocess.Popen([sys.executable, "-m", "keyservo.cli", "keep-awake"], stdout=subprocess.PIPE, text=True,
                           cwd="/")                                # any folder: the spinners still import keyservo
    try:
        assert "kept awake" in cli.stdout.readline()
        kids = [int(p) for p in subprocess.run(["pgrep", "-P", str(cli.pid)], capture_output=True,
                                               text=True).stdout.split()]
        assert len(kids) == len(os.sched_getaffinity(0))
        assert all(_policy(pid) == os.SCHED_IDLE for pid in kids)
        cli.send_signal(signal.SIGTERM)
        assert cli.wait(timeout=10) == 0
        assert not any(_alive(pid) for pid in kids)
    finally:
        cli.kill()
        cli.wait()
