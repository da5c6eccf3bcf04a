"""Zenoh session factory and the shared ``--mode/--connect/--listen/--zenoh-config`` options.

As in zenoh-python's examples, one place defines the network options of every program, and
:func:`open_session` turns them into a session that is used as a context manager.
Multicast scouting is off unless ``--scout`` is given: explicit endpoints make a network
deterministic (tests, ``keyservo up``); gossip still lets peers that share one endpoint find
each other.

Secure mode (``--secure DIR``, a ``keyservo secure init`` folder): every link is mutual TLS
(``tls/HOST:PORT``) with the certificate of the program's identity (a service's name, ``operator``,
``recorder``; a router uses ``router`` and enforces the folder's access-control policy). A secure
program other than the router is a client of that router, so no message reaches a service without
passing the policy. A session that cannot open or connect raises :class:`LinkError` with one line
that says why (:mod:`common.tls`).
"""

from __future__ import annotations

import argparse
import json
import random
import socket
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common.settings import SettingsError
from common.tls import LinkError, SecureFolder

MODES = ("peer", "client", "router")
PORTS_FROM = 20000                  # free_port draws from here up to the kernel's ephemeral range
ROUTER_IDENTITY = "router"


@dataclass(frozen=True)
class ZenohSettings:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    scout: bool = False
    secure: str | None = None   # a `keyservo secure init` folder: mutual TLS and the access policy
    identity: str = ""          # whose certificate a secure client presents (a router presents "router")

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SettingsError(f"--mode {self.mode!r}: choose one of {', '.join(MODES)}")
        for flag, eps in (("--connect", self.connect), ("--listen", self.listen)):
            for ep in eps:
                if "/" not in ep:
                    raise SettingsError(f"{flag} {ep!r}: an endpoint must look like tcp/127.0.0.1:7447")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise SettingsError(f"--zenoh-config {self.config_file}: no such file")
        if self.secure is not None:
            self._check_secure()

    def _check_secure(self) -> None:
        if not Path(self.secure).is_dir():
            raise SettingsError(f"--secure {self.secure}: no such folder; "
                             f"make it with `keyservo secure init {self.secure}`")
        if self.mode == "peer":
            raise SettingsError("--secure: a secure program is a client of the secure router, which enforces the "
                             "policy; use --mode client (the default with --secure), not --mode peer")
        for ep in (*self.connect, *self.listen):
            if not ep.startswith("tls/"):
                raise SettingsError(f"--secure speaks TLS only: use tls/{ep.partition('/')[2]} instead of {ep}")

    @property
    def identity_name(self) -> str:
        """The certificate a secure session presents: the router's, or the program's identity."""
        return ROUTER_IDENTITY if self.mode == "router" else self.identity

    def to_args(self) -> list[str]:
        """The CLI arguments that rebuild these settings in a child process."""
        out = ["--mode", self.mode]
        for ep in self.connect:
            out += ["--connect", ep]
        for ep in self.listen:
            out += ["--listen", ep]
        if self.config_file:
            out += ["--zenoh-config", self.config_file]
        if self.scout:
            out.append("--scout")
        if self.secure:
            out += ["--secure", self.secure]
        return out


def add_zenoh_args(parser: argparse.ArgumentParser, *, secure: bool = False) -> None:
    """The shared network options; ``secure``: also ``--secure DIR`` (for programs that know their identity)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", default=None, choices=MODES,
                   help="zenoh session mode (default peer; client with --secure)")
    g.add_argument("--connect", "-e", action="append", default=[], metavar="EP",
                   help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--listen", "-l", action="append", default=[], metavar="EP",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config file")
    g.add_argument("--scout", action="store_true", help="enable multicast scouting (off by default)")
    if secure:
        g.add_argument("--secure", default=None, metavar="DIR",
                       help="mutual TLS with the certificates of a `keyservo secure init DIR` folder")


def settings_from_args(args: argparse.Namespace, identity: str = "") -> ZenohSettings:
    """The settings the shared options name; ``identity``: whose certificate a secure client presents."""
    secure = getattr(args, "secure", None)
    mode = args.mode or ("client" if secure else "peer")
    return ZenohSettings(mode=mode, connect=tuple(args.connect), listen=tuple(args.listen),
                         config_file=args.zenoh_config, scout=args.scout, secure=secure, identity=identity)


def _tls_keys(s: ZenohSettings) -> dict[str, object]:
    """``transport/link/tls`` for a secure session: our CA, mutual TLS, the identity's certificate."""
    folder, ident = SecureFolder(Path(s.secure).resolve()), s.identity_name
    tls: dict[str, object] = {"root_ca_certificate": str(folder.ca), "enable_mtls": True,
                              "verify_name_on_connect": True,
                              "connect_private_key": str(folder.key(ident)),
                              "connect_certificate": str(folder.cert(ident))}
    if s.mode == "router":
        tls.update(listen_private_key=str(folder.key(ident)), listen_certificate=str(folder.cert(ident)))
    return tls


def make_config(s: ZenohSettings) -> zenoh.Config:
    """The zenoh config of ``s``; in secure mode the TLS keys and, for a router, the folder's policy."""
    conf = zenoh.Config.from_file(s.config_file) if s.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(s.mode))
    if s.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(s.connect)))
    if s.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(s.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(s.scout))
    if s.secure:
        for name, value in _tls_keys(s).items():
            conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
        if s.mode == "router":
            conf.insert_json5("access_control", json.dumps(SecureFolder(Path(s.secure)).access_control()))
    return conf


def _explain(s: ZenohSettings, detail: str) -> str:
    """Why ``s`` could not connect: the first endpoint whose probe names a fault, else zenoh's own words."""
    from common.tls import diagnose

    folder = SecureFolder(Path(s.secure)) if s.secure else None
    for ep in s.connect:
        why = diagnose(ep, folder, s.identity_name if folder else None)
        if why:
            return why
    eps = ", ".join(s.connect) or "(no --connect endpoint)"
    return f"cannot connect to {eps}: {detail.split(' at /', 1)[0].strip()}"


def open_session(s: ZenohSettings) -> zenoh.Session:
    """Open a session; use it as ``with open_session(s) as session:``.

    Raises :class:`LinkError` (one line) when a secure identity's files cannot pass the router's check,
    when a client cannot connect, or when a plain peer's only endpoint is a TLS router (zenoh itself
    would open that session and retry in silence). A listener that cannot bind raises zenoh's error.
    """
    if s.secure:
        from common.tls import check_identity

        if not s.identity_name:
            raise LinkError("--secure: this program has no identity to present (a bug: set ZenohSettings.identity)")
        check_identity(SecureFolder(Path(s.secure)), s.identity_name)
    conf = make_config(s)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        if s.connect and "connect" in str(exc).lower():
            raise LinkError(_explain(s, str(exc))) from None
        raise
    if s.mode == "peer" and s.connect and not s.secure and not _linked(session):
        why = _explain_plain_peer(s)
        if why:
            session.close()
            raise LinkError(why)
    return session


def _linked(session: zenoh.Session) -> bool:
    return bool(list(session.info.routers_zid()) or list(session.info.peers_zid()))


def _explain_plain_peer(s: ZenohSettings) -> str | None:
    """A plain peer whose endpoints did not answer: a fault only if one of them is a TLS router."""
    from common.tls import diagnose

    for ep in s.connect:
        why = diagnose(ep, None)
        if why and "TLS router" in why:
            return why
    return None


def ephemeral_start() -> int:
    """The first port of the kernel's range for ports it picks itself (``connect()``, ``bind(0)``)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768                                          # Linux's default


def free_port(exclude: Collection[int] = ()) -> int:
    """A TCP port on loopback that is free right now and not in ``exclude``, for a listener that binds it later.

    Drawn at random below the kernel's ephemeral range (from 20000), so that no ``connect()`` and no
    ``bind(0)`` of any process can take it before its listener binds it; ``exclude`` keeps ports handed out
    but not yet bound (one launcher's services) apart. Falls back to the kernel's pick when that range is
    too small."""
    end = ephemeral_start()
    if end - PORTS_FROM >= 1000:
        draw = random.SystemRandom()
        for _ in range(200):
            port = draw.randrange(PORTS_FROM, end)
            if port not in exclude and _bindable(port):
                return port
    while True:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            if (port := sock.getsockname()[1]) not in exclude:
                return port


def _bindable(port: int) -> bool:
    with socket.socket() as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def loopback(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@dataclass
class LocalNetwork:
    """Endpoints on loopback for a rig on one machine.

    Plain: a peer mesh, one hub (the launcher's own session) that tools join, one listener per service.
    Secure (``secure`` is a secure folder): a router on the hub enforces the folder's policy, and the
    launcher (as ``operator``) and every service (as itself) are its TLS clients.
    """

    hub_port: int
    ports: dict[str, int] = field(default_factory=dict)
    secure: str | None = None
    handed_out: set[int] = field(default_factory=set, repr=False)   # the hub, this network's ports, its siblings'

    def __post_init__(self) -> None:
        self.handed_out.update((self.hub_port, *self.ports.values()))

    def hub(self) -> str:
        return f"tls/127.0.0.1:{self.hub_port}" if self.secure else loopback(self.hub_port)

    def sibling(self) -> LocalNetwork:
        """Another rig's endpoints on this hub: its own services' ports, distinct from every port either hands out."""
        return LocalNetwork(hub_port=self.hub_port, secure=self.secure, handed_out=self.handed_out)

    def for_service(self, name: str) -> ZenohSettings:
        if self.secure:
            return ZenohSettings(mode="client", connect=(self.hub(),), secure=self.secure, identity=name)
        if name not in self.ports:                            # distinct: earlier ones may not be bound yet
            self.ports[name] = free_port(exclude=self.handed_out)
            self.handed_out.add(self.ports[name])
        port = self.ports[name]
        return ZenohSettings(mode="peer", connect=(self.hub(),), listen=(loopback(port),))

    def launcher(self, listen: str | None = None) -> ZenohSettings:
        """The launcher's own session: the hub's listener (on ``listen``, whose port is the hub's, when given),
        or (secure) the operator's client of the hub's router."""
        if self.secure:
            return ZenohSettings(mode="client", connect=(self.hub(),), secure=self.secure, identity="operator")
        return ZenohSettings(mode="peer", listen=(listen or self.hub(),))

    def router(self, listen: str | None = None) -> ZenohSettings:
        """The hub's router (secure only): it listens on the hub (``listen`` over TLS, when given) and enforces
        the folder's policy."""
        ep = f"tls/{listen.partition('/')[2]}" if listen else self.hub()
        return ZenohSettings(mode="router", listen=(ep,), secure=self.secure)
