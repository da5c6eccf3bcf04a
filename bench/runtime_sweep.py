"""Per-network latency and accuracy parity of each inference runtime, eager torch in the same run.

    python bench/runtime_sweep.py [--profile panda-3j5kp] [--calls 30] [--threads 1] [--frames 100]
                                  [--inpaint-frames 24] [--runtimes torch,onnx,openvino,openvino-bf16]
                                  [--detector PATH] [--inpainter PATH] [--json]

Latency: the detector and the occlusion inpainter, each built once per runtime as its service builds it
(:class:`services.detect.learned.LearnedBackend`, :class:`services.inpaint.inpainter.OcclusionInpainter`),
are timed on the same rendered 480x480 frame, ``--calls`` calls each, interleaved (one call of every
runtime per round, so a busy neighbour slows them alike), with the same thread count: the network alone
(``net``: the resized uint8 frame in, the raw outputs out) and the whole per-frame work of the stage
(``stage``: resize, normalise, network, decode; for the inpainter also the change mask and the composite).
Medians and p95 in ms, and each median's speed-up over torch.

Parity: the detector on ``--frames`` fresh marker-free renders (``keyservo eval detector``'s frames and
seed), mean error and within-5-px rate against the sim truth, and their change from torch (bounds:
≤ 0.05 px and ≤ 0.2 points); the inpainter on ``--inpaint-frames`` renders with the small and the large
occluder sets (alternating) against their unoccluded twins: PSNR inside the occluder masks (pixels the
occluders changed), pooled, and its drop from torch (bound: ≤ 0.2 dB). A runtime that passes every bound is
eligible; the fastest eligible one per network is what the services should default to.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from common.inference import RUNTIMES, check_runtime  # noqa: E402

DETECTOR_BOUNDS = {"mean_px": 0.05, "within5_pct": 0.2}
PSNR_DROP_DB = 0.2


def interleaved(fns: dict[str, Callable[[], Any]], calls: int, gap_s: float = 0.0,
                spin: bool = False) -> dict[str, dict[str, float]]:
    """Median and p95 ms of each function over ``calls`` rounds, one call of each per round (after 3 warm-ups);
    ``gap_s``: idle before each call (as a stage idles between a camera's frames), asleep or, with ``spin``,
    busy (the CPU kept from halting, as ``keyservo keep-awake`` keeps it)."""
    for f in fns.values():
        for _ in range(3):
            f()
    ms: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(calls):
        for k, f in fns.items():
            if gap_s and spin:
                until = time.perf_counter() + gap_s
                while time.perf_counter() < until:
                    pass
            elif gap_s:
                time.sleep(gap_s)
            t0 = time.perf_counter()
            f()
            ms[k].append((time.perf_counter() - t0) * 1e3)
    return {k: {"p50": statistics.median(v), "p95": float(np.percentile(v, 95))} for k, v in ms.items()}


def occluded_pairs(profile: str, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` (occluded, clean twin, occluder mask) renders at random reachable poses, small and large sets."""
    from sim.scene import Scene, SceneSettings, sample_goal

    out = []
    for occluder, count in (("small", (n + 1) // 2), ("large", n // 2)):
        rng = np.random.default_rng(seed)
        with Scene(SceneSettings(profile, markers=False, occluder=occluder, seed=seed)) as scene:
            for _ in range(count):
                scene.set_q(sample_goal(scene, rng))
                occluded, clean = scene.render(), scene.render(occluders=False)
                out.append((occluded, clean, np.abs(occluded.astype(np.int16) - clean).max(axis=2) > 0))
    return out


def pooled_psnr(outputs: list[np.ndarray], pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> float:
    """PSNR of the squared error pooled over every occluder-mask pixel of every frame (dB)."""
    from keyservo.evaluate.image_metrics import psnr_from_mse

    se = sum(float(((o[m].astype(np.float64) - c[m]) ** 2).sum()) for o, (_, c, m) in zip(outputs, pairs))
    n = sum(int(m.sum()) * 3 for _, _, m in pairs)
    return psnr_from_mse(se / max(n, 1))


def run(args: argparse.Namespace) -> dict[str, Any]:
    from common.profiles import get_profile
    from keyservo.evaluate.detector import EVAL_SEED, render_frames, score_predictions
    from keyservo.torch_threads import torch_threads
    from services.detect.backends import default_model_path
    from services.detect.learned import LearnedBackend, LearnedSettings, resize_input
    from services.inpaint.inpainter import InpainterSettings, OcclusionInpainter

    runtimes = ["torch", *(r for r in args.runtimes if r != "torch")]
    k = len(get_profile(args.profile).markers)
    with torch_threads(args.threads):
        t0 = time.perf_counter()
        det_path = args.detector or default_model_path(args.profile)
        dets = {r: LearnedBackend(k, det_path, LearnedSettings(runtime=r, threads=args.threads)) for r in runtimes}
        inps = {r: OcclusionInpainter(args.inpainter or None, InpainterSettings(runtime=r, threads=args.threads))
                for r in runtimes}
        startup_s = time.perf_counter() - t0
        ran = {"detector": {r: d.runtime for r, d in dets.items()},
               "inpainter": {r: i.runtime for r, i in inps.items()}}

        frames = list(render_frames(args.profile, args.frames, EVAL_SEED))
        pairs = occluded_pairs(args.profile, args.inpaint_frames, EVAL_SEED)
        frame = pairs[0][0]                                              # one occluded 480x480 render
        small_d = np.ascontiguousarray(resize_input(frame, dets["torch"].config.input_size))[None]
        small_i = np.ascontiguousarray(resize_input(frame, inps["torch"].size))[None]
        latency = {
            "detector net": interleaved({r: (lambda d=d: d.net(small_d)) for r, d in dets.items()}, args.calls),
            "detector stage": interleaved({r: (lambda d=d: d.detect(frame)) for r, d in dets.items()}, args.calls),
            "inpainter net": interleaved({r: (lambda i=i: i.net(small_i)) for r, i in inps.items()}, args.calls),
            "inpainter stage": interleaved({r: (lambda i=i: i(frame)) for r, i in inps.items()}, args.calls),
        }

        truth = np.array([t for _, t in frames])
        detector: dict[str, dict[str, float]] = {}
        for r, d in dets.items():
            found = [d.detect(im) for im, _ in frames]
            m = score_predictions(np.array([f.xy for f in found]), np.array([f.visible for f in found]), truth)
            detector[r] = {"mean_px": m["mean_px"], "within5_pct": m["within5_pct"]}
        inpainter: dict[str, dict[str, float]] = {}
        ref = [inps["torch"](o) for o, _, _ in pairs]
        for r, i in inps.items():
            outs = ref if r == "torch" else [i(o) for o, _, _ in pairs]
            diff = [np.abs(a.astype(np.int16) - b) for a, b in zip(outs, ref)]
            inpainter[r] = {"psnr_db": pooled_psnr(outs, pairs), "max_grey_diff": int(max(x.max() for x in diff)),
                            "mean_grey_diff": float(np.mean([x.mean() for x in diff]))}
    input_psnr = pooled_psnr([o for o, _, _ in pairs], pairs)
    for r in runtimes:
        dd = detector[r]
        dd["d_mean_px"] = dd["mean_px"] - detector["torch"]["mean_px"]
        dd["d_within5_pct"] = dd["within5_pct"] - detector["torch"]["within5_pct"]
        dd["passes"] = abs(dd["d_mean_px"]) <= DETECTOR_BOUNDS["mean_px"] and \
            abs(dd["d_within5_pct"]) <= DETECTOR_BOUNDS["within5_pct"] and ran["detector"][r] == r
        ii = inpainter[r]
        ii["psnr_drop_db"] = inpainter["torch"]["psnr_db"] - ii["psnr_db"]
        ii["passes"] = ii["psnr_drop_db"] <= PSNR_DROP_DB and ran["inpainter"][r] == r
    best = {net: min((r for r in runtimes if table[r]["passes"]), key=lambda r: latency[f"{net} net"][r]["p50"])
            for net, table in (("detector", detector), ("inpainter", inpainter))}
    return {"profile": args.profile, "detector_weights": Path(det_path).name,
            "inpainter_weights": inps["torch"].weights.name, "threads": args.threads, "calls": args.calls,
            "frames": args.frames,
            "inpaint_frames": args.inpaint_frames, "startup_s": startup_s, "ran": ran, "latency_ms": latency,
            "detector": detector, "inpainter": inpainter, "inpainter_input_psnr_db": input_psnr,
            "fastest_passing": best, "load_avg": os.getloadavg()[0]}


def format_report(r: dict[str, Any]) -> str:
    runtimes = list(r["detector"])
    lines = [f"runtime sweep: {r['profile']}, {r['threads']} thread(s), median (p95) of {r['calls']} interleaved calls "
             f"on one 480x480 frame, load average {r['load_avg']:.1f} at the end",
             f"weights: {r['detector_weights']}, {r['inpainter_weights']}", "",
             "| ms | " + " | ".join(runtimes) + " |", "|---|" + "---:|" * len(runtimes)]
    for name, row in r["latency_ms"].items():
        base = row["torch"]["p50"]
        lines.append(f"| {name} | " + " | ".join(
            f"{row[x]['p50']:.2f} ({row[x]['p95']:.1f}) x{base / row[x]['p50']:.2f}" for x in runtimes) + " |")
    lines += ["", f"detector parity ({r['frames']} eval frames; bounds |Δmean| ≤ {DETECTOR_BOUNDS['mean_px']} px, "
              f"|Δwithin5| ≤ {DETECTOR_BOUNDS['within5_pct']} points)", "",
              "| runtime | ran as | mean px | Δ mean px | within 5 px % | Δ points | passes |",
              "|---|---|---:|---:|---:|---:|---|"]
    for x in runtimes:
        d = r["detector"][x]
        lines.append(f"| {x} | {r['ran']['detector'][x]} | {d['mean_px']:.4f} | {d['d_mean_px']:+.4f} | "
                     f"{d['within5_pct']:.2f} | {d['d_within5_pct']:+.2f} | {d['passes']} |")
    lines += ["", f"inpainter parity ({r['inpaint_frames']} occluded renders, small and large sets; PSNR inside the "
              f"occluder masks, the occluded input: {r['inpainter_input_psnr_db']:.2f} dB; "
              f"bound: drop ≤ {PSNR_DROP_DB} dB)",
              "", "| runtime | ran as | PSNR dB | drop dB | max grey diff vs torch | mean grey diff | passes |",
              "|---|---|---:|---:|---:|---:|---|"]
    for x in runtimes:
        d = r["inpainter"][x]
        lines.append(f"| {x} | {r['ran']['inpainter'][x]} | {d['psnr_db']:.3f} | {d['psnr_drop_db']:+.3f} | "
                     f"{d['max_grey_diff']} | {d['mean_grey_diff']:.4f} | {d['passes']} |")
    lines += ["", "fastest runtime passing parity: " + ", ".join(f"{k} {v}" for k, v in r["fastest_passing"].items()),
              f"(start-up of all {len(runtimes)} runtimes x 2 networks: {r['startup_s']:.1f} s, exports cached)"]
    return "\n".join(lines)


def record_figure(r: dict[str, Any], path: str) -> None:
    """One figure row per runtime (keyservo.evaluate.results): both networks' p50 and their parity with torch."""
    from keyservo.evaluate.results import record

    rows = []
    for x in r["detector"]:
        det, inp = r["detector"][x], r["inpainter"][x]
        lat = {name: row[x]["p50"] for name, row in r["latency_ms"].items()}
        rows.append((x, {"runtime": x, **{f"{name}_ms": v for name, v in lat.items()},
                         "mean_px": round(det["mean_px"], 4), "within5_pct": det["within5_pct"],
                         "psnr_db": round(inp["psnr_db"], 3), "max_grey_diff": inp["max_grey_diff"],
                         "passes": bool(det["passes"] and inp["passes"])}))
    names = list(r["latency_ms"])
    record(path, name=Path(path).stem, title="Inference runtimes: speed and parity with eager torch",
           columns=[("runtime", "runtime"), *((f"{n}_ms", f"{n} p50 ms") for n in names),
                    ("mean_px", "detector mean px"), ("within5_pct", "within 5 px %"),
                    ("psnr_db", "inpainter PSNR dB"), ("max_grey_diff", "max grey diff vs torch"),
                    ("passes", "parity holds")], rows=rows,
           note=f"{r['profile']}, {r['threads']} thread(s) per network, median of {r['calls']} interleaved calls on "
                f"one 480×480 frame; detector scored on {r['frames']} renders, inpainter on {r['inpaint_frames']} "
                f"occluded renders; weights {r['detector_weights']}, {r['inpainter_weights']}.")


def _runtimes(text: str) -> list[str]:
    return [check_runtime(x.strip()) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="panda-3j5kp")
    p.add_argument("--calls", type=int, default=30, help="timed calls per runtime (>= 30)")
    p.add_argument("--threads", type=int, default=1, help="threads of every runtime (torch included)")
    p.add_argument("--frames", type=int, default=100, help="detector evaluation frames")
    p.add_argument("--inpaint-frames", type=int, default=24, help="occluded renders for the inpainter's PSNR")
    p.add_argument("--runtimes", default=",".join(RUNTIMES), help=f"comma-separated, of {', '.join(RUNTIMES)}")
    p.add_argument("--detector", default="", metavar="PATH", help="detector weights (default: the profile's)")
    p.add_argument("--inpainter", default="", metavar="PATH", help="occlusion inpainter weights (default: the default)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--results", default="", metavar="FILE", help="also write one row per runtime into a figure file")
    args = p.parse_args(argv)
    try:
        args.runtimes = _runtimes(args.runtimes)
    except ValueError as exc:
        p.error(str(exc))
    if args.calls < 30 or args.threads < 1 or args.frames < 1 or args.inpaint_frames < 2:
        p.error("need --calls >= 30, --threads >= 1, --frames >= 1 and --inpaint-frames >= 2")
    result = run(args)
    if args.results:
        record_figure(result, args.results)
    print(json.dumps(result, indent=1, default=lambda x: None if isinstance(x, float) and math.isnan(x) else x)
          if args.json else format_report(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
