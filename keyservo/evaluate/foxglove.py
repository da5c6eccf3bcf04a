"""``keyservo export foxglove RUN.mcap OUT.mcap``: a recording in the schemas the Foxglove app displays.

A keyservo MCAP carries msgpack, which Foxglove cannot decode. This writes, with the ``foxglove-sdk`` package,
for each rig ``R`` of the recording (topics keep the keyservo key, with a leading ``/``):

* ``/keyservo/R/camera/image`` and ``/keyservo/R/inpaint/image``: ``foxglove.CompressedImage`` (JPEG, or PNG);
* ``/keyservo/R/detect/keypoints``, ``…/track/keypoints``, ``…/camera/truth``: ``foxglove.ImageAnnotations``
  of the keypoints each message reports (detect and truth: visible; track: visible and measured, predicted or
  gated, predicted ones in a paler colour), stamped with their image's capture time;
* ``/keyservo/R/servo/goal``: ``foxglove.ImageAnnotations`` of the goal in force, once per camera frame with that
  frame's capture time, so the Image panel shows it on every frame;
* ``/keyservo/R/robot/state``, ``…/servo/command``, ``…/servo/status``: JSON with a JSON schema;
* ``/keyservo/log``: ``foxglove.Log``, the services' warnings and errors (the ``logs/`` folder that
  ``keyservo up`` writes beside ``session.mcap``, or ``--logs DIR``) and the exporter's own note of what it skipped.

Every message's log time is its capture stamp (``stamps["capture"]``), so the streams line up; a message without
one (robot/state, a command issued before the first frame) uses its earliest stamp, and a message without stamps
its recording time. Malformed messages are skipped and counted, never fatal.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

import cv2
import foxglove
import numpy as np
from foxglove import channels as fch
from foxglove import messages as fm
from foxglove.mcap import MCAPWriteOptions

from common import keys
from common import messages as msg
from common.mcap_io import RUN_METADATA, McapReadError, read_messages, read_metadata
from keyservo.evaluate.score import reported
from keyservo.evaluate.video import DETECT_BGR, GOAL_BGR, TRACK_BGR, TRUTH_BGR

LOG_TOPIC = "/keyservo/log"
_KP_STYLE = MappingProxyType({keys.DETECT_KEYPOINTS: (DETECT_BGR, 10.0), keys.TRACK_KEYPOINTS: (TRACK_BGR, 6.0),
                              keys.CAMERA_TRUTH: (TRUTH_BGR, 4.0), keys.SERVO_GOAL: (GOAL_BGR, 12.0)})
_IMAGE_STREAMS = (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE)
_JSON_STREAMS = (keys.ROBOT_STATE, keys.SERVO_COMMAND, keys.SERVO_STATUS)
_LOG_LINE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) (\S+) (DEBUG|INFO|WARNING|ERROR|CRITICAL) (.*)$")
_LOG_LEVELS = MappingProxyType({"WARNING": fm.LogLevel.Warning, "ERROR": fm.LogLevel.Error,
                                "CRITICAL": fm.LogLevel.Fatal})


class ExportError(ValueError):
    """Export arguments or an input that cannot be exported (one line saying what to change)."""


@dataclass(frozen=True)
class ExportSettings:
    """``rig``: None = every rig; ``logs``: service log folder (None = ``logs/`` beside the recording)."""

    rig: str | None = None
    image_format: str = "jpeg"
    jpeg_quality: int = 90
    logs: str | None = None

    def __post_init__(self) -> None:
        if self.image_format not in ("jpeg", "png"):
            raise ExportError(f"--image-format {self.image_format!r}: choose jpeg or png")
        if not 1 <= self.jpeg_quality <= 100:
            raise ExportError(f"--jpeg-quality {self.jpeg_quality}: choose 1..100")


@dataclass
class ExportResult:
    """Messages written per topic, malformed inputs skipped per stream, service log lines exported."""

    path: Path
    counts: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, int] = field(default_factory=dict)
    logs: int = 0


# --------------------------------------------------------------------------------------------- conversions

def source_time_ns(m: msg.Message, log_ns: int) -> int:
    """A message's capture stamp, else its earliest stamp, else its recording time."""
    if "capture" in m.stamps:
        return int(m.stamps["capture"])
    return int(min(m.stamps.values())) if m.stamps else int(log_ns)


def _ts(ns: int) -> fm.Timestamp:
    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _color(bgr: tuple[int, int, int], alpha: float = 1.0) -> fm.Color:
    return fm.Color(r=bgr[2] / 255, g=bgr[1] / 255, b=bgr[0] / 255, a=alpha)


def shown_keypoints(stream: str, kp: msg.Keypoints) -> np.ndarray:
    """Indices of the keypoints exported for a message: track's reported ones, else the visible ones."""
    mask = reported(kp) if stream == keys.TRACK_KEYPOINTS else np.asarray(kp.visible, bool)
    return np.flatnonzero(mask & np.isfinite(kp.xy).all(axis=1))


def annotations(stream: str, kp: msg.Keypoints, t_ns: int) -> fm.ImageAnnotations:
    """The keypoints as one points annotation (one colour per point) and a text label per point."""
    bgr, size = _KP_STYLE[stream]
    idx = shown_keypoints(stream, kp)
    ts = _ts(t_ns)
    predicted = kp.status != msg.KP_MEASURED
    colors = [_color(bgr, 0.5 if stream == keys.TRACK_KEYPOINTS and predicted[k] else 1.0) for k in idx]
    points = fm.PointsAnnotation(timestamp=ts, type=fm.PointsAnnotationType.Points, thickness=size,
                                 points=[fm.Point2(x=float(kp.xy[k, 0]), y=float(kp.xy[k, 1])) for k in idx],
                                 outline_colors=colors, outline_color=_color(bgr), fill_color=_color(bgr))
    texts = [fm.TextAnnotation(timestamp=ts, position=fm.Point2(x=float(kp.xy[k, 0]) + 6, y=float(kp.xy[k, 1]) - 6),
                               text=f"{kp.kind} {k}", font_size=10.0, text_color=_color(bgr),
                               background_color=fm.Color(r=0, g=0, b=0, a=0.5)) for k in idx] \
        if stream == keys.TRACK_KEYPOINTS else []
    return fm.ImageAnnotations(points=[points], texts=texts)


def _floats(a: np.ndarray | None) -> Any:
    return None if a is None else a.tolist()   # decoded arrays are finite


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def as_json(m: msg.Message) -> dict[str, Any]:
    """The exported JSON of a JointState, JointCommand or ServoStatus (non-finite numbers as null)."""
    head: dict[str, Any] = {"seq": m.seq, "stamps": dict(m.stamps)}
    if isinstance(m, msg.JointState):
        return {**head, "names": list(m.names), "q": m.q.tolist(), "qdot": m.qdot.tolist()}
    if isinstance(m, msg.JointCommand):
        return {**head, "names": list(m.names), "qdot": m.qdot.tolist()}
    if isinstance(m, msg.ServoStatus):
        return {**head, "phase": m.phase, "error_px": m.error_px, "cond": _finite(m.cond), "reason": m.reason,
                "dq": _floats(m.dq), "feature_error": _floats(m.feature_error), "jhat": _floats(m.jhat)}
    raise TypeError(f"no JSON export for {type(m).__name__}")


_NUMS = {"type": "array", "items": {"type": "number"}}
_HEAD = {"seq": {"type": "integer"}, "stamps": {"type": "object", "additionalProperties": {"type": "integer"},
                                                 "description": "stage -> wall-clock ns"}}


def json_schema(stream: str) -> dict[str, Any]:
    """The JSON schema of an exported JSON stream (robot/state, servo/command, servo/status)."""
    body: dict[str, Any] = {
        keys.ROBOT_STATE: {"names": {"type": "array", "items": {"type": "string"}},
                           "q": {**_NUMS, "description": "rad"}, "qdot": {**_NUMS, "description": "rad/s"}},
        keys.SERVO_COMMAND: {"names": {"type": "array", "items": {"type": "string"}},
                             "qdot": {**_NUMS, "description": "rad/s"}},
        keys.SERVO_STATUS: {"phase": {"type": "string", "enum": list(msg.SERVO_PHASES)},
                            "error_px": {"type": "number", "description": "||e|| px"},
                            "cond": {"type": ["number", "null"], "description": "condition number of J-hat"},
                            "reason": {"type": "string"},
                            "dq": {"type": ["array", "null"], "items": {"type": "number"}},
                            "feature_error": {"type": ["array", "null"], "items": {"type": "number"},
                                              "description": "e = p - p* px"},
                            "jhat": {"type": ["array", "null"], "items": _NUMS}},
    }[stream]
    title = {keys.ROBOT_STATE: "keyservo.JointState", keys.SERVO_COMMAND: "keyservo.JointCommand",
             keys.SERVO_STATUS: "keyservo.ServoStatus"}[stream]
    return {"title": title, "type": "object", "properties": {**_HEAD, **body}, "required": ["seq", "stamps"]}


def service_warnings(folder: Path) -> Iterator[tuple[int, str, str, str, str]]:
    """(time ns, level, logger, message, file name) of each WARNING+ entry in ``folder/*.log``.

    Times are the lines' local-time asctime (the services run on this machine); lines that do not start an
    entry (a traceback) belong to the entry before them.
    """
    for path in sorted(folder.glob("*.log")):
        entry: list[Any] | None = None
        try:
            lines = path.read_text(errors="replace").splitlines()
        except OSError:
            continue
        for line in lines:
            m = _LOG_LINE.match(line)
            if m is None:
                if entry is not None:
                    entry[3] += "\n" + line
                continue
            if entry is not None:
                yield tuple(entry)  # type: ignore[misc]
                entry = None
            if m.group(4) in _LOG_LEVELS:
                t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S").timestamp()
                entry = [int(t) * 1_000_000_000 + int(m.group(2)) * 1_000_000, m.group(4), m.group(3), m.group(5),
                         path.name]
        if entry is not None:
            yield tuple(entry)  # type: ignore[misc]


# --------------------------------------------------------------------------------------------- export

class _Out:
    """The foxglove channels of one export (created on first use) and their message counts."""

    def __init__(self, ctx: foxglove.Context) -> None:
        self.ctx = ctx
        self.channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def log(self, topic: str, make: Any, message: Any, t_ns: int) -> None:
        ch = self.channels.get(topic)
        if ch is None:
            ch = self.channels[topic] = make(topic)
        ch.log(message, log_time=int(t_ns))
        self.counts[topic] = self.counts.get(topic, 0) + 1


def _split(topic: str) -> tuple[str, str] | None:
    parts = topic.split("/", 2)
    return (parts[1], parts[2]) if len(parts) == 3 and parts[0] == keys.PREFIX else None


def export_foxglove(src: str | os.PathLike[str], dst: str | os.PathLike[str],
                    settings: ExportSettings | None = None) -> ExportResult:
    """Write the Foxglove recording of ``src`` (a .mcap, or a run directory holding session.mcap) to ``dst``."""
    s = settings or ExportSettings()
    src_p, dst_p = Path(src), Path(dst)
    if src_p.is_dir():
        src_p = src_p / "session.mcap"
    if dst_p.exists() and src_p.exists() and dst_p.resolve() == src_p.resolve():
        raise ExportError(f"OUT.mcap {dst_p} is the input; write the export to another file")
    if not dst_p.parent.is_dir():
        raise ExportError(f"OUT.mcap {dst_p}: folder {dst_p.parent} does not exist; create it or pick another path")
    try:
        meta = read_metadata(src_p)
        records = read_messages(src_p, topics=f"{keys.PREFIX}/**")
    except McapReadError as exc:
        raise ExportError(str(exc)) from None
    logs_dir = Path(s.logs) if s.logs is not None else src_p.parent / "logs"
    if s.logs is not None and not logs_dir.is_dir():
        raise ExportError(f"--logs {logs_dir}: no such folder; pass the run's logs/ folder or leave --logs out")
    ctx = foxglove.Context()
    out = _Out(ctx)
    image_ch = lambda t: fch.CompressedImageChannel(t, context=ctx)  # noqa: E731
    ann_ch = lambda t: fch.ImageAnnotationsChannel(t, context=ctx)  # noqa: E731
    log_ch = lambda t: fch.LogChannel(t, context=ctx)  # noqa: E731
    malformed: dict[str, int] = {}
    captures: dict[str, dict[int, int]] = {}     # rig -> seq -> capture ns of its camera frames
    goals: dict[str, msg.Keypoints] = {}          # rig -> the goal in force
    ext = ".jpg" if s.image_format == "jpeg" else ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, s.jpeg_quality] if s.image_format == "jpeg" else []
    tmp = dst_p.with_name(dst_p.name + ".part")
    last_ns = 0
    n_logs = 0
    try:
        with foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx,
                                writer_options=MCAPWriteOptions(compression_threads=0)) as writer:
            if meta:
                writer.write_metadata(RUN_METADATA, dict(meta))
            for rec in records:
                where = _split(rec.topic)
                if where is None or (s.rig is not None and where[0] != s.rig):
                    continue
                rig, stream = where
                if stream not in (*_IMAGE_STREAMS, *_JSON_STREAMS, *_KP_STYLE):
                    continue
                try:
                    m = msg.decode_any(rec.payload)
                    ok = isinstance(m, msg.Frame) if stream in _IMAGE_STREAMS else \
                        isinstance(m, msg.Keypoints) if stream in _KP_STYLE else \
                        not isinstance(m, (msg.Frame, msg.Keypoints))
                    if not ok:
                        raise msg.MessageError(f"{type(m).__name__} on {stream}")
                except msg.MessageError:
                    malformed[stream] = malformed.get(stream, 0) + 1
                    continue
                topic = f"/{rec.topic}"
                last_ns = max(last_ns, rec.log_time_ns)
                seq_caps = captures.setdefault(rig, {})
                if isinstance(m, msg.Frame):
                    t = source_time_ns(m, rec.log_time_ns)
                    if stream == keys.CAMERA_IMAGE:
                        seq_caps[m.seq] = t
                    ok, buf = cv2.imencode(ext, m.image, params)
                    out.log(topic, image_ch, fm.CompressedImage(timestamp=_ts(t), frame_id="camera",
                                                                data=buf.tobytes(), format=s.image_format), t)
                    if stream == keys.CAMERA_IMAGE and rig in goals:
                        out.log(f"/{keys.key(rig, keys.SERVO_GOAL)}", ann_ch,
                                annotations(keys.SERVO_GOAL, goals[rig], t), t)
                elif isinstance(m, msg.Keypoints) and stream == keys.SERVO_GOAL:
                    goals[rig] = m
                elif isinstance(m, msg.Keypoints):
                    t = int(m.stamps["capture"]) if "capture" in m.stamps else \
                        seq_caps.get(m.seq, source_time_ns(m, rec.log_time_ns))
                    out.log(topic, ann_ch, annotations(stream, m, t), t)
                else:
                    t = source_time_ns(m, rec.log_time_ns)
                    out.log(topic, lambda tp, st=stream: foxglove.Channel(tp, schema=json_schema(st), context=ctx),
                            as_json(m), t)
            if logs_dir.is_dir():
                for t, level, name, text, fname in service_warnings(logs_dir):
                    out.log(LOG_TOPIC, log_ch, fm.Log(timestamp=_ts(t), level=_LOG_LEVELS[level], message=text,
                                                      name=name, file=fname), t)
                    n_logs += 1
            for stream, n in sorted(malformed.items()):
                out.log(LOG_TOPIC, log_ch, fm.Log(timestamp=_ts(last_ns), level=fm.LogLevel.Warning,
                                                  name="keyservo.export", file=src_p.name,
                                                  message=f"skipped {n} malformed message(s) on {stream}"), last_ns)
        os.replace(tmp, dst_p)
    finally:
        tmp.unlink(missing_ok=True)
    return ExportResult(dst_p, dict(sorted(out.counts.items())), dict(sorted(malformed.items())), n_logs)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: ``argv`` is what follows ``keyservo export foxglove``."""
    ap = argparse.ArgumentParser(prog="keyservo export foxglove",
                                 description="Write a recording in Foxglove's schemas (images, keypoint "
                                 "annotations, JSON joint/servo streams, service warnings).")
    ap.add_argument("run", metavar="RUN.mcap", help="a keyservo recording (or a run directory)")
    ap.add_argument("out", metavar="OUT.mcap", help="the Foxglove MCAP to write (replaced if it exists)")
    ap.add_argument("--rig", default=None, help="export only this rig (default: every rig)")
    ap.add_argument("--image-format", default="jpeg", help="jpeg (default) or png")
    ap.add_argument("--jpeg-quality", type=int, default=90, help="1..100 (default 90)")
    ap.add_argument("--logs", default=None, help="folder of service *.log files (default: logs/ beside RUN.mcap)")
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        res = export_foxglove(args.run, args.out, ExportSettings(rig=args.rig, image_format=args.image_format,
                                                                 jpeg_quality=args.jpeg_quality, logs=args.logs))
    except ExportError as exc:
        print(f"keyservo export foxglove: {exc}", file=sys.stderr)
        return 2
    print(f"{res.path}: " + ", ".join(f"{t} {n}" for t, n in res.counts.items()))
    if res.malformed:
        print(f"skipped malformed: {res.malformed}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
