"""``keyservo view``: a live Foxglove WebSocket bridge of a running rig.

It joins the rig's Zenoh network (``--connect``, default ``tcp/127.0.0.1:7447``, the hub of ``keyservo up``),
subscribes to ``keyservo/<rig>/**`` and republishes the streams on a Foxglove WebSocket server (foxglove-sdk),
on ``ws://127.0.0.1:8765`` unless ``--host``/``--port`` say otherwise, in the schemas and topics of
``keyservo export foxglove`` (:mod:`keyservo.evaluate.foxglove_schema`): ``foxglove.CompressedImage`` for
camera and inpainted frames, ``foxglove.ImageAnnotations`` for detected, tracked, truth and goal keypoints,
JSON for joint state, command and servo status. Every channel is advertised at start, before data flows.

Nothing queues without bound. Zenoh's callback only stores the payload: images latest-only, other streams the
newest ``queue`` messages; what is replaced before it was converted is counted as dropped. One thread decodes and
converts; an image nobody subscribes to is not encoded. The server keeps at most ``backlog`` messages per client
and drops the oldest when a client is slow. A malformed message is dropped, counted and warned about at a limited
rate; it never stops the bridge.

:func:`start_view` runs the bridge as a child process beside a rig (``keyservo up --view``).
"""

from __future__ import annotations

import logging
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field, replace
from typing import IO, Any

import foxglove
import zenoh

from common import keys
from common import messages as msg
from common.service import PARENT_PID_ENV, RateLimitedLog, die_with_launcher
from common.settings import ArgumentParser
from common.zenoh_session import (
    LinkError,
    LocalNetwork,
    ZenohSettings,
    add_zenoh_args,
    open_session,
    settings_from_args,
)
from keyservo.evaluate.foxglove_schema import IMAGE_STREAMS, STREAMS, Channels, Converter, decode, kind_of, topic_of
from keyservo.rig.pipeline import child_env

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
IDENTITY = "recorder"    # secure mode: the viewer presents the recorder's certificate (it may put nothing)
READY = "keyservo view: serving "


class ViewError(RuntimeError):
    """The bridge cannot start (port in use, bad host, no rig network): one line saying what to change."""


@dataclass(frozen=True)
class ViewSettings:
    """What the bridge serves, and how much it may buffer."""

    rig: str = keys.DEFAULT_RIG
    host: str = "127.0.0.1"       # the WebSocket server's address; 0.0.0.0 exposes the rig to the network
    port: int = 8765              # 0: any free port (the ready line names it)
    image_format: str = "jpeg"    # jpeg | png
    jpeg_quality: int = 80
    backlog: int = 64             # messages the server buffers per client; the oldest are dropped when full
    queue: int = 16               # newest non-image messages kept per stream before conversion (images: 1)
    stats_every_s: float = 10.0
    zenoh: ZenohSettings = field(default_factory=lambda: ZenohSettings(connect=(DEFAULT_CONNECT,)))

    def __post_init__(self) -> None:
        keys.check_rig(self.rig)
        if not self.host.strip():
            raise ValueError("--host is empty: give an address such as 127.0.0.1")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port {self.port}: choose 0..65535 (0 = any free port)")
        if self.image_format not in ("jpeg", "png"):
            raise ValueError(f"--image-format {self.image_format!r}: choose jpeg or png")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"--jpeg-quality {self.jpeg_quality}: choose 1..100")
        if self.backlog < 1:
            raise ValueError(f"--backlog {self.backlog}: choose a number of messages >= 1")
        if self.queue < 1:
            raise ValueError(f"--queue {self.queue}: choose a number of messages >= 1")


class Inbox:
    """Per-stream bounded buffers between Zenoh's callback and the converter thread."""

    def __init__(self, depth: int) -> None:
        self._depth = depth
        self._cond = threading.Condition()
        self._items: dict[str, deque[tuple[bytes, int]]] = {}
        self.received: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()

    def put(self, stream: str, payload: bytes, t_ns: int) -> None:
        with self._cond:
            q = self._items.get(stream)
            if q is None:
                q = self._items[stream] = deque(maxlen=1 if stream in IMAGE_STREAMS else self._depth)
            if len(q) == q.maxlen:
                self.dropped[stream] += 1
            q.append((payload, t_ns))
            self.received[stream] += 1
            self._cond.notify()

    def take(self, timeout_s: float) -> list[tuple[str, bytes, int]]:
        """Everything buffered, oldest first (waits up to ``timeout_s`` for something)."""
        with self._cond:
            if not any(self._items.values()):
                self._cond.wait(timeout_s)
            out = [(s, p, t) for s, q in self._items.items() for p, t in q]
            for q in self._items.values():
                q.clear()
        return sorted(out, key=lambda item: item[2])

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()


class Bridge:
    """The rig's streams on a Foxglove WebSocket server: :meth:`serve`, then :meth:`run` with a Zenoh session."""

    def __init__(self, settings: ViewSettings) -> None:
        self.settings = settings
        self.log = logging.getLogger("keyservo.view")
        self.limited = RateLimitedLog(self.log)
        self.ctx = foxglove.Context()
        self.channels = Channels(self.ctx)
        for stream in STREAMS:                      # advertised before data flows
            self.channels.open(topic_of(settings.rig, stream), kind_of(stream), stream)
        self.converter = Converter(settings.image_format, settings.jpeg_quality, wanted=self.channels.has_sinks)
        self.inbox = Inbox(settings.queue)
        self.malformed: Counter[str] = Counter()
        self.published: Counter[str] = Counter()
        self.server: Any = None
        self._prefix = f"{keys.PREFIX}/{settings.rig}/"

    def serve(self) -> int:
        """Start the WebSocket server; its port. ViewError (one line) when it cannot listen."""
        s = self.settings
        try:
            self.server = foxglove.start_server(name=f"keyservo {s.rig}", host=s.host, port=s.port,
                                                context=self.ctx, message_backlog_size=s.backlog)
        except RuntimeError as exc:
            why = str(exc).removeprefix("FoxgloveError: ")
            hint = "stop what holds it or pick another --port" if "in use" in why else "check --host and --port"
            raise ViewError(f"cannot serve on {s.host}:{s.port}: {why}; {hint}") from None
        return int(self.server.port)

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's callback: store the payload, nothing more."""
        key = str(sample.key_expr)
        stream = key[len(self._prefix):] if key.startswith(self._prefix) else ""
        if stream in STREAMS:
            self.inbox.put(stream, sample.payload.to_bytes(), time.time_ns())

    def pump(self, timeout_s: float = 0.5) -> int:
        """Convert and publish what is buffered; the number of Foxglove messages logged."""
        n = 0
        for stream, payload, t_ns in self.inbox.take(timeout_s):
            try:
                items = self.converter.convert(self.settings.rig, stream, decode(stream, payload), t_ns)
            except Exception as exc:  # noqa: BLE001  a bad message is dropped and counted, never fatal
                self.malformed[stream] += 1
                why = exc if isinstance(exc, msg.MessageError) else f"{type(exc).__name__}: {exc}"
                self.limited.warn(f"bad:{stream}", f"dropped malformed message on {stream}: {why}")
                continue
            for item in items:
                self.channels.log(item)
                self.published[item.topic] += 1
                n += 1
        return n

    def stats(self) -> dict[str, dict[str, int]]:
        return {"received": dict(self.inbox.received), "dropped": dict(self.inbox.dropped),
                "malformed": dict(self.malformed), "published": dict(self.published)}

    def run(self, session: zenoh.Session, stop: threading.Event) -> None:
        """Subscribe to the rig and pump until ``stop`` is set."""
        sub = session.declare_subscriber(keys.all_streams(self.settings.rig), self.on_sample)
        next_stats = time.monotonic() + self.settings.stats_every_s
        try:
            while not stop.is_set():
                self.pump(0.2)
                if time.monotonic() >= next_stats:
                    self.log.info("stats %s", self.stats())
                    next_stats = time.monotonic() + self.settings.stats_every_s
        finally:
            sub.undeclare()

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None


def serve_rig(settings: ViewSettings, stop: threading.Event, ready: IO[str] | None = None) -> Bridge:
    """The whole bridge until ``stop``: server, Zenoh session, pump; prints the ready line to ``ready``."""
    bridge = Bridge(settings)
    port = bridge.serve()
    try:
        zs = settings.zenoh
        with open_session(replace(zs, identity=zs.identity or IDENTITY) if zs.secure else zs) as session:
            if ready is not None:
                print(f"{READY}ws://{settings.host}:{port} (rig {settings.rig}, via "
                      f"{', '.join(zs.connect) or 'scouting'}); in Foxglove: Open connection, Foxglove WebSocket",
                      file=ready, flush=True)
            bridge.run(session, stop)
    finally:
        bridge.close()
        bridge.log.info("stopped: %s", bridge.stats())
    return bridge


# --------------------------------------------------------------------------------------------- command line

def parse_args(argv: Sequence[str] | None) -> ViewSettings:
    """The settings of ``keyservo view``; a bad argument exits 2 with one line saying what to change."""
    prog = "keyservo view"
    parser = ArgumentParser(prog=prog, description="A live Foxglove WebSocket bridge of a running rig: it joins "
                            f"--connect (default {DEFAULT_CONNECT}, the hub of `keyservo up`) and serves "
                            "ws://HOST:PORT.")
    parser.add_argument("--rig", default=keys.DEFAULT_RIG, help="rig name in keyservo/<rig>/... (default sim0)")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0 = any free)")
    parser.add_argument("--image-format", default="jpeg", help="jpeg (default) or png")
    parser.add_argument("--jpeg-quality", type=int, default=80, help="1..100 (default 80)")
    parser.add_argument("--backlog", type=int, default=64, help="messages buffered per client (default 64)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_zenoh_args(parser, secure=True)
    args = parser.parse_args(argv)
    try:
        zs = settings_from_args(args, identity=IDENTITY)
        if not zs.connect and not zs.scout:
            zs = replace(zs, connect=(f"tls/{DEFAULT_CONNECT.partition('/')[2]}" if zs.secure else DEFAULT_CONNECT,))
        settings = ViewSettings(rig=args.rig, host=args.host, port=args.port, image_format=args.image_format,
                                jpeg_quality=args.jpeg_quality, backlog=args.backlog, zenoh=zs)
    except ValueError as exc:
        parser.exit(2, f"{prog}: error: {exc}\n")
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return settings


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: ``argv`` is what follows ``keyservo view``."""
    settings = parse_args(list(sys.argv[1:] if argv is None else argv))
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        if not die_with_launcher():
            return 0
    try:
        serve_rig(settings, stop, ready=sys.stdout)
    except (ViewError, LinkError) as exc:
        print(f"keyservo view: error: {exc}", file=sys.stderr)
        return 1
    return 0


# --------------------------------------------------------------------------------------------- beside a rig

def rig_zenoh(network: LocalNetwork) -> ZenohSettings:
    """How a bridge beside ``keyservo up`` joins its network: a peer of the hub, or (secure) a TLS client of
    the hub's router with the recorder's certificate."""
    if network.secure:
        return ZenohSettings(mode="client", connect=(network.hub(),), secure=network.secure, identity=IDENTITY)
    return ZenohSettings(mode="peer", connect=(network.hub(),))


@dataclass
class ViewProcess:
    """A bridge child process; ``url`` is where it serves. Use as a context manager, or call :meth:`close`."""

    proc: subprocess.Popen
    url: str

    def close(self, timeout_s: float = 5.0) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()

    def __enter__(self) -> ViewProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def view_beside(network: LocalNetwork, *, enabled: bool, rig: str = keys.DEFAULT_RIG, port: int = 8765,
                log_path: str | os.PathLike[str] | None = None) -> AbstractContextManager[ViewProcess | None]:
    """For ``keyservo up --view``: the bridge of ``network``'s rig (started now), or None when not ``enabled``."""
    return start_view(rig_zenoh(network), rig=rig, port=port, log_path=log_path, port_flag="--view-port") \
        if enabled else nullcontext()


def start_view(zenoh_settings: ZenohSettings, *, rig: str = keys.DEFAULT_RIG, host: str = "127.0.0.1",
               port: int = 8765, log_path: str | os.PathLike[str] | None = None,
               timeout_s: float = 20.0, port_flag: str = "--port") -> ViewProcess:
    """Start ``python -m keyservo.rig.view`` as a child that dies with this process; return once it serves.

    Raises ValueError with the child's one line when it cannot serve (a port in use, say) or connect;
    ``port_flag``: the caller's name for the port option, in that line.
    """
    ViewSettings(rig=rig, host=host, port=port, zenoh=zenoh_settings)   # a bad value fails here, in one line
    cmd = [sys.executable, "-m", "keyservo.rig.view", "--rig", rig, "--host", host, "--port", str(port),
           *zenoh_settings.to_args()]
    log: IO[bytes] = open(log_path, "w+b") if log_path is not None else tempfile.TemporaryFile()
    env = {**child_env(), PARENT_PID_ENV: str(os.getpid())}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, env=env, text=True)
    view = ViewProcess(proc, "")
    try:
        line = _ready_line(proc, timeout_s)
        if line is None:
            log.seek(0)
            tail = [t for t in log.read().decode(errors="replace").splitlines() if t.strip()]
            why = next((t for t in reversed(tail) if "error" in t.lower()), tail[-1] if tail else "")
            why = why.removeprefix("keyservo view: error: ").replace("--port", port_flag)
            code = proc.poll()
            raise ValueError(f"the Foxglove bridge did not start: {why or f'exit code {code}'}"
                             if code is not None else f"the Foxglove bridge did not serve within {timeout_s:.0f} s")
        view.url = line.removeprefix(READY).split(" ", 1)[0]
        return view
    except BaseException:
        view.close()
        raise
    finally:
        log.close()       # the child keeps its own descriptor


def _ready_line(proc: subprocess.Popen, timeout_s: float) -> str | None:
    """The child's ready line, or None when it exits or stays silent for ``timeout_s``."""
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while (left := deadline - time.monotonic()) > 0:
            if sel.select(min(left, 0.2)):
                line = proc.stdout.readline()
                if line.startswith(READY):
                    return line.strip()
                if not line:         # EOF: the child is gone
                    proc.wait(timeout=5)
                    return None
            elif proc.poll() is not None:
                return None
    return None


if __name__ == "__main__":
    sys.exit(main())
