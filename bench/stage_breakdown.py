"""Where the detect and inpaint stages spend a frame: each step of their per-frame work, timed in-process.

    python bench/stage_breakdown.py [--profile panda-3j5kp] [--calls 40] [--threads 0] [--gap-ms 0] [--spin]
                                    [--detector PATH ...] [--inpainter PATH ...] [--json]

On one occluded 480x480 render, as the services run it (default runtimes; ``--threads`` as the services' own,
0: two for the runtimes and the resizes, one for torch and OpenCV): the camera message's ``Frame.decode``, the
``cv2.INTER_AREA`` resize to the network's input, the network, the detector's peak decoding, the inpainter's
change mask and composite, and each stage's whole ``process`` with the encode of its output. Every step is
timed ``--calls`` times, one call of each per round (interleaved, so that a busy neighbour slows them alike),
median and p95 in ms. ``--gap-ms`` idles between rounds, as a stage does between frames at a camera's rate (a
halted vCPU resumes slower);
``--spin`` spends that gap busy instead, so the CPU never halts (what ``keyservo keep-awake`` does).
Each ``--detector`` and ``--inpainter`` (weights files; default: the defaults) gets its own rows, so two
networks compare in one run. The difference between a stage's ``process`` here and its p50 in
``keyservo bench`` is what the chain adds: transport, wake-up, and the other processes on the same cores.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from runtime_sweep import interleaved, occluded_pairs  # noqa: E402


def run(args: argparse.Namespace) -> dict[str, Any]:
    import cv2

    from common.inference import network_threads, set_process_threads
    from common.messages import Frame
    from common.views import plan_views, resize_frame
    from services.detect.backends import default_model_path
    from services.detect.learned import decode
    from services.detect.stage import DetectSettings, DetectStage
    from services.inpaint.inpainter import soften
    from services.inpaint.stage import InpaintSettings, InpaintStage

    cv2_default = cv2.getNumThreads()
    set_process_threads(network_threads(args.threads, "torch"))
    frame = occluded_pairs(args.profile, 1, 0)[0][0]
    h, w = frame.shape[:2]
    message = Frame(seq=1, stamps={"capture": time.time_ns()}, image=frame, source="sim").encode()
    fns: dict[str, Callable[[], Any]] = {"Frame.decode (camera message)": lambda: Frame.decode(message)}
    models = {}
    for path in args.detector or [str(default_model_path(args.profile))]:
        stage = DetectStage(DetectSettings(profile=args.profile, backend="learned", model=path, threads=args.threads))
        backend, name = stage.backend, Path(path).name
        view = plan_views((w, h), backend.config.input_size, "tiles")[0]
        small = np.ascontiguousarray(view.take(resize_frame(frame, view, backend.resize), 0))[None]
        logits, offsets = backend.net(small)
        models[name] = {"runtime": backend.runtime, "input": backend.config.input_size}
        live = Frame(seq=1, stamps={"capture": 1, "camera": 2}, image=frame, source="sim")
        fns |= {
            f"detect {name}: resize": lambda view=view, b=backend: resize_frame(frame, view, b.resize),
            f"detect {name}: network": lambda b=backend, x=small: b.net(x),
            f"detect {name}: decode peaks": lambda lo=logits, of=offsets: decode(lo, of),
            f"detect {name}: process + encode": lambda s=stage, f=live: s.process(f).encode(),
        }
    inpainters = {}
    for path in args.inpainter or [""]:
        inpaint = InpaintStage(InpaintSettings(model=path, threads=args.threads, policy="always"))
        net = inpaint.network
        assert net is not None
        name = net.weights.name
        small = np.ascontiguousarray(cv2.resize(frame, (net.size, net.size), interpolation=cv2.INTER_AREA))
        gen = net.generate(small)
        net(frame)
        inpainters[name] = {"runtime": net.runtime, "changed_pct": round(100 * net.changed_share, 1)}
        live = Frame(seq=1, stamps={"capture": 1, "camera": 2}, image=frame, source="sim")
        fns |= {
            f"inpaint {name}: resize": lambda n=net: n.resize(frame, (n.size, n.size)),
            f"inpaint {name}: network": lambda n=net, x=small[None]: n.net(x),
            f"inpaint {name}: change mask": lambda n=net, x=small, g=gen: soften(n._change_mask(x, g)),
            f"inpaint {name}: process + encode": lambda st=inpaint, f=live: st.process(f).encode(),
        }
    return {"profile": args.profile, "threads": args.threads, "cv2_default_threads": cv2_default,
            "calls": args.calls, "gap_ms": args.gap_ms, "detectors": models, "inpainters": inpainters,
            "spin": args.spin, "latency_ms": interleaved(fns, args.calls, args.gap_ms / 1e3, args.spin)}


def format_report(r: dict[str, Any]) -> str:
    dets = ", ".join(f"{k} ({v['runtime']}, {v['input']}²)" for k, v in r["detectors"].items())
    inps = ", ".join(f"{k} ({v['runtime']}, {v['changed_pct']:g} % of the frame repainted)"
                     for k, v in r["inpainters"].items())
    lines = [f"stage breakdown: {r['profile']}, {r['threads']} thread(s) (OpenCV's default here: "
             f"{r['cv2_default_threads']}), {r['calls']} rounds, {r['gap_ms']:g} ms "
             f"{'spinning' if r.get('spin') else 'idle'} between rounds",
             f"detectors: {dets}", f"inpainters: {inps}",
             f"| {'step':<56} | p50 ms | p95 ms |", f"|{'-' * 58}|-------:|-------:|"]
    lines += [f"| {k:<56} | {v['p50']:6.2f} | {v['p95']:6.2f} |" for k, v in r["latency_ms"].items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/stage_breakdown.py", description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="panda-3j5kp")
    p.add_argument("--calls", type=int, default=40, help="timed rounds (>= 10)")
    p.add_argument("--threads", type=int, default=0,
                   help="the networks' threads, as the services' --threads (0: their default, common.inference)")
    p.add_argument("--gap-ms", type=float, default=0.0, help="idle between rounds (100 ≈ a stage at 10 Hz)")
    p.add_argument("--spin", action="store_true", help="spend the gap spinning, not asleep (the CPU never halts)")
    p.add_argument("--detector", action="append", metavar="PATH", help="detector weights (repeat to compare)")
    p.add_argument("--inpainter", action="append", metavar="PATH",
                   help="occlusion inpainter weights (repeat to compare; default: the default inpainter)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.calls < 10 or args.threads < 0 or args.gap_ms < 0:
        p.error("--calls must be >= 10, --threads >= 0 and --gap-ms >= 0")
    r = run(args)
    print(json.dumps(r, indent=1) if args.json else format_report(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
