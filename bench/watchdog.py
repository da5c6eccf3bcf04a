"""robot_sim's watchdog: how long after the last servo command the arm is still (median of N runs).

    .venv/bin/python bench/watchdog.py [--runs 10] [--profile planar3] [--watchdog-s 0.25]

One robot_sim process; each run streams joint velocity commands at 10 Hz (the servo's rate) for
``--move-s`` seconds, then goes silent, as a killed servo does. The stop latency is the time from the
last command sent to the first robot/state with max|q̇| < 1e-3 rad/s (receive times, this process's
clock; the arm must then stay still). tests/test_watchdog.py checks the behaviour with a generous
bound; this is the tight figure (about watchdog_s plus one state period).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from common import keys  # noqa: E402
from common.messages import JointCommand, JointState  # noqa: E402
from common.profiles import get_profile  # noqa: E402
from common.zenoh_session import LocalNetwork, ZenohSettings, free_port, open_session  # noqa: E402
from keyservo.rig.pipeline import Pipeline  # noqa: E402

STILL = 1e-3


def one_run(session, pub, states: list, lock: threading.Lock, names: list[str], sign: float,
            move_s: float, settle_s: float) -> tuple[float, float]:
    """(stop latency s, speed at the last command rad/s) of one move-then-silence run."""
    qdot = sign * 0.2 * np.ones(len(names))
    n = max(1, round(move_s * 10))
    for i in range(n):
        pub.put(JointCommand(seq=i, names=names, qdot=qdot).encode())
        t_last = time.time_ns()
        time.sleep(0.1)
    time.sleep(settle_s)
    with lock:
        after = [(t, float(np.abs(s.qdot).max())) for t, s in states if t > t_last]
        states.clear()
    still = [t for t, v in after if v < STILL]
    if not still or not after or after[0][1] < STILL:
        raise RuntimeError(f"no stop observed (speeds {after[:3]} ... {after[-3:]})")
    if any(v >= STILL for t, v in after if t >= still[0]):
        raise RuntimeError("the arm moved again without commands")
    return (still[0] - t_last) / 1e9, after[0][1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--profile", default="planar3")
    ap.add_argument("--watchdog-s", type=float, default=0.25)
    ap.add_argument("--move-s", type=float, default=1.0)
    args = ap.parse_args()
    prof = get_profile(args.profile)
    names = list(prof.active)
    network = LocalNetwork(hub_port=free_port())
    rig = keys.DEFAULT_RIG
    states: list[tuple[int, JointState]] = []
    lock = threading.Lock()

    def on_state(sample) -> None:
        s = JointState.decode(sample.payload.to_bytes())
        with lock:
            states.append((time.time_ns(), s))

    with tempfile.TemporaryDirectory() as logs, \
            open_session(ZenohSettings(listen=(network.hub(),))) as session, \
            Pipeline(network, log_dir=Path(logs)) as pipe:
        pipe.start("robot_sim", ["--profile", args.profile, "--watchdog-s", str(args.watchdog_s)])
        pipe.wait_ready(session)
        sub = session.declare_subscriber(keys.key(rig, keys.ROBOT_STATE), on_state)
        pub = session.declare_publisher(keys.key(rig, keys.SERVO_COMMAND))
        deadline = time.monotonic() + 20
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        latencies = []
        print(f"robot_sim watchdog, profile {args.profile}, watchdog_s {args.watchdog_s:g}, "
              f"{args.runs} runs of {args.move_s:g} s at 10 Hz then silence")
        print(f"{'run':>4}{'speed rad/s':>13}{'stop ms':>10}")
        for k in range(args.runs):
            lat, speed = one_run(session, pub, states, lock, names, 1.0 if k % 2 == 0 else -1.0,
                                 args.move_s, args.watchdog_s + 1.0)
            latencies.append(lat)
            print(f"{k + 1:>4}{speed:>13.3f}{1e3 * lat:>10.1f}")
        sub.undeclare()
        ms = np.array(latencies) * 1e3
        print(f"{'median':>17}{statistics.median(ms):>10.1f}")
        print(f"{'min':>17}{ms.min():>10.1f}")
        print(f"{'max':>17}{ms.max():>10.1f}")
        print(f"{'watchdog_s':>17}{1e3 * args.watchdog_s:>10.1f}")


if __name__ == "__main__":
    main()
