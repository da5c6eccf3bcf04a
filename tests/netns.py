"""Hosts as network namespaces: a rig spread over "machines" on one Linux box (root only).

:class:`Hosts` makes one network namespace per host and veth links between them, each end with a
127.x.y.z address (``route_localnet`` on; nothing but 127.0.0.0/8 is used, and only inside the
namespaces it makes), with ``lo`` left down. It starts processes in a host (``ip netns exec``), cuts and
restores a link (both veth ends down/up), limits a link's egress with ``tc tbf``, and on exit kills what
it started (each in its own process group) and deletes the namespaces, also when the test failed.
Namespace names carry the pid and an instance number (``ks<pid>-<n>-<host>``), so parallel runs never
collide; namespaces left by a run that was killed are deleted by the next one.

With ``lo`` down a process cannot reach an address of its own namespace (the kernel delivers local
traffic through ``lo``; a connect to one's own veth address times out). So every TCP connection here
crosses a veth; the one process beside a router on its host (the camera) reaches it over a Unix socket
(``unixsock-stream/PATH``), which needs no network.

:class:`Rig` is the topology the across-hosts tests and ``bench/delay_tolerance.py`` share (link k of
:data:`LINKS` is 127.N.k.0/24, N = 1 + (7·pid + instance) mod 254; its first host has .1, its second .2)::

    robot ───── 127.N.1.1 │ 127.N.1.2 ── camera ── 127.N.2.2 │ 127.N.2.1 ── link ── 127.N.3.2 │ 127.N.3.1 ── perception
    robot_sim, servo,        router :7447 on both addresses        delay proxy :7448 (detect, track)    inpaint,
    [recorder], observer     and unixsock (for the camera)         delay proxy :7449 (inpaint alone)    detect, track
                                                                   [mesh: router :7447 --connect hub]

Every service is a Zenoh *client* with ``up``'s own arguments (:func:`service_args`). The robot host's
services connect to the router across their veth; the perception host's go through the delay proxies
(:mod:`keyservo.rig.delay_proxy`) in ``link``, one for the inpainter alone (so it can be cut alone) and one
for detect and track, each forwarding to the router across the link–camera veth. With ``mesh=True`` there
are no proxies: ``link`` runs a second router (the perception site's) with ``--connect`` to the first, and
the perception host's services are its clients. The test process is in none of these namespaces; it sees
the rig through :class:`Observer`, a Zenoh client in the robot host that streams the samples of chosen keys
to it and puts what it is given.

Each process also gets a ``/dev/shm`` of its own, as on a host of its own: Zenoh 1.x hands payloads over
3 KB over in shared memory to any process that can open its segments (``transport/shared_memory``, on by
default), and would carry the frames around the links (measured: 10 KB/s on a veth that carried 10 frames/s).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from tests.samples import Samples

ROUTER_PORT, PERCEPTION_PORT, INPAINT_PORT = 7447, 7448, 7449
SERVICE_HOST = {"robot_sim": "robot", "servo": "robot", "recorder": "robot", "camera": "camera",
                "inpaint": "perception", "detect": "perception", "track": "perception"}
HOSTS = ("robot", "camera", "link", "perception")
LINKS = (("robot", "camera"), ("link", "camera"), ("perception", "link"))
START_TIMEOUT_S = 180.0   # a first start exports detect's and inpaint's networks: slow on a loaded machine
_instances = itertools.count()
# Each process gets a /dev/shm of its own (in the mount namespace `ip netns exec` gives it): see the docstring.
_OWN_SHM = 'mount -t tmpfs -o size=256m,mode=1777 keyservo-shm /dev/shm && exec "$@"'
# and dies with the process that started it, even killed (the routers, proxies and observer have no launcher
# rule of their own; a namespace deleted under a running process lives on with it)
_DIE_WITH_US = ["setpriv", "--pdeathsig", "TERM"] if shutil.which("setpriv") else []


class NetnsError(RuntimeError):
    """A namespace, link or process of the harness could not be set up; the message says which command."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run(list(args), capture_output=True, text=True)
    if check and out.returncode:
        raise NetnsError(f"`{' '.join(args)}` failed: {out.stderr.strip() or out.stdout.strip()}")
    return out


def unavailable() -> str | None:
    """Why namespaces cannot be used here (a skip reason), or None."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "iproute2 (`ip`, `tc`) is not installed"
    probe = f"ks{os.getpid()}-probe"
    out = _ip("ip", "netns", "add", probe, check=False)
    if out.returncode:
        return f"`ip netns add` fails here: {out.stderr.strip()}"
    _ip("ip", "netns", "del", probe, check=False)
    return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def delete_stale() -> list[str]:
    """Delete the namespaces of harness runs whose process is gone (a killed test leaves them)."""
    gone = []
    for line in _ip("ip", "netns", "list", check=False).stdout.splitlines():
        name = line.split()[0] if line.strip() else ""
        m = re.fullmatch(r"ks(\d+)-(\d+|probe)(-.*)?", name)
        if m and not _alive(int(m.group(1))):
            _ip("ip", "netns", "del", name, check=False)
            gone.append(name)
    return gone


@dataclass(frozen=True)
class Link:
    a: str
    b: str
    dev_a: str      # the veth end in a (named after its peer host: "to-<b>")
    dev_b: str
    addr_a: str
    addr_b: str


@dataclass
class Proc:
    host: str
    name: str
    popen: subprocess.Popen
    log: Path | None

    @property
    def running(self) -> bool:
        return self.popen.poll() is None

    def tail(self, n: int = 1500) -> str:
        return self.log.read_text(errors="replace")[-n:] if self.log and self.log.exists() else ""


class Hosts:
    """Namespaces ``hosts`` linked by veth pairs ``links``; a context manager (everything goes on exit)."""

    def __init__(self, hosts: Sequence[str] = HOSTS, links: Sequence[tuple[str, str]] = LINKS,
                 log_dir: Path | None = None) -> None:
        self.inst = next(_instances)
        self.tag = f"{os.getpid()}-{self.inst}"
        self.ns = {h: f"ks{self.tag}-{h}" for h in hosts}
        octet = 1 + (os.getpid() * 7 + self.inst) % 254          # 127.<octet>.<link>.<1|2>
        self.links = [Link(a, b, f"to-{b}"[:15], f"to-{a}"[:15], f"127.{octet}.{i + 1}.1", f"127.{octet}.{i + 1}.2")
                      for i, (a, b) in enumerate(links)]
        self.log_dir = log_dir
        self.procs: list[Proc] = []
        self.sock_dir = Path(tempfile.mkdtemp(prefix=f"ks{self.tag}-"))   # Unix sockets beside a router
        self._made: list[str] = []

    # -- set-up and tear-down --------------------------------------------------------------------
    def __enter__(self) -> Hosts:
        try:
            self.create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _sysctl(self, ns: str, key: str, value: str) -> None:
        _ip("ip", "netns", "exec", ns, "sysctl", "-qw", f"{key}={value}")

    def create(self) -> None:
        delete_stale()
        for ns in self.ns.values():
            _ip("ip", "netns", "add", ns)
            self._made.append(ns)
            for conf in ("all", "default"):
                self._sysctl(ns, f"net.ipv4.conf.{conf}.route_localnet", "1")
        for ln in self.links:
            na, nb = self.ns[ln.a], self.ns[ln.b]
            _ip("ip", "-n", na, "link", "add", ln.dev_a, "type", "veth", "peer", "name", ln.dev_b, "netns", nb)
            for ns, dev, addr in ((na, ln.dev_a, ln.addr_a), (nb, ln.dev_b, ln.addr_b)):
                self._sysctl(ns, f"net.ipv4.conf.{dev}.route_localnet", "1")
                _ip("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                _ip("ip", "-n", ns, "link", "set", dev, "up")

    def close(self) -> None:
        self.stop(*reversed(self.procs))
        for ns in reversed(self._made):
            _ip("ip", "netns", "del", ns, check=False)
        self._made.clear()
        shutil.rmtree(self.sock_dir, ignore_errors=True)

    # -- addresses and links ---------------------------------------------------------------------
    def link(self, a: str, b: str) -> Link:
        for ln in self.links:
            if {ln.a, ln.b} == {a, b}:
                return ln
        raise KeyError(f"no link between {a} and {b}")

    def addr(self, host: str, toward: str) -> str:
        """``host``'s address on its link to ``toward``."""
        ln = self.link(host, toward)
        return ln.addr_a if ln.a == host else ln.addr_b

    def dev(self, host: str, toward: str) -> str:
        ln = self.link(host, toward)
        return ln.dev_a if ln.a == host else ln.dev_b

    def set_link(self, a: str, b: str, up: bool) -> None:
        """Take the link a–b down (both veth ends: a cut cable) or bring it back up."""
        for host in (a, b):
            _ip("ip", "-n", self.ns[host], "link", "set", self.dev(host, b if host == a else a),
                "up" if up else "down")

    def lo_state(self, host: str) -> str:
        return _ip("ip", "-n", self.ns[host], "-br", "link", "show", "lo").stdout.split()[1]

    def limit(self, host: str, toward: str, rate: str = "20mbit", burst: str = "64kb", latency: str = "50ms") -> None:
        """A token bucket on ``host``'s egress toward ``toward`` (tc tbf: the link's rate in that direction)."""
        _ip("tc", "-n", self.ns[host], "qdisc", "replace", "dev", self.dev(host, toward), "root", "tbf",
            "rate", rate, "burst", burst, "latency", latency)

    def unlimit(self, host: str, toward: str) -> None:
        _ip("tc", "-n", self.ns[host], "qdisc", "del", "dev", self.dev(host, toward), "root", check=False)

    def qdisc_stats(self, host: str, toward: str) -> dict[str, int]:
        """``sent`` bytes, ``dropped`` and ``overlimits`` packets of the root qdisc on that egress."""
        text = _ip("tc", "-n", self.ns[host], "-s", "qdisc", "show", "dev", self.dev(host, toward)).stdout
        m = re.search(r"Sent (\d+) bytes \d+ pkt \(dropped (\d+), overlimits (\d+)", text)
        return dict(zip(("sent", "dropped", "overlimits"), map(int, m.groups()))) if m else {}

    # -- processes ---------------------------------------------------------------------------------
    def start(self, host: str, name: str, argv: Sequence[str], *, stdin=None, stdout=None,
              env: dict[str, str] | None = None) -> Proc:
        """Run ``argv`` in ``host`` as its own process group; its output goes to ``<log_dir>/<name>.log``
        unless ``stdout`` is given. It dies with this process (``KEYSERVO_PARENT_PID``) and on :meth:`close`."""
        from common.service import PARENT_PID_ENV
        from keyservo.rig.pipeline import child_env

        log = self.log_dir / f"{name}.log" if self.log_dir else None
        sink = open(log, "ab") if log else subprocess.DEVNULL  # noqa: SIM115 (the child holds it)
        cmd = ["ip", "netns", "exec", self.ns[host], *_DIE_WITH_US, "sh", "-c", _OWN_SHM, "sh", *argv]
        popen = subprocess.Popen(cmd, stdin=stdin if stdin is not None else subprocess.DEVNULL,
                                 stdout=stdout if stdout is not None else sink, stderr=sink,
                                 env={**(env or child_env()), PARENT_PID_ENV: str(os.getpid())},
                                 start_new_session=True)
        if log:
            sink.close()
        proc = Proc(host, name, popen, log)
        self.procs.append(proc)
        return proc

    def stop(self, *procs: Proc, timeout_s: float = 10.0) -> None:
        """SIGINT to each one's process group, all at once; SIGKILL to those still running after ``timeout_s``."""
        def signal_group(proc: Proc, sig: int) -> None:
            try:
                os.killpg(proc.popen.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass

        for proc in procs:
            if proc.popen.poll() is None:
                signal_group(proc, signal.SIGINT)
        deadline = time.monotonic() + timeout_s
        for proc in procs:
            try:
                proc.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                signal_group(proc, signal.SIGKILL)
                proc.popen.wait()
            signal_group(proc, signal.SIGKILL)     # children left in its group (none, normally)
            for stream in (proc.popen.stdin, proc.popen.stdout):
                if stream is not None:
                    stream.close()
            if proc in self.procs:
                self.procs.remove(proc)


def read_ready(proc: Proc, word: str, timeout_s: float = 30.0) -> str:
    """The first stdout line of ``proc`` (which must contain ``word``); NetnsError otherwise."""
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: lines.put(proc.popen.stdout.readline().decode(errors="replace")),
                     daemon=True).start()
    try:
        line = lines.get(timeout=timeout_s)
    except queue.Empty:
        line = ""
    if word not in line:
        raise NetnsError(f"{proc.name} in {proc.host} did not start: {line.strip() or proc.tail()}")
    return line.strip()


# ------------------------------------------------------------------------------------- the observer

class Observer(Samples):
    """A Zenoh client in one host that streams the samples of ``streams`` (and the rig's liveliness tokens)
    to this process, and puts what it is given: the test's eyes and hands inside the rig.

    Read it as any :class:`tests.samples.Samples`: ``get(stream)`` → [(receive_ns, payload)].
    """

    def __init__(self, hosts: Hosts, host: str, connect: str, rig: str, streams: Sequence[str],
                 zenoh_config: Path | None = None, timeout_s: float = 30.0) -> None:
        super().__init__()
        self.rig = rig
        self.alive: set[str] = set()
        self.replies: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self._ready = threading.Event()
        self._asked = 0
        argv = [sys.executable, "-m", "tests.netns", "observe", "--connect", connect, "--rig", rig,
                *[a for s in streams for a in ("--stream", s)],
                *(["--zenoh-config", str(zenoh_config)] if zenoh_config else [])]
        self.proc = hosts.start(host, "observer", argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(timeout_s):
            raise NetnsError(f"the observer in {host} did not join {connect}: {self.proc.tail()}")

    def _read(self) -> None:
        unpacker = msgpack.Unpacker(raw=False)
        fd = self.proc.popen.stdout.fileno()
        while data := os.read(fd, 1 << 16):
            unpacker.feed(data)
            for kind, name, t_ns, payload in unpacker:
                if kind == "s":
                    self.add(name, t_ns, payload)
                elif kind in ("a", "d"):
                    with self.lock:
                        (self.alive.add if kind == "a" else self.alive.discard)(name)
                elif kind == "r":
                    self.replies.put((name, payload))
                elif kind == "ready":
                    self._ready.set()

    def _send(self, *cmd: object) -> None:
        with self.lock:
            self.proc.popen.stdin.write(msgpack.packb(list(cmd), use_bin_type=True))
            self.proc.popen.stdin.flush()

    def put(self, stream: str, payload: bytes) -> None:
        self._send("put", stream, payload)

    def stats(self, service: str, timeout_s: float = 8.0) -> dict[str, int] | None:
        """A service's counters (its ``stats/<service>`` queryable), or None."""
        self._asked += 1
        ask = f"{service}#{self._asked}"        # a late answer to an earlier ask is not this one's
        self._send("stats", ask, b"")
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                name, payload = self.replies.get(timeout=left)
            except queue.Empty:
                break
            if name == ask:
                return json.loads(payload) if payload else None
        return None

    def wait_alive(self, names: Sequence[str], timeout_s: float, check: Hosts | None = None) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                missing = set(names) - self.alive
            if not missing:
                return
            if check is not None:
                dead = [p for p in check.procs if not p.running]
                if dead:
                    raise NetnsError(f"{dead[0].name} in {dead[0].host} exited ({dead[0].popen.returncode}): "
                                     f"{dead[0].tail()}")
            time.sleep(0.1)
        raise NetnsError(f"not alive after {timeout_s:g} s: {sorted(missing)}")


def observe(argv: list[str]) -> int:
    """The observer's side (``python -m tests.netns observe``): samples out on stdout, commands in on stdin,
    both msgpack ``[kind, name, t_ns, payload]`` / ``[verb, name, payload]``."""
    import zenoh

    from common import keys
    from common.zenoh_session import ZenohSettings, open_session

    ap = argparse.ArgumentParser(prog="python -m tests.netns observe")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--rig", required=True)
    ap.add_argument("--stream", action="append", default=[])
    ap.add_argument("--zenoh-config", default=None)
    args = ap.parse_args(argv)
    out, lock = sys.stdout.buffer, threading.Lock()

    def emit(kind: str, name: str, payload: bytes = b"") -> None:
        rec = msgpack.packb([kind, name, time.time_ns(), payload], use_bin_type=True)
        with lock:
            out.write(rec)
            out.flush()

    def on_alive(sample: zenoh.Sample) -> None:
        emit("a" if sample.kind == zenoh.SampleKind.PUT else "d", str(sample.key_expr).rsplit("/", 1)[-1])

    with open_session(ZenohSettings(mode="client", connect=(args.connect,), config_file=args.zenoh_config)) as session:
        subs = [session.declare_subscriber(keys.key(args.rig, s),
                                           lambda smp, s=s: emit("s", s, smp.payload.to_bytes()))
                for s in args.stream]
        subs.append(session.liveliness().declare_subscriber(keys.alive(args.rig, "*"), on_alive, history=True))
        emit("ready", "")
        unpacker = msgpack.Unpacker(raw=False)
        while data := os.read(0, 1 << 20):
            unpacker.feed(data)
            for verb, name, payload in unpacker:
                if verb == "put":
                    session.put(keys.key(args.rig, name), payload)
                elif verb == "stats":
                    answer = b""
                    for reply in session.get(keys.stats(args.rig, name.partition("#")[0]), timeout=5.0):
                        if reply.ok:
                            answer = reply.ok.payload.to_bytes()
                    emit("r", name, answer)
        for sub in subs:
            sub.undeclare()
    return 0


# ------------------------------------------------------------------------------------------- the rig

class _ArgsOf:
    """Stands in for ``keyservo.rig.pipeline.Pipeline`` to collect the arguments ``up`` gives each service."""

    def __init__(self) -> None:
        self.args: dict[str, list[str]] = {}

    def start(self, name: str, args: list[str], *_: object, **__: object) -> None:
        self.args[name] = list(args)

    def wait_ready(self, session: object, *args: object, **kwargs: object) -> None:
        pass


def service_args(s, mcap_path: Path | None = None, meta: dict[str, str] | None = None) -> dict[str, list[str]]:
    """Each service's arguments exactly as ``keyservo up`` passes them for the settings ``s``
    (:func:`keyservo.rig.up.start_chain`, :func:`~keyservo.rig.up.start_loop`)."""
    from keyservo.rig.up import start_chain, start_loop

    shim = _ArgsOf()
    start_chain(shim, None, s)
    start_loop(shim, None, s, mcap_path, meta or {})
    return shim.args


@dataclass
class Rig:
    """The across-hosts rig of the module docstring, for ``up``-like settings ``s`` (an ``UpSettings``).

    ``delay_ms``/``jitter_ms``: the delay proxies' one-way delay between the perception host and the
    router; ``mesh``: two routers instead (no proxies); ``mcap_path``/``meta``: also run the recorder.
    """

    hosts: Hosts
    s: object
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    seed: int = 1
    mesh: bool = False
    mcap_path: Path | None = None
    meta: dict[str, str] | None = None
    observe: Sequence[str] = ()
    zenoh: dict | None = None          # a Zenoh config every process of the rig loads (--zenoh-config)
    services: dict[str, Proc] = field(default_factory=dict)
    routers: list[Proc] = field(default_factory=list)
    proxies: dict[str, Proc] = field(default_factory=dict)
    observer: Observer | None = None
    _scene: object = None

    # endpoints ---------------------------------------------------------------------------------
    @property
    def zenoh_args(self) -> list[str]:
        if not self.zenoh:
            return []
        path = self.hosts.sock_dir / "zenoh.json5"
        if not path.exists():
            path.write_text(json.dumps(self.zenoh))
        return ["--zenoh-config", str(path)]

    def hub(self, toward: str) -> str:
        """The camera host's router, as seen from ``toward`` (robot or link)."""
        return f"tcp/{self.hosts.addr('camera', toward)}:{ROUTER_PORT}"

    @property
    def unix_socket(self) -> str:
        return f"unixsock-stream/{self.hosts.sock_dir / 'router.sock'}"

    def endpoint(self, service: str) -> str:
        host = SERVICE_HOST[service]
        if host == "robot":
            return self.hub("robot")
        if host == "camera":
            return self.unix_socket
        port = ROUTER_PORT if self.mesh else INPAINT_PORT if service == "inpaint" else PERCEPTION_PORT
        return f"tcp/{self.hosts.addr('link', 'perception')}:{port}"

    # processes ---------------------------------------------------------------------------------
    def start_router(self, host: str, listen: Sequence[str], connect: Sequence[str] = (), name: str = "") -> Proc:
        argv = [sys.executable, "-m", "keyservo.rig.router", *[a for ep in listen for a in ("--listen", ep)],
                *[a for ep in connect for a in ("--connect", ep)], *self.zenoh_args]
        proc = self.hosts.start(host, name or f"router-{host}", argv, stdout=subprocess.PIPE)
        read_ready(proc, "listening on")
        self.routers.append(proc)
        return proc

    def start_proxy(self, name: str, port: int, delay_ms: float | None = None) -> Proc:
        """The delay proxy ``name`` (perception or inpaint) in ``link``, on ``port``, to the router."""
        argv = [sys.executable, "-m", "keyservo.rig.delay_proxy",
                "--listen", f"{self.hosts.addr('link', 'perception')}:{port}",
                "--to", f"{self.hosts.addr('camera', 'link')}:{ROUTER_PORT}",
                "--delay-ms", f"{self.delay_ms if delay_ms is None else delay_ms:g}",
                "--jitter-ms", f"{self.jitter_ms:g}", "--seed", str(self.seed + port)]
        proc = self.hosts.start("link", f"proxy-{name}", argv, stdout=subprocess.PIPE)
        read_ready(proc, "listening on")
        self.proxies[name] = proc
        return proc

    def stop_proxy(self, name: str) -> None:
        self.hosts.stop(self.proxies.pop(name))

    def start_service(self, name: str, args: Sequence[str]) -> Proc:
        argv = [sys.executable, "-m", f"services.{name}", "--rig", self.s.rig, "--mode", "client",
                "--connect", self.endpoint(name), *self.zenoh_args, *args]
        proc = self.hosts.start(SERVICE_HOST[name], name, argv)
        self.services[name] = proc
        return proc

    def start_network(self) -> None:
        """The routers (and the delay proxies), then the observer."""
        from common import keys

        self.start_router("camera", [self.hub("robot"), self.hub("link"), self.unix_socket], name="router")
        if self.mesh:
            self.start_router("link", [f"tcp/{self.hosts.addr('link', 'perception')}:{ROUTER_PORT}"],
                              [self.hub("link")], name="router-perception-site")
        else:
            self.start_proxy("perception", PERCEPTION_PORT)
            self.start_proxy("inpaint", INPAINT_PORT)
        streams = self.observe or (keys.ROBOT_STATE, keys.SERVO_COMMAND, keys.SERVO_STATUS, keys.SERVO_GOAL,
                                   keys.DETECT_KEYPOINTS, keys.CAMERA_TRUTH)
        self.observer = Observer(self.hosts, "robot", self.hub("robot"), self.s.rig, streams,
                                 zenoh_config=Path(self.zenoh_args[1]) if self.zenoh else None)

    def start_services(self, names: Sequence[str], timeout_s: float = START_TIMEOUT_S) -> None:
        """Start ``names`` with ``up``'s arguments (the recorder only with ``mcap_path``); wait until alive."""
        args = service_args(self.s, self.mcap_path, self.meta)
        for name in names:
            if name in args:
                self.start_service(name, args[name])
        self.observer.wait_alive(list(self.services), timeout_s, check=self.hosts)

    def start(self) -> Rig:
        """The network, then every service (the camera last, once the others are alive)."""
        self.start_network()
        self.start_services(["recorder", "robot_sim", "servo", "inpaint", "detect", "track"])
        self.start_services(["camera"])
        return self

    def check_running(self) -> None:
        for name, proc in self.services.items():
            if not proc.running:
                raise NetnsError(f"{name} exited ({proc.popen.returncode}): {proc.tail()}")

    # goals and convergence -----------------------------------------------------------------------
    def ask_goal(self, goal, timeout_s: float = 30.0):
        """Put the goal frame on goal/image (every second) until detect answers it on servo/goal; the answer."""
        from common import keys
        from common.messages import Keypoints

        frame = goal.frame()
        frame.stamp("goal")
        payload = frame.encode()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.observer.put(keys.GOAL_IMAGE, payload)
            until = time.monotonic() + 1.0
            while time.monotonic() < until:
                for _, p in self.observer.get(keys.SERVO_GOAL):
                    kp = Keypoints.decode(p)
                    if kp.kind == "goal" and kp.seq == goal.seq:
                        return kp
                time.sleep(0.05)
            self.check_running()
        raise NetnsError(f"detect did not answer goal frame {goal.seq} in {timeout_s:g} s")

    def set_goal(self, seed: int, skip: int = 0):
        """:meth:`find_goal`, and its answer put on servo/goal once more (detect's answer set it already)."""
        from common import keys

        goal = self.find_goal(seed, skip)
        self.observer.put(keys.SERVO_GOAL, goal.keypoints.encode())   # the servo ignores a repeat
        return goal

    def find_goal(self, seed: int, skip: int = 0):
        """The first goal of ``seed`` (after ``skip`` of them) in which the chain finds every control keypoint,
        rendered as ``up`` renders it (``UpSettings.goal_scene``) and put on goal/image as ``up`` puts it;
        detect's answer is on ``goal.keypoints``."""
        from common.profiles import get_profile
        from keyservo.rig.goal import missing_control, random_goals
        from sim.scene import Scene

        profile = get_profile(self.s.profile)
        if self._scene is None:
            self._scene = Scene(self.s.goal_scene())
        for i, goal in enumerate(random_goals(self._scene, seed)):
            if i < skip:
                continue
            kp = self.ask_goal(goal)
            if not missing_control(profile, kp):
                goal.keypoints = kp
                return goal
        raise NetnsError(f"no goal of seed {seed} with every control keypoint found")

    def close(self) -> None:
        """Stop every process of the rig (the recorder last) and drop the goal renderer; the hosts stay."""
        if self._scene is not None:
            self._scene.close()
            self._scene = None
        self.hosts.stop(*[p for n, p in self.services.items() if n != "recorder"])
        self.hosts.stop(*[p for n, p in self.services.items() if n == "recorder"])   # it takes the others' last
        self.services.clear()
        self.hosts.stop(*self.proxies.values(), *([self.observer.proc] if self.observer else []), *self.routers)
        self.proxies.clear()
        self.routers.clear()
        self.observer = None

    def statuses(self, after_ns: int = 0) -> list[tuple[int, object]]:
        from common import keys
        from common.messages import ServoStatus

        return [(t, ServoStatus.decode(p)) for t, p in self.observer.get(keys.SERVO_STATUS) if t > after_ns]

    def wait_converged(self, after_ns: int, timeout_s: float, hold_s: float = 1.0) -> float | None:
        """Seconds from ``after_ns`` to the start of a converged stretch of ``hold_s`` (status receive
        times), or None when none came within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            since = None
            for t, st in self.statuses(after_ns):
                if st.phase == "converged":
                    since = t if since is None else since
                    if (t - since) / 1e9 >= hold_s:
                        return (since - after_ns) / 1e9
                else:
                    since = None
            self.check_running()
            time.sleep(0.1)
        return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["observe"]:
        return observe(argv[1:])
    print("usage: python -m tests.netns observe --connect EP --rig R [--stream S]...", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
