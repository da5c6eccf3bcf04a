"""Real recordings for the report, video and Foxglove tests, each made once per test session.

``inpainted_run`` is a real ``keyservo up`` run (MuJoCo renders, every service a process, the recorder's MCAP and
the report ``up`` writes): panda-3j5kp, the learned detector behind the inpainter, the small occluders, truth.
``record_like`` derives from it what ``keyservo record`` captures on a real rig: the same messages without the
sim-only streams (camera/truth, robot/state) and without the run metadata (no dt: the rate must come from the
capture stamps). Both live under the session's base temp folder, so the test modules share them.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from common import keys
from common.mcap_io import McapRecorder, read_messages, read_metadata
from common.zenoh_session import free_port
from keyservo.rig.pipeline import REPO_ROOT, child_env

RUN_ARGS = ("--profile", "panda-3j5kp", "--detector", "learned", "--inpaint", "on", "--occluder", "small",
            "--goal", "random", "--seed", "1", "--duration", "6")
SIM_ONLY = (keys.CAMERA_TRUTH, keys.ROBOT_STATE)


def inpainted_run(factory: pytest.TempPathFactory) -> Path:
    """The run directory (session.mcap, summary.json, logs/, report/) of the shared ``keyservo up`` run."""
    run_dir = factory.getbasetemp() / "shared-runs" / "panda-inpaint"
    if (run_dir / "summary.json").is_file():
        return run_dir
    shutil.rmtree(run_dir, ignore_errors=True)
    cmd = [sys.executable, "-m", "keyservo.cli", "up", *RUN_ARGS, "--out", str(run_dir),
           "--listen", f"tcp/127.0.0.1:{free_port()}", "--quiet"]
    proc = subprocess.run(cmd, env=child_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir


def record_like(factory: pytest.TempPathFactory) -> Path:
    """``rig.mcap``: the shared run as a real rig's ``keyservo record`` would hold it (no truth, no metadata)."""
    out = factory.getbasetemp() / "shared-runs" / "rig" / "rig.mcap"
    if out.is_file():
        return out
    src = inpainted_run(factory) / "session.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    rig = read_metadata(src).get("rig", keys.DEFAULT_RIG)
    part = out.with_name("rig.mcap.part")
    with McapRecorder(part, metadata={"rig": rig}) as rec:
        for m in read_messages(src):
            if not any(m.topic == keys.key(rig, s) for s in SIM_ONLY):
                rec.write(m.topic, m.payload, m.log_time_ns, m.publish_time_ns)
    part.replace(out)
    return out
