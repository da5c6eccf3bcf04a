"""``keyservo ablation``: the paper's occlusion ablation (its ``tab:inpaint_ablation``) in simulation.

1. **Record.** N sequences. Sequence k moves the arm through four reachable configurations
   (:func:`sim.scene.sample_goal` with ``default_rng([seed, k])``), each segment a minimum-jerk
   move q(τ) = q_a + (q_b − q_a)(10τ³ − 15τ⁴ + 6τ⁵) over ``frames / 3`` frames at ``rate_hz``.
   Every frame is rendered twice from the same state: with the occluders (``occluded.mcap``) and
   without them (``clean.mcap``, the unoccluded twin, matched by ``seq``). ``--occluder mixed``
   alternates the ``small`` and ``large`` sets (even k small, odd k large).
2. **Run the pipelines** on the recorded frames with the services' own stage classes:
   ``visible-only`` (the clean-trained detector on the occluded frames), ``kf``, ``ekf``, ``ukf``
   (the same detections through the track stage's filters), ``inpaint`` and ``inpaint+ukf`` (the
   inpaint stage first), ``occlusion-trained`` and ``occlusion-trained+ukf`` (a detector trained on
   occluded images, no inpainting). Each writes ``<pipeline>.mcap`` (``camera/truth`` and its
   keypoints on ``track/keypoints``), so ``keyservo score DIR/seq0/ukf.mcap --reference
   DIR/seq0/reference.mcap`` rescores one sequence (``reference.mcap``: the clean detector on the twin).
3. **Score** every pipeline over all sequences (:func:`common.metrics.keypoint_metrics`) two ways:
   against the clean detector on the unoccluded twin (``clean``: the paper's protocol; the
   reference's keypoints are those it reports) and against the sim truth (``truth``).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common import keys
from common.mcap_io import McapRecorder, read_messages
from common.messages import Frame, Keypoints
from common.metrics import keypoint_metrics
from common.profiles import get_profile
from common.settings import parse_settings
from keyservo.evaluate.score import reported

# pipeline → (its detections: the clean detector on the occluded frame, on the inpainted frame, or the
# occlusion-trained detector on the occluded frame; its track filter, or None for the raw detections)
PIPELINES: dict[str, tuple[str, str | None]] = {
    "visible-only": ("visible", None), "kf": ("visible", "kf"), "ekf": ("visible", "ekf"), "ukf": ("visible", "ukf"),
    "inpaint": ("inpainted", None), "inpaint+ukf": ("inpainted", "ukf"),
    "occlusion-trained": ("occlusion", None), "occlusion-trained+ukf": ("occlusion", "ukf"),
}
ABLATION_OCCLUDERS = ("mixed", "small", "large", "moving")
METRICS = ("mean_px", "rmse_px", "failure_pct", "detection_pct")


class AblationError(ValueError):
    """Bad ablation settings or a missing model."""


@dataclass
class AblationSettings:
    profile: str = field(default="panda-3j5kp", metadata={"help": "rig profile"})
    sequences: int = field(default=5, metadata={"help": "number of occluded sequences N"})
    seed: int = field(default=0, metadata={"help": "trajectory seed S"})
    occluder: str = field(default="mixed", metadata={"help": "mixed (small and large alternating)|small|large|moving"})
    background: str = field(default="black", metadata={"help": "black|clutter|room|skimage:NAME|PATH"})
    camera_offset: str = field(default="", metadata={"help": "DX,DY,DZ,ROLL,PITCH,YAW (m, deg): the camera moved"})
    frames: int = field(default=90, metadata={"help": "frames per sequence"})
    rate_hz: float = field(default=10.0, metadata={"help": "frame rate (the filters' dt = 1 / rate)"})
    out: str = field(default="", metadata={"help": "output folder (default runs/ablation-<rig name>-<UTC stamp>)"})
    # the defaults are found as `keyservo models` lists them: $KEYSERVO_MODELS, then the installed weights
    model: str = field(default="", metadata={"help": "clean detector (default <profile>/detector.pt)"})
    occlusion_model: str = field(default="", metadata={
        "help": "occlusion-trained detector (default <profile>/detector_occluded.pt)"})
    inpainter: str = field(default="", metadata={"help": "occlusion inpainter (default occlusion_inpainter_shift.pt)"})
    json: bool = field(default=False, metadata={"help": "print the result as JSON"})
    quiet: bool = field(default=False, metadata={"help": "no progress bar"})
    results: str = field(default="", metadata={
        "help": "also write the table vs the truth as a figure file (e.g. bench/results/ablation.json)"})

    def __post_init__(self) -> None:
        get_profile(self.profile)
        from sim.scene import check_background, parse_camera_offset
        if not 1 <= self.sequences <= 1000:
            raise AblationError(f"--sequences must be in 1..1000, got {self.sequences}")
        if self.occluder not in ABLATION_OCCLUDERS:
            raise AblationError(f"--occluder {self.occluder!r}: choose one of {', '.join(ABLATION_OCCLUDERS)}")
        check_background(self.background)
        parse_camera_offset(self.camera_offset)
        if self.frames < 6:
            raise AblationError(f"--frames must be at least 6, got {self.frames}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise AblationError("--rate-hz must be a positive number")
        if self.seed < 0:
            raise AblationError(f"--seed must be >= 0, got {self.seed}")
        for name, path in (("--model", self.model), ("--occlusion-model", self.occlusion_model),
                           ("--inpainter", self.inpainter)):
            if path and not Path(path).is_file():
                raise AblationError(f"{name} {path}: no such file")

    def occluder_of(self, k: int) -> str:
        if self.occluder == "mixed":
            return "small" if k % 2 == 0 else "large"
        return self.occluder

    def out_dir(self) -> Path:
        if self.out:
            return Path(self.out)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        return Path("runs") / f"ablation-{get_profile(self.profile).name}-{stamp}"


# --------------------------------------------------------------------------------------------- sequences


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """10τ³ − 15τ⁴ + 6τ⁵: zero velocity and acceleration at both ends."""
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


def trajectory(scene: Any, rng: np.random.Generator, frames: int) -> np.ndarray:
    """(frames, J) joint configurations: three minimum-jerk moves through four sampled goals."""
    from sim.scene import sample_goal

    way = [sample_goal(scene, rng) for _ in range(4)]
    n = [frames // 3 + (1 if i < frames % 3 else 0) for i in range(3)]
    out = []
    for (a, b), m in zip(zip(way[:-1], way[1:]), n):
        s = min_jerk(np.linspace(0.0, 1.0, m, endpoint=False) if m > 1 else np.zeros(1))
        out.append(a + (b - a) * s[:, None])
    return np.concatenate(out)


def record_sequence(s: AblationSettings, k: int, folder: Path) -> dict[str, Any]:
    """Render sequence ``k`` with and without its occluders into ``occluded.mcap`` and ``clean.mcap``."""
    from sim.scene import Scene, SceneSettings, parse_camera_offset

    folder.mkdir(parents=True, exist_ok=True)
    occluder = s.occluder_of(k)
    meta = {"profile": get_profile(s.profile).name, "sequence": str(k), "seed": str(s.seed), "occluder": occluder,
            "background": s.background, "camera_offset": s.camera_offset, "rate_hz": str(s.rate_hz)}
    topic = {name: keys.key(keys.DEFAULT_RIG, name) for name in (keys.CAMERA_IMAGE, keys.CAMERA_TRUTH)}
    hidden = []
    with Scene(SceneSettings(profile=s.profile, markers=False, occluder=occluder, background=s.background,
                             seed=s.seed, camera_offset=parse_camera_offset(s.camera_offset))) as scene, \
            McapRecorder(folder / "occluded.mcap", metadata={**meta, "view": "occluded"}) as rec_occ, \
            McapRecorder(folder / "clean.mcap", metadata={**meta, "view": "clean"}) as rec_clean:
        qs = trajectory(scene, np.random.default_rng([s.seed, k]), s.frames)
        for i, q in enumerate(qs):
            seq, t_ns = i + 1, int(i / s.rate_hz * 1e9)
            scene.set_q(q)
            scene.set_time(i / s.rate_hz)
            occ, clean = scene.render(), scene.render(occluders=False)
            truth = scene.truth()
            px = np.round(truth).astype(int)
            inside = (px[:, 0] >= 0) & (px[:, 0] < occ.shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < occ.shape[0])
            pc = np.clip(px, 0, [occ.shape[1] - 1, occ.shape[0] - 1])
            hidden.append(inside & (np.abs(occ[pc[:, 1], pc[:, 0]].astype(int) - clean[pc[:, 1], pc[:, 0]]).max(1) > 0))
            tkp = Keypoints(seq=seq, stamps={"capture": t_ns}, kind="truth", xy=truth)
            for rec, img in ((rec_occ, occ), (rec_clean, clean)):
                rec.write(topic[keys.CAMERA_IMAGE], Frame(seq=seq, stamps={"capture": t_ns}, image=img,
                                                          source="sim").encode(), t_ns)
                rec.write(topic[keys.CAMERA_TRUTH], tkp.encode(), t_ns)
    return {"sequence": k, "occluder": occluder, "frames": len(hidden),
            "hidden_pct": round(100 * float(np.mean(hidden)), 2)}


def read_sequence(path: Path) -> tuple[list[Frame], dict[int, Keypoints]]:
    frames, truth = [], {}
    for m in read_messages(path):
        if m.topic.endswith("/" + keys.CAMERA_IMAGE):
            frames.append(Frame.decode(m.payload))
        elif m.topic.endswith("/" + keys.CAMERA_TRUTH):
            kp = Keypoints.decode(m.payload)
            truth[kp.seq] = kp
    return sorted(frames, key=lambda f: f.seq), truth


# --------------------------------------------------------------------------------------------- pipelines


@dataclass
class Stages:
    """The stage objects the pipelines share (each tracker is made per sequence)."""

    clean: Any
    occlusion: Any
    inpaint: Any


def build_stages(s: AblationSettings) -> Stages:
    from common.model_paths import OCCLUSION_INPAINTER, detector_name, occluded_detector_name, resolve
    from services.detect.stage import DetectSettings, DetectStage
    from services.inpaint.stage import InpaintSettings, InpaintStage

    # every weights file through common.model_paths (the flag, then $KEYSERVO_MODELS, then the package)
    name = get_profile(s.profile).name
    model = resolve(detector_name(name), s.model or None, what="detector model", flag="--model",
                    train="keyservo train detector --data DIR", rig=s.profile)
    occ_model = resolve(occluded_detector_name(name), s.occlusion_model or None,
                        what="occlusion-trained detector", flag="--occlusion-model", rig=s.profile,
                        train="keyservo train detector --data DIR --variant occluded --out PATH")
    inpainter = resolve(OCCLUSION_INPAINTER, s.inpainter or None, what="occlusion inpainter", flag="--inpainter",
                        train="keyservo train inpainter --data DIR")
    clean = DetectStage(DetectSettings(profile=s.profile, backend="learned", model=str(model)))
    occlusion = DetectStage(DetectSettings(profile=s.profile, backend="learned", model=str(occ_model)))
    return Stages(clean, occlusion, InpaintStage(InpaintSettings(model=str(inpainter), device="cpu")))


def _as_track(kp: Keypoints) -> Keypoints:
    """A detection recorded as a pipeline's output (its status: measured where visible, else missing)."""
    return Keypoints(seq=kp.seq, stamps=dict(kp.stamps), kind="track", xy=kp.xy, visible=kp.visible,
                     confidence=kp.confidence, status=kp.status)


def run_pipelines(stages: Stages, profile: str, frames: list[Frame], clean_frames: list[Frame]
                  ) -> dict[str, list[Keypoints]]:
    """Every pipeline's keypoints per frame, and the reference (``clean``: the clean detector on the twin)."""
    from services.track.stage import TrackServiceSettings, TrackStage

    trackers = {name: TrackStage(TrackServiceSettings(profile=profile, filter=f))
                for name, (_, f) in PIPELINES.items() if f is not None}
    out: dict[str, list[Keypoints]] = {name: [] for name in ("clean", *PIPELINES)}
    for frame, twin in zip(frames, clean_frames):
        detections = {"visible": stages.clean.process(frame),
                      "inpainted": stages.clean.process(stages.inpaint.process(frame)),
                      "occlusion": stages.occlusion.process(frame)}
        out["clean"].append(_as_track(stages.clean.process(twin)))
        for name, (source, _) in PIPELINES.items():
            det = detections[source]
            out[name].append(trackers[name].process(det) if name in trackers else _as_track(det))
    return out


def write_outputs(folder: Path, outputs: dict[str, list[Keypoints]], truth: dict[int, Keypoints],
                  meta: dict[str, str]) -> None:
    truth_topic = keys.key(keys.DEFAULT_RIG, keys.CAMERA_TRUTH)
    track_topic = keys.key(keys.DEFAULT_RIG, keys.TRACK_KEYPOINTS)
    for name, kps in outputs.items():
        path = folder / ("reference.mcap" if name == "clean" else f"{name}.mcap")
        with McapRecorder(path, metadata={**meta, "pipeline": name}) as rec:
            for kp in kps:
                t_ns = int(kp.stamps.get("capture", 0))
                if kp.seq in truth:
                    rec.write(truth_topic, truth[kp.seq].encode(), t_ns)
                rec.write(track_topic, kp.encode(), t_ns)


# --------------------------------------------------------------------------------------------- scoring


def score(outputs: list[dict[str, list[Keypoints]]], truths: list[dict[int, Keypoints]]
          ) -> dict[str, dict[str, dict[str, float | None]]]:
    """{pipeline: {"clean": metrics, "truth": metrics}} pooled over every frame of every sequence."""
    result = {}
    for name in PIPELINES:
        pred, rep, ref_c, exp_c, ref_t = [], [], [], [], []
        for out, truth in zip(outputs, truths):
            for kp, ref in zip(out[name], out["clean"]):
                pred.append(kp.xy)
                rep.append(reported(kp))
                ref_c.append(ref.xy)
                exp_c.append(reported(ref))
                ref_t.append(truth[kp.seq].xy)
        p, r = np.stack(pred), np.stack(rep)
        result[name] = {"clean": keypoint_metrics(p, r, np.stack(ref_c), np.stack(exp_c)),
                        "truth": keypoint_metrics(p, r, np.stack(ref_t))}
    return result


def run_ablation(s: AblationSettings) -> dict[str, Any]:
    """Every sequence through every pipeline, scored; torch runs on one thread meanwhile (as the services do)."""
    from keyservo.torch_threads import torch_threads

    with torch_threads(1):
        return _run_ablation(s)


def _run_ablation(s: AblationSettings) -> dict[str, Any]:
    from tqdm import tqdm

    out_dir = s.out_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    stages = build_stages(s)
    outputs, truths, sequences = [], [], []
    name = get_profile(s.profile).name
    t0 = time.perf_counter()
    for k in tqdm(range(s.sequences), desc=f"ablation {name}", unit="seq", disable=s.quiet, file=sys.stderr):
        folder = out_dir / f"seq{k}"
        info = record_sequence(s, k, folder)
        frames, truth = read_sequence(folder / "occluded.mcap")
        clean_frames, _ = read_sequence(folder / "clean.mcap")
        out = run_pipelines(stages, s.profile, frames, clean_frames)
        write_outputs(folder, out, truth, {"profile": name, "sequence": str(k), "occluder": info["occluder"]})
        outputs.append(out)
        truths.append(truth)
        sequences.append(info)
    result = {"settings": {k: v for k, v in asdict(s).items() if k not in ("json", "quiet")},
              "out": str(out_dir), "sequences": sequences, "wall_s": round(time.perf_counter() - t0, 1),
              "hidden_pct": round(float(np.mean([q["hidden_pct"] for q in sequences])), 2),
              "pipelines": score(outputs, truths)}
    (out_dir / "ablation.json").write_text(json.dumps(result, indent=1) + "\n")
    return result


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def format_table(r: dict[str, Any]) -> str:
    st = r["settings"]
    lines = [f"keyservo ablation: {st['profile']}, {len(r['sequences'])} sequences x {st['frames']} frames, "
             f"occluder {st['occluder']} ({', '.join(q['occluder'] for q in r['sequences'])}), background "
             f"{st['background']}; keypoints hidden by an occluder: {r['hidden_pct']:.2f} %",
             "", "| pipeline | reference | mean_px | rmse_px | failure_pct | detection_pct |",
             "|---|---|---|---|---|---|"]
    for name, by_ref in r["pipelines"].items():
        for ref in ("clean", "truth"):
            m = by_ref[ref]
            lines.append(f"| {name} | {ref} | " + " | ".join(_fmt(m[k]) for k in METRICS) + " |")
    lines += ["", "clean = the clean detector on the unoccluded twin (the paper's protocol); truth = the sim "
              "projection",
              f"recordings and per-pipeline MCAPs: {r['out']}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    settings = parse_settings("keyservo ablation", __doc__.splitlines()[0], AblationSettings, argv)
    try:
        result = run_ablation(settings)
    except ValueError as exc:
        print(f"keyservo ablation: error: {exc}", file=sys.stderr)
        return 2
    if settings.results:
        record_figure(result, settings.results)
    print(json.dumps(result, indent=1) if settings.json else format_table(result))
    return 0


def record_figure(r: dict[str, Any], path: str) -> None:
    """The pipelines' scores against the truth as rows of the figure at ``path`` (keyservo.evaluate.results)."""
    from keyservo.evaluate.results import record

    st = r["settings"]
    note = (f"{st['profile']}, {len(r['sequences'])} sequences of {st['frames']} frames from seed {st['seed']}, "
            f"occluder {st['occluder']}, background {st['background']}; {r['hidden_pct']:.2f} % of the keypoints "
            "hidden by an occluder; scored against the sim truth.")
    record(path, name=Path(path).stem, title=f"Occlusion ablation ({st['background']} background)",
           columns=[("pipeline", "pipeline"), ("mean_px", "mean px"), ("rmse_px", "RMSE px"),
                    ("failure_pct", "failure %"), ("detection_pct", "detection %")],
           rows=[(name, {"pipeline": name, **{k: by_ref["truth"][k] for k in METRICS}})
                 for name, by_ref in r["pipelines"].items()], note=note)


if __name__ == "__main__":
    sys.exit(main())

