"""End to end over Zenoh with real processes: convergence, offline score, replay, killed recorder."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from common import keys
from common.mcap_io import McapRecorder, read_messages
from common.messages import Frame, Keypoints
from keyservo.evaluate.score import summarize
from keyservo.rig.pipeline import REPO_ROOT, child_env
from keyservo.rig.replay import replay
from tests.conftest import Tap


@pytest.fixture(scope="module")
def planar_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run") / "planar3"
    from common.zenoh_session import free_port
    cmd = [sys.executable, "-m", "keyservo.cli", "up", "--profile", "planar3", "--detector", "aruco",
           "--goal", "random", "--seed", "1", "--duration", "60", "--out", str(run_dir),
           "--listen", f"tcp/127.0.0.1:{free_port()}", "--quiet"]
    proc = subprocess.run(cmd, env=child_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir, proc.stdout


def test_up_converges_and_writes_the_run_directory(planar_run):
    run_dir, stdout = planar_run
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["converged"], summary
    assert summary["final_error_px"] <= 3.0
    assert summary["final_truth_error_px"] <= 3.0
    assert (run_dir / "session.mcap").stat().st_size > 0
    assert (run_dir / "report" / "error_norm.png").stat().st_size > 0
    assert (run_dir / "report" / "keypoint_trajectories.png").stat().st_size > 0
    assert str(run_dir.resolve()) in stdout


def test_offline_score_equals_the_runs_summary(planar_run):
    run_dir, _ = planar_run
    out = subprocess.run([sys.executable, "-m", "keyservo.cli", "score", str(run_dir / "session.mcap"), "--json"],
                         env=child_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == json.loads((run_dir / "summary.json").read_text())


def test_replayed_images_reproduce_the_recorded_track(planar_run, rig_net, tmp_path):
    run_dir, _ = planar_run
    session, pipe, _ = rig_net
    pipe.start("detect", ["--profile", "planar3"])
    pipe.start("track", ["--profile", "planar3"])
    pipe.wait_ready(session)
    tap = Tap(session, keys.DEFAULT_RIG, [keys.TRACK_KEYPOINTS])
    time.sleep(0.5)  # let the new subscriptions propagate, so the first replayed frame is not lost in routing
    # The stages keep only the newest frame, so a burst on a loaded host drops one by design. Hence: only the
    # frames the recorded track used (one the live run dropped never reached the recorded filters, and would
    # give the fresh ones an extra update), at half speed (a recording's first frames can come 3 ms apart, the
    # camera catching up after a slow first render). The track's time comes from the stamps, so its output is
    # the same.
    recorded = {}
    for m in read_messages(run_dir / "session.mcap", topics="keyservo/*/track/keypoints"):
        kp = Keypoints.decode(m.payload)
        recorded[kp.seq] = kp
    used = tmp_path / "used_frames.mcap"
    with McapRecorder(used) as out:
        for m in read_messages(run_dir / "session.mcap", topics="keyservo/*/camera/image"):
            if Frame.decode(m.payload).seq in recorded:
                out.write(m.topic, m.payload, m.log_time_ns)
    sent = replay(session, used, rate=0.5, pattern="camera/image")
    assert sent == len(recorded) > 20
    time.sleep(1.0)
    fresh = {kp.seq: kp for kp in (Keypoints.decode(p) for _, p in tap.get(keys.TRACK_KEYPOINTS))}
    common = sorted(set(recorded) & set(fresh))
    assert len(common) >= 0.99 * len(recorded)
    close = [np.nanmax(np.abs(recorded[s].xy - fresh[s].xy)) <= 0.01 for s in common]
    assert np.mean(close) >= 0.99, f"{np.mean(close):.3f} of frames within 0.01 px"


def test_score_reads_a_recording_after_sigkill(rig_net, tmp_path):
    session, pipe, _ = rig_net
    prof = ["--profile", "planar3"]
    path = tmp_path / "killed.mcap"
    rec = pipe.start("recorder", ["--out", str(path), "--chunk-size", "65536"])
    pipe.start("robot_sim", prof)
    pipe.start("camera", prof)
    pipe.wait_ready(session)
    tap = Tap(session, keys.DEFAULT_RIG, [keys.CAMERA_IMAGE])
    assert tap.wait_for(keys.CAMERA_IMAGE, 20)
    rec.proc.send_signal(signal.SIGKILL)
    rec.proc.wait()
    n = sum(1 for _ in read_messages(path, topics="keyservo/*/camera/image"))
    assert n >= 10
    summary = summarize(path)
    assert summary["frames"] == n


def test_markerless_loop_converges_with_the_committed_planar3_detector(tmp_path):
    """No markers in the scene: the learned detector alone drives the arm to the goal."""
    from common.zenoh_session import free_port
    run_dir = tmp_path / "learned"
    cmd = [sys.executable, "-m", "keyservo.cli", "up", "--profile", "planar3", "--detector", "learned",
           "--goal", "random", "--seed", "2", "--duration", "60", "--out", str(run_dir),
           "--listen", f"tcp/127.0.0.1:{free_port()}", "--quiet", "--no-report"]
    proc = subprocess.run(cmd, env=child_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["detector"] == "learned"
    assert summary["converged"] and summary["final_error_px"] <= 3.0, summary
    assert summary["final_truth_error_px"] <= 5.0, summary


def test_occluded_loop_converges_through_the_inpainter(tmp_path):
    """Small occluders in front of the Panda: inpaint → learned detector → UKF still drives it to the goal."""
    from common.zenoh_session import free_port
    run_dir = tmp_path / "occluded"
    cmd = [sys.executable, "-m", "keyservo.cli", "up", "--profile", "panda-3j5kp", "--detector", "learned",
           "--inpaint", "on", "--occluder", "small", "--goal", "random", "--seed", "1", "--duration", "60",
           "--out", str(run_dir), "--listen", f"tcp/127.0.0.1:{free_port()}", "--quiet", "--no-report"]
    proc = subprocess.run(cmd, env=child_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["inpaint"] == "on" and "inpaint" in summary["latency_ms"], summary
    assert summary["converged"] and summary["final_error_px"] <= 3.0, summary
    assert summary["final_truth_error_px"] <= 6.0, summary
