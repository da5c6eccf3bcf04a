"""franky-sim, the libfranka-protocol simulator, as its own process on a loopback address of its own: the arm
the franky driver's tests and benchmarks drive (``keyservo run driver franky --host HOST --no-realtime``).

``FrankySim(host, log_dir)`` runs ``franky-sim -s mujoco --hostname HOST`` (its ``auto`` choice tries Genesis
first and fails without it); ``command`` runs another server in its place (the tests' reflex-injecting one).
franky-sim keeps its 1 kHz loop in Python; under SCHED_FIFO (when this process may ask for it) it keeps up with
real time on a busy 2-core machine, where it falls well behind otherwise, and an arm that runs slow in wall
time fails velocity checks that are not the driver's fault. :func:`free_host` finds a 127.x.y.z address whose
FCI port (1337) is free, so runs do not meet.
"""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

FCI_PORT = 1337
READY_LINE = "Press Ctrl+C to stop the server"


def franky_available() -> str:
    """"" when franky and franky-sim are installed, else why they cannot run (what to install)."""
    try:
        import franky  # noqa: F401
        import franky_sim  # noqa: F401
    except ImportError as exc:
        return f"the franka extra is not installed ({exc.name}): pip install -e '.[franka-sim]'"
    return ""


def free_host() -> str:
    rng = random.Random()
    for _ in range(50):
        host = f"127.{rng.randint(1, 254)}.{rng.randint(0, 255)}.{rng.randint(1, 254)}"
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, FCI_PORT))
            except OSError:
                continue
            return host
    raise RuntimeError("no free loopback address for franky-sim")


def _realtime() -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (PermissionError, OSError, AttributeError):
        pass


class FrankySim:
    """One franky-sim server process; :meth:`start` again after :meth:`kill` is a restarted arm."""

    def __init__(self, host: str, log_dir: Path, *, command: list[str] | None = None) -> None:
        self.host, self.log_dir = host, Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.command = command or [str(Path(sys.executable).with_name("franky-sim")), "-s", "mujoco",
                                   "--hostname", host]
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self, timeout_s: float = 60.0) -> FrankySim:
        from keyservo.rig.pipeline import child_env

        self.starts += 1
        log = self.log_dir / f"franky-sim-{self.starts}.log"
        self.proc = subprocess.Popen(self.command, stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                                     env=child_env(), preexec_fn=_realtime)
        deadline = time.monotonic() + timeout_s
        while READY_LINE not in log.read_text(errors="replace"):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"franky-sim did not start: {log.read_text(errors='replace')[-2000:]}")
            time.sleep(0.1)
        return self

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def signal(self, sig: int = signal.SIGUSR1) -> None:
        """Send the server a signal (the tests' reflex-injecting server raises a reflex on SIGUSR1)."""
        if self.proc is not None:
            self.proc.send_signal(sig)

    def __enter__(self) -> FrankySim:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.kill()


def restart_while_servoing(sim: FrankySim, endpoint: str, rig: str, *, after_s: float = 0.5, down_s: float = 1.0,
                           timeout_s: float = 180.0) -> dict[str, float]:
    """Kill ``sim`` ``after_s`` after the rig's servo first reports phase ``servo`` and start it again ``down_s``
    later (a crashed and restarted arm, mid-motion); the rig's other services run on. Joins the rig at
    ``endpoint``; returns the servo's error (px) at the kill and the kill's wall time. Blocks until restarted."""
    import threading

    from common import keys
    from common.messages import MessageError, ServoStatus
    from common.zenoh_session import ZenohSettings, open_session

    servoing, last = threading.Event(), [float("nan")]

    def on_status(sample) -> None:
        try:
            st = ServoStatus.decode(sample.payload.to_bytes())
        except MessageError:
            return
        last[0] = st.error_px
        if st.phase == "servo":
            servoing.set()

    with open_session(ZenohSettings(connect=(endpoint,))) as session:
        sub = session.declare_subscriber(keys.key(rig, keys.SERVO_STATUS), on_status)
        if not servoing.wait(timeout_s):
            raise RuntimeError(f"the servo did not start servoing within {timeout_s:g} s")
        time.sleep(after_s)
        killed = {"error_px": last[0], "killed_at": time.time()}
        sim.kill()
        time.sleep(down_s)
        sim.start()
        sub.undeclare()
    return killed
