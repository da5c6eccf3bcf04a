"""keyservo report: the figures and summary.md exist and are real PNGs / a table, also for sparse logs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common import messages as msg
from common.mcap_io import McapRecorder
from keyservo.evaluate.report import main, make_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("error_norm.png", "keypoint_trajectories.png", "feature_errors.png")


def _write_run(run_dir: Path, n: int = 30) -> None:
    """A small converging run: 2 keypoints moving toward their goal over a 64x64 frame."""
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = {"rig": "sim0", "profile": "planar3", "control": "[0, 1]", "converge_px": "2.0", "dt": "0.1"}
    goal = np.array([[40.0, 20.0], [50.0, 45.0]])
    start = np.array([[10.0, 50.0], [20.0, 10.0]])
    t0 = 10**18
    with McapRecorder(run_dir / "session.mcap", metadata=meta) as rec:
        rec.write("keyservo/sim0/servo/goal", msg.Keypoints(xy=goal, kind="goal").encode(), t0)
        for i in range(n):
            t = t0 + i * 100_000_000
            xy = goal + (start - goal) * np.exp(-i / 6)
            img = np.zeros((64, 64, 3), np.uint8)
            img[20:40, 20:40] = (0, 0, 255)
            rec.write("keyservo/sim0/camera/image", msg.Frame(seq=i, image=img).encode(), t)
            rec.write("keyservo/sim0/track/keypoints", msg.Keypoints(seq=i, xy=xy, kind="track").encode(), t + 1)
            e = (xy - goal).ravel()
            phase = "excite" if i < 3 else ("converged" if np.linalg.norm(e) < 2 else "servo")
            st = msg.ServoStatus(seq=i, phase=phase, error_px=float(np.linalg.norm(e)), cond=3.0,
                                 jhat=np.eye(4, 2), dq=np.zeros(2), feature_error=e)
            rec.write("keyservo/sim0/servo/status", st.encode(), t + 2)


def _check_outputs(paths: list[Path], run_dir: Path) -> None:
    names = [p.name for p in paths]
    assert names == [*FIGURES, "summary.md"]
    for name in FIGURES:
        data = (run_dir / "report" / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5000, name


def test_report_writes_figures_and_summary(tmp_path):
    run_dir = tmp_path / "run"
    _write_run(run_dir)
    paths = make_report(run_dir)
    _check_outputs(paths, run_dir)
    md = (run_dir / "report" / "summary.md").read_text()
    assert "| final_error_px |" in md and "| control.rise_s |" in md and "| profile | planar3 |" in md


def test_report_prefers_existing_summary_json(tmp_path):
    run_dir = tmp_path / "run"
    _write_run(run_dir, n=5)
    (run_dir / "summary.json").write_text(json.dumps({"profile": "marker-profile", "converged": False}))
    make_report(run_dir)
    assert "| profile | marker-profile |" in (run_dir / "report" / "summary.md").read_text()


def test_report_on_a_log_with_no_messages(tmp_path):
    run_dir = tmp_path / "empty"
    run_dir.mkdir()
    McapRecorder(run_dir / "session.mcap", metadata={"profile": "planar3"}).close()
    _check_outputs(make_report(run_dir), run_dir)


@pytest.mark.parametrize("make", ["missing_dir", "no_session", "junk_session"])
def test_cli_bad_run_dir_exits_2(tmp_path, capsys, make):
    run_dir = tmp_path / "r"
    if make != "missing_dir":
        run_dir.mkdir()
    if make == "junk_session":
        (run_dir / "session.mcap").write_bytes(b"not an mcap file")
    assert main([str(run_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("keyservo report:")


def test_cli_prints_written_paths(tmp_path, capsys):
    run_dir = tmp_path / "run"
    _write_run(run_dir, n=8)
    assert main([str(run_dir)]) == 0
    assert capsys.readouterr().out.split() == [str(run_dir / "report" / n) for n in (*FIGURES, "summary.md")]
