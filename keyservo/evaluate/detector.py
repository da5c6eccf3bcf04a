"""``keyservo eval detector``: score a learned detector on fresh marker-free renders against the sim truth.

Frames: a :class:`sim.scene.Scene` built with ``markers=False`` (the run-time look), posed at
random reachable configurations from :func:`sim.scene.sample_goal` with
``np.random.default_rng(seed)`` (every marker centre inside the image, facing the camera, not
occluded, no contact). Each frame is scored against ``scene.truth()`` with
:func:`common.metrics.keypoint_metrics` over all K keypoints (every one is expected);
``ms_p50`` is the median wall time of ``detect()`` (resize, network and decoding, batch 1), with the
network run by ``--runtime`` (the detect service's default; ``runtime`` in the result is what ran).
The default seed (``EVAL_SEED``) is one that training data does not use; it also draws the scene
(the clutter layout, the room), so an evaluated scene is never a training one.

A **condition** is the scene the frames are rendered in: background, light scale, camera offset and
occluder set; one run scores one condition (one row). ``--suite shift`` scores the standard shifts
(:data:`SHIFT_SUITE`) with the same detector, frames and seed and prints one row each: black, clutter,
room, a photograph held out of every training room (``skimage:rocket``), light ×0.5 and ×1.5, the camera
moved 5 cm and 3° (three ways), and clutter with the small and with the large occluders.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.inference import DETECTOR_RUNTIME, RUNTIMES, check_runtime
from common.metrics import keypoint_metrics
from common.profiles import get_profile
from common.settings import ArgumentParser, add_settings_args, settings_from_namespace

EVAL_SEED = 910_000          # training datasets use small seeds; keep evaluation apart from them
SUITES = ("", "shift")


@dataclass(frozen=True)
class Condition:
    """One scene shift: the frames' background, light scale, camera offset and occluder set."""

    name: str
    background: str = "black"
    light_scale: float = 1.0
    camera_offset: str = ""          # DX,DY,DZ,ROLL,PITCH,YAW (m, deg)
    occluder: str = "none"


# The standard shifts of ``--suite shift`` (the held-out photograph: sim.textures.HELD_OUT_PHOTOS).
SHIFT_SUITE: tuple[Condition, ...] = (
    Condition("black"),
    Condition("clutter", background="clutter"),
    Condition("room", background="room"),
    Condition("photo (held out)", background="skimage:rocket"),
    Condition("light x0.5", light_scale=0.5),
    Condition("light x1.5", light_scale=1.5),
    Condition("camera +5 cm x, +3 deg yaw", camera_offset="0.05,0,0,0,0,3"),
    Condition("camera +5 cm y, +3 deg pitch", camera_offset="0,0.05,0,0,3,0"),
    Condition("camera +5 cm z, +3 deg roll", camera_offset="0,0,0.05,3,0,0"),
    Condition("clutter + small occluders", background="clutter", occluder="small"),
    Condition("clutter + large occluders", background="clutter", occluder="large"),
)
ROW_KEYS = ("within5_pct", "within10_pct", "mean_px", "rmse_px", "detection_pct", "failure_pct", "ms_p50")


@dataclass(frozen=True)
class EvalSettings:
    profile: str = "panda-3j5kp"
    model: str = field(default="", metadata={"help": "weights file (default models/<profile>/detector.pt)"})
    frames: int = 200
    seed: int = field(default=EVAL_SEED, metadata={"help": "goal sampling seed"})
    background: str = field(default="black", metadata={
        "help": "black|clutter|room|skimage:NAME|PATH (clutter and room drawn from --seed)"})
    occluder: str = field(default="none", metadata={"help": "none|small|large|moving (moving: t = frame / 10 s)"})
    light_scale: float = 1.0
    camera_offset: str = field(default="", metadata={"help": "DX,DY,DZ,ROLL,PITCH,YAW (m, deg): the camera moved"})
    suite: str = field(default="", metadata={"help": "shift: every standard condition, one row each"})
    threshold: float = field(default=0.3, metadata={"help": "visible = confidence >= threshold"})
    threads: int = field(default=1, metadata={"help": "torch and runtime threads (the detect backend's default)"})
    runtime: str = field(default=DETECTOR_RUNTIME, metadata={
        "help": f"{'|'.join(RUNTIMES)}: what runs the network (the detect service's default; torch: eager)"})

    def __post_init__(self) -> None:
        from sim.scene import OCCLUDERS, check_background, parse_camera_offset

        get_profile(self.profile)
        check_runtime(self.runtime)
        if self.frames < 1:
            raise ValueError(f"--frames must be at least 1, got {self.frames}")
        check_background(self.background)
        parse_camera_offset(self.camera_offset)
        if self.occluder not in OCCLUDERS:
            raise ValueError(f"--occluder {self.occluder!r}: choose one of {', '.join(OCCLUDERS)}")
        if self.suite not in SUITES:
            raise ValueError(f"--suite {self.suite!r}: the one suite is 'shift'")
        if self.suite and self.condition() != Condition(self.condition().name):
            raise ValueError("--suite shift runs its own conditions: drop --background, --light-scale, "
                             "--camera-offset and --occluder")

    def condition(self) -> Condition:
        return Condition(self.background, self.background, self.light_scale, self.camera_offset, self.occluder)


def render_frames(profile: str, n: int, seed: int, *, background: str = "black", occluder: str = "none",
                  light_scale: float = 1.0, camera_offset: str = "") -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield ``n`` (image BGR (H, W, 3) uint8, truth (K, 2)) marker-free frames at random reachable poses.

    The poses come from ``default_rng(seed)``; a clutter or room background from ``seed`` too.
    """
    from sim.scene import Scene, SceneSettings, parse_camera_offset, sample_goal

    rng = np.random.default_rng(seed)
    with Scene(SceneSettings(profile, markers=False, background=background, occluder=occluder,
                             light_scale=light_scale, seed=seed,
                             camera_offset=parse_camera_offset(camera_offset))) as scene:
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
        return _evaluate(settings, return_arrays, *_backend(settings))


def evaluate_suite(settings: EvalSettings, conditions: Sequence[Condition] = SHIFT_SUITE) -> dict[str, Any]:
    """:func:`evaluate` for each condition with the same detector, frames and seed: one row each."""
    from keyservo.torch_threads import torch_threads

    rows = []
    with torch_threads(settings.threads):
        backend, path = _backend(settings)
        for c in conditions:
            one = replace(settings, suite="", background=c.background, light_scale=c.light_scale,
                          camera_offset=c.camera_offset, occluder=c.occluder)
            r = _evaluate(one, False, backend, path)
            rows.append({"condition": c.name, "background": c.background, "light_scale": c.light_scale,
                         "camera_offset": c.camera_offset, "occluder": c.occluder, **{k: r[k] for k in ROW_KEYS}})
    return {"profile": settings.profile, "model": str(path), "runtime": backend.runtime, "frames": settings.frames,
            "seed": settings.seed,
            "suite": settings.suite or "custom", "rows": rows}


def _backend(settings: EvalSettings) -> tuple[Any, Path]:
    from services.detect.backends import default_model_path
    from services.detect.learned import LearnedBackend, LearnedSettings

    k = len(get_profile(settings.profile).markers)
    path = Path(settings.model) if settings.model else default_model_path(settings.profile)
    backend = LearnedBackend(k, path, LearnedSettings(threshold=settings.threshold, runtime=settings.runtime,
                                                      threads=settings.threads))
    return backend, path


def _evaluate(settings: EvalSettings, return_arrays: bool, backend: Any, path: Path) -> dict[str, Any]:
    preds, reps, truths, ms = [], [], [], []
    for image, truth in render_frames(settings.profile, settings.frames, settings.seed,
                                      background=settings.background, occluder=settings.occluder,
                                      light_scale=settings.light_scale, camera_offset=settings.camera_offset):
        t0 = time.perf_counter()
        det = backend.detect(image)
        ms.append((time.perf_counter() - t0) * 1e3)
        preds.append(det.xy)
        reps.append(det.visible)
        truths.append(truth)
    pred, rep, tru, msa = np.array(preds), np.array(reps), np.array(truths), np.array(ms)
    out = score_predictions(pred, rep, tru, msa)
    out.update(profile=settings.profile, model=str(path), runtime=backend.runtime, frames=settings.frames,
               seed=settings.seed,
               background=settings.background, occluder=settings.occluder, light_scale=settings.light_scale,
               camera_offset=settings.camera_offset)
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
    p.add_argument("--results", default="", metavar="FILE",
                   help="also write the scores as rows of a figure file (e.g. bench/results/detector_accuracy.json)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        settings = settings_from_namespace(args, EvalSettings)
        result = evaluate_suite(settings) if settings.suite else evaluate(settings)
    except ValueError as exc:            # SceneError, ProfileError, ModelError are ValueErrors
        print(f"keyservo eval detector: error: {exc}", file=sys.stderr)
        return 2
    if args.results:
        record_figure(result, args.results)
    if settings.suite:
        print(json.dumps(result, indent=1) if args.json else format_suite(result))
    elif args.json:
        keys = ("within5_pct", "within10_pct", "mean_px", "rmse_px", "detection_pct", "failure_pct", "ms_p50",
                "frames", "background", "occluder")
        shifted = {k: result[k] for k in ("light_scale", "camera_offset") if result[k] != getattr(EvalSettings, k)}
        print(json.dumps({**{k: result[k] for k in keys}, **shifted}))   # the light and camera when shifted
    else:
        print(format_result(result))
    return 0


FIGURE_COLUMNS = (("within5_pct", "within 5 px %"), ("within10_pct", "within 10 px %"), ("mean_px", "mean px"),
                  ("detection_pct", "detection %"))


def record_figure(r: dict[str, Any], path: str) -> None:
    """The scores as figure rows (keyservo.evaluate.results): one per suite condition, or one keyed by the profile
    and whatever differs from the defaults."""
    from keyservo.evaluate.results import record

    model = "/".join(Path(r["model"]).parts[-2:])
    if "rows" in r:
        rows = [(row["condition"], {"condition": row["condition"], **{k: row[k] for k, _ in FIGURE_COLUMNS}})
                for row in r["rows"]]
        record(path, name=Path(path).stem, title=f"Detector under shifted conditions ({r['profile']})",
               columns=[("condition", "condition"), *FIGURE_COLUMNS],
               rows=rows, note=f"{r['frames']} fresh renders per condition (seed {r['seed']}), `{model}`.")
        return
    shifted = [f"{k} {r[k]}" for k in ("background", "occluder", "light_scale", "camera_offset")
               if r[k] != getattr(EvalSettings, k)]
    key = ", ".join([r["profile"], *shifted])
    record(path, name=Path(path).stem, title="Detector accuracy on fresh marker-free renders",
           columns=[("rig", "rig"), ("model", "model"), *FIGURE_COLUMNS, ("frames", "frames")],
           rows=[(key, {"rig": key, "model": model, **{k: r[k] for k, _ in FIGURE_COLUMNS}, "frames": r["frames"]})],
           note="Against the sim truth (the projection of each keypoint), on frames and poses never used in training.")


def format_suite(r: dict[str, Any]) -> str:
    """The suite as a Markdown table, one row per condition."""
    def f(x: float | None, spec: str = ".2f") -> str:
        return "-" if x is None else format(x, spec)
    lines = [f"{r['profile']}: {r['frames']} frames per condition (seed {r['seed']}), {r['model']} "
             f"({r.get('runtime', 'torch')})", "",
             "| condition | within 5 px % | within 10 px % | mean px | rmse px | detection % | failure % |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for row in r["rows"]:
        lines.append(f"| {row['condition']} | {f(row['within5_pct'])} | {f(row['within10_pct'])} | "
                     f"{f(row['mean_px'])} | {f(row['rmse_px'])} | {f(row['detection_pct'])} | "
                     f"{f(row['failure_pct'])} |")
    return "\n".join(lines)


def format_result(r: dict[str, Any]) -> str:
    def f(x: float | None, spec: str = ".2f") -> str:
        return "-" if x is None else format(x, spec)
    per = ", ".join(f(x) for x in r["per_keypoint_mean_px"])
    cam = f", camera {r['camera_offset']}" if r.get("camera_offset") else ""
    return (f"{r['profile']}: {r['frames']} frames (seed {r['seed']}, {r['background']}, occluder {r['occluder']}, "
            f"light x{r['light_scale']}{cam})\n"
            f"  within 5 px {f(r['within5_pct'])} %  within 10 px {f(r['within10_pct'])} %  "
            f"mean {f(r['mean_px'], '.3f')} px  rmse {f(r['rmse_px'], '.3f')} px  max {f(r['max_px'])} px\n"
            f"  detection {f(r['detection_pct'])} %  failure {f(r['failure_pct'])} %  detect p50 "
            f"{f(r['ms_p50'], '.1f')} ms ({r.get('runtime', 'torch')})\n  per keypoint mean px: {per}")


if __name__ == "__main__":
    sys.exit(main())
