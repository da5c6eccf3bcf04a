"""What a file given to a command is, and the one line that says so when it is not what the command reads.

:func:`identify` looks at a path without decoding messages: a keyservo recording (an MCAP of msgpack
messages on ``keyservo/`` keys, as ``keyservo record`` and ``keyservo up`` write it; a run directory stands for
its ``session.mcap``), a ROS 2 bag (a rosbag2 folder with ``metadata.yaml``, or a bare ``.mcap`` or ``.db3``
storage file), a ROS 1 bag, an MCAP of another encoding (protobuf, JSON, ...), an MCAP cut off inside its header,
an empty file, a folder that is neither, or a file that is no log at all.

:func:`require_recording` is what ``score``, ``report``, ``replay`` and ``export`` call first: it returns the
recording's path or raises :class:`NotOursError` whose text names what the file is and what to do instead.
A recording cut short by SIGKILL is still a recording (the readers take every message before the tear), unless
the cut came before its first message; a finished recording with no messages is an empty run.
"""

from __future__ import annotations

import os
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from common import keys
from common.mcap_io import MESSAGE_ENCODING, RUN_METADATA

MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
ROS1_MAGIC = b"#ROSBAG V2.0"
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
KEYSERVO_LIBRARY = "keyservo.mcap_io"
EXPORT_MARK = "keyservo.export"       # custom_data key of a bag written by `keyservo export ros2`

KEYSERVO, ROS2, ROS1, OTHER_MCAP, TRUNCATED, EMPTY, MISSING, FOLDER, OTHER = (
    "keyservo", "ros2", "ros1", "other-mcap", "truncated", "empty", "missing", "folder", "other")


RECOVER = ("rosbags reads finished bags only: rebuild its end with `mcap recover FILE -o FIXED.mcap` (the mcap "
           "CLI), then use the fixed file")


class NotOursError(ValueError):
    """A file that is not what the command reads; the text is one line: what it is and what to do."""


@dataclass(frozen=True)
class FileInfo:
    """What :func:`identify` found.

    ``path``: the path to read (a run directory's ``session.mcap``; a bag's folder when given one of its files);
    ``what``: a phrase such as "a ROS 2 bag (MCAP storage, 3 topics)"; ``storage``: a bag's storage (``mcap`` or
    ``sqlite3``); ``encodings``: an MCAP's message encodings; ``messages``: the message count when the file's
    index gives it; ``finished``: an MCAP with its footer; ``export``: a bag written by ``keyservo export ros2``.
    """

    path: Path
    kind: str
    what: str
    storage: str = ""
    encodings: tuple[str, ...] = ()
    messages: int | None = None
    finished: bool = True
    export: bool = False
    topics: tuple[str, ...] = field(default=())


def identify(path: str | os.PathLike[str]) -> FileInfo:
    """What ``path`` is (see the module docstring); never raises for a file it cannot read, it says so."""
    p = Path(path)
    if not p.exists():
        return FileInfo(p, MISSING, "no such file or folder")
    if p.is_dir():
        if (p / "session.mcap").is_file():
            return identify(p / "session.mcap")
        if (p / "metadata.yaml").is_file():
            return _bag_folder(p)
        return FileInfo(p, FOLDER, "a folder that is neither a run directory (no session.mcap) nor a ROS 2 bag "
                                   "(no metadata.yaml)")
    if p.name == "metadata.yaml":
        return _bag_folder(p.parent)
    if (p.parent / "metadata.yaml").is_file() and p.suffix in (".mcap", ".db3", ".zstd"):
        return _bag_folder(p.parent)
    try:
        with open(p, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        return FileInfo(p, MISSING, f"cannot be read ({exc.strerror or exc})")
    if not head:
        return FileInfo(p, EMPTY, "an empty file")
    if head.startswith(MCAP_MAGIC):
        return _mcap(p)
    if MCAP_MAGIC.startswith(head):
        return FileInfo(p, TRUNCATED, f"an MCAP file cut off after {len(head)} bytes, inside its magic; "
                                      "nothing in it can be read", finished=False)
    if head.startswith(SQLITE_MAGIC):
        return _sqlite(p)
    if head.startswith(ROS1_MAGIC):
        return FileInfo(p, ROS1, "a ROS 1 bag")
    if head.startswith(ZSTD_MAGIC):
        return FileInfo(p, OTHER, "a zstd-compressed file (a ROS 2 bag compressed per file is read from its "
                                  "folder, with its metadata.yaml)")
    return FileInfo(p, OTHER, "not an MCAP file, a ROS 2 bag or a run directory")


def _bag_folder(folder: Path) -> FileInfo:
    from ruamel.yaml import YAML, YAMLError

    try:
        doc = YAML(typ="safe").load((folder / "metadata.yaml").read_text())
        info = doc["rosbag2_bagfile_information"]
        storage = str(info.get("storage_identifier", "?"))
        topics = tuple(str(t["topic_metadata"]["name"]) for t in info.get("topics_with_message_count") or ())
        count = int(info.get("message_count", 0))
        custom = info.get("custom_data") or {}
    except (OSError, YAMLError, KeyError, TypeError, ValueError, AttributeError):
        return FileInfo(folder, OTHER, "a folder whose metadata.yaml is not a rosbag2 metadata file")
    export = isinstance(custom, dict) and EXPORT_MARK in custom
    files = [folder / str(f) for f in info.get("relative_file_paths") or ()]
    cut = [f.name for f in files if f.suffix == ".mcap" and not _ends_with_magic(f)]
    if cut:
        return FileInfo(folder, ROS2, f"a ROS 2 bag whose MCAP file {cut[0]} is cut off before its end (no footer)",
                        storage=storage, messages=count, export=export, topics=topics, finished=False)
    what = f"a ROS 2 bag ({storage} storage, {_n(len(topics), 'topic')}, {_n(count, 'message')})"
    return FileInfo(folder, ROS2, what, storage=storage, messages=count, export=export, topics=topics)


def _n(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _ends_with_magic(path: Path) -> bool:
    """Whether an MCAP file is finished (a missing file counts as finished: rosbags says it is missing)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell() < len(MCAP_MAGIC):
                return False
            fh.seek(-len(MCAP_MAGIC), os.SEEK_END)
            return fh.read() == MCAP_MAGIC
    except FileNotFoundError:
        return True
    except OSError:
        return False


def _sqlite(p: Path) -> FileInfo:
    try:
        con = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro", uri=True)
        try:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if not {"topics", "messages"} <= tables:
                return FileInfo(p, OTHER, "an SQLite database that is not a ROS 2 bag (no topics and messages "
                                          "tables)")
            topics = tuple(r[0] for r in con.execute("SELECT name FROM topics ORDER BY id"))
            count = int(con.execute("SELECT COUNT(*) FROM messages").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error as exc:
        return FileInfo(p, TRUNCATED, f"an SQLite file that cannot be read ({exc}); a cut-off or damaged ROS 2 bag?")
    return FileInfo(p, ROS2, f"a ROS 2 bag (sqlite3 storage file, {_n(len(topics), 'topic')}, "
                             f"{_n(count, 'message')})",
                    storage="sqlite3", messages=count, topics=topics)


def _mcap(p: Path) -> FileInfo:
    """Header, channels and (from the summary, when the file is finished) the message count of an MCAP."""
    header: Header | None = None
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    run_meta = False
    messages: int | None = None
    finished = False
    with open(p, "rb") as fh:
        try:
            reader = make_reader(fh)
            header = reader.get_header()
            summary = reader.get_summary()
            finished = True
            if summary is not None:
                channels = dict(summary.channels)
                schemas = dict(summary.schemas)
                if summary.statistics is not None:
                    messages = summary.statistics.message_count
        except Exception:  # no footer, a torn header: read from the start instead
            finished = False
        if not channels:
            header, run_meta, messages = _scan(fh, p, channels, schemas, header, run_meta, messages)
    if header is None:
        size = p.stat().st_size
        return FileInfo(p, TRUNCATED, f"an MCAP file cut off after {size} bytes, inside its header; nothing in it "
                                      "can be read", finished=False)
    encodings = tuple(sorted({c.message_encoding for c in channels.values()}))
    topics = tuple(sorted({c.topic for c in channels.values()}))
    ours = header.library == KEYSERVO_LIBRARY or run_meta or any(
        c.message_encoding == MESSAGE_ENCODING and c.topic.startswith(keys.PREFIX + "/") for c in channels.values())
    if header.profile == "ros2" or "cdr" in encodings:
        what = (f"a ROS 2 bag (MCAP storage file, {_n(len(topics), 'topic')})" if finished else
                "a ROS 2 bag's MCAP file cut off before its end (no footer)")
        return FileInfo(p, ROS2, what, storage="mcap", encodings=encodings, messages=messages, finished=finished,
                        topics=topics)
    if ours:
        cut = "" if finished else ", cut off before its end"
        return FileInfo(p, KEYSERVO, f"a keyservo recording{cut}", encodings=encodings, messages=messages,
                        finished=finished, topics=topics)
    if not channels and not finished:
        return FileInfo(p, TRUNCATED, f"an MCAP file cut off after {p.stat().st_size} bytes, before its first "
                                      "channel; nothing in it can be read", finished=False)
    by = f" written by {header.library}" if header.library else ""
    if "foxglove" in header.library.lower() and any(t.startswith(f"/{keys.PREFIX}/") for t in topics):
        by += " (a `keyservo export foxglove` output)"
    enc = ", ".join(e or "no encoding" for e in encodings) or "no channels"
    return FileInfo(p, OTHER_MCAP, f"an MCAP file of {enc} messages{by}", encodings=encodings, messages=messages,
                    finished=finished, topics=topics)


def _scan(fh, p: Path, channels: dict[int, Channel], schemas: dict[int, Schema], header: Header | None,
          run_meta: bool, messages: int | None) -> tuple[Header | None, bool, int | None]:
    """Records from the start up to the first message: the header, metadata, schemas and channels."""
    fh.seek(0)
    size = p.stat().st_size
    reader = StreamReader(fh, emit_chunks=False, validate_crcs=False, record_size_limit=max(size, 1))
    seen = 0
    try:
        for rec in reader.records:
            if isinstance(rec, Header):
                header = rec
            elif isinstance(rec, Metadata) and rec.name == RUN_METADATA:
                run_meta = True
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                seen += 1
                if seen >= 64:           # enough to know the encodings; the count is not known without a summary
                    break
            elif isinstance(rec, Footer):
                break
    except Exception:  # torn or corrupt: what was read before it stands
        pass
    if messages is None and seen == 0:
        messages = 0
    return header, run_meta, messages


def _advice(info: FileInfo, verb: str, bag_ok: bool) -> str:
    src = str(info.path)
    if info.kind == ROS2 and not info.finished:
        return RECOVER
    if info.kind == ROS2:
        if bag_ok:
            return (f"add --map TOPIC=KEY for the topics to play (`keyservo inspect {src}` lists its topics and a "
                    "--map that fits)")
        return (f"{verb} reads keyservo recordings: convert the bag first with `keyservo import rosbag {src} "
                f"OUT.mcap --map TOPIC=KEY` (`keyservo inspect {src}` lists its topics and a --map that fits)")
    if info.kind == ROS1:
        return "convert it to a ROS 2 bag with `rosbags-convert --src BAG --dst FOLDER`, then import that"
    if info.kind == MISSING:
        return "pass the path of a keyservo recording (a run's session.mcap, or its run directory)"
    if info.kind == OTHER_MCAP and "keyservo export foxglove" in info.what:
        return f"{verb} reads the original recording: pass the run's session.mcap"
    return (f"{verb} reads keyservo recordings (msgpack messages on keyservo/ keys) as `keyservo record` or "
            "`keyservo up` write them" + ("" if not bag_ok else ", or ROS 2 bags with --map"))


def require_recording(path: str | os.PathLike[str], verb: str, *, bag_ok: bool = False) -> Path:
    """The keyservo recording at ``path`` (a run directory gives its ``session.mcap``), else :class:`NotOursError`.

    ``verb`` is the command as the user typed it (``keyservo score``), for the advice; ``bag_ok``: the command
    reads ROS 2 bags too when given ``--map`` (``replay``), so the advice for a bag is to add one.
    """
    info = identify(path)
    if info.kind == KEYSERVO:
        if info.messages == 0 and not info.finished:
            raise NotOursError(f"{info.path}: a keyservo recording cut off before its first message, so it holds "
                               "nothing; record the run again (`keyservo up`, or `keyservo record OUT.mcap` beside "
                               "a running rig)")
        return info.path
    raise NotOursError(f"{info.path}: {info.what}; {_advice(info, verb, bag_ok)}")
