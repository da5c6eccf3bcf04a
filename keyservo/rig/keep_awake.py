"""``keyservo keep-awake``: keep a host's idle CPUs from halting, one lowest-priority spinner per CPU.

Why. Between two frames every stage sleeps. On a VM an idle vCPU halts, the hypervisor lends its core
out, and the next frame waits for the vCPU to resume on a cold core: each stage's work takes longer after an
idle gap than back to back, and each hop's wake-up is slower. On the 2-core VM this was written on, the
10 Hz chain's end to end fell from 30.2 to 23.4 ms (detect 16.5 → 12.8 ms, camera 9.0 → 6.9 ms) with two
spinners running; the numbers in the README's Speed section are measured both ways.

How. Each spinner is a process pinned to one CPU under ``SCHED_IDLE``: it runs only when nothing else on
that CPU wants to, and the kernel preempts it at once when a normal task wakes there (wake-up preemption
always favours a normal task over an idle-policy one), so the services keep their whole share while the CPU
never halts. The CPUs read 100 % busy: this trades power for latency, as booting with ``idle=poll``, the
guest haltpoll cpuidle driver or a zero ``/dev/cpu_dma_latency`` do at the kernel's level (prefer those where
you own the host's kernel). Spinners die with the process that started them (``PR_SET_PDEATHSIG``).

    keyservo keep-awake [--cpus 0,1]      # until Ctrl-C or SIGTERM
    keyservo up … --keep-awake            # and keyservo bench … --keep-awake: for the run's length
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class KeepAwakeSettings:
    cpus: str = ""      # CPUs to keep awake, e.g. "0,1"; "": every CPU this process may run on

    def cpu_set(self) -> list[int]:
        allowed = sorted(os.sched_getaffinity(0))
        if not self.cpus.strip():
            return allowed
        try:
            cpus = sorted({int(c) for c in self.cpus.split(",") if c.strip()})
        except ValueError:
            raise ValueError(f"--cpus {self.cpus!r}: give CPU numbers separated by commas, e.g. 0,1") from None
        bad = [c for c in cpus if c not in allowed]
        if bad or not cpus:
            raise ValueError(f"--cpus {self.cpus!r}: this process may run on CPUs "
                             f"{','.join(map(str, allowed))}; choose among them")
        return cpus


def spin(cpu: int) -> None:
    """The spinner's body: killed with its parent, pinned to ``cpu``, ``SCHED_IDLE``; spins until killed."""
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    parent = int(os.environ.get("KEYSERVO_SPIN_PARENT", "0"))
    if parent and os.getppid() != parent:       # the parent died before the death signal was armed
        return
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))   # last: the tests read it as "armed"
    while True:
        pass


class KeepAwake:
    """Context manager: one :func:`spin` process per CPU of ``settings`` while the block runs."""

    def __init__(self, settings: KeepAwakeSettings | None = None) -> None:
        self.cpus = (settings or KeepAwakeSettings()).cpu_set()
        self.spinners: list[subprocess.Popen] = []

    def __enter__(self) -> KeepAwake:
        package_root = str(Path(__file__).resolve().parents[2])     # importable from any folder, installed or not
        path = os.pathsep.join(p for p in (package_root, os.environ.get("PYTHONPATH", "")) if p)
        env = dict(os.environ, KEYSERVO_SPIN_PARENT=str(os.getpid()), PYTHONPATH=path)
        for cpu in self.cpus:
            self.spinners.append(subprocess.Popen(
                [sys.executable, "-c", f"from keyservo.rig.keep_awake import spin; spin({cpu})"],
                env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        try:
            self._wait_armed()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _wait_armed(self, timeout_s: float = 10.0) -> None:
        """Until every spinner runs at ``SCHED_IDLE`` (its last step before spinning); one that exits instead
        is a RuntimeError with its last line of stderr."""
        deadline = time.monotonic() + timeout_s
        for cpu, p in zip(self.cpus, self.spinners):
            while True:
                if p.poll() is not None:
                    err = (p.stderr.read().decode(errors="replace").strip().splitlines() or ["no output"])[-1]
                    raise RuntimeError(f"the spinner for CPU {cpu} exited at start ({err})")
                try:
                    if os.sched_getscheduler(p.pid) == os.SCHED_IDLE:
                        break
                except ProcessLookupError:
                    continue
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the spinner for CPU {cpu} did not start within {timeout_s:g} s")
                time.sleep(0.01)

    def __exit__(self, *exc: object) -> None:
        for p in self.spinners:
            p.kill()
        for p in self.spinners:
            p.wait()
            if p.stderr:
                p.stderr.close()
        self.spinners.clear()


def main(argv: list[str] | None = None) -> int:
    from common.settings import parse_settings

    try:
        settings = parse_settings("keyservo keep-awake", __doc__.splitlines()[0], KeepAwakeSettings, argv)
        keeper = KeepAwake(settings)
    except ValueError as exc:
        print(f"keyservo keep-awake: error: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        keeper.__enter__()
    except RuntimeError as exc:
        print(f"keyservo keep-awake: error: {exc}", file=sys.stderr)
        return 1
    try:
        print(f"keyservo keep-awake: CPUs {','.join(map(str, keeper.cpus))} kept awake (SCHED_IDLE spinners); "
              "Ctrl-C stops", flush=True)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        keeper.__exit__()
    return 0


if __name__ == "__main__":
    sys.exit(main())
