"""Closed-loop table: ``keyservo up`` over profiles × seeds, one row per run (medians at the end).

    .venv/bin/python bench/control_matrix.py --profiles planar3 panda-3j5kp --seeds 1 2 3 --detector aruco
    .venv/bin/python bench/control_matrix.py --profiles panda-3j5kp --detector learned \
        --up-args "--inpaint on --occluder small"       # occluded control (extra `keyservo up` flags)

``--results FILE`` also writes one row per profile (keyed by the profile, detector and extra flags) into a figure
file (keyservo.evaluate.results), e.g. ``bench/results/control.json``, which the docs render.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
from pathlib import Path

from common.profiles import get_profile
from common.zenoh_session import free_port, loopback

COLUMNS = ("converged", "final_error_px", "final_truth_error_px", "final_joint_error_rad",
           "rise_s", "settling_s", "overshoot_pct", "ee_rise_s", "ee_settling_s", "ee_overshoot_pct", "frames")


def run_one(profile: str, seed: int, detector: str, out_root: Path, duration: float, extra: list[str]) -> dict:
    name = get_profile(profile).name           # a built-in name or a rig file's path
    out = out_root / f"{name}-s{seed}"
    # a free port of its own, not up's default 7447, so that the matrix runs beside another rig on this host
    cmd = [sys.executable, "-m", "keyservo.cli", "up", "--profile", profile, "--detector", detector, "--goal",
           "random", "--seed", str(seed), "--duration", str(duration), "--out", str(out), "--quiet",
           "--no-report", "--listen", loopback(free_port()), *extra]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"control_matrix: `keyservo up` for {profile} seed {seed} exited {done.returncode}: "
                         f"{done.stderr.strip().splitlines()[-1] if done.stderr.strip() else 'no message'}")
    s = json.loads((out / "summary.json").read_text())
    return {"profile": name, "seed": seed, **{k: s.get(k) for k in COLUMNS[:4]}, **s["control"],
            "frames": s["frames"]}


def fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def mean_std(rows: list[dict], col: str) -> str:
    """``mean ± std`` (sample std) of a column over the runs that have it, as the paper's control tables."""
    v = [r[col] for r in rows if isinstance(r.get(col), (int, float)) and not isinstance(r.get(col), bool)]
    if not v:
        return "None"
    return f"{statistics.mean(v):.2f} ± {statistics.stdev(v) if len(v) > 1 else 0.0:.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", nargs="+", default=["planar3", "panda-2j3kp", "panda-3j5kp", "panda-4j6kp"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5])
    ap.add_argument("--detector", default="aruco")
    ap.add_argument("--duration", type=float, default=90.0)
    ap.add_argument("--out", type=Path, default=Path("runs/control_matrix"))
    ap.add_argument("--up-args", default="", help="extra `keyservo up` flags, e.g. \"--inpaint on --occluder small\"")
    ap.add_argument("--results", default="", metavar="FILE", help="also write the medians as a figure file's rows")
    args = ap.parse_args()
    rows = []
    print("| profile | seed | " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * (len(COLUMNS) + 2))
    for p in args.profiles:
        for seed in args.seeds:
            r = run_one(p, seed, args.detector, args.out, args.duration, shlex.split(args.up_args))
            rows.append(r)
            print(f"| {p} | {seed} | " + " | ".join(fmt(r.get(c)) for c in COLUMNS) + " |", flush=True)
    for p in (get_profile(p).name for p in args.profiles):
        sub = [r for r in rows if r["profile"] == p]
        med = {c: statistics.median([r[c] for r in sub if isinstance(r.get(c), (int, float))
                                     and not isinstance(r.get(c), bool)] or [float("nan")]) for c in COLUMNS[1:]}
        conv = sum(bool(r["converged"]) for r in sub)
        print(f"| {p} | median | {conv}/{len(sub)} | " + " | ".join(fmt(med[c]) for c in COLUMNS[1:]) + " |")
        print(f"| {p} | mean ± std | {conv}/{len(sub)} | " + " | ".join(mean_std(sub, c) for c in COLUMNS[1:]) + " |")
    if args.results:
        record_figure(args, rows)
    return 0


def span(rows: list[dict], col: str) -> str | None:
    """``lo–hi`` of a column over the runs that have it."""
    v = [r[col] for r in rows if isinstance(r.get(col), (int, float)) and not isinstance(r.get(col), bool)]
    return f"{min(v):.2f}–{max(v):.2f}" if v else None


def record_figure(args: argparse.Namespace, rows: list[dict]) -> None:
    from keyservo.evaluate.results import record

    out = []
    for p in (get_profile(p).name for p in args.profiles):   # rows name a rig file's rig by its name
        sub = [r for r in rows if r["profile"] == p]
        key = " ".join([p, args.detector, args.up_args]).strip()
        out.append((key, {"run": f"{p}, {args.detector}{', ' + args.up_args if args.up_args else ''}",
                          "seeds": " ".join(str(r["seed"]) for r in sub),
                          "converged": f"{sum(bool(r['converged']) for r in sub)}/{len(sub)}",
                          "settling_s": mean_std(sub, "settling_s"), "overshoot_pct": mean_std(sub, "overshoot_pct"),
                          "final_truth_error_px": span(sub, "final_truth_error_px")}))
    record(args.results, name=Path(args.results).stem, title="Closed loop: `keyservo up` to a random goal per seed",
           columns=[("run", "rig, detector, flags"), ("seeds", "seeds"), ("converged", "converged"),
                    ("settling_s", "settling s (mean ± sd)"), ("overshoot_pct", "overshoot % (mean ± sd)"),
                    ("final_truth_error_px", "final error vs true goal, px (range)")], rows=out,
           note="Settling and overshoot as the metric definitions give them; the final error is the true keypoints "
                "at the end against the true keypoints of the goal pose.")


if __name__ == "__main__":
    sys.exit(main())
