"""``keyservo report RUN_DIR|RUN.mcap [--no-video] [--out DIR]``: figures, a video and a page for a recorded run.

Reads ``RUN_DIR/session.mcap`` (or any recording, e.g. one made by ``keyservo record`` on a real rig) and writes
``RUN_DIR/report/`` (for a file: ``report/`` beside it, or ``--out``):

* ``error_norm.png``: ‖e(t)‖ = servo/status error_px over time, log y, the convergence threshold
  (metadata converge_px) as a line, servo phases shaded;
* ``keypoint_trajectories.png``: the track keypoints' image paths over the first camera frame, with start
  (first track message) and goal (last servo/goal) markers;
* ``feature_errors.png``: each coordinate of e = p − p* (servo/status feature_error) over time;
* ``summary.md``: the summary (``RUN_DIR/summary.json`` when present, else scored from the log) as a table;
* ``run.mp4`` and ``poster.jpg``: the annotated video (:mod:`keyservo.evaluate.video`), unless ``--no-video``
  or the recording has no camera frames;
* ``index.html``: the video, the plots and the summary on one offline page (:mod:`keyservo.evaluate.html_report`).

Figures are drawn with matplotlib's Agg canvas (no display, no pyplot state).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from keyservo.evaluate.html_report import PageFigure, write_html
from keyservo.evaluate.score import REPORTED_STATUS, RunLog, ScoreError, load_run, summarize_log
from keyservo.evaluate.video import VideoError, VideoResult, VideoSettings, write_video
from keyservo.ros2.identify import NotOursError, require_recording

PHASE_COLORS = {"idle": "#dddddd", "excite": "#ffd59e", "servo": "#c6dbef", "converged": "#c7e9c0",
                "hold": "#fcbba1"}


class ReportError(ValueError):
    """A run directory that cannot be reported on."""


def _t0(log: RunLog) -> int:
    times = [s.t_ns for s in log.statuses] + [t for t, _ in log.track]
    return min(times) if times else 0


def _no_data(ax: Axes, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in the log", ha="center", va="center", transform=ax.transAxes)


def plot_error_norm(log: RunLog, path: Path) -> Path:
    """‖e‖ over time on a log scale, threshold line, phases shaded."""
    fig = Figure(figsize=(8, 4.5), dpi=100)
    ax = fig.add_subplot()
    st = log.statuses
    if st:
        t0 = _t0(log)
        t = np.array([(s.t_ns - t0) / 1e9 for s in st])
        err = np.maximum(np.array([s.error_px for s in st]), 1e-3)
        seen: dict[str, None] = {}
        start = 0
        for i in range(1, len(st) + 1):
            if i == len(st) or st[i].phase != st[start].phase:
                end = t[i] if i < len(st) else t[-1]
                ax.axvspan(t[start], end, color=PHASE_COLORS.get(st[start].phase, "#eeeeee"), lw=0, alpha=0.8)
                seen[st[start].phase] = None
                start = i
        ax.plot(t, err, color="k", lw=1.5, label="‖e‖")
        ax.set_yscale("log")
        conv = log.meta_float("converge_px")
        handles: list[Any] = [ax.lines[0]]
        if conv is not None and conv > 0:
            handles.append(ax.axhline(conv, color="tab:red", ls="--", lw=1, label=f"threshold {conv:g} px"))
        handles += [Patch(color=PHASE_COLORS.get(p, "#eeeeee"), label=p) for p in seen]
        ax.legend(handles=handles, loc="upper right", fontsize=8)
    else:
        _no_data(ax, "servo/status messages")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("feature error ‖e‖ (px)")
    ax.set_title(f"{log.metadata.get('profile', 'run')}: feature error norm")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _track_arrays(log: RunLog) -> np.ndarray | None:
    """(T, K, 2) track positions with NaN where a keypoint was not reported."""
    if not log.track:
        return None
    k = len(log.track[0][1].xy)
    rows = []
    for _, m in log.track:
        if len(m.xy) != k:
            continue
        rep = np.asarray(m.visible, bool) & np.isin(m.status, REPORTED_STATUS)
        rows.append(np.where(rep[:, None], m.xy, np.nan))
    return np.stack(rows)


def plot_trajectories(log: RunLog, path: Path) -> Path:
    """Track keypoint paths over the first camera frame, with start and goal markers."""
    fig = Figure(figsize=(6.5, 6.5), dpi=100)
    ax = fig.add_subplot()
    if log.first_frame is not None:
        ax.imshow(log.first_frame[..., ::-1])  # bgr8 -> rgb
    xy = _track_arrays(log)
    if xy is not None:
        colors = [f"C{i % 10}" for i in range(xy.shape[1])]
        for k in range(xy.shape[1]):
            ax.plot(xy[:, k, 0], xy[:, k, 1], "-", color=colors[k], lw=1.5, label=f"kp {k}")
            ok = np.flatnonzero(np.isfinite(xy[:, k, 0]))
            if ok.size:
                ax.plot(*xy[ok[0], k], "o", color=colors[k], mec="w", ms=8)
        ax.plot([], [], "o", color="gray", mec="w", ms=8, label="start")
    else:
        _no_data(ax, "track/keypoints")
    if log.goal is not None:
        g = log.goal.xy
        ax.plot(g[:, 0], g[:, 1], "*", color="yellow", mec="k", ms=14, ls="none", label="goal")
    if log.first_frame is None:
        ax.invert_yaxis()
        ax.set_aspect("equal")
    ax.set_title("track keypoints over the first frame")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8, framealpha=0.8)
    fig.tight_layout()
    fig.savefig(path)
    return path


def plot_feature_errors(log: RunLog, path: Path) -> Path:
    """Each coordinate of e = p − p* over time."""
    fig = Figure(figsize=(8, 4.5), dpi=100)
    ax = fig.add_subplot()
    st = [s for s in log.statuses if s.feature_error is not None]
    sizes = {s.feature_error.size for s in st}  # type: ignore[union-attr]
    if st and len(sizes) == 1:
        t0 = _t0(log)
        t = np.array([(s.t_ns - t0) / 1e9 for s in st])
        e = np.stack([s.feature_error for s in st])  # type: ignore[misc]
        ctrl = log.control_indices()
        n_c = e.shape[1] // 2
        names = ctrl if ctrl is not None and len(ctrl) == n_c else list(range(n_c))
        for j in range(e.shape[1]):
            ax.plot(t, e[:, j], color=f"C{(j // 2) % 10}", ls="-" if j % 2 == 0 else "--", lw=1.2,
                    label=f"kp {names[j // 2]} {'xy'[j % 2]}" if j // 2 < len(names) else f"e{j}")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    else:
        _no_data(ax, "servo/status feature_error")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("e = p − p* (px)")
    ax.set_title("feature error per coordinate")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _flatten(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, dict) and v:
            rows += _flatten(v, f"{prefix}{k}.")
        else:
            rows.append((f"{prefix}{k}", v))
    return rows


def summary_rows(summary: dict[str, Any]) -> list[tuple[str, str]]:
    """(dotted field, shown value) of each summary field: ``–`` for nothing, JSON for lists and maps."""
    def cell(v: Any) -> str:
        if v is None:
            return "–"
        if isinstance(v, (list, dict)):
            return json.dumps(v) if v else "–"
        return str(v)

    return [(k, cell(v)) for k, v in _flatten(summary)]


def summary_markdown(summary: dict[str, Any]) -> str:
    """The summary as a two-column markdown table."""
    lines = [f"# Run summary: {summary.get('profile') or 'run'}", "", "| field | value |", "|---|---|"]
    lines += ["| {} | {} |".format(k, v.replace("|", "\\|")) for k, v in summary_rows(summary)]
    return "\n".join(lines) + "\n"


FIGURE_CAPTIONS = MappingProxyType({
    "error_norm.png": "Feature error norm ‖e‖ over time (log scale), servo phases shaded",
    "keypoint_trajectories.png": "Tracked keypoint paths over the first camera frame",
    "feature_errors.png": "Each coordinate of e = p − p* over time"})


def _headline(summary: dict[str, Any]) -> list[tuple[str, str, bool | None]]:
    def num(v: Any, unit: str) -> str:
        return "–" if not isinstance(v, (int, float)) else f"{v:g} {unit}".strip()

    conv = summary.get("converged")
    return [("converged", "–" if conv is None else ("yes" if conv else "no"), None if conv is None else bool(conv)),
            ("final ‖e‖", num(summary.get("final_error_px"), "px"), None),
            ("final truth error", num(summary.get("final_truth_error_px"), "px"), None),
            ("detector", str(summary.get("detector") or "–"), None),
            ("inpaint", str(summary.get("inpaint") or "–"), None),
            ("frames", num(summary.get("frames"), ""), None)]


def write_index(out: Path, summary: dict[str, Any], figures: Sequence[Path], video: VideoResult | None,
                why_no_video: str) -> Path:
    """``out/index.html``: the video, the figures and the summary table on one offline page."""
    return write_html(out / "index.html", title=f"keyservo run: {summary.get('profile') or 'run'}",
                      headline=_headline(summary), rows=summary_rows(summary),
                      figures=[PageFigure(f, FIGURE_CAPTIONS.get(f.name, f.stem)) for f in figures],
                      video=video, why_no_video=why_no_video)


def _locate(run: Path, out: str | Path | None) -> tuple[Path, Path, Path | None]:
    """(recording, report folder, summary.json or None) of a run directory or a recording file."""
    try:
        session = require_recording(run, "keyservo report")
    except NotOursError as exc:
        raise ReportError(str(exc)) from None
    if run.is_file():
        return session, Path(out) if out is not None else run.parent / "report", None
    return session, Path(out) if out is not None else run / "report", run / "summary.json"


def make_report(run_dir: str | Path, *, video: bool = True, out: str | Path | None = None,
                video_settings: VideoSettings | None = None) -> list[Path]:
    """Write the report (three PNGs, summary.md, run.mp4 + poster.jpg, index.html); return the paths written.

    ``run_dir``: a run directory holding session.mcap, or a recording file; ``out``: the report folder
    (default ``report/`` in the run directory, or beside the file).
    """
    session, out_dir, sj = _locate(Path(run_dir), out)
    try:
        log = load_run(session, verb="keyservo report")
    except ScoreError as exc:
        raise ReportError(str(exc)) from None
    summary: dict[str, Any] | None = None
    if sj is not None and sj.is_file():
        try:
            loaded = json.loads(sj.read_text())
            summary = loaded if isinstance(loaded, dict) else None
        except (OSError, ValueError):
            summary = None
    if summary is None:
        summary = summarize_log(log)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = [plot_error_norm(log, out_dir / "error_norm.png"),
               plot_trajectories(log, out_dir / "keypoint_trajectories.png"),
               plot_feature_errors(log, out_dir / "feature_errors.png")]
    md = out_dir / "summary.md"
    md.write_text(summary_markdown(summary))
    written = [*figures, md]
    result, why_not = None, "not made (--no-video)"
    if video:
        try:
            result = write_video(session, out_dir / "run.mp4", video_settings or VideoSettings(),
                                 poster_path=out_dir / "poster.jpg")
        except VideoError as exc:
            why_not = str(exc)
    if result is not None:
        written += [result.path] + ([result.poster] if result.poster is not None else [])
    written.append(write_index(out_dir, summary, figures, result, why_not))
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: ``argv`` is what follows ``keyservo report``."""
    ap = argparse.ArgumentParser(prog="keyservo report", description="Draw a recorded run's report: plots, "
                                 "summary, annotated video (run.mp4) and an offline page (index.html).")
    ap.add_argument("run_dir", help="a run directory holding session.mcap, or a .mcap recording")
    ap.add_argument("--video", action=argparse.BooleanOptionalAction, default=True,
                    help="write report/run.mp4, the annotated video (default: on; --no-video skips it)")
    ap.add_argument("--out", default=None, help="the report folder (default: RUN_DIR/report, or report/ "
                    "beside a .mcap file)")
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        paths = make_report(args.run_dir, video=args.video, out=args.out)
    except ReportError as exc:
        print(f"keyservo report: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
