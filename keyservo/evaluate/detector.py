"""``keyservo eval detector``: score a learned detector on fresh marker-free renders against the sim truth.

Frames: a :class:`common.scene.Scene` built with ``markers=False`` (the run-time look), posed at
random reachable configurations from :func:`common.scene.sample_goal` with
``np.random.default_rng(seed)`` (every marker centre inside the image, facing the camera, not
occluded, no contact). Each frame is scored against ``scene.truth()`` with
:func:`common.metrics.keypoint_metrics` over all K keypoints (every one is expected);
``ms_p50`` is the median wall time of ``detect()`` (resize, network and decoding, batch 1).
The default seed (``EVAL_SEED``) is one that training data does not use.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.metrics import keypoint_metrics
from common.profiles import get_profile
from common.settings import ArgumentParser, add_settings_args, settings_from_namespace

EVAL_SEED = 910_000          # training datasets use small seeds; keep evaluation apart from them


@dataclass(frozen=True)
class EvalSettings:
    profile: str = "panda-3j5kp"
    model: str = field(default="", metadata={"help": "weights file (default models/<profile>/detector.pt)"})
    frames: int = 200
    seed: int = field(default=EVAL_SEED, metadata={"help": "goal sampling seed"})
    background: str = field(default="black", metadata={"help": "black|clutter"})
    occluder: str = field(default="none", metadata={"help": "none|small|large|moving (moving: t = frame / 10 s)"})
    light_scale: float = 1.0
    threshold: float = field(default=0.3, metadata={"help": "visible = confidence >= threshold"})
    threads: int = field(default=1, metadata={"help": "torch threads (the detect backend's default)"})

    def __post_init__(self) -> None:
        get_profile(self.profile)
        if self.frames < 1:
            raise ValueError(f"--frames must be at least 1, got {self.frames}")


def render_frames(profile: str, n: int, seed: int, *, background: str = "black", occluder: str = "none",
                  light_scale: float = 1.0) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield ``n`` (image BGR (H, W, 3) uint8, truth (K, 2)) marker-free frames at random reachable poses."""
    from common.scene import Scene, SceneSettings, sample_goal

    rng = np.random.default_rng(seed)
    with Scene(SceneSettings(profile, markers=False, background=background, occluder=occluder,
                             light_scale=light_scale)) as scene:
        for i in range(n):
            scene.set_q(sample_goal(scene, rng))
            scene.set_time(i / 10.0)
            yield scene.render(), scene.truth()


def score_predictions(pred: np.ndarray, reported: np.ndarray, truth: np.ndarray,
                      ms: np.ndarray | None = None) -> dict[str, Any]:
    """The ``--json`` figures for (T, K, 2) predictions, (T, K) reported flags and (T, K, 2) truth."""
    m = keypoint_metrics(pred, reported, truth)
    out: dict[str, Any] = {k: m[k] for k in ("within5_pct", "within10_pct", "mean_px", "rmse_px",
                                             "detection_pct", "failure_pct")}
    out["ms_p50"] = float(np.median(ms)) if ms is not None and len(ms) else None
    return out


def evaluate(settings: EvalSettings, *, return_arrays: bool = False) -> dict[str, Any]:
    """Render ``settings.frames`` frames, run the detector on each, and score it (see the module docstring).

    With ``return_arrays`` the result also holds ``"pred"``, ``"reported"``, ``"truth"`` and ``"ms"``.
    Runs torch with ``settings.threads`` threads (the caller's count is restored).
    """
    from keyservo.torch_threads import torch_threads

    with torch_threads(settings.threads):
        return _evaluate(settings, return_arrays)


def _evaluate(settings: EvalSettings, return_arrays: bool) -> dict[str, Any]:
    from services.detect.backends import default_model_path
    from services.detect.learned import LearnedBackend, LearnedSettings

    k = len(get_profile(settings.profile).markers)
    path = Path(settings.model) if settings.model else default_model_path(settings.profile)
    backend = LearnedBackend(k, path, LearnedSettings(threshold=settings.threshold))
    preds, reps, truths, ms = [], [], [], []
    for image, truth in render_frames(settings.profile, settings.frames, settings.seed,
                                      background=settings.background, occluder=settings.occluder,
                                      light_scale=settings.light_scale):
        t0 = time.perf_counter()
        det = backend.detect(image)
        ms.append((time.perf_counter() - t0) * 1e3)
        preds.append(det.xy)
        reps.append(det.visible)
        truths.append(truth)
    pred, rep, tru, msa = np.array(preds), np.array(reps), np.array(truths), np.array(ms)
    out = score_predictions(pred, rep, tru, msa)
    out.update(profile=settings.profile, model=str(path), frames=settings.frames, seed=settings.seed,
               background=settings.background, occluder=settings.occluder, light_scale=settings.light_scale)
    err = np.linalg.norm(pred - tru, axis=-1)
    out["per_keypoint_mean_px"] = [float(np.nanmean(e)) if np.isfinite(e).any() else None for e in err.T]
    out["max_px"] = float(np.nanmax(err)) if np.isfinite(err).any() else None
    if return_arrays:
        out.update(pred=pred, reported=rep, truth=tru, ms=msa)
    return out


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog="keyservo eval detector",
                       description="Score a learned detector on fresh marker-free renders against the sim truth.")
    add_settings_args(p, EvalSettings)
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        result = evaluate(settings_from_namespace(args, EvalSettings))
    except ValueError as exc:            # SceneError, ProfileError, ModelError are ValueErrors
        print(f"keyservo eval detector: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        keys = ("within5_pct", "within10_pct", "mean_px", "rmse_px", "detection_pct", "failure_pct", "ms_p50",
                "frames", "background", "occluder")
        print(json.dumps({k: result[k] for k in keys}))
    else:
        print(format_result(result))
    return 0


def format_result(r: dict[str, Any]) -> str:
    def f(x: float | None, spec: str = ".2f") -> str:
        return "-" if x is None else format(x, spec)
    per = ", ".join(f(x) for x in r["per_keypoint_mean_px"])
    return (f"{r['profile']}: {r['frames']} frames (seed {r['seed']}, {r['background']}, occluder {r['occluder']}, "
            f"light x{r['light_scale']})\n"
            f"  within 5 px {f(r['within5_pct'])} %  within 10 px {f(r['within10_pct'])} %  "
            f"mean {f(r['mean_px'], '.3f')} px  rmse {f(r['rmse_px'], '.3f')} px  max {f(r['max_px'])} px\n"
            f"  detection {f(r['detection_pct'])} %  failure {f(r['failure_pct'])} %  detect p50 "
            f"{f(r['ms_p50'], '.1f')} ms\n  per keypoint mean px: {per}")


if __name__ == "__main__":
    sys.exit(main())
