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
killed ``up`` leaves no services behind and the recorder still closes its file. A stop that has not ended the
process :data:`STOP_DEADLINE_S` after the signal is stuck: the threads' tracebacks go to stderr (the log) and
the process exits with status 1 (:func:`faulthandler.dump_traceback_later`, whose watchdog needs no GIL).
With ``--secure DIR`` a service presents the certificate named after itself (``DIR/<name>.crt``), so the
router grants it its own keys only.

One process may serve several rigs (``--rig sim0 --rig sim1``; only services whose :class:`ServiceSpec`
has ``per_rig``: inpaint, detect, track). :meth:`Service.for_rig` adds a rig on the same session and run
thread: that rig has its own subscriptions, publishers, counters, liveliness token and stats queryable
(under its own ``keyservo/<rig>/``), and its own stage (``per_rig``: its own state, the first stage's
network). :meth:`Service.run` serves the rigs round-robin: each round hands every rig its newest inputs
once, the rig after the last round's first going first, so a busy rig never starves another.
"""

from __future__ import annotations

import argparse
import faulthandler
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
from common.settings import ArgumentParser, SettingsError, add_settings_args, settings_errors, settings_from_namespace
from common.zenoh_session import LinkError, ZenohSettings, add_zenoh_args, open_session, settings_from_args


@dataclass
class Counters:
    """The four counters every service keeps, and any a stage adds by name (:meth:`Service.count`)."""

    received: int = 0
    dropped: int = 0
    bad: int = 0
    published: int = 0
    extra: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        return dict(received=self.received, dropped=self.dropped, bad=self.bad, published=self.published,
                    **self.extra)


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
class _Timer:
    fn: Callable[[], None]
    period_s: float
    next_at: float = 0.0


@dataclass
class _Shared:
    """What the rigs of one process share: one lock and wake-up, one stop, the launcher's pid, the members."""

    wake: threading.Condition = field(default_factory=threading.Condition)
    stop: threading.Event = field(default_factory=threading.Event)
    members: list[Service] = field(default_factory=list)
    parent: int | None = None    # the launcher's pid while it is this process's parent
    deadline: bool = False       # the hard-exit deadline of a stop is armed


@dataclass
class ServiceOptions:
    """What every service takes from the command line: rig(s) and network.

    ``rigs``: every rig the process serves, the first being ``rig``; empty means ``(rig,)``.
    """

    rig: str = keys.DEFAULT_RIG
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    log_level: str = "INFO"
    rigs: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.rigs = tuple(self.rigs) or (self.rig,)
        self.rig = self.rigs[0]


PARENT_PID_ENV = "KEYSERVO_PARENT_PID"
STOP_DEADLINE_S = 10.0       # from a stop signal (or the launcher's death) to a hard exit when the stop is stuck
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


SEVERAL_RIGS = ("inpaint", "detect", "track")   # the services whose one process may serve several rigs


def add_service_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", action="append", default=None, metavar="RIG",
                        help=f"rig name in keyservo/<rig>/... (default {keys.DEFAULT_RIG}); "
                             f"{', '.join(SEVERAL_RIGS)} take it once per rig to serve several from one process")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_zenoh_args(parser, secure=True)


def check_rigs(rigs: list[str] | tuple[str, ...], several: bool = False) -> tuple[str, ...]:
    """The rigs of ``--rig``, each a valid name (:func:`keys.check_rig`) given once; more than one only if ``several``.

    A :class:`~common.settings.SettingsError` says what to change, in one line.
    """
    for rig in rigs:
        try:
            keys.check_rig(rig)
        except SettingsError as exc:
            raise SettingsError(f"--rig: {exc}") from None
    repeated = next((r for i, r in enumerate(rigs) if r in rigs[:i]), None)
    if repeated is not None:
        raise SettingsError(f"--rig {repeated} is given twice: name each rig once")
    if len(rigs) > 1 and not several:
        raise SettingsError(f"--rig is given {len(rigs)} times ({', '.join(rigs)}), but this serves one rig: start "
                         f"one per rig (only {', '.join(SEVERAL_RIGS)} serve several from one process)")
    return tuple(rigs)


def options_from_args(args: argparse.Namespace, several: bool = False) -> ServiceOptions:
    """The service options ``args`` name; ``several``: the process may serve more than one rig."""
    rigs = check_rigs(args.rig or [keys.DEFAULT_RIG], several)
    return ServiceOptions(rigs=rigs, zenoh=settings_from_args(args), log_level=args.log_level)


class Service:
    """One pipeline stage's connection to one rig; use as a context manager (the first rig's, see :meth:`for_rig`)."""

    def __init__(self, name: str, options: ServiceOptions, *, _host: Service | None = None,
                 _rig: str | None = None) -> None:
        self.name, self.options = name, options
        self.rig = _rig or options.rig
        self._host = _host                   # the service that owns the session; None: this one
        self._shared = _host._shared if _host is not None else _Shared()
        self._shared.members.append(self)
        self.counters = Counters()
        several = len(options.rigs) > 1 or _host is not None
        self.log = logging.getLogger(f"keyservo.{name}" + (f".{self.rig}" if several else ""))
        self.limited = RateLimitedLog(self.log)
        self._inboxes: dict[str, _Inbox] = {}
        self._timers: list[_Timer] = []
        self._wake = self._shared.wake
        self._stop = self._shared.stop
        self._session: zenoh.Session | None = None
        self._resources: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}

    # -- lifecycle -----------------------------------------------------------------------------
    def session_settings(self) -> ZenohSettings:
        """The network settings; in secure mode the service presents the certificate named after itself."""
        zs = self.options.zenoh
        return replace(zs, identity=self.name) if zs.secure and not zs.identity else zs

    def __enter__(self) -> Service:
        if self._host is not None:
            raise RuntimeError("a rig added with for_rig() lives in its host's `with` block")
        logging.basicConfig(level=self.options.log_level, stream=sys.stderr,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
        self._session = open_session(self.session_settings())
        self._declare_presence()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stop_within_deadline())
            if not die_with_launcher():
                self.log.warning("the launcher (pid %s) is gone: stopping", os.environ.get(PARENT_PID_ENV))
                self.stop_within_deadline()
        if os.environ.get(PARENT_PID_ENV, "").isdigit():
            self._shared.parent = os.getppid()   # run() also stops when this changes (the signal's backstop)
        return self

    def _declare_presence(self) -> None:
        """This rig's liveliness token ``alive/<name>`` and stats queryable ``stats/<name>``."""
        self._resources.append(self.session.liveliness().declare_token(keys.alive(self.rig, self.name)))
        self._resources.append(self.session.declare_queryable(keys.stats(self.rig, self.name), self._answer_stats))

    def __exit__(self, *exc: object) -> None:
        self.stop()
        for member in reversed(self._shared.members):
            for res in reversed(member._resources):
                try:
                    res.undeclare()
                except Exception:  # already gone with the session: nothing left to release
                    pass
        if self._session is not None:
            self._session.close()
        for member in self._shared.members:
            member.log.info("stopped: %s", member.counters.as_dict())

    def for_rig(self, rig: str) -> Service:
        """Another rig served by this process: its own keys, inboxes, counters, token and stats queryable, on this
        service's session and run loop (inside its ``with`` block; :meth:`run` serves them all)."""
        host = self._host or self
        if host._session is None:
            raise RuntimeError("add rigs inside the first rig's `with` block")
        if rig in (m.rig for m in self._shared.members):
            raise ValueError(f"rig {rig!r} is already served by this process")
        member = Service(self.name, self.options, _host=host, _rig=keys.check_rig(rig))
        member._declare_presence()
        return member

    def _answer_stats(self, query: zenoh.Query) -> None:
        with self._wake:
            counters = self.counters.as_dict()
        query.reply(keys.stats(self.rig, self.name), json.dumps(counters))

    def stop(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()

    def stop_within_deadline(self) -> None:
        """:meth:`stop`, and end the process :data:`STOP_DEADLINE_S` later if it is still running then (a stop
        signal, the launcher's death): a stage stuck in a call never outlives what stopped it."""
        if not self._shared.deadline:
            self._shared.deadline = True
            faulthandler.dump_traceback_later(STOP_DEADLINE_S, exit=True, file=sys.stderr)
        self.stop()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def session(self) -> zenoh.Session:
        session = self._host._session if self._host is not None else self._session
        if session is None:
            raise RuntimeError("use the Service inside a `with` block")
        return session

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

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to the stage's own counter ``name``, reported with the others on ``stats/<service>``."""
        with self._wake:
            self.counters.extra[name] = self.counters.extra.get(name, 0) + n

    def every(self, period_s: float, fn: Callable[[], None]) -> None:
        """Call ``fn()`` on the run thread every ``period_s`` seconds, from the first round of :meth:`run` on."""
        self._timers.append(_Timer(fn, period_s))

    # -- the loop ------------------------------------------------------------------------------
    def _take_ready(self) -> list[tuple[_Inbox, bytes]]:
        ready = []
        for inbox in self._inboxes.values():
            if inbox.payload is not None:
                ready.append((inbox, inbox.payload))
                inbox.payload = None
        return ready

    def _has_ready(self) -> bool:
        return any(inbox.payload is not None for inbox in self._inboxes.values())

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

    def _run_timers(self, now: float) -> None:
        for timer in self._timers:
            if now >= timer.next_at:
                timer.fn()
                # keep the schedule without bursting after a stall
                timer.next_at = max(timer.next_at + timer.period_s, time.monotonic())

    def run(self, tick: Callable[[], None] | None = None, period_s: float | None = None,
            stats_every_s: float = 10.0) -> None:
        """Process inputs until stopped; call ``tick()`` every ``period_s`` seconds if given (:meth:`every`).

        Serves every rig of the process (:meth:`for_rig`) round-robin: each round runs each rig's due timers
        and hands it its newest inputs once, starting one rig further on than the round before.
        """
        if tick is not None and period_s is not None:
            self.every(period_s, tick)
        shared = self._shared
        members = shared.members
        now = time.monotonic()
        for member in members:
            for timer in member._timers:
                timer.next_at = now
        next_stats = now + stats_every_s
        first = 0
        while not self.stopping:
            if shared.parent is not None and os.getppid() != shared.parent:
                self.log.warning("the launcher (pid %s) is gone: stopping", shared.parent)
                self.stop_within_deadline()
                break
            now = time.monotonic()
            if now >= next_stats:
                for member in members:
                    member.log.info("stats %s", member.counters.as_dict())
                next_stats = now + stats_every_s
            served = False
            for i in range(len(members)):
                member = members[(first + i) % len(members)]
                member._run_timers(time.monotonic())
                with self._wake:
                    ready = member._take_ready()
                if ready:
                    member.dispatch(ready)
                    served = True
            first = (first + 1) % len(members)
            if served:
                continue
            due = [t.next_at for m in members for t in m._timers]
            timeout = min(0.5, max(0.0, min(due) - time.monotonic())) if due else 0.5
            with self._wake:
                if not self.stopping and not any(m._has_ready() for m in members):
                    self._wake.wait(timeout)


@dataclass(frozen=True)
class ServiceSpec:
    """What ``keyservo run NAME`` needs: the settings dataclass and how to build the stage from it.

    ``per_rig``: one more rig's stage from the first one (its own state, the first one's network), for a process
    that serves several rigs (``--rig A --rig B``); None: the service serves one rig and refuses a second ``--rig``.
    A stage that serves several has ``attach(service)``: it subscribes and sets its timers, and returns.
    """

    name: str
    description: str
    settings_cls: type
    build: Callable[[Any], Any]
    per_rig: Callable[[Any], Any] | None = None
    prog: str = ""          # the command that runs it, in help and errors; default ``keyservo run <name>``

    @property
    def command(self) -> str:
        return self.prog or f"keyservo run {self.name}"


def parse_service_args(spec: ServiceSpec, argv: list[str] | None = None) -> tuple[ServiceOptions, Any]:
    """Service and settings options from ``argv``; a refused value exits 2 with one line saying what to change
    (:func:`~common.settings.settings_errors`)."""
    parser = ArgumentParser(prog=spec.command, description=spec.description)
    add_service_args(parser)
    add_settings_args(parser, spec.settings_cls)
    args = parser.parse_args(argv)
    with settings_errors(parser.prog):
        options = options_from_args(args, several=spec.per_rig is not None)
        return options, settings_from_namespace(args, spec.settings_cls)


def run_spec(spec: ServiceSpec, argv: list[str] | None = None) -> int:
    """Shared ``main()``: parse the options, build the stage, run it inside a :class:`Service`.

    Several rigs: the stage is built once and ``spec.per_rig`` makes the other rigs' stages from it; each is
    attached to its rig's service (:meth:`Service.for_rig`) and one :meth:`Service.run` serves them all.

    One line on stderr, no traceback, for what stops a start: an option refused (a
    :class:`~common.settings.SettingsError`, at parsing or when the stage finds it unusable, say a ``--source`` that
    does not open: status 2), a stage that cannot load what it needs (a missing or unreadable model: status 1), or
    no router (:class:`~common.zenoh_session.LinkError`: status 1).
    """
    options, settings = parse_service_args(spec, argv)
    prog = spec.command
    try:
        with settings_errors(prog):
            stages = [spec.build(settings)]
            for _ in options.rigs[1:]:
                stages.append(spec.per_rig(stages[0]))   # type: ignore[misc]  # parse_service_args refused it if None
    except (ValueError, FileNotFoundError) as exc:
        sys.exit(f"{prog}: error: {exc}")
    try:
        with Service(spec.name, options) as service:
            if len(stages) == 1:
                stages[0].run(service)
                return 0
            for stage, rig in zip(stages, options.rigs, strict=True):
                stage.attach(service if rig == service.rig else service.for_rig(rig))
            service.log.info("serving rigs %s from one process", ", ".join(options.rigs))
            service.run()
    except LinkError as exc:  # no router, or a certificate or endpoint the router refuses: one line
        sys.exit(f"{spec.command}: error: {exc}")
    return 0
