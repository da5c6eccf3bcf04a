"""``keyservo bench``: per-stage latency over Zenoh, and the highest frame rate the chain sustains.

The real chain runs as separate processes (robot_sim, camera, [inpaint], detect, track, servo)
with a random goal so the servo computes real commands. Latency comes from the ``stamps`` map
of each ``servo/command``: stage i costs ``stamp_i − stamp_(i−1)``, end to end is
``servo − capture``. The rate ladder then restarts the camera at higher rates; a rate is
sustained when at least 99 % of its frames reach ``servo/command`` and the camera keeps 95 %
of the asked rate. ``--secure`` then measures the same chain in secure mode in the same run (every
stage a mutual-TLS client of a router enforcing the access policy) and reports both end-to-end p50s.

``--runtime`` runs the detect and inpaint networks with that inference runtime (default: each service's
own default, :mod:`common.inference`). ``--sweep`` benches the chain once per runtime in
:data:`SWEEP_RUNTIMES` (eager torch first: the baseline in the same run) and, with the learned detector,
with the inpainter off and on, each over the ladder 10, 20, 30 Hz, and prints one table: a row per run and
rate, with the per-stage latency of that rate's ladder step (a stage that idles longer between frames, at a
lower rate, runs slower on a VM whose idle vCPUs halt between frames: ``--keep-awake``, keep_awake.py).
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path

from common import keys
from common.inference import CHAIN_THREADS_HELP, check_runtime, check_threads
from common.messages import JointCommand, Keypoints
from common.metrics import STAGE_ORDER, latency_ms
from common.settings import parse_settings
from common.zenoh_session import LocalNetwork, free_port, open_session
from keyservo.deploy.secure import rig_folder
from keyservo.rig.goal import GoalClient
from keyservo.rig.keep_awake import KeepAwake
from keyservo.rig.pipeline import Pipeline
from keyservo.rig.router import HubRouter
from keyservo.rig.up import UpSettings, camera_args, find_goal, start_chain, start_loop


@dataclass
class BenchSettings:
    profile: str = "panda-3j5kp"
    detector: str = "aruco"
    inpaint: str = "off"
    occluder: str = "none"
    background: str = "black"     # black | clutter | room | skimage:NAME | PATH
    camera_offset: str = ""       # DX,DY,DZ,ROLL,PITCH,YAW (m, deg)
    frames: int = 200
    rate_hz: float = 10.0
    ladder: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 60.0, 80.0, 100.0, 120.0)
    ladder_s: float = 5.0
    json: bool = False
    secure: bool = False          # then the same chain over mutual TLS through the policy's router, in the same run
    runtime: str = ""             # torch, onnx, openvino, openvino-bf16 for detect and inpaint; "": each default
    threads: int = field(default=0, metadata={   # as on `up`
        "help": CHAIN_THREADS_HELP})
    model: str = ""               # learned detector weights, as on `up`; "": models/<profile>/detector.pt
    inpainter: str = ""           # occlusion inpainter weights, as on `up`; "": models/occlusion_inpainter_shift.pt
    sweep: bool = False           # one run per runtime (torch first) x inpaint off/on, ladder 10-30 Hz, one table
    keep_awake: bool = False      # SCHED_IDLE spinners keep every CPU from halting while it runs (keep_awake.py)
    results: str = field(default="", metadata={
        "help": "also write the run as a row of a figure file (e.g. bench/results/latency.json); not with --sweep"})

    def __post_init__(self) -> None:
        if self.frames < 10:
            raise ValueError("--frames must be at least 10")
        if self.runtime:
            check_runtime(self.runtime)
        check_threads(self.threads)
        if self.inpaint not in ("off", "on"):
            raise ValueError("--inpaint: choose off or on")
        from sim.scene import OCCLUDERS, check_background, parse_camera_offset
        if self.occluder not in OCCLUDERS:
            raise ValueError(f"--occluder: choose one of {', '.join(OCCLUDERS)}")
        check_background(self.background)
        parse_camera_offset(self.camera_offset)


SWEEP_RUNTIMES = ("torch", "")          # eager torch (the baseline), then each service's default
SWEEP_LADDER = (10.0, 20.0, 30.0)


@dataclass
class Collector:
    """Counts camera frames and keeps the stamps of every servo command, by seq."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.frames: set[int] = set()
        self.commands: dict[int, dict[str, int]] = {}

    def on_truth(self, payload: bytes) -> None:
        seq = Keypoints.decode(payload).seq
        with self.lock:
            self.frames.add(seq)

    def on_command(self, payload: bytes) -> None:
        cmd = JointCommand.decode(payload)
        if "capture" in cmd.stamps:
            with self.lock:
                self.commands[cmd.seq] = cmd.stamps

    def reset(self) -> None:
        with self.lock:
            self.frames.clear()
            self.commands.clear()

    def snapshot(self) -> tuple[set[int], dict[int, dict[str, int]]]:
        with self.lock:
            return set(self.frames), dict(self.commands)


def _wait_frames(col: Collector, n: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and len(col.snapshot()[0]) < n:
        time.sleep(0.05)


def run_bench(b: BenchSettings, secure: str | None = None) -> dict:
    """``secure``: a secure folder; every stage is then a TLS client of a router with its policy."""
    up = UpSettings(profile=b.profile, detector=b.detector, inpaint=b.inpaint, occluder=b.occluder,
                    background=b.background, camera_offset=b.camera_offset, camera_hz=b.rate_hz, seed=0, quiet=True,
                    runtime=b.runtime, threads=b.threads, model=b.model, inpainter=b.inpainter)
    network = LocalNetwork(hub_port=free_port(), secure=secure)
    col = Collector()
    with HubRouter(network), open_session(network.launcher()) as session, \
            Pipeline(network) as pipe:
        session.declare_subscriber(keys.key(up.rig, keys.CAMERA_TRUTH), lambda s: col.on_truth(s.payload.to_bytes()))
        session.declare_subscriber(keys.key(up.rig, keys.SERVO_COMMAND),
                                   lambda s: col.on_command(s.payload.to_bytes()))
        start_chain(pipe, session, up)
        client = GoalClient(session, up.rig)
        goal = find_goal(client, up)                      # as `up` finds it: the running chain sees the goal
        start_loop(pipe, session, up, mcap_path=None, meta={})
        time.sleep(0.5)
        deadline = time.monotonic() + 15.0
        while not col.snapshot()[1] and time.monotonic() < deadline:  # until the servo has the goal
            client.put(goal)
            time.sleep(1.0)
        col.reset()
        _wait_frames(col, b.frames, timeout_s=b.frames / b.rate_hz * 3 + 10)
        frames, commands = col.snapshot()
        ordered = [commands[k] for k in sorted(commands)]
        third = max(1, len(ordered) // 3)
        result = {"profile": b.profile, "detector": b.detector, "inpaint": b.inpaint, "runtime": b.runtime or "default",
                  "threads": b.threads or "default", "model": b.model or "default",
                  "inpainter": b.inpainter or "default", "occluder": b.occluder,
                  "background": b.background, "camera_offset": b.camera_offset, "rate_hz": b.rate_hz,
                  "frames": len(frames), "dropped_frames": len(frames - set(commands)),
                  "latency_ms": latency_ms(ordered),
                  # a growing queue shows as end-to-end latency rising from the first third to the last
                  "end_to_end_first_third_ms": latency_ms(ordered[:third])["end_to_end"]["p50"],
                  "end_to_end_last_third_ms": latency_ms(ordered[-third:])["end_to_end"]["p50"]}
        ladder = []
        for rate in b.ladder:
            pipe.stop("camera")
            network.ports.pop("camera", None)
            pipe.start("camera", camera_args(up, rate))
            pipe.wait_ready(session)
            time.sleep(1.0)
            col.reset()
            t0 = time.monotonic()
            time.sleep(b.ladder_s)
            frames, _ = col.snapshot()
            window = time.monotonic() - t0
            time.sleep(0.5)  # the commands of the last frames are still in flight
            _, commands = col.snapshot()
            achieved = len(frames) / window
            delivered = len(frames & set(commands)) / max(1, len(frames))
            ok = delivered >= 0.99 and achieved >= 0.95 * rate
            ladder.append({"rate_hz": rate, "camera_fps": round(achieved, 1),
                           "delivered_pct": round(100 * delivered, 1), "sustained": ok,
                           # the step's own latency: a stage idles between frames for longer at a lower rate
                           "latency_ms": latency_ms([commands[k] for k in sorted(frames & set(commands))])})
            if not ok:
                break
        result["ladder"] = ladder
        result["max_fps"] = max((r["rate_hz"] for r in ladder if r["sustained"]), default=0.0)
    return result


def run_plain_and_secure(b: BenchSettings) -> dict:
    """The plain run, then the same chain in secure mode (certificates in a temporary folder), in one run:
    the plain result with ``secure`` (the secure run's) and ``secure_overhead_ms`` (end-to-end p50, secure − plain)."""
    result = run_bench(b)
    with tempfile.TemporaryDirectory(prefix="keyservo-secure-") as tmp:
        secure = run_bench(b, secure=rig_folder(True, tmp, Path(tmp)))
    result["secure"] = secure
    result["secure_overhead_ms"] = round(secure["latency_ms"]["end_to_end"]["p50"]
                                         - result["latency_ms"]["end_to_end"]["p50"], 2)
    return result


def format_secure(r: dict) -> list[str]:
    s, plain_p50 = r["secure"], r["latency_ms"]["end_to_end"]["p50"]
    lines = [f"secure (mutual TLS through the policy's router): {s['frames']} frames, {s['dropped_frames']} dropped",
             f"{'stage':<12}{'p50 ms':>9}{'p95 ms':>9}"]
    lines += [f"{stage:<12}{v['p50']:>9.2f}{v['p95']:>9.2f}" for stage, v in s["latency_ms"].items()]
    lines.append(f"end to end p50: plain {plain_p50:.2f} ms, secure {s['latency_ms']['end_to_end']['p50']:.2f} ms, "
                 f"overhead {r['secure_overhead_ms']:+.2f} ms; secure max sustained frame rate {s['max_fps']:g} Hz")
    return lines


def run_sweep(b: BenchSettings) -> dict:
    """:func:`run_bench` per runtime of :data:`SWEEP_RUNTIMES` and (learned detector) inpaint off and on."""
    inpaints = ("off", "on") if b.detector == "learned" else ("off",)
    runs = [run_bench(replace(b, runtime=rt, inpaint=ip, ladder=SWEEP_LADDER, sweep=False))
            for ip in inpaints for rt in SWEEP_RUNTIMES]
    return {"profile": b.profile, "detector": b.detector, "runs": runs}


def format_sweep(r: dict) -> str:
    """One row per run and camera rate: per-stage p50/p95 and end to end over that ladder step, and the share of
    its frames delivered."""
    seen = {s for run in r["runs"] for s in run["latency_ms"]}
    stages = [s for s in (*STAGE_ORDER, "end_to_end") if s in seen]     # in the pipeline's order
    lines = [f"keyservo bench --sweep: {r['profile']} detector={r['detector']} model={r['runs'][0]['model']} "
             f"(p50/p95 ms over each rate's ladder step; delivered %)",
             "| runtime | inpaint | camera Hz | " + " | ".join(stages) + " | delivered % |",
             "|---|---|---:|" + "---:|" * (len(stages) + 1)]
    for run in r["runs"]:
        steps = {row["rate_hz"]: row for row in run["ladder"]}
        for rate in SWEEP_LADDER:
            row = steps.get(rate)
            lat = row.get("latency_ms", {}) if row else {}
            cells = [f"{lat[s]['p50']:.1f}/{lat[s]['p95']:.1f}" if lat.get(s, {}).get("p50") is not None
                     else ("-" if row is None else "–") for s in stages]
            cells.append(f"{row['delivered_pct']:.1f}" if row else "-")
            lines.append(f"| {run['runtime']} | {run['inpaint']} | {rate:g} | " + " | ".join(cells) + " |")
    lines.append("runtime 'default': each service's own (the detector's and the inpainter's, common.inference); "
                 "'–': the stage is not in that chain; a row of '-': the rate was not reached (the ladder stops at "
                 "the first rate not sustained)")
    return "\n".join(lines)


def format_table(r: dict) -> str:
    lines = [f"keyservo bench: {r['profile']} detector={r['detector']} inpaint={r['inpaint']} "
             f"runtime={r.get('runtime', 'default')} threads={r.get('threads', 'default')} "
             f"occluder={r['occluder']} at {r['rate_hz']:g} Hz, "
             f"{r['frames']} frames, {r['dropped_frames']} dropped",
             f"{'stage':<12}{'p50 ms':>9}{'p95 ms':>9}"]
    for stage, v in r["latency_ms"].items():
        lines.append(f"{stage:<12}{v['p50']:>9.2f}{v['p95']:>9.2f}")
    lines.append(f"end to end p50, first third {r['end_to_end_first_third_ms']:.2f} ms, "
                 f"last third {r['end_to_end_last_third_ms']:.2f} ms (a growing queue would raise it)")
    lines.append(f"{'rate Hz':<12}{'camera fps':>11}{'delivered %':>13}{'e2e p50 ms':>12}  sustained")
    for row in r["ladder"]:
        e2e = row.get("latency_ms", {}).get("end_to_end", {}).get("p50")
        lines.append(f"{row['rate_hz']:<12g}{row['camera_fps']:>11.1f}{row['delivered_pct']:>13.1f}"
                     f"{'-' if e2e is None else f'{e2e:.2f}':>12}  {row['sustained']}")
    lines.append(f"max sustained frame rate: {r['max_fps']:g} Hz")
    if "secure" in r:
        lines += format_secure(r)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    b = parse_settings("keyservo bench", __doc__.splitlines()[0], BenchSettings, argv)
    try:
        UpSettings(profile=b.profile, detector=b.detector)
    except ValueError as exc:
        print(f"keyservo bench: error: {exc}", file=sys.stderr)
        return 2
    if b.sweep and b.results:
        print("keyservo bench: error: --results records one chain; leave out --sweep", file=sys.stderr)
        return 2
    with KeepAwake() if b.keep_awake else nullcontext():
        if b.sweep:
            result = run_sweep(b)
            print(json.dumps(result, indent=2) if b.json else format_sweep(result))
            return 0
        result = run_plain_and_secure(b) if b.secure else run_bench(b)
    if b.results:
        record_figure(b, result)
    print(json.dumps(result, indent=2) if b.json else format_table(result))
    return 0


FIGURE_STAGES = ("camera", "inpaint", "detect", "track", "servo", "end_to_end")


def record_figure(b: BenchSettings, r: dict) -> None:
    """The run as one figure row (keyservo.evaluate.results), keyed by the chain it measured."""
    from keyservo.evaluate.results import record

    key = ", ".join([b.profile, b.detector, f"inpaint {b.inpaint}", f"occluder {b.occluder}",
                     *([b.runtime] if b.runtime else []), *(["keep-awake"] if b.keep_awake else [])])
    lat = r["latency_ms"]
    cells: dict = {"chain": key}
    cells.update({s: (f"{lat[s]['p50']:.1f} / {lat[s]['p95']:.1f}" if s in lat else None) for s in FIGURE_STAGES})
    cells["delivered"] = ", ".join(f"{row['delivered_pct']:.1f} % at {row['rate_hz']:g} Hz" for row in r["ladder"])
    record(b.results, name=Path(b.results).stem, title="Latency per stage (p50 / p95 ms)",
           columns=[("chain", "chain"), *((s, s.replace("_", " ")) for s in FIGURE_STAGES),
                    ("delivered", "frames delivered")], rows=[(key, cells)],
           note="Each stage's time is the difference of consecutive stamps on the servo's commands; end to end is "
                "capture to command. Frames delivered: the share of the camera's frames that reached a command at "
                "each rate of the ladder.")


if __name__ == "__main__":
    sys.exit(main())
