"""A ROS 2 bag as a stream of keyservo messages: what ``keyservo import rosbag`` writes and ``replay BAG`` plays.

:class:`BagSource` opens a rosbag2 folder (or a bare ``.mcap`` or ``.db3`` storage file) with ``rosbags``, checks
each ``--map`` against the bag (the topic exists, its type feeds the stream, and its first message converts:
a 16-bit depth image or a missing joint is refused here in one line), then yields
:class:`common.mcap_io.RecordedMessage` records on keyservo keys, in the bag's time order:

* the record's time is the bag's timestamp (when the message was recorded);
* a message from a user's bag gets ``seq`` = its index on its topic and ``stamps = {"capture": header stamp}``
  (the bag's timestamp when the header stamp is zero);
* a bag that ``keyservo export ros2`` wrote maps itself (no ``--map`` needed) and gives back each message's own
  ``seq`` and stamps (the keypoint and status types carry them; the standard types' ``<topic>/stamps`` sidecar
  does for the others).

Messages are deserialised with the definitions stored in the bag (the ROS 2 interfaces that ``rosbags`` ships
for a bag that stores none). A message that does not deserialise or convert is counted against its topic and
skipped; a storage that breaks off ends the stream there, with a note.
"""

from __future__ import annotations

import functools
import json
import os
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.interfaces import Connection, MessageDefinitionFormat
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from common import keys
from common import messages as msg
from common.mcap_io import RecordedMessage, topic_matcher
from common.profiles import get_profile
from keyservo.ros2 import from_ros, msgs
from keyservo.ros2.identify import EXPORT_MARK, KEYSERVO, RECOVER, ROS2, identify
from keyservo.ros2.maps import STREAM_TYPES, MapError, TopicMap, check_maps, check_type

RUN_KEY = "keyservo.run"              # custom_data of an export: the recording's run metadata (JSON)
TOPICS_KEY = "keyservo.topics"        # custom_data of an export: {bag topic: keyservo key} (JSON)
_PEEK = 8                             # messages looked at per topic when checking a map


class BagError(ValueError):
    """A bag that cannot be read, or maps that do not fit it (one line saying what to change)."""


@dataclass(frozen=True)
class BagSettings:
    """How a bag becomes keyservo streams: the maps, the rig of streams given without one, and the profile whose
    joints a ``sensor_msgs/JointState`` is matched to (by name; None keeps the topic's joints as they are) and
    whose active joints a ``Float64MultiArray`` command names."""

    maps: tuple[TopicMap, ...] = ()
    rig: str = keys.DEFAULT_RIG
    profile: str | None = None

    def __post_init__(self) -> None:
        keys.check_rig(self.rig)
        if self.profile is not None:
            get_profile(self.profile)


@dataclass
class TopicCount:
    """Per mapped topic: messages read, converted and skipped, and the first reason one was skipped."""

    read: int = 0
    converted: int = 0
    skipped: int = 0
    reason: str = ""

    def skip(self, why: str) -> None:
        self.skipped += 1
        self.reason = self.reason or why


@dataclass
class _Route:
    """One mapped topic: its connections, the typestore its messages decode with, its converter and sidecar."""

    map: TopicMap
    key: str
    msgtype: str
    connections: list[Connection]
    store: Typestore | None
    store_error: str
    convert: Callable[[Any, int, int, dict[str, int] | None, list[str] | None], msg.Message]
    sidecar: list[Connection] = field(default_factory=list)


class BagSource:
    """An open bag and its maps; use as a context manager. ``counts``: per mapped topic, over every pass of
    :meth:`messages`."""

    def __init__(self, path: str | os.PathLike[str], settings: BagSettings) -> None:
        info = identify(path)
        if info.kind == KEYSERVO:
            raise BagError(f"{info.path}: {info.what} already, not a ROS 2 bag: score, report or replay it as it is")
        if info.kind != ROS2:
            raise BagError(f"{info.path}: {info.what}, not a ROS 2 bag (a rosbag2 folder, or its .mcap or .db3 file)")
        if not info.finished:
            raise BagError(f"{info.path}: {info.what}; {RECOVER}")
        self.path = info.path
        self.info = info
        self.settings = settings
        self._notes: list[str] = []
        self._unstamped = 0
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as exc:  # rosbags raises ReaderError, FileNotFoundError, YAML and struct errors
            raise BagError(f"{self.path}: a ROS 2 bag that rosbags cannot open ({_one_line(exc)})") from None
        try:
            self.custom = _custom_data(self.path)
            self.export = EXPORT_MARK in self.custom
            self._profile = get_profile(settings.profile) if settings.profile else None
            self.run_metadata = self._run_metadata()
            self._routes = self._make_routes()
            self.counts = {r.map.topic: TopicCount() for r in self._routes}
            for route in self._routes:
                self._check_first(route)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------------------------------- opening

    def close(self) -> None:
        if getattr(self, "_reader", None) is not None and self._reader.is_open:
            self._reader.close()

    def __enter__(self) -> BagSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def notes(self) -> list[str]:
        """What the user should know about the reading: a storage that broke off, zero header stamps, ..."""
        out = list(self._notes)
        if self._unstamped:
            out.append(f"{self._unstamped} message(s) had a zero header stamp; their capture stamp is the time the "
                       "bag recorded them")
        return out

    @property
    def maps(self) -> tuple[TopicMap, ...]:
        return tuple(r.map for r in self._routes)

    def keys_matching(self, keys_glob: str | None) -> list[str]:
        """The mapped keys (those matching the full-key glob ``keys_glob``)."""
        match = topic_matcher(keys_glob)
        return [r.key for r in self._routes if match is None or match.match(r.key)]

    def _run_metadata(self) -> dict[str, str]:
        """The keyservo.run metadata of the recording this bag becomes."""
        if self.export and RUN_KEY in self.custom:
            try:
                meta = json.loads(self.custom[RUN_KEY])
                if isinstance(meta, dict) and all(isinstance(v, str) for v in meta.values()):
                    return dict(meta)
            except ValueError:
                pass
            self._notes.append(f"custom_data {RUN_KEY} is not a JSON map of strings; ignored")
        meta = {"rig": self.settings.rig, "source": "rosbag", "bag": str(self.path)}
        if self.settings.profile:
            meta["profile"] = self.settings.profile
        return meta

    def _default_maps(self) -> tuple[TopicMap, ...]:
        """An export's own topic → key table (the maps a user would have to write otherwise)."""
        try:
            table = json.loads(self.custom.get(TOPICS_KEY, "{}"))
        except ValueError:
            table = {}
        out = []
        for topic, key in (table.items() if isinstance(table, dict) else ()):
            where = keys.split_key(str(key))
            if where is not None:
                out.append(TopicMap(str(topic), where[1], where[0]))
        return tuple(out)

    def _make_routes(self) -> list[_Route]:
        maps = self.settings.maps or (self._default_maps() if self.export else ())
        if not maps:
            raise BagError(f"{self.path}: {self.info.what} and no --map; name the topics to use, e.g. --map "
                           f"/camera/color/image_raw=camera/image (`keyservo inspect {self.path}` lists its topics "
                           "and a --map that fits)")
        try:
            maps = check_maps(maps, self.settings.rig)
        except MapError as exc:
            raise BagError(str(exc)) from None
        by_topic: dict[str, list[Connection]] = {}
        for c in self._reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        routes = []
        for m in maps:
            conns = by_topic.get(m.topic)
            if not conns:
                have = ", ".join(sorted(by_topic)) or "none"
                raise BagError(f"--map {m}: the bag has no topic {m.topic} (its topics: {have})")
            types = sorted({c.msgtype for c in conns})
            msgtype = next((t for t in types if t in STREAM_TYPES[m.stream]), types[0])
            try:
                check_type(m, msgtype)
            except MapError as exc:
                raise BagError(str(exc)) from None
            conns = [c for c in conns if c.msgtype == msgtype]
            store, why = store_for(conns[0])
            route = _Route(m, m.key(self.settings.rig), msgtype, conns, store, why, self._converter(m, msgtype))
            route.sidecar = [c for c in by_topic.get(m.topic + msgs.STAMPS_SUFFIX, ()) if c.msgtype == msgs.STAMPS]
            routes.append(route)
        return routes

    def _check_first(self, route: _Route) -> None:
        """Convert the first message that deserialises: a topic the stream cannot use is refused here."""
        if route.store is None:
            return
        names = None
        try:
            for _, _, raw in self._reader.messages(connections=route.sidecar):
                names = [str(n) for n in msgs.typestore().deserialize_cdr(raw, msgs.STAMPS).names] or None
                break
        except Exception:  # noqa: BLE001 - a sidecar that does not read: its messages are skipped later
            pass
        try:
            for i, (_, t, raw) in enumerate(self._reader.messages(connections=route.connections)):
                if i >= _PEEK:
                    break
                try:
                    ros = route.store.deserialize_cdr(raw, route.msgtype)
                except Exception:  # noqa: BLE001 - any CDR failure: look at the next one
                    continue
                try:
                    from_ros.payload(route.convert(ros, 0, t, None, names))
                except from_ros.Unsupported as exc:
                    raise BagError(f"--map {route.map}: {exc}") from None
                except from_ros.ConvertError:
                    continue
                return
        except BagError:
            raise
        except Exception:  # noqa: BLE001 - a storage that breaks: messages() says so
            return

    # ------------------------------------------------------------------------------------------- converting

    def _converter(self, m: TopicMap, msgtype: str):
        profile = self._profile
        joints = list(profile.joints) if profile is not None else None
        active = list(profile.active) if profile is not None else None
        source = f"rosbag:{m.topic}"

        def header_time(ros, t: int) -> int:
            ns = from_ros.stamp_ns(ros.header.stamp)
            if ns == 0:
                self._unstamped += 1
                return t
            return ns

        def frame(ros, seq, t, stamps, _names):
            img = (from_ros.bgr_from_image(ros) if msgtype == msgs.IMAGE else from_ros.bgr_from_compressed(ros))
            return msg.Frame(seq=seq, stamps=stamps or {"capture": header_time(ros, t)}, image=img, source=source)

        def state(ros, seq, t, stamps, _names):
            names, q, qd = from_ros.state_from_joint_state(ros, joints, m.topic)
            return msg.JointState(seq=seq, stamps=stamps or {"capture": header_time(ros, t)}, names=names, q=q,
                                  qdot=qd)

        def command(ros, seq, t, stamps, names):
            names, qd = from_ros.command_from_array(ros, names or active, m.topic)
            return msg.JointCommand(seq=seq, stamps=stamps or {}, names=names, qdot=qd)

        def keypoints(ros, _seq, _t, _stamps, _names):
            return from_ros.keypoints_from_msg(ros)

        def status(ros, _seq, _t, _stamps, _names):
            return from_ros.status_from_msg(ros)

        if msgtype in (msgs.IMAGE, msgs.COMPRESSED_IMAGE):
            return frame
        return {msgs.JOINT_STATE: state, msgs.FLOAT64_ARRAY: command, msgs.KEYPOINTS: keypoints,
                msgs.SERVO_STATUS: status}[msgtype]

    def messages(self, *, keys_glob: str | None = None, loop: int = 0) -> Iterator[RecordedMessage]:
        """The mapped messages as keyservo records, in the bag's time order.

        ``keys_glob``: only keys matching it (full-key glob, :func:`common.mcap_io.topic_matcher`);
        ``loop``: the pass over the bag (``replay --loop``): pass k shifts times and stamps by k spans of the bag
        and ``seq`` by k times the topic's message count, so that the chain sees one stream that goes on.
        """
        match = topic_matcher(keys_glob)
        routes = [r for r in self._routes if match is None or match.match(r.key)]
        span = self._span() * loop
        by_conn: dict[int, tuple[_Route, bool]] = {}
        for r in routes:
            for c in r.connections:
                by_conn[c.id] = (r, False)
            for c in r.sidecar:
                by_conn[c.id] = (r, True)
        if not by_conn:
            return
        index: dict[str, int] = {r.map.topic: 0 for r in routes}
        waiting: dict[str, deque] = {r.map.topic: deque() for r in routes if r.sidecar}
        sides: dict[str, deque] = {r.map.topic: deque() for r in routes if r.sidecar}
        seq_shift = {r.map.topic: loop * sum(c.msgcount for c in r.connections) for r in routes}
        conns = [c for r in routes for c in (*r.connections, *r.sidecar)]
        try:
            for conn, t, raw in self._reader.messages(connections=conns):
                route, is_side = by_conn[conn.id]
                topic = route.map.topic
                if not route.sidecar:
                    i = index[topic]
                    index[topic] = i + 1
                    out = self._convert(route, raw, t, i, None, span, seq_shift[topic])
                    if out is not None:
                        yield out
                    continue
                (sides if is_side else waiting)[topic].append((t, raw))
                while waiting[topic] and sides[topic]:
                    (tm, rm), (_, rs) = waiting[topic].popleft(), sides[topic].popleft()
                    i = index[topic]
                    index[topic] = i + 1
                    out = self._convert(route, rm, tm, i, rs, span, seq_shift[topic])
                    if out is not None:
                        yield out
        except Exception as exc:  # noqa: BLE001 - a damaged storage: keep what was read
            self._notes.append(f"the bag's storage broke off ({_one_line(exc)}); the messages before it are kept")
        for topic, left in waiting.items():
            for _ in left:
                self.counts[topic].read += 1
                self.counts[topic].skip(f"no {topic}{msgs.STAMPS_SUFFIX} message for it")

    def _convert(self, route: _Route, raw: bytes, t: int, i: int, side: bytes | None, span: int,
                 seq_shift: int) -> RecordedMessage | None:
        count = self.counts[route.map.topic]
        count.read += 1
        if route.store is None:
            count.skip(route.store_error)
            return None
        try:
            ros = route.store.deserialize_cdr(raw, route.msgtype)
        except Exception as exc:  # noqa: BLE001 - rosbags raises many types for a bad buffer
            count.skip(f"does not deserialise as {route.msgtype} ({_one_line(exc)})")
            return None
        seq, stamps, names = i, None, None
        if side is not None:
            try:
                s = msgs.typestore().deserialize_cdr(side, msgs.STAMPS)
                seq, stamps = int(s.seq), from_ros.stamps_of(s.stamp_stages, s.stamp_ns)
                names = [str(n) for n in s.names] or None
            except Exception as exc:  # noqa: BLE001
                count.skip(f"its {msgs.STAMPS} sidecar does not deserialise ({_one_line(exc)})")
                return None
        try:
            m = route.convert(ros, seq, t, stamps, names)
            if span or seq_shift:
                m.seq += seq_shift
                m.stamps = {k: v + span for k, v in m.stamps.items()}
            data = from_ros.payload(m)
        except from_ros.ConvertError as exc:
            count.skip(str(exc))
            return None
        count.converted += 1
        return RecordedMessage(route.key, t + span, data, t + span)

    def _span(self) -> int:
        """One pass over the bag in ns: its duration plus one mean interval between its messages."""
        start, end, n = self._reader.start_time, self._reader.end_time, max(self._reader.message_count, 1)
        dur = max(end - start, 0)
        return dur + max(dur // max(n - 1, 1), 1)

    def topic_lines(self) -> list[str]:
        """One line per mapped topic: what it became, and what was skipped and why."""
        lines = []
        for r in self._routes:
            c = self.counts[r.map.topic]
            skipped = f", {c.skipped} skipped ({c.reason})" if c.skipped else ""
            lines.append(f"{r.map.topic} ({r.msgtype}) -> {r.key}: {c.converted} messages{skipped}")
        return lines


def store_for(conn: Connection) -> tuple[Typestore | None, str]:
    """The typestore that decodes ``conn``: its stored definition, else the shipped ROS 2 interfaces."""
    return _store(conn.msgtype, conn.msgdef.format, conn.msgdef.data)


@functools.cache
def _store(msgtype: str, fmt: MessageDefinitionFormat, text: str) -> tuple[Typestore | None, str]:
    """One typestore per definition (the topics of one type share it)."""
    try:
        if fmt == MessageDefinitionFormat.NONE or not text:
            store = msgs.typestore()
            if msgtype not in store.fielddefs:
                return None, f"the bag stores no definition of {msgtype} and rosbags does not know it"
            return store, ""
        store = get_typestore(Stores.EMPTY)
        if fmt == MessageDefinitionFormat.MSG:
            store.register(get_types_from_msg(text, msgtype))
        else:
            sep = "=" * 80 + "\n"
            parts = text.split(sep)[1:] if text.startswith(f"{sep}IDL: ") else [text]
            for part in parts:
                store.register(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
        store.get_msgdef(msgtype)
        return store, ""
    except Exception as exc:  # noqa: BLE001 - a definition that does not parse: its messages are skipped
        return None, f"its stored definition of {msgtype} does not parse ({_one_line(exc)})"


def _custom_data(path: Path) -> dict[str, str]:
    """``custom_data`` of a bag folder's metadata.yaml ({} for a bare storage file or none)."""
    from ruamel.yaml import YAML

    meta = path / "metadata.yaml"
    if not meta.is_file():
        return {}
    try:
        info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
        custom = info.get("custom_data") or {}
        return {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}
    except Exception:  # noqa: BLE001 - identify() has vetted the file; a bad custom_data is no custom_data
        return {}


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."

