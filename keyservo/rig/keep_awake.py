"""``keyservo keep-awake``: keep a host's idle CPUs from halting, one lowest-priority spinner per CPU.

Why. Between two frames every stage sleeps. On a VM an idle vCPU halts, the hypervisor lends its core
out, and the next frame waits for the vCPU to resume on a cold core: each stage's work takes longer after an
idle gap than back to back, and each hop's wake-up is slower (``keyservo bench --keep-awake`` and
bench/stage_breakdown.py measure it; docs/performance.md).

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

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

# A spinner: standard library only (``python -I``: no site, no environment), so it starts in tens of ms from any
# folder. argv: the parent's pid, the CPU.
SPINNER = """
import ctypes, os, signal, sys
ctypes.CDLL(None).prctl(1, signal.SIGKILL)                    # PR_SET_PDEATHSIG: killed with its parent
if os.getppid() != int(sys.argv[1]):                          # the parent died before that was armed
    sys.exit(0)
os.sched_setaffinity(0, {int(sys.argv[2])})
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))    # last: KeepAwake reads it as armed
while True:
    pass
"""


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


class KeepAwake:
    """Context manager: one :data:`SPINNER` process per CPU of ``settings`` while the block runs."""

    def __init__(self, settings: KeepAwakeSettings | None = None) -> None:
        self.cpus = (settings or KeepAwakeSettings()).cpu_set()
        self.spinners: list[subprocess.Popen] = []

    def __enter__(self) -> KeepAwake:
        for cpu in self.cpus:
            self.spinners.append(subprocess.Popen(
                [sys.executable, "-I", "-c", SPINNER, str(os.getpid()), str(cpu)],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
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
                except ProcessLookupError:   # it just exited: poll() says so on the next round
                    pass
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
        with keeper:
            print(f"keyservo keep-awake: CPUs {','.join(map(str, keeper.cpus))} kept awake (SCHED_IDLE spinners); "
                  "Ctrl-C stops", flush=True)
            while True:
                time.sleep(3600)
    except RuntimeError as exc:                  # a spinner that did not start
        print(f"keyservo keep-awake: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
