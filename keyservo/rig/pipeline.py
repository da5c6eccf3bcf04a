"""Start the pipeline's services as separate OS processes on one machine.

The processes form a Zenoh peer mesh on loopback: the launcher's own session listens on the hub
endpoint (``tcp/127.0.0.1:7447`` by default), every service connects to it and listens on a
port of its own, and gossip links them directly. Any other tool joins with
``--connect <hub>``.

Children run in the caller's folder, so a relative path means the same to them as to the caller
(callers still pass absolute paths). They import the same packages as the launcher: from the
installed package, or from the folder the launcher imported them from when that is not installed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import sysconfig
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common import keys
from common.service import PARENT_PID_ENV
from common.zenoh_session import LocalNetwork

# The folder the running packages (common, sim, services, keyservo) were imported from: a checkout, or
# site-packages. Here only the children's imports use it; it is never their working directory or a data path.
REPO_ROOT = Path(__file__).resolve().parents[2]
LAST = ("recorder",)
# A service is alive once it has built its stage. The first start of detect and inpaint on a machine exports
# their networks (common.inference: ~5-10 s each, several times that on a loaded 2-core machine); later starts
# load the cached export. The deadline is for a hang, not for that.
START_TIMEOUT_S = 180.0  # stopped after the others have exited, so that it takes their last messages


class PipelineError(RuntimeError):
    """A service failed to start or died."""


def _installed(root: Path) -> bool:
    paths = {sysconfig.get_paths()[k] for k in ("purelib", "platlib")}
    return any(root == Path(p).resolve() for p in paths)


def child_env() -> dict[str, str]:
    """The launcher's environment, with the launcher's own packages importable from any folder."""
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    if not _installed(REPO_ROOT):  # site-packages on PYTHONPATH would come before the standard library
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


@dataclass
class ServiceProcess:
    name: str
    proc: subprocess.Popen
    log_path: Path


@dataclass
class Pipeline:
    """Launches ``python -m services.<name>`` children and stops them in reverse order."""

    network: LocalNetwork
    rig: str = keys.DEFAULT_RIG
    log_dir: Path | None = None
    children: list[ServiceProcess] = field(default_factory=list)

    def start(self, name: str, args: list[str], *, module: str | None = None) -> ServiceProcess:
        cmd = [sys.executable, "-m", module or f"services.{name}", "--rig", self.rig,
               *self.network.for_service(name).to_args(), *args]
        log_path = (self.log_dir or Path(os.devnull).parent) / f"{name}.log"
        log = open(log_path, "wb") if self.log_dir else subprocess.DEVNULL
        env = {**child_env(), PARENT_PID_ENV: str(os.getpid())}   # it dies with this launcher (common.service)
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)  # the caller's folder
        child = ServiceProcess(name, proc, log_path)
        self.children.append(child)
        return child

    def check_alive(self) -> None:
        for c in self.children:
            code = c.proc.poll()
            if code is not None:
                tail = c.log_path.read_text(errors="replace")[-2000:] if self.log_dir else ""
                raise PipelineError(f"service {c.name} exited with code {code} (log: {c.log_path})\n{tail}")

    def wait_ready(self, session: zenoh.Session, timeout_s: float = START_TIMEOUT_S,
                   notice: Callable[[list[str]], None] | None = None, notice_after_s: float = 15.0) -> None:
        """Block until every child has declared its ``alive/<name>`` liveliness token (a child that dies
        raises at once); ``notice(missing)`` once if that takes longer than ``notice_after_s``."""
        want = {c.name for c in self.children}
        start = time.monotonic()
        deadline, noticed = start + timeout_s, notice is None
        while time.monotonic() < deadline:
            self.check_alive()
            seen = {str(r.ok.key_expr).rsplit("/", 1)[-1]
                    for r in session.liveliness().get(keys.alive(self.rig, "*"), timeout=1.0) if r.ok}
            if want <= seen:
                return
            if not noticed and time.monotonic() - start > notice_after_s:
                notice(sorted(want - seen))
                noticed = True
            time.sleep(0.2)
        raise PipelineError(f"services not alive after {timeout_s:.0f} s: {sorted(want - seen)}")

    def stop(self, name: str | None = None, timeout_s: float = 10.0) -> None:
        """SIGINT then wait (SIGKILL after ``timeout_s``); all children in reverse order by default,
        those named in :data:`LAST` (the recorder) once the others have exited."""
        targets = [c for c in reversed(self.children) if name is None or c.name == name]
        for group in ([c for c in targets if c.name not in LAST], [c for c in targets if c.name in LAST]):
            for c in group:
                if c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGINT)
            for c in group:
                try:
                    c.proc.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    c.proc.kill()
                    c.proc.wait()
                self.children.remove(c)

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def query_stats(session: zenoh.Session, rig: str, service: str, timeout_s: float = 2.0) -> dict[str, int] | None:
    """A running service's message counters (received, dropped, bad, published), or None."""
    import json

    for reply in session.get(keys.stats(rig, service), timeout=timeout_s):
        if reply.ok:
            return json.loads(reply.ok.payload.to_string())
    return None
