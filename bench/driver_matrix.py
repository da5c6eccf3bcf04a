"""Closed loops through the driver layer: ``keyservo up`` per driver × profile × seed, one row per run.

    .venv/bin/python bench/driver_matrix.py --drivers robot_sim franky --profiles panda-3j5kp --seeds 1 2 3 4 5
    .venv/bin/python bench/driver_matrix.py --drivers franky franky-restart robot_sim --profiles panda-4j6kp \
        --seeds 1 2 3
    .venv/bin/python bench/driver_matrix.py --drivers position --profiles panda-3j5kp --seeds 1 2 3

Drivers: ``robot_sim`` (the simulated velocity servo), ``position`` (robot_sim behind position servos, through
the driver layer's position interface), ``franky`` (``--driver franky`` on a franky-sim server started for the
run, under SCHED_FIFO where allowed), ``franky-restart`` (the same, with the server killed half a second into
the servo phase and started again a second later). Every run is the learned detector (``--detector``) to a
random goal of its seed. Columns: converged, settling time and overshoot (the metric definitions), the final
true error, and for franky the largest joint acceleration and jerk in robot/state as a share of Franka's
published limits (``services/driver/franka_limits.py``). ``--results FILE`` writes one row per driver and
profile into a figure file (keyservo.evaluate.results).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

DRIVERS = ("robot_sim", "position", "franky", "franky-restart")


def run_one(driver: str, profile: str, seed: int, detector: str, out_root: Path, duration: float) -> dict:
    from common import keys
    from common.zenoh_session import free_port
    from keyservo.evaluate.arm_dynamics import arm_dynamics
    from keyservo.rig.franky_sim import FrankySim, free_host, restart_while_servoing
    from services.driver.franka_limits import FRANKA

    out, port = out_root / f"{driver}-{profile}-s{seed}", free_port()
    cmd = [sys.executable, "-m", "keyservo.cli", "up", "--profile", profile, "--detector", detector, "--goal",
           "random", "--seed", str(seed), "--duration", str(duration), "--out", str(out), "--quiet", "--no-report",
           "--listen", f"tcp/127.0.0.1:{port}"]
    row: dict = {"driver": driver, "profile": profile, "seed": seed}
    if driver == "position":
        cmd += ["--driver-args", "--interface position"]
    if not driver.startswith("franky"):
        subprocess.run(cmd, check=True, capture_output=True)
    else:
        with FrankySim(free_host(), Path(tempfile.mkdtemp(prefix="franky-sim-"))) as sim:
            cmd += ["--driver", "franky", "--driver-args", f"--host {sim.host} --no-realtime"]
            up = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            fault: dict = {}
            if driver == "franky-restart":
                threading.Thread(target=lambda: fault.update(restart_while_servoing(
                    sim, f"tcp/127.0.0.1:{port}", keys.DEFAULT_RIG)), daemon=True).start()
            _, err = up.communicate()
            if up.returncode:
                raise RuntimeError(f"keyservo up failed: {err[-2000:]}")
        dyn = arm_dynamics(out / "session.mcap")
        row["acc_share"], row["jerk_share"] = dyn.worst(FRANKA.acceleration, FRANKA.jerk)
        row["max_acc"], row["max_jerk"] = float(dyn.max_acc.max()), float(dyn.max_jerk.max())
        row["kill_error_px"] = fault.get("error_px")
    s = json.loads((out / "summary.json").read_text())
    row.update(converged=s["converged"], settling_s=s["control"]["settling_s"],
               overshoot_pct=s["control"]["overshoot_pct"], final_truth_error_px=s.get("final_truth_error_px"),
               frames=s["frames"])
    return row


def _num(rows: list[dict], col: str) -> list[float]:
    return [r[col] for r in rows if isinstance(r.get(col), (int, float)) and not isinstance(r.get(col), bool)]


def mean_std(rows: list[dict], col: str) -> str | None:
    v = _num(rows, col)
    if not v:
        return None
    return f"{statistics.mean(v):.2f} ± {statistics.stdev(v) if len(v) > 1 else 0.0:.2f}"


def span(rows: list[dict], col: str, fmt: str = "{:.2f}") -> str | None:
    v = _num(rows, col)
    return f"{fmt.format(min(v))}–{fmt.format(max(v))}" if v else None


def fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    return f"{v:.3f}" if isinstance(v, float) else str(v)


COLUMNS = ("driver", "profile", "seed", "converged", "settling_s", "overshoot_pct", "final_truth_error_px",
           "max_acc", "acc_share", "max_jerk", "jerk_share", "kill_error_px", "frames")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drivers", nargs="+", default=["robot_sim", "franky"], choices=DRIVERS)
    ap.add_argument("--profiles", nargs="+", default=["panda-3j5kp"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5])
    ap.add_argument("--detector", default="learned")
    ap.add_argument("--duration", type=float, default=90.0)
    ap.add_argument("--out", type=Path, default=Path("runs/driver_matrix"))
    ap.add_argument("--results", default="", metavar="FILE", help="also write one row per driver and profile")
    args = ap.parse_args()
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    rows = []
    for profile in args.profiles:
        for driver in args.drivers:
            for seed in args.seeds:
                r = run_one(driver, profile, seed, args.detector, args.out, args.duration)
                rows.append(r)
                print("| " + " | ".join(fmt(r.get(c)) for c in COLUMNS) + " |", flush=True)
    for profile in args.profiles:
        for driver in args.drivers:
            sub = [r for r in rows if r["driver"] == driver and r["profile"] == profile]
            print(f"{driver} {profile}: converged {sum(bool(r['converged']) for r in sub)}/{len(sub)}, settling "
                  f"{mean_std(sub, 'settling_s')} s, overshoot {mean_std(sub, 'overshoot_pct')} % (max "
                  f"{max(_num(sub, 'overshoot_pct') or [float('nan')]):.2f}), final {span(sub, 'final_truth_error_px')}"
                  f" px, acc share {span(sub, 'acc_share')}, jerk share {span(sub, 'jerk_share')}")
    if args.results:
        record_figure(args, rows)
    return 0


def record_figure(args: argparse.Namespace, rows: list[dict]) -> None:
    from keyservo.evaluate.results import record

    out = []
    for profile in args.profiles:
        for driver in args.drivers:
            sub = [r for r in rows if r["driver"] == driver and r["profile"] == profile]
            out.append((f"{driver} {profile} {args.detector}", {
                "run": f"{driver}, {profile}", "seeds": " ".join(str(r["seed"]) for r in sub),
                "converged": f"{sum(bool(r['converged']) for r in sub)}/{len(sub)}",
                "settling_s": mean_std(sub, "settling_s"), "overshoot_pct": span(sub, "overshoot_pct"),
                "final_truth_error_px": span(sub, "final_truth_error_px"),
                "acc_share": span(sub, "acc_share", "{:.0%}"), "jerk_share": span(sub, "jerk_share", "{:.0%}")}))
    name = Path(args.results).stem
    record(args.results, name=name, title="Closed loop through the driver layer: `keyservo up` per driver",
           columns=[("run", "driver, rig"), ("seeds", "seeds"), ("converged", "converged"),
                    ("settling_s", "settling s (mean ± sd)"), ("overshoot_pct", "overshoot % (range)"),
                    ("final_truth_error_px", "final error vs true goal, px (range)"),
                    ("acc_share", "largest joint acceleration, share of Franka's limit"),
                    ("jerk_share", "largest joint jerk, share of Franka's limit")], rows=out,
           note="Learned detector, a random goal per seed. franky: the franky driver on a franky-sim server over the "
                "libfranka protocol; franky-restart: that server killed half a second into the servo phase and "
                "started again a second later; position: robot_sim behind position servos (20 ms latency, 50 ms "
                "lag) through the position interface. Accelerations and jerks are finite differences of the "
                "measured joint velocities in robot/state at 100 Hz over the arm's own clock, against the smaller "
                "of the Panda's and the FR3's published limits.")


if __name__ == "__main__":
    sys.exit(main())
