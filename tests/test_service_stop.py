"""A service whose stop is stuck (its stage blocked in a call) still ends after a stop signal: its threads'
tracebacks go to stderr and it exits STOP_DEADLINE_S later, so it never outlives the launcher that stopped it."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from common.service import STOP_DEADLINE_S
from common.zenoh_session import free_port
from keyservo.rig.pipeline import REPO_ROOT, child_env

SCRIPT = """
import sys, threading
from common.service import Service, ServiceOptions
from common.zenoh_session import ZenohSettings

def stuck_in_a_call():
    print("ticking", flush=True)
    threading.Event().wait() if sys.argv[2] == "stuck" else None

with Service("stuck", ServiceOptions(zenoh=ZenohSettings(listen=(f"tcp/127.0.0.1:{sys.argv[1]}",)))) as service:
    service.run(tick=stuck_in_a_call, period_s=0.05)
"""


def _start(how: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(free_port()), how], env=child_env(), cwd=REPO_ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ticking", proc.stderr.read()
    return proc


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stuck_stop_ends_the_process_with_its_tracebacks(sig):
    proc = _start("stuck")
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=STOP_DEADLINE_S + 20)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"still running {STOP_DEADLINE_S + 20:.0f} s after the signal")
    waited = time.monotonic() - t0
    assert proc.returncode == 1
    assert waited >= STOP_DEADLINE_S - 1                 # the stop had its chance first
    assert "Timeout" in err and "stuck_in_a_call" in err  # where it was stuck, in its log


def test_a_stop_that_ends_in_time_exits_cleanly():
    proc = _start("free")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=STOP_DEADLINE_S + 20)
    assert proc.returncode == 0, err[-2000:]
    assert "Timeout" not in err
