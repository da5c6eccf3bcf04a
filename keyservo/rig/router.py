"""``keyservo router``: a Zenoh router process (there is no zenohd on PyPI or apt).

Services and tools on other machines join it with ``--connect tcp/HOST:7447``. It takes the shared
Zenoh options (``--listen``, ``--connect``, ``--zenoh-config``, ``--scout``); its mode is always
``router``. With ``--secure DIR`` it listens on ``tls/`` only (default ``tls/0.0.0.0:7447``), asks every
client for a certificate signed by ``DIR/ca.crt`` (mutual TLS), presents ``DIR/router.crt``, and
enforces the access-control policy of ``DIR/router.json5``.

:class:`HubRouter` starts such a router as a child process on a :class:`LocalNetwork`'s hub for
``keyservo up --secure`` and ``keyservo bench --secure``.
"""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path

from common.settings import ArgumentParser
from common.tls import LinkError, SecureFolder
from common.zenoh_session import LocalNetwork, ZenohSettings, add_zenoh_args, open_session, settings_from_args
from keyservo.rig.pipeline import child_env

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"
DEFAULT_SECURE_LISTEN = "tls/0.0.0.0:7447"
READY = "zenoh router listening on"


class RouterError(ValueError):
    """The hub's router did not come up (its endpoint is taken, or its folder is bad); the message holds its
    last line."""


def _drain(stream, lines: queue.Queue[str]) -> None:
    for line in stream:
        lines.put(line)
    lines.put("")


def serve(zs: ZenohSettings, stop: threading.Event) -> None:
    """Hold a router session open on ``zs`` until ``stop`` is set."""
    with open_session(zs):
        policy = f" (mutual TLS; the policy of {Path(zs.secure) / 'router.json5'})" if zs.secure else ""
        print(f"{READY} {', '.join(zs.listen)}{policy}", flush=True)
        while not stop.wait(0.5):
            pass


def settings_from_argv(parser: ArgumentParser, argv: list[str] | None) -> ZenohSettings:
    add_zenoh_args(parser, secure=True)
    parser.set_defaults(mode="router")
    args = parser.parse_args(argv)
    if args.mode != "router":
        parser.exit(2, f"{parser.prog}: error: --mode {args.mode}: a router runs in router mode; drop --mode\n")
    if args.secure and not args.listen:
        args.listen = [DEFAULT_SECURE_LISTEN]
    try:
        zs = settings_from_args(args)
        if zs.secure:
            SecureFolder(Path(zs.secure)).access_control()  # a missing or disabled policy: one line now
    except (ValueError, LinkError) as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    return zs if zs.listen else replace(zs, listen=(DEFAULT_LISTEN,))


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="keyservo router", description=__doc__.splitlines()[0])
    zs = settings_from_argv(parser, argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        serve(zs, stop)
    except LinkError as exc:
        print(f"keyservo router: error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # zenoh's ZError: the listen endpoint is taken or unusable
        print(f"keyservo router: error: cannot listen on {', '.join(zs.listen)}: {str(exc).split(' at /')[0]}",
              file=sys.stderr)
        return 1
    return 0


class HubRouter:
    """A ``keyservo router --secure`` child on ``network``'s hub, started at construction and stopped by
    :meth:`close` (or at the end of a ``with`` block); nothing at all when the network is plain.

    ``listen``: the launcher's ``--listen`` endpoint, served over TLS (``tcp/0.0.0.0:7447`` becomes
    ``tls/0.0.0.0:7447``, for tools on other hosts); the hub's services reach it on loopback either way.
    """

    def __init__(self, network: LocalNetwork, log_dir: Path | None = None, listen: str | None = None,
                 timeout_s: float = 30.0) -> None:
        self.proc: subprocess.Popen | None = None
        self._log = None
        if not network.secure:
            return
        cmd = [sys.executable, "-m", "keyservo.rig.router", *network.router(listen).to_args()]
        self._log = open(log_dir / "router.log", "w") if log_dir else None  # noqa: SIM115 (closed in close())
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._log or subprocess.DEVNULL,
                                     text=True, env=child_env())
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=_drain, args=(self.proc.stdout, lines), daemon=True).start()
        try:
            line = lines.get(timeout=timeout_s)  # the ready line, or "" when it exited
        except queue.Empty:
            line = f"no ready line after {timeout_s:g} s"
        if READY not in line:
            self.close()
            log = (log_dir / "router.log").read_text(errors="replace").strip().splitlines() if log_dir else []
            why = (log or [line])[-1].strip()
            hint = ("; is another `keyservo up` running? Pick a free endpoint with --listen tcp/127.0.0.1:PORT"
                    if "in use" in why else "")
            raise RouterError(f"the secure router on {network.hub()} did not start: {why}{hint}")

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._log is not None:
            self._log.close()
        self.proc, self._log = None, None

    def __enter__(self) -> HubRouter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


if __name__ == "__main__":
    sys.exit(main())
