"""``keyservo up`` ended from outside: SIGTERM is a Ctrl-C (stopped, scored), and a launcher killed outright
(SIGKILL) leaves no service running and a readable recording (each service dies with its launcher)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.mcap_io import read_messages
from common.zenoh_session import free_port
from keyservo.rig.pipeline import REPO_ROOT, child_env


def _services_of(port: int) -> list[int]:
    """PIDs of the service processes that connect to this hub port (what one `up` started)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"-m" in cmd and any(c.startswith(b"services.") for c in cmd) and \
                any(f"127.0.0.1:{port}".encode() in c for c in cmd):
            pids.append(int(d.name))
    return pids


def _start_up(tmp_path: Path) -> tuple[subprocess.Popen, int, Path]:
    port = free_port()
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "keyservo.cli", "up", "--profile", "planar3", "--detector", "aruco", "--goal",
           "random", "--seed", "1", "--duration", "60", "--out", str(run_dir), "--listen",
           f"tcp/127.0.0.1:{port}", "--no-report", "--converged-hold-s", "30"]
    err = tmp_path / "up.err"
    proc = subprocess.Popen(cmd, env=child_env(), cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=err.open("wb"))
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:                      # running: up's progress line shows frames
        if proc.poll() is not None:
            pytest.fail(f"up exited early: {err.read_text()[-2000:]}")
        rates = re.findall(r"fps: camera +([0-9.]+)", err.read_text(errors="replace"))
        if rates and float(rates[-1]) > 0:                  # frames flow through the chain
            break
        time.sleep(0.2)
    time.sleep(2.0)                                         # a few frames into the recording
    return proc, port, run_dir


def _wait_gone(port: int, timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (left := _services_of(port)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return left


def _describe(pid: int, log_dir: Path) -> str:
    """A survivor for the failure message: its command line, process state and the end of its log."""
    try:
        cmd = (Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
        status = {k: v.strip() for k, _, v in (line.partition(":") for line in
                                               Path(f"/proc/{pid}/status").read_text().splitlines())}
        wchan = Path(f"/proc/{pid}/wchan").read_text()
    except OSError as exc:
        return f"{pid}: gone while looked at ({exc})"
    name = next((c.removeprefix("services.") for c in cmd.split() if c.startswith("services.")), "?")
    log = log_dir / f"{name}.log"
    tail = log.read_text(errors="replace")[-1500:] if log.exists() else "(no log)"
    return (f"{pid} {name}: state {status.get('State')}, ppid {status.get('PPid')}, threads {status.get('Threads')}, "
            f"wchan {wchan}, SigCgt {status.get('SigCgt')}\n  {cmd}\n{tail}")


def test_sigterm_ends_a_run_like_ctrl_c(tmp_path):
    proc, port, run_dir = _start_up(tmp_path)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    err = (tmp_path / "up.err").read_text(errors="replace")
    assert proc.returncode == 0, err[-2000:]
    assert "interrupted: stopping the services" in err
    assert json.loads((run_dir / "summary.json").read_text())["frames"] > 0
    assert _wait_gone(port, 5.0) == []


def test_a_killed_launcher_takes_its_services_with_it(tmp_path):
    proc, port, run_dir = _start_up(tmp_path)
    children = _services_of(port)
    assert len(children) >= 6
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    left = _wait_gone(port, 20.0)
    report = [_describe(pid, run_dir / "logs") for pid in left]
    for pid in left:                                        # never leave them behind, even when failing
        os.kill(pid, signal.SIGKILL)
    assert left == [], "services outlived their launcher:\n" + "\n".join(report)
    topics = {m.topic.rsplit("/", 2)[-2] + "/" + m.topic.rsplit("/", 1)[-1]
              for m in read_messages(run_dir / "session.mcap")}
    assert {"camera/image", "servo/command", "robot/state"} <= topics
