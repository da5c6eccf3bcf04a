"""Tolerance to delay between the perception host and the router: a markdown table over delays x seeds.

    sudo .venv/bin/python bench/delay_tolerance.py [--delays 0 10 20 50] [--seeds 1 2 3] [--jitter-frac 0.25]
                                                   [--duration 60] [--out runs/delay_tolerance]

Each run is ``keyservo up --profile panda-3j5kp --detector learned --inpaint on --goal random --seed S``
spread over hosts (network namespaces: ``tests/netns.py``, root only), with the delay proxies
(``keyservo.rig.delay_proxy``) between the perception host (inpaint, detect, track) and the router: a
one-way delay D on each direction with a jitter of ``--jitter-frac`` x D (uniform, never reordering). It
runs as ``up`` runs: the chain first, the goal as the chain sees it, then the recorder, the servo and the
camera; it ends when the servo has reported convergence for 1 s or at ``--duration``, and the recording
is scored as ``keyservo score`` scores it (``converged``, ``control.settling_s``, ``control.overshoot_pct``,
``final_truth_error_px``). Each run starts its rig afresh, so the arm starts from home every time.

``run_one`` and ``table`` are importable (``from bench.delay_tolerance import run_one`` with the checkout on
``sys.path``): a test may call them, which the import rules otherwise forbid for bench/.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

try:
    from tests import netns
except ImportError:  # run as a script: the checkout that holds tests/ (the harness), not a data path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests import netns

from common import keys  # noqa: E402
from keyservo.evaluate.score import summarize  # noqa: E402
from keyservo.rig.up import HOLD_MARGIN_S, UpSettings, run_metadata  # noqa: E402

PROFILE = "panda-3j5kp"
CHAIN = ("robot_sim", "inpaint", "detect", "track")


def converged_for(rig: netns.Rig, after_ns: int) -> float:
    """The span of the current converged stretch of servo/status (s), as ``up`` measures it."""
    since = last = None
    for t, st in rig.statuses(after_ns):
        if st.phase == "converged":
            since, last = since or t, t
        else:
            since = last = None
    return 0.0 if since is None else (last - since) / 1e9


def run_one(delay_ms: float, seed: int, out: Path, *, jitter_ms: float | None = None, duration_s: float = 60.0,
            camera_hz: float = 10.0) -> dict:
    """One ``up``-like run with ``delay_ms`` one way between perception and router; its summary's figures."""
    jitter_ms = delay_ms / 4 if jitter_ms is None else jitter_ms
    s = UpSettings(profile=PROFILE, detector="learned", inpaint="on", seed=seed, camera_hz=camera_hz,
                   duration=duration_s)
    run_dir = out / f"delay{delay_ms:g}-seed{seed}"
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    mcap = run_dir / "session.mcap"
    t_start = time.monotonic()
    with netns.Hosts(log_dir=run_dir / "logs") as hosts:
        rig = netns.Rig(hosts, s, delay_ms=delay_ms, jitter_ms=jitter_ms, seed=seed, mcap_path=mcap)
        try:
            rig.start_network()
            rig.start_services(CHAIN)
            goal = rig.find_goal(seed)
            rig.meta = run_metadata(s, goal)
            rig.start_services(["recorder", "servo"])
            rig.start_services(["camera"])
            time.sleep(0.5)                        # let the subscriptions propagate
            frame = goal.frame()
            frame.stamp("goal")
            t0 = time.time_ns()
            next_goal = 0.0
            while (time.time_ns() - t0) / 1e9 < duration_s:
                rig.check_running()
                if time.monotonic() >= next_goal and not rig.observer.count(keys.SERVO_STATUS):
                    rig.observer.put(keys.GOAL_IMAGE, frame.encode())   # until the servo has it, as `up` does
                    next_goal = time.monotonic() + 1.0
                if converged_for(rig, t0) >= s.converged_hold_s + HOLD_MARGIN_S:
                    break
                time.sleep(0.05)
            time.sleep(0.3)                        # the recorder takes the last messages in flight
        finally:
            rig.close()                            # the recorder last
    summary = summarize(mcap)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    control = summary.get("control", {})
    return {"delay_ms": delay_ms, "jitter_ms": jitter_ms, "seed": seed, "converged": summary.get("converged"),
            "settling_s": control.get("settling_s"), "overshoot_pct": control.get("overshoot_pct"),
            "final_error_px": summary.get("final_error_px"),
            "final_truth_error_px": summary.get("final_truth_error_px"), "wall_s": round(time.monotonic() - t_start, 1)}


def _num(v) -> str:
    return "-" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v)


def _mean_sd(rows: list[dict], col: str) -> str:
    v = [r[col] for r in rows if isinstance(r.get(col), (int, float)) and not isinstance(r.get(col), bool)]
    if not v:
        return "-"
    return f"{statistics.mean(v):.2f} ± {statistics.stdev(v) if len(v) > 1 else 0.0:.2f}"


def table(rows: list[dict]) -> str:
    """Markdown: one line per delay (converged count, settling and overshoot mean ± sd over the converged
    runs), then one line per run."""
    out = ["| one-way delay (ms) | jitter (ms) | converged | settling time (s) | overshoot (%) |",
           "|---|---|---|---|---|"]
    for d in sorted({r["delay_ms"] for r in rows}):
        group = [r for r in rows if r["delay_ms"] == d]
        ok = [r for r in group if r["converged"]]
        out.append(f"| {d:g} | {group[0]['jitter_ms']:g} | {len(ok)}/{len(group)} | {_mean_sd(ok, 'settling_s')} | "
                   f"{_mean_sd(ok, 'overshoot_pct')} |")
    cols = ("delay_ms", "seed", "converged", "settling_s", "overshoot_pct", "final_error_px",
            "final_truth_error_px", "wall_s")
    out += ["", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(_num(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--delays", nargs="+", type=float, default=[0.0, 10.0, 20.0, 50.0], help="one-way, ms")
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--jitter-frac", type=float, default=0.25, help="jitter as a share of the delay (default 0.25)")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds before a run counts as not converged")
    ap.add_argument("--camera-hz", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=Path("runs/delay_tolerance"))
    args = ap.parse_args(argv)
    why = netns.unavailable()
    if why:
        print(f"delay_tolerance: {why}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))   # a kill still tears the namespaces down (finally)
    rows = []
    for d in args.delays:
        for seed in args.seeds:
            rows.append(run_one(d, seed, args.out.resolve(), jitter_ms=args.jitter_frac * d,
                                duration_s=args.duration, camera_hz=args.camera_hz))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    text = table(rows)
    print(text)
    (args.out / "table.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
