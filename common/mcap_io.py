"""MCAP recording and crash-tolerant reading of keyservo message streams.

File layout written by :class:`McapRecorder`:

* Header, then one Metadata record ``"keyservo.run"`` (all values strings), flushed to the OS at once, so a
  file whose recorder was SIGKILLed still says what run it holds.
* zstd-compressed chunks. A chunk is closed when it holds ``chunk_size`` bytes *or* spans ``max_chunk_s``
  seconds (log time or wall time), and every closed chunk is flushed to the OS. A SIGKILL therefore loses
  only the open chunk: at most ~0.5 s of messages, or ~1.5 frames of a 10 Hz 480x480 bgr8 stream
  (691 KB per frame, 1 MiB chunks).
* One channel per topic (the full Zenoh key), ``message_encoding="msgpack"``. The channel's schema is the
  JSON schema (encoding ``"jsonschema"``) of the payload's ``schema`` field (``"keyservo.Frame/1"``, ...).
  A payload whose schema is unknown or unreadable is still recorded, on a schema-less channel (schema id 0)
  of the same topic: the recorder never drops data.
* On :meth:`McapRecorder.close` the summary section (indexes, statistics) and the footer.

Readers (:func:`read_messages`, :func:`read_metadata`) walk the records with mcap's stream reader, checking
chunk CRCs, and stop quietly at the first broken record, so they read unfinished files: no summary, and a
torn last chunk.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import msgpack
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from common import messages as msg

RUN_METADATA = "keyservo.run"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
_MAGIC = b"\x89MCAP0\r\n"


class McapReadError(ValueError):
    """A file that cannot be read as MCAP at all (missing, empty, or not MCAP)."""


class RecorderError(RuntimeError):
    """Misuse of :class:`McapRecorder` (bad arguments, writing after close)."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One recorded message: the full key, the recorder's receive time and the raw payload."""

    topic: str
    log_time_ns: int
    payload: bytes
    publish_time_ns: int = 0


# --------------------------------------------------------------------------------------------- JSON schemas

_ARRAY = {
    "type": "object",
    "description": "n-d array: raw little-endian bytes of the given dtype, C order",
    "properties": {
        "dtype": {"type": "string", "enum": ["uint8", "bool", "int32", "int64", "float32", "float64"]},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "data": {"type": "string", "contentEncoding": "base64", "description": "msgpack bin"},
    },
    "required": ["dtype", "shape", "data"],
}


def _array(description: str) -> dict[str, Any]:
    return {**_ARRAY, "description": description}


_HEADER_PROPS: dict[str, Any] = {
    "schema": {"type": "string", "description": "keyservo.<Type>/<version>"},
    "seq": {"type": "integer", "minimum": 0, "description": "camera frame this message derives from"},
    "stamps": {"type": "object", "additionalProperties": {"type": "integer"},
               "description": "stage -> wall-clock ns (capture, camera, inpaint, detect, track, servo)"},
}

_BODY_PROPS: dict[str, dict[str, Any]] = {
    msg.Frame.SCHEMA: {
        "encoding": {"type": "string", "enum": ["bgr8"]},
        "image": _array("(H, W, 3) uint8 bgr8"),
        "source": {"type": "string"},
    },
    msg.Keypoints.SCHEMA: {
        "kind": {"type": "string", "enum": list(msg.Keypoints.KINDS)},
        "xy": _array("(K, 2) float64 px, OpenCV convention"),
        "visible": _array("(K,) bool"),
        "confidence": _array("(K,) float32 in [0, 1]"),
        "status": _array("(K,) uint8: 0 measured, 1 predicted, 2 gated, 3 missing"),
        "jacobian": _array("(2K, N) float64, optional: true composite image Jacobian dp/dq (sim truth)"),
        "image_size": {"type": "array", "items": {"type": "integer", "minimum": 1}, "minItems": 2, "maxItems": 2,
                       "description": "[W, H] px, optional: the image the points were found in"},
    },
    msg.JointState.SCHEMA: {
        "names": {"type": "array", "items": {"type": "string"}},
        "q": _array("(N,) float64 rad"),
        "qdot": _array("(N,) float64 rad/s"),
        "arm_time_ns": {"type": "integer", "description": "optional: the arm's own clock at the measurement, ns "
                                                          "(its own epoch: intervals only)"},
    },
    msg.JointCommand.SCHEMA: {
        "names": {"type": "array", "items": {"type": "string"}},
        "qdot": _array("(N,) float64 rad/s"),
    },
    msg.ServoStatus.SCHEMA: {
        "phase": {"type": "string", "enum": list(msg.SERVO_PHASES)},
        "error_px": {"type": "number", "description": "||e|| over the control features"},
        "cond": {"type": "number", "description": "condition number of J-hat"},
        "jhat": _array("(2C, N) float64, optional: current Jacobian estimate"),
        "dq": _array("(N,) float64 rad/s, optional: commanded joint velocity"),
        "feature_error": _array("(2C,) float64 px, optional: e = p - p*"),
        "reason": {"type": "string", "description": "optional: why the servo holds"},
    },
}
_REQUIRED_BODY = {
    msg.Frame.SCHEMA: ["encoding", "image"],
    msg.Keypoints.SCHEMA: ["kind", "xy", "visible", "confidence", "status"],
    msg.JointState.SCHEMA: ["names", "q", "qdot"],
    msg.JointCommand.SCHEMA: ["names", "qdot"],
    msg.ServoStatus.SCHEMA: ["phase", "error_px", "cond"],
}


def json_schema(schema_name: str) -> dict[str, Any]:
    """The JSON schema recorded for one keyservo message type (``"keyservo.Frame/1"``, ...)."""
    if schema_name not in _BODY_PROPS:
        raise KeyError(f"no JSON schema for {schema_name!r}; known: {sorted(_BODY_PROPS)}")
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": schema_name,
        "description": "msgpack map; see common/messages.py",
        "type": "object",
        "properties": {**_HEADER_PROPS, **_BODY_PROPS[schema_name]},
        "required": ["schema", "seq", "stamps", *_REQUIRED_BODY[schema_name]],
    }


def payload_schema(payload: bytes) -> str | None:
    """The known keyservo schema name a payload declares, or None when unreadable or unknown."""
    try:
        obj = msgpack.unpackb(payload, raw=False)
    except Exception:  # msgpack raises several unrelated types
        return None
    name = obj.get("schema") if isinstance(obj, dict) else None
    return name if isinstance(name, str) and name in _BODY_PROPS else None


# --------------------------------------------------------------------------------------------- writing

class McapRecorder:
    """Writes keyservo messages to an MCAP file; use as a context manager.

    ``metadata``: the ``"keyservo.run"`` record (string values; JSON-encode structured ones), written first.
    ``chunk_size``: uncompressed bytes per chunk; ``max_chunk_s``: longest span of a chunk, in log time or
    wall time. Both bound what a SIGKILL can lose. Thread-safe: ``write`` may be called from several threads.
    ``count`` is the number of messages written.
    """

    def __init__(self, path: str | os.PathLike[str], *, metadata: dict[str, str] | None = None,
                 chunk_size: int = 1 << 20, max_chunk_s: float = 0.5) -> None:
        if chunk_size < 1024:
            raise RecorderError(f"chunk_size={chunk_size} is too small; use at least 1024 bytes")
        if not max_chunk_s > 0:
            raise RecorderError(f"max_chunk_s={max_chunk_s} must be > 0 (seconds of data per chunk)")
        if metadata is not None:
            bad = [k for k, v in metadata.items() if not isinstance(k, str) or not isinstance(v, str)]
            if bad:
                raise RecorderError(f"metadata values must be strings (JSON-encode structured ones); fix {bad}")
        self.path = Path(path)
        self._lock = threading.Lock()
        self._fh: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="keyservo.mcap_io")
        if metadata is not None:
            self._writer.add_metadata(RUN_METADATA, dict(metadata))
        self._fh.flush()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, int], int] = {}
        self._max_chunk_ns = int(max_chunk_s * 1e9)
        self._chunk_log0: int | None = None   # log time of the first message in the open chunk
        self._chunk_wall0 = 0.0
        self._pos = self._fh.tell()
        self._closed = False
        self.count = 0

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _schema_id(self, payload: bytes) -> int:
        name = payload_schema(payload)
        if name is None:
            return 0
        sid = self._schemas.get(name)
        if sid is None:
            data = json.dumps(json_schema(name), separators=(",", ":")).encode()
            sid = self._writer.register_schema(name, SCHEMA_ENCODING, data)
            self._schemas[name] = sid
        return sid

    def write(self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Record one payload on ``topic`` (a full key such as ``keyservo/sim0/camera/image``)."""
        if not isinstance(topic, str) or not topic:
            raise RecorderError(f"topic must be a non-empty string, got {topic!r}")
        if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, int) or log_time_ns < 0:
            raise RecorderError(f"log_time_ns must be a non-negative int (ns), got {log_time_ns!r}")
        pub = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        payload = bytes(payload)
        with self._lock:
            if self._closed:
                raise RecorderError(f"{self.path} is closed; open a new McapRecorder to record more")
            sid = self._schema_id(payload)
            cid = self._channels.get((topic, sid))
            if cid is None:
                cid = self._writer.register_channel(topic, MESSAGE_ENCODING, sid)
                self._channels[(topic, sid)] = cid
            self._writer.add_message(cid, log_time_ns, payload, max(pub, 0), sequence=self.count & 0xFFFFFFFF)
            self.count += 1
            pos = self._fh.tell()
            if pos != self._pos:  # the writer closed a full chunk: hand it to the OS now
                self._fh.flush()
                self._pos = pos
                self._chunk_log0 = None
            elif self._chunk_log0 is None:
                self._chunk_log0, self._chunk_wall0 = log_time_ns, time.monotonic()
            elif (log_time_ns - self._chunk_log0 >= self._max_chunk_ns
                  or time.monotonic() - self._chunk_wall0 >= self._max_chunk_ns / 1e9):
                self._flush_locked()

    def _flush_locked(self) -> None:
        self._writer.flush()
        self._pos = self._fh.tell()
        self._chunk_log0 = None

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS (call from an idle timer to bound loss on SIGKILL)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def close(self) -> None:
        """Finish the file: last chunk, summary section, footer. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._fh.close()


# --------------------------------------------------------------------------------------------- reading

_GLOB_TOKEN = re.compile(r"/\*\*$|\*\*/|\*\*|\*|\?|(?:[^*?/]|/(?!\*\*$))+")


def topic_matcher(pattern: str | None) -> re.Pattern[str] | None:
    """Compile a key glob: ``*`` one segment part (no ``/``), ``**`` any number of segments, ``?`` one char.

    ``keyservo/*/camera/*`` matches ``keyservo/sim0/camera/image``; ``keyservo/**`` matches every keyservo key
    (and ``keyservo`` itself, as in Zenoh).
    """
    if pattern is None:
        return None
    out = []
    for tok in _GLOB_TOKEN.findall(pattern):
        if tok == "/**":
            out.append(r"(?:/.*)?")
        elif tok == "**/":
            out.append(r"(?:.*/)?")
        elif tok == "**":
            out.append(r".*")
        elif tok == "*":
            out.append(r"[^/]*")
        elif tok == "?":
            out.append(r"[^/]")
        else:
            out.append(re.escape(tok))
    return re.compile("".join(out) + r"\Z")


def _check_file(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    if not p.is_file():
        raise McapReadError(f"{p}: no such file; pass the path of a .mcap recording (a run's session.mcap)")
    with open(p, "rb") as fh:
        head = fh.read(len(_MAGIC))
    if head != _MAGIC:
        what = "empty" if not head else "not an MCAP file (bad magic)"
        raise McapReadError(f"{p}: {what}; pass a file written by `keyservo record` or `keyservo up`")
    return p


def _records(path: Path, *, emit_chunks: bool) -> Iterator[Any]:
    """Records in file order; stops quietly at the first torn or corrupt record."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        reader = StreamReader(fh, emit_chunks=emit_chunks, validate_crcs=False,
                              record_size_limit=max(size, 1))
        try:
            yield from reader.records
        except Exception:  # EndOfFile, struct/zstd/unicode errors: the rest of the file is unreadable
            return


def read_messages(path: str | os.PathLike[str], *, topics: str | None = None) -> Iterator[RecordedMessage]:
    """Messages in file order, optionally only topics matching the glob ``topics`` (see :func:`topic_matcher`).

    Reads unfinished files: stops at the first broken record (e.g. a chunk torn by SIGKILL); a chunk whose
    CRC does not match is treated as broken. Raises :class:`McapReadError` only when the file is not MCAP.
    """
    p = _check_file(path)
    match = topic_matcher(topics)
    return _iter_messages(p, match)


def _iter_messages(p: Path, match: re.Pattern[str] | None) -> Iterator[RecordedMessage]:
    channels: dict[int, str] = {}
    wanted: dict[int, bool] = {}

    def on_record(rec: Any) -> Iterator[RecordedMessage]:
        if isinstance(rec, Channel):
            channels[rec.id] = rec.topic
            wanted[rec.id] = match is None or match.match(rec.topic) is not None
        elif isinstance(rec, Message) and wanted.get(rec.channel_id):
            yield RecordedMessage(channels[rec.channel_id], rec.log_time, bytes(rec.data), rec.publish_time)

    for rec in _records(p, emit_chunks=True):
        if isinstance(rec, Chunk):
            try:
                inner = breakup_chunk(rec, validate_crc=True)
            except Exception:  # torn or corrupt chunk: nothing after it can be trusted
                return
            for r in inner:
                yield from on_record(r)
        else:
            yield from on_record(rec)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``"keyservo.run"`` metadata (merged, later records win); ``{}`` when the file has none."""
    p = _check_file(path)
    out: dict[str, str] = {}
    for rec in _records(p, emit_chunks=True):  # chunks are skipped undecompressed
        if isinstance(rec, Metadata) and rec.name == RUN_METADATA:
            out.update(rec.metadata)
    return out


def read_schemas(path: str | os.PathLike[str]) -> dict[str, str]:
    """Topic -> schema name of each channel (``""`` for a schema-less channel); for inspection and tests."""
    p = _check_file(path)
    schemas: dict[int, str] = {}
    out: dict[str, str] = {}
    for rec in _records(p, emit_chunks=False):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            name = schemas.get(rec.schema_id, "")
            if rec.topic not in out or name:
                out[rec.topic] = name
    return out
