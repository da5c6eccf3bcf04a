"""Compute time of one servo step (``AdaptiveIBVS.step``) per loop rate: the median step and the step that
ends the excitation (the loop-delay fit and the initial Ĵ), which runs while a frame waits.

    .venv/bin/python bench/servo_step.py [--rates 10 20 30] [--goals 5]

The plant is linear, p = p0 + J q (10 features, 3 joints, a random J of a few hundred px/rad), frames
captured every Δt with the servo stepping 40 ms after each capture (stamp timing), and a new goal every
150 steps, so each goal runs its own excitation and fit. Times are ``time.perf_counter`` around ``step``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from services.servo.ibvs import AdaptiveIBVS, ServoSettings


def time_steps(hz: float, goals: int) -> tuple[float, float]:
    """(median step ms, median excitation-ending step ms) at ``hz``."""
    rng = np.random.default_rng(0)
    j = rng.normal(size=(10, 3)) * 300.0
    ctrl = AdaptiveIBVS(3, 10, ServoSettings(dt=1.0 / hz))
    q, t, steps, fits = np.zeros(3), 1.7e9, [], []
    for _ in range(goals):
        ctrl.reset()
        ctrl.set_goal(j @ rng.uniform(-0.2, 0.2, 3) + 50.0)
        for _ in range(150):
            exciting = ctrl.phase == "excite"
            t0 = time.perf_counter()
            out = ctrl.step(j @ q + 50.0, t_capture=t, t_now=t + 0.04)
            elapsed = (time.perf_counter() - t0) * 1e3
            (fits if exciting and out.phase != "excite" else steps).append(elapsed)
            q, t = q + out.qdot / hz, t + 1.0 / hz
    return statistics.median(steps), statistics.median(fits)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", nargs="+", type=float, default=[10.0, 20.0, 30.0])
    ap.add_argument("--goals", type=int, default=5)
    args = ap.parse_args()
    print("| rate Hz | frame ms | step ms (median) | excitation-ending step ms (median) |")
    print("|---:|---:|---:|---:|")
    for hz in args.rates:
        step, fit = time_steps(hz, args.goals)
        print(f"| {hz:g} | {1e3 / hz:.1f} | {step:.2f} | {fit:.2f} |")


if __name__ == "__main__":
    main()
