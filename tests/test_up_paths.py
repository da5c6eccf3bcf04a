"""Paths on the command line are the caller's: ``up --out`` and ``record OUT`` from a folder outside the checkout."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from common import keys
from common.mcap_io import read_messages
from common.messages import Keypoints
from common.zenoh_session import free_port
from keyservo.rig.pipeline import REPO_ROOT, child_env

NAMES = ("run", "run.mcap", "elsewhere")  # what these tests write, relative to their folder


def _checkout_state() -> set[str]:
    """The checkout's entries named like what these tests write (untracked or ignored ones included)."""
    found = {name for name in NAMES if (REPO_ROOT / name).exists()}
    if (REPO_ROOT / ".git").exists():
        out = subprocess.run(["git", "status", "--porcelain", "--ignored", "--untracked-files=all"], cwd=REPO_ROOT,
                             capture_output=True, text=True, timeout=60)
        found |= {ln[3:] for ln in out.stdout.splitlines() if ln[3:].split("/")[0] in NAMES}
    return found


def test_up_out_is_the_callers_folder(tmp_path):
    before = _checkout_state()
    cmd = [sys.executable, "-m", "keyservo.cli", "up", "--profile", "planar3", "--detector", "aruco", "--goal",
           "random", "--seed", "1", "--duration", "30", "--out", "run", "--listen",
           f"tcp/127.0.0.1:{free_port()}", "--quiet", "--no-report"]
    proc = subprocess.run(cmd, env=child_env(), cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run_dir = tmp_path / "run"
    assert (run_dir / "session.mcap").stat().st_size > 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["profile"] == "planar3" and summary["frames"] > 0
    assert (run_dir / "logs" / "recorder.log").is_file()
    assert f"run directory: {run_dir.resolve()}" in proc.stdout
    assert _checkout_state() == before, "up wrote into the checkout"


def test_record_out_is_the_callers_folder(rig_net, tmp_path):
    session, _, network = rig_net
    where = tmp_path / "elsewhere"
    where.mkdir()
    before = _checkout_state()
    rec = subprocess.Popen([sys.executable, "-m", "keyservo.cli", "record", "run.mcap", "--connect", network.hub()],
                           env=child_env(), cwd=where, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if any(r.ok for r in session.liveliness().get(keys.alive(keys.DEFAULT_RIG, "recorder"), timeout=1.0)):
                break
            time.sleep(0.2)
        time.sleep(0.5)  # its subscription follows its liveliness token
        goal = Keypoints(kind="goal", xy=np.ones((5, 2)))
        for _ in range(10):
            session.put(keys.key(keys.DEFAULT_RIG, keys.SERVO_GOAL), goal.encode())
            time.sleep(0.05)
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGINT)
        out, _ = rec.communicate(timeout=30)
    assert rec.returncode == 0, out
    path = where / "run.mcap"
    assert sum(1 for _ in read_messages(path, topics="keyservo/*/servo/goal")) >= 1
    assert not (tmp_path / "run.mcap").exists() and not Path(REPO_ROOT / "elsewhere").exists()
    assert _checkout_state() == before, "record wrote into the checkout"
