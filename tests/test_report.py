"""keyservo report: each figure plots the recorded series, summary.md holds the summary's values, and
sparse or broken logs are handled."""

from __future__ import annotations

import html
import json
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.figure import Figure

from common import messages as msg
from common.mcap_io import McapRecorder
from keyservo.evaluate.report import main, make_report, summary_rows
from keyservo.evaluate.score import load_run, summarize_log

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("error_norm.png", "keypoint_trajectories.png", "feature_errors.png")
SIZES = {"error_norm.png": (800, 450), "keypoint_trajectories.png": (650, 650), "feature_errors.png": (800, 450)}
T0 = 10**18
GOAL = np.array([[40.0, 20.0], [50.0, 45.0]])
START = np.array([[10.0, 50.0], [20.0, 10.0]])


def _write_run(run_dir: Path, n: int = 30) -> dict[str, np.ndarray]:
    """A small converging run: 2 keypoints moving toward their goal over a 64x64 frame.

    Returns what was recorded: status times ``t`` (s after the first track message), ``error_px``,
    ``feature_error`` (n, 4), ``phase`` and the track positions ``xy`` (n, 2, 2)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = {"rig": "sim0", "profile": "planar3", "control": "[0, 1]", "converge_px": "2.0", "dt": "0.1"}
    rec_t, rec_err, rec_e, rec_phase, rec_xy = [], [], [], [], []
    with McapRecorder(run_dir / "session.mcap", metadata=meta) as rec:
        rec.write("keyservo/sim0/servo/goal", msg.Keypoints(xy=GOAL, kind="goal").encode(), T0)
        for i in range(n):
            t = T0 + i * 100_000_000
            xy = GOAL + (START - GOAL) * np.exp(-i / 6)
            img = np.zeros((64, 64, 3), np.uint8)
            img[20:40, 20:40] = (0, 0, 255)
            rec.write("keyservo/sim0/camera/image", msg.Frame(seq=i, image=img).encode(), t)
            rec.write("keyservo/sim0/track/keypoints", msg.Keypoints(seq=i, xy=xy, kind="track").encode(), t + 1)
            e = (xy - GOAL).ravel()
            phase = "excite" if i < 3 else ("converged" if np.linalg.norm(e) < 2 else "servo")
            st = msg.ServoStatus(seq=i, phase=phase, error_px=float(np.linalg.norm(e)), cond=3.0,
                                 jhat=np.eye(4, 2), dq=np.zeros(2), feature_error=e)
            rec.write("keyservo/sim0/servo/status", st.encode(), t + 2)
            rec_t.append((t + 2 - (T0 + 1)) / 1e9)
            rec_err.append(float(np.linalg.norm(e)))
            rec_e.append(e)
            rec_phase.append(phase)
            rec_xy.append(xy)
    return {"t": np.array(rec_t), "error_px": np.array(rec_err), "feature_error": np.array(rec_e),
            "phase": np.array(rec_phase), "xy": np.array(rec_xy)}


@pytest.fixture
def saved_figures(monkeypatch) -> dict[str, Figure]:
    """file name → the Figure that make_report saved under it (the PNG on disk is that figure)."""
    saved: dict[str, Figure] = {}
    original = Figure.savefig

    def spy(self: Figure, fname: Any, *args: Any, **kwargs: Any) -> Any:
        saved[Path(fname).name] = self
        return original(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    return saved


def _png_size(data: bytes) -> tuple[int, int]:
    assert data.startswith(PNG_MAGIC) and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _check_outputs(paths: list[Path], run_dir: Path, video: bool = True) -> None:
    names = [p.name for p in paths]
    assert names == [*FIGURES, "summary.md", *(("run.mp4", "poster.jpg") if video else ()), "index.html"]
    assert all(p.parent == run_dir / "report" and p.stat().st_size > 0 for p in paths)
    for name in FIGURES:
        data = (run_dir / "report" / name).read_bytes()
        assert _png_size(data) == SIZES[name], name
        assert len(data) > 5000, name


def _lines(fig: Figure) -> dict[str, Any]:
    (ax,) = fig.axes
    return {line.get_label(): line for line in ax.lines if not line.get_label().startswith("_")}


def _md_table(md: str) -> list[tuple[str, Any]]:
    """summary.md's rows, each value read back ('–' → None, JSON lists and maps, bools, numbers)."""
    rows = []
    for line in md.splitlines():
        if not line.startswith("| ") or line in ("| field | value |",):
            continue
        field, cell = (c.strip() for c in line.strip("|").split(" | ", 1))
        if cell == "–":
            value: Any = None
        elif cell in ("True", "False"):
            value = cell == "True"
        else:
            try:
                value = json.loads(cell.replace("\\|", "|"))
            except ValueError:
                value = cell
        rows.append((field, value))
    return rows


def _flat(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """The summary as (dotted field, value); empty lists/maps are shown as nothing."""
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out += _flat(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", None if v in ({}, []) else v))
    return out


def _assert_rows_equal(md_rows: list[tuple[str, Any]], expected: list[tuple[str, Any]]) -> None:
    assert [f for f, _ in md_rows] == [f for f, _ in expected]
    for (field, got), (_, want) in zip(md_rows, expected):
        if isinstance(want, float):
            assert got == pytest.approx(want, rel=1e-12), field
        else:
            assert got == want, field


def test_error_norm_figure_plots_the_recorded_error(tmp_path, saved_figures):
    run_dir = tmp_path / "run"
    rec = _write_run(run_dir)
    _check_outputs(make_report(run_dir), run_dir)
    fig = saved_figures["error_norm.png"]
    lines = _lines(fig)
    assert set(lines) == {"‖e‖", "threshold 2 px"}
    err = lines["‖e‖"]
    np.testing.assert_allclose(err.get_xdata(), rec["t"], atol=1e-9)
    np.testing.assert_allclose(err.get_ydata(), rec["error_px"], rtol=1e-12)
    np.testing.assert_allclose(lines["threshold 2 px"].get_ydata(), [2.0, 2.0])
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    # the phase shading: one span per run of equal phases, in order
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["‖e‖", "threshold 2 px", "excite", "servo", "converged"]
    assert len(ax.patches) == 3
    first_converged = int(np.flatnonzero(rec["phase"] == "converged")[0])
    spans = [p.get_x() for p in ax.patches]
    np.testing.assert_allclose(spans, [rec["t"][0], rec["t"][3], rec["t"][first_converged]], atol=1e-9)


def test_feature_error_figure_plots_each_coordinate(tmp_path, saved_figures):
    run_dir = tmp_path / "run"
    rec = _write_run(run_dir)
    make_report(run_dir)
    lines = _lines(saved_figures["feature_errors.png"])
    names = ["kp 0 x", "kp 0 y", "kp 1 x", "kp 1 y"]
    assert set(lines) == set(names)
    for j, name in enumerate(names):
        np.testing.assert_allclose(lines[name].get_xdata(), rec["t"], atol=1e-9)
        np.testing.assert_allclose(lines[name].get_ydata(), rec["feature_error"][:, j], rtol=1e-12, atol=1e-12)


def test_trajectory_figure_plots_the_track_and_goal(tmp_path, saved_figures):
    run_dir = tmp_path / "run"
    rec = _write_run(run_dir)
    make_report(run_dir)
    fig = saved_figures["keypoint_trajectories.png"]
    lines = _lines(fig)
    assert set(lines) == {"kp 0", "kp 1", "start", "goal"}
    for k in range(2):
        np.testing.assert_allclose(np.c_[lines[f"kp {k}"].get_xdata(), lines[f"kp {k}"].get_ydata()],
                                   rec["xy"][:, k], rtol=1e-12)
    np.testing.assert_allclose(np.c_[lines["goal"].get_xdata(), lines["goal"].get_ydata()], GOAL)
    starts = [np.r_[line.get_xdata(), line.get_ydata()] for line in fig.axes[0].lines
              if line.get_label().startswith("_") and line.get_marker() == "o"]
    np.testing.assert_allclose(starts, rec["xy"][0])
    (img,) = fig.axes[0].images
    assert img.get_array().shape == (64, 64, 3)


def test_summary_md_holds_the_scored_summary(tmp_path):
    run_dir = tmp_path / "run"
    rec = _write_run(run_dir)
    make_report(run_dir)
    rows = _md_table((run_dir / "report" / "summary.md").read_text())
    _assert_rows_equal(rows, _flat(summarize_log(load_run(run_dir / "session.mcap"))))
    got = dict(rows)
    assert got["profile"] == "planar3" and got["converged"] is True and got["frames"] == 30
    assert got["final_error_px"] == pytest.approx(rec["error_px"][-1], abs=1e-4)
    assert got["messages.servo/status"] == 30 and got["control.rise_s"] > 0


def test_report_prefers_existing_summary_json(tmp_path):
    run_dir = tmp_path / "run"
    _write_run(run_dir, n=5)
    summary = {"profile": "marker-profile", "converged": False, "final_error_px": 12.3456, "frames": 5,
               "detector": None, "control": {"rise_s": 1.25, "overshoot_pct": 0.0, "nested": {"x": -3}},
               "warnings": ["a | b", "c"], "malformed_by_stream": {}, "inpaint": "auto"}
    (run_dir / "summary.json").write_text(json.dumps(summary))
    make_report(run_dir)
    md = (run_dir / "report" / "summary.md").read_text()
    assert md.startswith("# Run summary: marker-profile\n")
    _assert_rows_equal(_md_table(md), _flat(summary))


def test_report_on_a_log_with_no_messages(tmp_path, saved_figures):
    run_dir = tmp_path / "empty"
    run_dir.mkdir()
    McapRecorder(run_dir / "session.mcap", metadata={"profile": "planar3"}).close()
    _check_outputs(make_report(run_dir), run_dir, video=False)
    assert "No video: " in (run_dir / "report" / "index.html").read_text()
    for name in FIGURES:
        assert not _lines(saved_figures[name]), name
    texts = [t.get_text() for t in saved_figures["error_norm.png"].axes[0].texts]
    assert texts == ["no servo/status messages in the log"]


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
    assert capsys.readouterr().out.split() == [str(run_dir / "report" / n) for n in (
        *FIGURES, "summary.md", "run.mp4", "poster.jpg", "index.html")]


def test_cli_no_video_and_a_recording_file(tmp_path, capsys):
    run_dir = tmp_path / "run"
    _write_run(run_dir, n=8)
    assert main([str(run_dir), "--no-video"]) == 0
    assert capsys.readouterr().out.split() == [str(run_dir / "report" / n) for n in (
        *FIGURES, "summary.md", "index.html")]
    assert "No video: not made (--no-video)" in (run_dir / "report" / "index.html").read_text()
    rec = tmp_path / "rig" / "run.mcap"                   # `keyservo record run.mcap`: a file, not a run directory
    rec.parent.mkdir()
    (run_dir / "session.mcap").rename(rec)
    assert main([str(rec), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "run.mp4").stat().st_size > 0 and (tmp_path / "out" / "index.html").is_file()
    assert main([str(rec), "--no-video"]) == 0 and (rec.parent / "report" / "index.html").is_file()


def test_page_and_markdown_show_the_same_rows(tmp_path):
    run_dir = tmp_path / "run"
    _write_run(run_dir, n=8)
    make_report(run_dir)
    page = (run_dir / "report" / "index.html").read_text()
    rows = summary_rows(summarize_log(load_run(run_dir / "session.mcap")))
    assert rows and all(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" in page for k, v in rows)
    assert '<video id="run-video" src="run.mp4" poster="poster.jpg"' in page
