"""``keyservo score RUN.mcap [--reference truth|REF.mcap] [--json]``: a run's summary.json from its MCAP log.

Everything is computed from the log alone (docs/protocol.md, sections "Run directory and summary.json" and
"Metrics"):

* ``converged``: servo/status reported ``converged`` continuously for ≥ ``converged_hold_s`` (status log
  times), or the last status is ``converged``; ``converged_hold_s`` is the run's own (metadata
  "converged_hold_s", which ``keyservo up --converged-hold-s`` writes; 1 s for a recording without it) and
  is reported beside ``converged``; ``final_error_px``: the last status's error_px;
* ``frames``: camera/image messages; ``dropped_frames``: camera seqs with no track/keypoints message;
* ``final_truth_error_px`` = ‖truth_c − goal_truth_c‖ over the control keypoints c of the last camera/truth
  (sim only); ``final_joint_error_rad`` = ‖q_a − goal_q‖ over the active joints a of the last robot/state;
* ``control``: :func:`common.metrics.control_metrics` of servo/status feature_error, t from the status log
  times, starting at the first status in phase servo (the end of the excitation that initialises Ĵ: the
  excitation swing is not a response to the goal, so it must not count as overshoot);
* ``keypoints``: :func:`common.metrics.keypoint_metrics` of track/keypoints against camera/truth (or the
  reference run's track/keypoints) matched by seq, over all keypoints; reported = status measured, predicted
  or gated, and visible; expected = visible in the reference (and, for a reference run, reported there);
* ``latency_ms``: :func:`common.metrics.latency_ms` of the servo/command stamps;
* ``jacobian``: :func:`common.metrics.jacobian_metrics` of servo/status from the first servo-phase status
  on, Δq = dq·dt, s = feature_error (s = e + p*, the constant cancels), J = camera/truth jacobian rows of the
  control keypoints matched by seq.

Malformed payloads are skipped and counted (``malformed_messages``), never fatal.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common import keys
from common import messages as msg
from common.mcap_io import McapReadError, read_messages, read_metadata
from common.metrics import control_metrics, jacobian_metrics, keypoint_metrics, latency_ms

DEFAULT_CONVERGED_HOLD_S = 1.0    # hold of a recording whose metadata has no converged_hold_s (older runs)
REPORTED_STATUS = (msg.KP_MEASURED, msg.KP_PREDICTED, msg.KP_GATED)
_DECODERS: dict[str, type[msg.Message]] = {
    keys.ROBOT_STATE: msg.JointState,
    keys.CAMERA_IMAGE: msg.Frame,
    keys.CAMERA_TRUTH: msg.Keypoints,
    keys.INPAINT_IMAGE: msg.Frame,
    keys.DETECT_KEYPOINTS: msg.Keypoints,
    keys.TRACK_KEYPOINTS: msg.Keypoints,
    keys.SERVO_GOAL: msg.Keypoints,
    keys.SERVO_COMMAND: msg.JointCommand,
    keys.SERVO_STATUS: msg.ServoStatus,
}


class ScoreError(ValueError):
    """A log that cannot be scored (missing, unreadable, or not an MCAP recording)."""


@dataclass
class StatusSample:
    """One servo/status message with its log time."""

    t_ns: int
    seq: int
    phase: str
    error_px: float
    cond: float
    jhat: np.ndarray | None
    dq: np.ndarray | None
    feature_error: np.ndarray | None


@dataclass
class RunLog:
    """The decoded streams of one rig in a recording (images dropped except the first)."""

    path: Path
    metadata: dict[str, str]
    rig: str | None = None
    frame_seqs: list[int] = field(default_factory=list)
    first_frame: np.ndarray | None = None
    truth: dict[int, msg.Keypoints] = field(default_factory=dict)
    last_truth: msg.Keypoints | None = None
    track: list[tuple[int, msg.Keypoints]] = field(default_factory=list)
    goal: msg.Keypoints | None = None
    last_state: msg.JointState | None = None
    command_stamps: list[dict[str, int]] = field(default_factory=list)
    statuses: list[StatusSample] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def add(self, stream: str, log_ns: int, m: msg.Message) -> None:
        """File one decoded message (its type is the one :data:`_DECODERS` gives for ``stream``)."""
        self.counts[stream] = self.counts.get(stream, 0) + 1
        if isinstance(m, msg.Frame) and stream == keys.CAMERA_IMAGE:
            self.frame_seqs.append(m.seq)
            if self.first_frame is None:
                self.first_frame = np.array(m.image)
        elif isinstance(m, msg.Keypoints) and stream == keys.CAMERA_TRUTH:
            self.truth[m.seq] = m
            self.last_truth = m
        elif isinstance(m, msg.Keypoints) and stream == keys.TRACK_KEYPOINTS:
            self.track.append((log_ns, m))
        elif isinstance(m, msg.Keypoints) and stream == keys.SERVO_GOAL:
            self.goal = m
        elif isinstance(m, msg.JointState):
            self.last_state = m
        elif isinstance(m, msg.JointCommand):
            self.command_stamps.append(dict(m.stamps))
        elif isinstance(m, msg.ServoStatus):
            self.statuses.append(StatusSample(log_ns, m.seq, m.phase, m.error_px, m.cond, m.jhat, m.dq,
                                              m.feature_error))

    # -------------------------------------------------------------------------------- metadata access

    def meta_json(self, name: str) -> Any:
        """A JSON-encoded metadata value, or None when absent or not JSON (noted in ``warnings``)."""
        raw = self.metadata.get(name)
        if raw is None:
            return None
        try:
            return json.loads(raw)
        except ValueError:
            self.warnings.append(f"metadata {name}={raw!r} is not JSON; ignored")
            return None

    def meta_float(self, name: str) -> float | None:
        raw = self.metadata.get(name)
        if raw is None:
            return None
        try:
            val = float(raw)
        except ValueError:
            self.warnings.append(f"metadata {name}={raw!r} is not a number; ignored")
            return None
        return val if math.isfinite(val) else None

    def control_indices(self) -> list[int] | None:
        ctrl = self.meta_json("control")
        if isinstance(ctrl, list) and all(isinstance(c, int) and c >= 0 for c in ctrl) and ctrl:
            return ctrl
        return None


def load_run(path: str | Path, *, rig: str | None = None) -> RunLog:
    """Decode one rig's streams from an MCAP log (``path`` or a run directory holding session.mcap).

    The rig: the ``rig`` argument, else the metadata "rig" when it has streams, else the rig with the most
    servo/status messages (noted in ``warnings``).
    """
    p = Path(path)
    if p.is_dir():
        p = p / "session.mcap"
    try:
        metadata = read_metadata(p)
        logs: dict[str, RunLog] = {}
        for rec in read_messages(p, topics=f"{keys.PREFIX}/**"):
            parts = rec.topic.split("/", 2)
            if len(parts) != 3 or (rig is not None and parts[1] != rig):
                continue
            stream = parts[2]
            cls = _DECODERS.get(stream)
            if cls is None:
                continue
            log = logs.setdefault(parts[1], RunLog(p, metadata, parts[1]))
            try:
                m = cls.decode(rec.payload)
            except msg.MessageError:
                log.malformed[stream] = log.malformed.get(stream, 0) + 1
                continue
            log.add(stream, rec.log_time_ns, m)
    except McapReadError as exc:
        raise ScoreError(str(exc)) from None
    except OSError as exc:
        raise ScoreError(f"{p}: cannot read ({exc.strerror or exc}); check the path and its permissions") from None
    if rig is not None:
        return logs.get(rig, RunLog(p, metadata, rig))
    meta_rig = metadata.get("rig")
    if meta_rig in logs:
        return logs[meta_rig]
    if not logs:
        return RunLog(p, metadata, meta_rig)
    busiest = max(logs.values(), key=lambda lg: (len(lg.statuses), sum(lg.counts.values())))
    if meta_rig is not None:
        busiest.warnings.append(f"metadata rig {meta_rig!r} has no streams; scored {busiest.rig!r}")
    elif len(logs) > 1:
        busiest.warnings.append(f"several rigs {sorted(logs)} and no metadata rig; scored {busiest.rig!r}")
    return busiest


# --------------------------------------------------------------------------------------------- pieces

def _converged(statuses: list[StatusSample], hold_s: float = DEFAULT_CONVERGED_HOLD_S) -> bool:
    """Converged for ``hold_s`` without a break (status log times), or converged at the last status."""
    if not statuses:
        return False
    if statuses[-1].phase == "converged":
        return True
    start: int | None = None
    for st in statuses:
        if st.phase == "converged":
            start = st.t_ns if start is None else start
            if (st.t_ns - start) / 1e9 >= hold_s:
                return True
        else:
            start = None
    return False


def _converged_hold_s(log: RunLog) -> float:
    """The run's converged hold (metadata converged_hold_s), or the default for a recording without one."""
    hold = log.meta_float("converged_hold_s")
    if hold is not None and hold < 0:
        log.warnings.append(f"metadata converged_hold_s={hold} is negative; used {DEFAULT_CONVERGED_HOLD_S} s")
        hold = None
    return DEFAULT_CONVERGED_HOLD_S if hold is None else hold


def _final_truth_error(log: RunLog) -> float | None:
    goal = log.meta_json("goal_truth")
    if log.last_truth is None or goal is None:
        return None
    try:
        g = np.asarray(goal, np.float64).reshape(-1, 2)
    except (ValueError, TypeError):
        log.warnings.append("metadata goal_truth is not a (K, 2) list; final_truth_error_px skipped")
        return None
    xy = log.last_truth.xy
    ctrl = log.control_indices() or list(range(min(len(g), len(xy))))
    if max(ctrl) >= min(len(g), len(xy)):
        log.warnings.append(f"control {ctrl} exceeds truth/goal_truth keypoints; final_truth_error_px skipped")
        return None
    return float(np.linalg.norm(xy[ctrl] - g[ctrl]))


def _final_joint_error(log: RunLog) -> float | None:
    goal_q, active = log.meta_json("goal_q"), log.meta_json("active")
    st = log.last_state
    if st is None or not isinstance(goal_q, list) or not isinstance(active, list) or len(goal_q) != len(active):
        return None
    try:
        q = np.array([st.q[st.names.index(name)] for name in active])
    except ValueError:
        log.warnings.append(f"robot/state has no joint among {active}; final_joint_error_rad skipped")
        return None
    return float(np.linalg.norm(q - np.asarray(goal_q, np.float64)))


def _servo_series(statuses: list[StatusSample], start_phases: tuple[str, ...], need_jac: bool
                  ) -> list[StatusSample]:
    """Statuses from the first one in ``start_phases`` on that carry feature_error (and, with ``need_jac``,
    jhat (2C, N) and dq (N,)), all shaped like the first such status."""
    first = next((i for i, s in enumerate(statuses) if s.phase in start_phases), None)
    if first is None:
        return []
    out: list[StatusSample] = []
    ref: tuple[Any, ...] | None = None
    for s in statuses[first:]:
        fe = s.feature_error
        if fe is None or fe.size < 2 or fe.size % 2:
            continue
        if need_jac:
            if s.jhat is None or s.dq is None or s.jhat.shape != (fe.size, s.dq.size):
                continue
            shape: tuple[Any, ...] = (fe.shape, s.jhat.shape)
        else:
            shape = (fe.shape,)
        ref = shape if ref is None else ref
        if shape == ref:
            out.append(s)
    return out


def _control(log: RunLog) -> dict[str, float | None]:
    series = _servo_series(log.statuses, ("servo",), need_jac=False)
    conv = log.meta_float("converge_px") or 0.0
    if len(series) < 2:
        return control_metrics(np.zeros(0), np.zeros((0, 2)), conv)
    t = np.array([(s.t_ns - series[0].t_ns) / 1e9 for s in series])
    e = np.stack([s.feature_error for s in series])  # type: ignore[misc]
    return control_metrics(t, e, conv)


def reported(kp: msg.Keypoints) -> np.ndarray:
    """(K,) bool: the keypoints a Keypoints message reports (visible, status measured, predicted or gated)."""
    return np.asarray(kp.visible, bool) & np.isin(kp.status, REPORTED_STATUS)


def _keypoints(log: RunLog, ref: RunLog | None) -> dict[str, float | None]:
    track = {m.seq: m for _, m in log.track}
    if ref is None:
        refs = {seq: (k.xy, np.asarray(k.visible, bool)) for seq, k in log.truth.items()}
    else:
        refs = {m.seq: (m.xy, reported(m)) for _, m in ref.track}
    preds, reps, rxy, exps = [], [], [], []
    mismatched = 0
    for seq in sorted(track.keys() & refs.keys()):
        kp, (xy, exp) = track[seq], refs[seq]
        if len(kp.xy) != len(xy):
            mismatched += 1
            continue
        preds.append(kp.xy)
        reps.append(reported(kp))
        rxy.append(xy)
        exps.append(exp)
    if mismatched:
        log.warnings.append(f"{mismatched} track/reference pairs differ in keypoint count; skipped")
    if not preds or len({len(p) for p in preds}) != 1:
        return keypoint_metrics(np.zeros((0, 1, 2)), np.zeros((0, 1), bool), np.zeros((0, 1, 2)))
    return keypoint_metrics(np.stack(preds), np.stack(reps), np.stack(rxy), np.stack(exps))


def _held_for(series: list[StatusSample], dt: float) -> np.ndarray:
    """How long each status's command was in force (s): until the next status, by the log times (one clock, the
    recorder's); ``dt`` for the last, and any gap clipped to [0, 5·dt] (a hold or a lost link is not motion).
    A dropped frame is then a longer interval, not a missing ``dt``."""
    t = np.array([s.t_ns for s in series], np.float64) / 1e9
    held = np.diff(t, append=t[-1] + dt) if len(t) else np.zeros(0)
    return np.clip(held, 0.0, 5.0 * dt)


def _jacobian(log: RunLog) -> dict[str, float | None]:
    series = _servo_series(log.statuses, ("servo",), need_jac=True)
    if not series:
        return jacobian_metrics(np.zeros((0, 2, 1)), np.zeros((0, 1)), np.zeros((0, 2)))
    dt = log.meta_float("dt")
    if dt is None or dt <= 0:
        tt = np.array([s.t_ns for s in series]) / 1e9
        dt = float(np.median(np.diff(tt))) if len(tt) > 1 else 0.0
        log.warnings.append(f"metadata dt missing; used the median status period {dt:.4f} s")
    jhat = np.stack([s.jhat for s in series])  # type: ignore[misc]
    dq = np.stack([s.dq for s in series]) * _held_for(series, dt)[:, None]  # type: ignore[misc]
    feats = np.stack([s.feature_error for s in series])  # type: ignore[misc]
    n_c = feats.shape[1] // 2
    ctrl = log.control_indices() or list(range(n_c))
    rows = np.ravel([[2 * c, 2 * c + 1] for c in ctrl]) if len(ctrl) == n_c else None
    j_true = np.full(jhat.shape, np.nan)
    found = False
    for i, s in enumerate(series):
        tr = log.truth.get(s.seq)
        if rows is None or tr is None or tr.jacobian is None:
            continue
        if tr.jacobian.shape[0] > rows.max() and tr.jacobian.shape[1] == jhat.shape[2]:
            j_true[i] = tr.jacobian[rows]
            found = True
    return jacobian_metrics(jhat, dq, feats, j_true if found else None)


def _round(x: float, nd: int) -> float:
    """``nd`` decimals, or ``nd`` significant digits below 1 (so 3.2e-5 rad stays 3.2e-5)."""
    if x == 0 or abs(x) >= 1:
        return round(x, nd)
    return round(x, nd - 1 - math.floor(math.log10(abs(x))))


def _clean(obj: Any, nd: int = 4) -> Any:
    """Round floats (see :func:`_round`); NaN/inf become None (JSON-safe)."""
    if isinstance(obj, dict):
        return {k: _clean(v, nd) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v, nd) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _round(float(obj), nd) if math.isfinite(obj) else None
    return obj


def summarize_log(log: RunLog, ref: RunLog | None = None) -> dict[str, Any]:
    """Every summary.json field from decoded streams (see the module docstring)."""
    md = log.metadata
    track_seqs = {m.seq for _, m in log.track}
    hold_s = _converged_hold_s(log)
    summary: dict[str, Any] = {
        "profile": md.get("profile"),
        "detector": md.get("detector"),
        "inpaint": md.get("inpaint"),
        "detector_model": md.get("detector_model"),
        "rig": log.rig,
        "converged": _converged(log.statuses, hold_s),
        "converged_hold_s": hold_s,
        "final_error_px": log.statuses[-1].error_px if log.statuses else None,
        "frames": len(log.frame_seqs),
        "dropped_frames": len(set(log.frame_seqs) - track_seqs),
        "final_truth_error_px": _final_truth_error(log),
        "final_joint_error_rad": _final_joint_error(log),
        "control": _control(log),
        "keypoints": _keypoints(log, ref),
        "latency_ms": latency_ms(log.command_stamps),
        "jacobian": _jacobian(log),
        "reference": "truth" if ref is None else str(ref.path),
        "messages": dict(sorted(log.counts.items())),
        "malformed_messages": sum(log.malformed.values()),
        "malformed_by_stream": dict(sorted(log.malformed.items())),
        "warnings": list(dict.fromkeys(log.warnings)),
    }
    return _clean(summary)


def summarize(path: str | Path, *, reference: str | Path = "truth") -> dict[str, Any]:
    """summary.json of the run recorded in ``path``; ``reference``: "truth" or a reference run's MCAP."""
    log = load_run(path)
    ref = None if str(reference) == "truth" else load_run(reference, rig=None)
    return summarize_log(log, ref)


# --------------------------------------------------------------------------------------------- CLI

def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) >= 1e4 or (v != 0 and abs(v) < 1e-3) else f"{v:.3f}".rstrip("0").rstrip(".")
    return str(v)


def format_table(summary: dict[str, Any]) -> str:
    """A readable, aligned text table of a summary."""
    lines: list[str] = []
    width = 24

    def row(name: str, val: Any, indent: int = 0) -> None:
        lines.append(f"{' ' * indent}{name:<{width - indent}} {_fmt(val)}")

    for k, v in summary.items():
        if k in ("messages", "malformed_by_stream", "warnings"):
            continue
        if isinstance(v, dict):
            lines.append(f"{k}:")
            for k2, v2 in v.items():
                if isinstance(v2, dict):
                    row(k2, "  ".join(f"{a}={_fmt(b)}" for a, b in v2.items()), 2)
                else:
                    row(k2, v2, 2)
        else:
            row(k, v)
    if summary.get("malformed_by_stream"):
        row("malformed by stream", ", ".join(f"{a}: {b}" for a, b in summary["malformed_by_stream"].items()))
    for w in summary.get("warnings", []):
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="keyservo score", description="Score a recorded run from its MCAP log.")
    ap.add_argument("run", help="RUN.mcap (or a run directory holding session.mcap)")
    ap.add_argument("--reference", default="truth",
                    help="'truth' (camera/truth, default) or REF.mcap: a reference run matched by seq")
    ap.add_argument("--json", action="store_true", help="print summary.json instead of a table")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: ``argv`` is what follows ``keyservo score``. Returns 0, or 2 on unusable input."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        summary = summarize(args.run, reference=args.reference)
    except ScoreError as exc:
        print(f"keyservo score: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2, allow_nan=False) if args.json else format_table(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
