"""Detect stage (and optionally the inpainter) per camera size: 480x480, 640x480, 1280x720.

    MUJOCO_GL=egl .venv/bin/python bench/resolution.py [--calls 50] [--runtimes default,torch] [--fit tiles]
                                                         [--inpaint]

The frame is a panda-3j5kp render (room background, markers off) embedded as tests/test_resolution.py does:
resized to H x H (``cv2.INTER_LINEAR``) and centred in a W x H black canvas. The stage's time per frame is
what the pipeline's ``detect`` stamp measures from the frame's arrival: ``Frame.decode`` of the payload,
``DetectStage.process`` and ``Keypoints.encode``. p50/p95 over ``--calls`` calls after 3 warm-up calls, on
the services' default threads (each network's runtime and resize: ``common.inference.network_threads``; torch
and OpenCV: one). The detector's views are its centred tiles
(``plan_views(..., centred=True)``: three at 4:3 and 16:9), and so are the inpainter's. The inpainter row times
``OcclusionInpainter.__call__`` alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from common.inference import DETECTOR_RUNTIME, INPAINTER_RUNTIME, set_process_threads  # noqa: E402
from common.messages import Frame  # noqa: E402
from common.views import plan_views  # noqa: E402
from services.detect.stage import DetectSettings, DetectStage  # noqa: E402
from sim.scene import Scene, SceneSettings  # noqa: E402

SIZES = ((480, 480), (640, 480), (1280, 720))


def embed(frame: np.ndarray, w: int, h: int) -> np.ndarray:
    big = frame if h == frame.shape[0] else cv2.resize(frame, (h, h), interpolation=cv2.INTER_LINEAR)
    canvas = np.zeros((h, w, 3), np.uint8)
    canvas[:, (w - h) // 2:(w - h) // 2 + h] = big
    return canvas


def timed(fn, calls: int) -> tuple[float, float]:
    for _ in range(3):
        fn()
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.percentile(ts, 50) * 1e3), float(np.percentile(ts, 95) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--runtimes", default="default,torch")
    ap.add_argument("--fit", default="tiles", choices=("tiles", "letterbox"))
    ap.add_argument("--inpaint", action="store_true", help="also time the occlusion inpainter per size")
    args = ap.parse_args()
    set_process_threads(1)                      # torch and OpenCV, as the detect service sets them by default
    with Scene(SceneSettings(profile="panda-3j5kp", markers=False, background="room")) as scene:
        base = scene.render().copy()
    payloads = {(w, h): Frame(seq=1, image=embed(base, w, h), source="bench").encode() for w, h in SIZES}
    print(f"the services' threads (each network's: common.inference.network_threads; torch and OpenCV: one), "
          f"{args.calls} calls, fit {args.fit}; the host's load: {os.getloadavg()[0]:.1f} (1 min)")
    print(f"{'stage':8} {'runtime':10} {'size':>10} {'views':>5} {'p50 ms':>7} {'p95 ms':>7}")
    for rt in args.runtimes.split(","):
        runtime = DETECTOR_RUNTIME if rt == "default" else rt
        stage = DetectStage(DetectSettings(profile="panda-3j5kp", backend="learned", runtime=runtime))
        stage.backend.settings = dataclasses.replace(stage.backend.settings, fit=args.fit)
        for (w, h), payload in payloads.items():
            p50, p95 = timed(lambda p=payload, st=stage: st.process(Frame.decode(p)).encode(), args.calls)
            n = len(plan_views((w, h), stage.backend.config.input_size, args.fit, centred=True))
            print(f"{'detect':8} {stage.backend.runtime:10} {f'{w}x{h}':>10} {n:>5} {p50:7.1f} {p95:7.1f}")
        if args.inpaint:
            from services.inpaint.inpainter import InpainterSettings, OcclusionInpainter

            inp = OcclusionInpainter(None, InpainterSettings(runtime=INPAINTER_RUNTIME if rt == "default" else rt,
                                                             fit=args.fit))
            for (w, h), payload in payloads.items():
                img = Frame.decode(payload).image
                p50, p95 = timed(lambda i=img, f=inp: f(i), args.calls)
                n = len(plan_views((w, h), inp.size, args.fit, centred=True))
                print(f"{'inpaint':8} {inp.runtime:10} {f'{w}x{h}':>10} {n:>5} {p50:7.1f} {p95:7.1f}")


if __name__ == "__main__":
    main()
