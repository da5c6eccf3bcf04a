"""Latest-only inboxes: how many messages a consumer of a given speed handles and drops (median of N runs).

    .venv/bin/python bench/inbox_drops.py [--runs 5] [--messages 20] [--period-ms 20]

One in-process :class:`common.service.Service` subscribes a handler that sleeps ``handler ms``; a client
publishes ``--messages`` commands every ``--period-ms``. A handler slower than the publisher drops the
older messages instead of queueing them, and the newest one is always handled. tests/test_service.py
checks that with a handler blocked until every message is in (dropping certain); this shows the
rates with real timing, e.g. the 200 ms handler against a 20 ms publisher that the test used to time.
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import numpy as np

from common import keys
from common.messages import JointCommand
from common.service import Service, ServiceOptions
from common.zenoh_session import ZenohSettings, free_port, loopback, open_session
from keyservo.rig.pipeline import query_stats


def one_run(handler_ms: float, messages: int, period_ms: float) -> tuple[int, int, int, bool]:
    """(received, handled, dropped, newest handled) of one burst."""
    port = free_port()
    got: list[int] = []
    svc = Service("bench", ServiceOptions(zenoh=ZenohSettings(listen=(loopback(port),))))
    with svc:
        def handler(cmd: JointCommand) -> None:
            got.append(cmd.seq)
            time.sleep(handler_ms / 1e3)

        svc.subscribe(keys.SERVO_COMMAND, JointCommand, handler)
        runner = threading.Thread(target=svc.run, daemon=True)
        runner.start()
        with open_session(ZenohSettings(connect=(loopback(port),))) as client:
            pub = client.declare_publisher(keys.key(keys.DEFAULT_RIG, keys.SERVO_COMMAND))
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            for i in range(messages):
                pub.put(JointCommand(seq=i, names=["a"], qdot=np.zeros(1)).encode())
                time.sleep(period_ms / 1e3)
            deadline = time.monotonic() + 10 + handler_ms / 1e3 * messages
            stats: dict[str, int] = {}
            while time.monotonic() < deadline:
                stats = query_stats(client, keys.DEFAULT_RIG, "bench") or {}
                if stats.get("received") == messages and got and len(got) + stats["dropped"] == messages:
                    break
                time.sleep(0.05)
        svc.stop()
        runner.join(5)
    return stats.get("received", 0), len(got), stats.get("dropped", 0), bool(got) and got[-1] == messages - 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--messages", type=int, default=20)
    ap.add_argument("--period-ms", type=float, default=20.0)
    args = ap.parse_args()
    print(f"{args.messages} messages every {args.period_ms:g} ms, median of {args.runs} runs")
    print(f"{'handler ms':>11}{'received':>10}{'handled':>9}{'dropped':>9}{'newest handled':>16}")
    for handler_ms in (0.0, 5.0, 20.0, 50.0, 200.0):
        runs = [one_run(handler_ms, args.messages, args.period_ms) for _ in range(args.runs)]
        med = [statistics.median(r[i] for r in runs) for i in range(3)]
        newest = sum(r[3] for r in runs)
        print(f"{handler_ms:>11.0f}{med[0]:>10g}{med[1]:>9g}{med[2]:>9g}{f'{newest}/{args.runs}':>16}")


if __name__ == "__main__":
    main()
