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
its recording time. Malformed messages are skipped and counted, never fatal. The conversions live in
:mod:`keyservo.evaluate.foxglove_schema`, shared with the live bridge (``keyservo view``).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

import foxglove
from foxglove import messages as fm
from foxglove.mcap import MCAPWriteOptions

from common import keys
from common import messages as msg
from common.mcap_io import RUN_METADATA, McapReadError, read_messages, read_metadata
from keyservo.evaluate.foxglove_schema import (
    LOG,
    STREAMS,
    Channels,
    Converter,
    Item,
    annotations,
    as_json,
    decode,
    json_schema,
    shown_keypoints,
    source_time_ns,
    timestamp,
)
from keyservo.ros2.identify import NotOursError, require_recording

__all__ = ["ExportError", "ExportResult", "ExportSettings", "annotations", "as_json", "export_foxglove",
           "json_schema", "main", "service_warnings", "shown_keypoints", "source_time_ns"]

LOG_TOPIC = "/keyservo/log"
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


# --------------------------------------------------------------------------------------------- service logs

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

def export_foxglove(src: str | os.PathLike[str], dst: str | os.PathLike[str],
                    settings: ExportSettings | None = None) -> ExportResult:
    """Write the Foxglove recording of ``src`` (a .mcap, or a run directory holding session.mcap) to ``dst``."""
    s = settings or ExportSettings()
    try:
        src_p = require_recording(src, "keyservo export foxglove")
    except NotOursError as exc:
        raise ExportError(str(exc)) from None
    dst_p = Path(dst)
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
    out = Channels(ctx)
    conv = Converter(s.image_format, s.jpeg_quality)
    malformed: dict[str, int] = {}
    tmp = dst_p.with_name(dst_p.name + ".part")
    last_ns = 0
    n_logs = 0
    try:
        with foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx,
                                writer_options=MCAPWriteOptions(compression_threads=0)) as writer:
            if meta:
                writer.write_metadata(RUN_METADATA, dict(meta))
            for rec in records:
                where = keys.split_key(rec.topic)
                if where is None or (s.rig is not None and where[0] != s.rig):
                    continue
                rig, stream = where
                if stream not in STREAMS:
                    continue
                try:
                    items = conv.convert(rig, stream, decode(stream, rec.payload), rec.log_time_ns)
                except msg.MessageError:
                    malformed[stream] = malformed.get(stream, 0) + 1
                    continue
                last_ns = max(last_ns, rec.log_time_ns)
                for item in items:
                    out.log(item)
            if logs_dir.is_dir():
                for t, level, name, text, fname in service_warnings(logs_dir):
                    out.log(Item(LOG_TOPIC, LOG, "", fm.Log(timestamp=timestamp(t), level=_LOG_LEVELS[level],
                                                            message=text, name=name, file=fname), t))
                    n_logs += 1
            for stream, n in sorted(malformed.items()):
                out.log(Item(LOG_TOPIC, LOG, "", fm.Log(timestamp=timestamp(last_ns), level=fm.LogLevel.Warning,
                                                        name="keyservo.export", file=src_p.name,
                                                        message=f"skipped {n} malformed message(s) on {stream}"),
                             last_ns))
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
