"""One perception host for two rigs: is a batch of both rigs' frames faster, and what camera rate does it carry?

    python bench/multi_rig.py [--profile panda-3j5kp] [--calls 40] [--threads 1] [--part batch|delivery|both]
                              [--rates 5,7.5,10] [--seconds 20] [--json]

Batching (``--part batch``).
A perception process that serves two rigs (``keyservo run detect --rig sim0 --rig sim1``) could run its
network once on both rigs' frames. This times exactly that choice, for the detector and the occlusion
inpainter, each in the runtime its service uses by default (:data:`common.inference.DETECTOR_RUNTIME`,
:data:`common.inference.INPAINTER_RUNTIME`) with ``--threads`` threads: the graph the service runs
(:class:`services.detect.learned.DetectorGraph`, :class:`services.inpaint.inpainter.GeneratorGraph`) is
compiled at batch 1 and at batch 2 (static shapes, so two exports), and on two renders of the arm (two
scene seeds, 256 x 256 inputs) it times, interleaved (one of each per round, so a busy neighbour slows
both alike): ``2 x batch 1``, two calls of one frame each, against ``1 x batch 2``, one call of both.
Medians and p95 in ms per pair of frames, and the speed-up of the batch. Batching is worth its code only
where the speed-up is clearly above 1 (the services batch nothing when it is not).

Delivery (``--part delivery``): two rigs, sim0 and sim1, each its own robot_sim and marker-free camera
(scene seeds 0 and 1), through ONE inpaint (``--policy always``), ONE detect (``--backend learned --input
inpaint``) and ONE track process, as ``keyservo up`` starts them (loopback peers, one hub), at each camera
rate of ``--rates`` for ``--seconds``: per rig, the camera frames sent and the share of them that reached
``inpaint/image``, ``detect/keypoints`` and ``track/keypoints``, and the p50 capture-to-track latency.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from runtime_sweep import interleaved  # noqa: E402  (bench/ is on the path when run as a script)


def two_frames(profile: str, size: int) -> np.ndarray:
    """Two rigs' renders (scene seeds 0 and 1, marker-free, a random reachable pose each) at ``size``², (2, S, S, 3)."""
    from services.detect.learned import resize_input
    from sim.scene import Scene, SceneSettings, sample_goal

    out = []
    for seed in (0, 1):
        with Scene(SceneSettings(profile, markers=False, seed=seed)) as scene:
            scene.set_q(sample_goal(scene, np.random.default_rng(seed)))
            out.append(resize_input(scene.render(), size))
    return np.ascontiguousarray(np.stack(out))


def compiled_pair(graph: Any, size: int, runtime: str, threads: int, weights: Any, tag: str,
                  what: str) -> tuple[Any, Any]:
    """``graph`` compiled as its service compiles it, at batch 1 and at batch 2."""
    from common.inference import compile_net, file_sha256

    sha = file_sha256(weights)
    rng = np.random.default_rng(0)
    return tuple(compile_net(graph, [rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8)], runtime,
                             threads=threads, weights_sha256=sha, tag=tag, what=f"{what} batch {b}")
                 for b in (1, 2))


def run(args: argparse.Namespace) -> dict[str, Any]:
    from common.fuse import fuse_batchnorm
    from common.inference import DETECTOR_RUNTIME, INPAINTER_RUNTIME
    from keyservo.torch_threads import torch_threads
    from services.detect.backends import default_model_path
    from services.detect.learned import DetectorGraph, load_model
    from services.inpaint.attention_unet import load_generator
    from services.inpaint.inpainter import GeneratorGraph, inpainter_path

    with torch_threads(args.threads):
        det_path = default_model_path(args.profile)
        det = load_model(det_path)
        det_graph = DetectorGraph(fuse_batchnorm(det), det.config).eval()
        inp_path = inpainter_path()
        gen, _ = load_generator(inp_path)
        gen_graph = GeneratorGraph(fuse_batchnorm(gen)).eval()
        nets = {
            "detector": (DETECTOR_RUNTIME, det.config.input_size, compiled_pair(
                det_graph, det.config.input_size, DETECTOR_RUNTIME, args.threads, det_path,
                "DetectorGraph/1 fuse=True", "detector")),
            "inpainter": (INPAINTER_RUNTIME, gen.config.input_size, compiled_pair(
                gen_graph, gen.config.input_size, INPAINTER_RUNTIME, args.threads, inp_path,
                "GeneratorGraph/1", "inpainter")),
        }
        rows: dict[str, dict[str, Any]] = {}
        for name, (runtime, size, (one, two)) in nets.items():
            frames = two_frames(args.profile, size)
            single = [np.ascontiguousarray(frames[i:i + 1]) for i in range(2)]
            same = max(float(np.max(np.abs(a[i:i + 1].astype(np.float64) - b)))
                       for i in range(2) for a, b in zip(two(frames), one(single[i])))
            lat = interleaved({"2 x batch 1": lambda one=one, single=single: [one(x) for x in single],
                               "1 x batch 2": lambda two=two, frames=frames: two(frames)}, args.calls)
            rows[name] = {"runtime": runtime, "ran": [one.runtime, two.runtime], "latency_ms": lat,
                          "speedup": lat["2 x batch 1"]["p50"] / lat["1 x batch 2"]["p50"], "max_abs_diff": same}
    return {"profile": args.profile, "threads": args.threads, "calls": args.calls, "rows": rows,
            "load_avg": os.getloadavg()[0]}


RIGS = ("sim0", "sim1")


def delivery(profile: str, rate_hz: float, seconds: float) -> dict[str, dict[str, float]]:
    """Two rigs through one shared inpaint, detect and track at ``rate_hz`` for ``seconds`` (module docstring)."""
    import tempfile
    from pathlib import Path

    import zenoh

    from common import keys
    from common.messages import unpack
    from common.zenoh_session import LocalNetwork, ZenohSettings, free_port, loopback, open_session
    from keyservo.rig.pipeline import Pipeline

    streams = (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE, keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS)
    seen: dict[tuple[str, str], list[dict[str, Any]]] = {(r, st): [] for r in RIGS for st in streams}
    counting = [False]

    def tap(rig: str, stream: str) -> Callable[[zenoh.Sample], None]:
        def on(sample: zenoh.Sample) -> None:
            if counting[0]:
                obj = unpack(sample.payload.to_bytes())
                seen[rig, stream].append({"seq": obj["seq"], "stamps": obj["stamps"], "t": time.time_ns()})
        return on

    hub = free_port()
    prof = ["--profile", profile]
    others = [a for r in RIGS[1:] for a in ("--rig", r)]
    with tempfile.TemporaryDirectory() as logs, open_session(ZenohSettings(listen=(loopback(hub),))) as session:
        for r in RIGS:
            (Path(logs) / r).mkdir()
        network = LocalNetwork(hub_port=hub)
        pipes = [Pipeline(network if i == 0 else network.sibling(), rig=r, log_dir=Path(logs) / r)
                 for i, r in enumerate(RIGS)]
        try:
            subs = [session.declare_subscriber(keys.key(r, st), tap(r, st)) for r in RIGS for st in streams]
            for pipe in pipes:
                pipe.start("robot_sim", prof)
            pipes[0].start("inpaint", [*others, "--policy", "always"])
            pipes[0].start("detect", [*others, *prof, "--backend", "learned", "--input", "inpaint"])
            pipes[0].start("track", [*others, *prof, "--dt", str(1.0 / rate_hz)])
            for pipe in pipes:
                pipe.wait_ready(session)
            for i, pipe in enumerate(pipes):
                pipe.start("camera", [*prof, "--rate-hz", str(rate_hz), "--no-markers", "--scene-seed", str(i)])
            for pipe in pipes:
                pipe.wait_ready(session)
            time.sleep(2.0)                      # past the first frames' warm-up
            counting[0] = True
            time.sleep(seconds)
            counting[0] = False
            for sub in subs:
                sub.undeclare()
        finally:
            for pipe in reversed(pipes):
                pipe.stop()
    out: dict[str, dict[str, float]] = {}
    for rig in RIGS:
        sent = {m["seq"] for m in seen[rig, keys.CAMERA_IMAGE]}
        row = {"camera_hz": len(sent) / seconds}
        for st in streams[1:]:
            row[st] = len({m["seq"] for m in seen[rig, st]} & sent) / max(len(sent), 1)
        lat = [(m["stamps"]["track"] - m["stamps"]["capture"]) / 1e6 for m in seen[rig, keys.TRACK_KEYPOINTS]
               if "capture" in m["stamps"] and "track" in m["stamps"]]
        row["p50_ms"] = statistics.median(lat) if lat else float("nan")
        out[rig] = row
    return out


def format_delivery(r: dict[str, Any]) -> str:
    lines = [f"two rigs through one inpaint, detect and track process: {r['profile']}, {r['seconds']:g} s per rate, "
             f"load average {r['load_avg']:.1f} at the end", "",
             "| camera Hz | rig | frames/s sent | inpaint/image % | detect/keypoints % | track/keypoints % | "
             "capture→track p50 ms |", "|---:|---|---:|---:|---:|---:|---:|"]
    for rate, rows in r["delivery"].items():
        for rig, row in rows.items():
            lines.append(f"| {rate} | {rig} | {row['camera_hz']:.2f} | {100 * row['inpaint/image']:.1f} | "
                         f"{100 * row['detect/keypoints']:.1f} | {100 * row['track/keypoints']:.1f} | "
                         f"{row['p50_ms']:.0f} |")
    return "\n".join(lines)


def format_report(r: dict[str, Any]) -> str:
    lines = [f"batching two rigs' frames: {r['profile']}, {r['threads']} thread(s), median (p95) ms per pair of "
             f"frames over {r['calls']} interleaved rounds, load average {r['load_avg']:.1f} at the end", "",
             "| network | runtime | 2 x batch 1 | 1 x batch 2 | speed-up of the batch | max |batch − single| |",
             "|---|---|---:|---:|---:|---:|"]
    for name, row in r["rows"].items():
        a, b = row["latency_ms"]["2 x batch 1"], row["latency_ms"]["1 x batch 2"]
        ran = row["runtime"] if set(row["ran"]) == {row["runtime"]} else f"{row['runtime']} (ran {row['ran']})"
        lines.append(f"| {name} | {ran} | {a['p50']:.2f} ({a['p95']:.1f}) | {b['p50']:.2f} ({b['p95']:.1f}) | "
                     f"x{row['speedup']:.2f} | {row['max_abs_diff']:.2g} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="panda-3j5kp")
    p.add_argument("--calls", type=int, default=40, help="timed rounds (>= 10)")
    p.add_argument("--threads", type=int, default=1,
                   help="batch: the runtimes' threads (default 1; delivery runs the services' own default)")
    p.add_argument("--part", default="both", choices=("batch", "delivery", "both"))
    p.add_argument("--rates", default="5,7.5,10", help="delivery: camera rates (Hz), comma-separated")
    p.add_argument("--seconds", type=float, default=20.0, help="delivery: seconds counted per rate")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        rates = [float(x) for x in args.rates.split(",") if x.strip()]
    except ValueError:
        p.error(f"--rates {args.rates!r}: give numbers of Hz, e.g. 5,10")
    if args.calls < 10 or args.threads < 1 or not rates or min(rates) <= 0 or args.seconds <= 0:
        p.error("need --calls >= 10, --threads >= 1, positive --rates and --seconds")
    if args.part in ("batch", "both"):
        result = run(args)
        print(json.dumps(result, indent=1) if args.json else format_report(result), flush=True)
    if args.part in ("delivery", "both"):
        result = {"profile": args.profile, "seconds": args.seconds,
                  "delivery": {f"{x:g}": delivery(args.profile, x, args.seconds) for x in rates},
                  "load_avg": os.getloadavg()[0]}
        print(json.dumps(result, indent=1) if args.json else format_delivery(result), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
