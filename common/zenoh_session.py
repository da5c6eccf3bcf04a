"""Zenoh session factory and the shared ``--mode/--connect/--listen/--zenoh-config`` options.

As in zenoh-python's examples, one place defines the network options of every program, and
:func:`open_session` turns them into a session that is used as a context manager.
Multicast scouting is off unless ``--scout`` is given: explicit endpoints make a network
deterministic (tests, ``keyservo up``); gossip still lets peers that share one endpoint find
each other.
"""

from __future__ import annotations

import argparse
import json
import socket
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohSettings:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    scout: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"--mode {self.mode!r}: choose one of {', '.join(MODES)}")
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise ValueError(f"endpoint {ep!r} must look like tcp/127.0.0.1:7447")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"--zenoh-config {self.config_file}: no such file")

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
        return out


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", default="peer", choices=MODES, help="zenoh session mode (default peer)")
    g.add_argument("--connect", "-e", action="append", default=[], metavar="EP",
                   help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--listen", "-l", action="append", default=[], metavar="EP",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config file")
    g.add_argument("--scout", action="store_true", help="enable multicast scouting (off by default)")


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    return ZenohSettings(mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen),
                         config_file=args.zenoh_config, scout=args.scout)


def make_config(s: ZenohSettings) -> zenoh.Config:
    conf = zenoh.Config.from_file(s.config_file) if s.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(s.mode))
    if s.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(s.connect)))
    if s.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(s.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(s.scout))
    return conf


def open_session(s: ZenohSettings) -> zenoh.Session:
    """Open a session; use it as ``with open_session(s) as session:``."""
    return zenoh.open(make_config(s))


def free_port() -> int:
    """A TCP port on loopback that is free right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def loopback(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@dataclass
class LocalNetwork:
    """Endpoints for a peer mesh on loopback: one hub that tools join, one listener per service."""

    hub_port: int
    ports: dict[str, int] = field(default_factory=dict)

    def hub(self) -> str:
        return loopback(self.hub_port)

    def for_service(self, name: str) -> ZenohSettings:
        port = self.ports.setdefault(name, free_port())
        return ZenohSettings(mode="peer", connect=(self.hub(),), listen=(loopback(port),))
