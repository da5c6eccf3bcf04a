"""The service runner every pipeline stage shares.

A :class:`Service` owns one Zenoh session, a liveliness token ``keyservo/<rig>/alive/<name>``,
latest-only inboxes for its input keys and the publishers for its outputs. Zenoh callbacks only
store the newest payload of a key (a payload replaced before it was read is counted as dropped);
all decoding and processing run on one thread in :meth:`Service.run`, so stage code needs no
locks. A payload that does not decode is counted as bad and warned about at a limited rate; it
never stops the service. The counters answer Zenoh queries on ``keyservo/<rig>/stats/<name>``
as JSON. SIGINT and SIGTERM end :meth:`Service.run` cleanly. A service started by a launcher that
names itself in ``$KEYSERVO_PARENT_PID`` (:class:`keyservo.rig.pipeline.Pipeline` does) dies with it:
Linux sends it SIGTERM when the launcher is gone, however it died (``prctl(PR_SET_PDEATHSIG)``), so a
killed ``up`` leaves no services behind and the recorder still closes its file. With ``--secure DIR`` a service
presents the certificate named after itself (``DIR/<name>.crt``), so the router grants it its own
keys only.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import zenoh

from common import keys
from common.messages import Message, MessageError
from common.settings import ArgumentParser, add_settings_args, settings_from_namespace
from common.zenoh_session import LinkError, ZenohSettings, add_zenoh_args, open_session, settings_from_args


@dataclass
class Counters:
    received: int = 0
    dropped: int = 0
    bad: int = 0
    published: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(received=self.received, dropped=self.dropped, bad=self.bad, published=self.published)


class RateLimitedLog:
    """Logs a message at most once per ``period_s`` per key; counts what it suppressed."""

    def __init__(self, logger: logging.Logger, period_s: float = 2.0) -> None:
        self._logger, self._period = logger, period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warn(self, key: str, msg: str) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) < self._period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        extra = self._suppressed.pop(key, 0)
        self._last[key] = now
        self._logger.warning("%s%s", msg, f" (+{extra} similar)" if extra else "")


@dataclass
class _Inbox:
    stream: str
    decode: Callable[[bytes], Message]
    handler: Callable[[Message], None]
    payload: bytes | None = None


@dataclass
class ServiceOptions:
    """What every service takes from the command line: rig and network."""

    rig: str = keys.DEFAULT_RIG
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    log_level: str = "INFO"


PARENT_PID_ENV = "KEYSERVO_PARENT_PID"
PR_SET_PDEATHSIG = 1


def die_with_launcher() -> bool:
    """Ask Linux for SIGTERM when the launcher ``$KEYSERVO_PARENT_PID`` exits; False if it already has.

    The signal follows the thread that started this process, so a launcher starts its services from its
    main thread. It does nothing (True) without the variable, off Linux, or when the launcher is alive
    but not this process's parent (something ran in between, a shell say).
    """
    want = os.environ.get(PARENT_PID_ENV, "")
    if not want.isdigit() or not sys.platform.startswith("linux"):
        return True
    if os.getppid() != int(want):
        return _running(int(want))           # dead (or a zombie): it died before this process got this far
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    return os.getppid() == int(want)         # it died between the two looks: nobody would signal


def _running(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie (a killed launcher not yet reaped still has a pid)."""
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def add_service_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", default=keys.DEFAULT_RIG, help="rig name in keyservo/<rig>/... (default sim0)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_zenoh_args(parser, secure=True)


def options_from_args(args: argparse.Namespace) -> ServiceOptions:
    return ServiceOptions(rig=keys.check_rig(args.rig), zenoh=settings_from_args(args), log_level=args.log_level)


class Service:
    """One pipeline stage's connection to the rig; use as a context manager."""

    def __init__(self, name: str, options: ServiceOptions) -> None:
        self.name, self.options, self.rig = name, options, options.rig
        self.counters = Counters()
        self.log = logging.getLogger(f"keyservo.{name}")
        self.limited = RateLimitedLog(self.log)
        self._inboxes: dict[str, _Inbox] = {}
        self._wake = threading.Condition()
        self._stop = threading.Event()
        self._session: zenoh.Session | None = None
        self._resources: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._parent: int | None = None      # the launcher's pid while it is this process's parent

    # -- lifecycle -----------------------------------------------------------------------------
    def session_settings(self) -> ZenohSettings:
        """The network settings; in secure mode the service presents the certificate named after itself."""
        zs = self.options.zenoh
        return replace(zs, identity=self.name) if zs.secure and not zs.identity else zs

    def __enter__(self) -> Service:
        logging.basicConfig(level=self.options.log_level, stream=sys.stderr,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
        self._session = open_session(self.session_settings())
        self._resources.append(self._session.liveliness().declare_token(keys.alive(self.rig, self.name)))
        self._resources.append(self._session.declare_queryable(keys.stats(self.rig, self.name), self._answer_stats))
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stop())
            if not die_with_launcher():
                self.log.warning("the launcher (pid %s) is gone: stopping", os.environ.get(PARENT_PID_ENV))
                self.stop()
        if os.environ.get(PARENT_PID_ENV, "").isdigit():
            self._parent = os.getppid()      # run() also stops when this changes (the signal's backstop)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        for res in reversed(self._resources):
            try:
                res.undeclare()
            except Exception:  # already gone with the session: nothing left to release
                pass
        if self._session is not None:
            self._session.close()
        self.log.info("stopped: %s", self.counters.as_dict())

    def _answer_stats(self, query: zenoh.Query) -> None:
        with self._wake:
            counters = self.counters.as_dict()
        query.reply(keys.stats(self.rig, self.name), json.dumps(counters))

    def stop(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("use the Service inside a `with` block")
        return self._session

    # -- inputs and outputs --------------------------------------------------------------------
    def subscribe(self, stream: str, msg_type: type[Message], handler: Callable[[Any], None]) -> None:
        """Call ``handler(msg)`` on the run thread with the newest valid message on ``stream``."""
        inbox = _Inbox(stream, msg_type.decode, handler)
        self._inboxes[stream] = inbox

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            with self._wake:
                self.counters.received += 1
                if inbox.payload is not None:
                    self.counters.dropped += 1
                inbox.payload = payload
                self._wake.notify()

        self._resources.append(self.session.declare_subscriber(keys.key(self.rig, stream), on_sample))

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes, int], None]) -> None:
        """``callback(key, payload, receive_ns)`` on Zenoh's thread for every sample (no dropping)."""

        def on_sample(sample: zenoh.Sample) -> None:
            with self._wake:
                self.counters.received += 1
            callback(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

        self._resources.append(self.session.declare_subscriber(key_expr, on_sample))

    def publish(self, stream: str, msg: Message) -> None:
        pub = self._publishers.get(stream)
        if pub is None:
            pub = self._publishers[stream] = self.session.declare_publisher(
                keys.key(self.rig, stream), congestion_control=zenoh.CongestionControl.DROP)
            self._resources.append(pub)
        pub.put(msg.encode())
        self.counters.published += 1

    # -- the loop ------------------------------------------------------------------------------
    def _take_ready(self) -> list[tuple[_Inbox, bytes]]:
        ready = []
        for inbox in self._inboxes.values():
            if inbox.payload is not None:
                ready.append((inbox, inbox.payload))
                inbox.payload = None
        return ready

    def dispatch(self, inbox_payloads: list[tuple[_Inbox, bytes]]) -> None:
        for inbox, payload in inbox_payloads:
            try:
                msg = inbox.decode(payload)
            except MessageError as exc:
                self.counters.bad += 1
                self.limited.warn(f"bad:{inbox.stream}", f"dropped bad message on {inbox.stream}: {exc}")
                continue
            try:
                inbox.handler(msg)
            except MessageError as exc:  # valid shape, but inconsistent with this stage (e.g. wrong K)
                self.counters.bad += 1
                self.limited.warn(f"bad:{inbox.stream}", f"dropped message on {inbox.stream}: {exc}")

    def run(self, tick: Callable[[], None] | None = None, period_s: float | None = None,
            stats_every_s: float = 10.0) -> None:
        """Process inputs until stopped; call ``tick()`` every ``period_s`` seconds if given."""
        next_tick = time.monotonic()
        next_stats = time.monotonic() + stats_every_s
        while not self.stopping:
            now = time.monotonic()
            if self._parent is not None and os.getppid() != self._parent:
                self.log.warning("the launcher (pid %s) is gone: stopping", self._parent)
                self.stop()
                break
            if tick is not None and period_s is not None and now >= next_tick:
                tick()
                # keep the schedule without bursting after a stall
                next_tick = max(next_tick + period_s, time.monotonic())
            if now >= next_stats:
                self.log.info("stats %s", self.counters.as_dict())
                next_stats = now + stats_every_s
            timeout = 0.5 if tick is None or period_s is None else max(0.0, next_tick - time.monotonic())
            with self._wake:
                ready = self._take_ready()
                if not ready and not self.stopping:
                    self._wake.wait(timeout)
                    ready = self._take_ready()
            self.dispatch(ready)


@dataclass(frozen=True)
class ServiceSpec:
    """What ``keyservo run NAME`` needs: the settings dataclass and how to build the stage from it."""

    name: str
    description: str
    settings_cls: type
    build: Callable[[Any], Any]


def parse_service_args(spec: ServiceSpec, argv: list[str] | None = None) -> tuple[ServiceOptions, Any]:
    """Service and settings options from ``argv``; a bad value exits with one line saying what to change."""
    parser = ArgumentParser(prog=f"keyservo run {spec.name}", description=spec.description)
    add_service_args(parser)
    add_settings_args(parser, spec.settings_cls)
    args = parser.parse_args(argv)
    try:
        return options_from_args(args), settings_from_namespace(args, spec.settings_cls)
    except ValueError as exc:
        parser.exit(2, f"keyservo run {spec.name}: error: {exc}\n")


def run_spec(spec: ServiceSpec, argv: list[str] | None = None) -> int:
    """Shared ``main()``: parse the options, build the stage, run it inside a :class:`Service`."""
    options, settings = parse_service_args(spec, argv)
    try:
        stage = spec.build(settings)
    except (ValueError, FileNotFoundError) as exc:
        sys.exit(f"keyservo run {spec.name}: error: {exc}")
    try:
        with Service(spec.name, options) as service:
            stage.run(service)
    except LinkError as exc:  # no router, or a certificate or endpoint the router refuses: one line
        sys.exit(f"keyservo run {spec.name}: error: {exc}")
    return 0
