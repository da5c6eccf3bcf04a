"""``keyservo arm train NAME``: from a rig file to a trained markerless detector, in one resumable command.

NAME is a built-in rig, a rig file's path, or the name of a rig in the user's rigs folder
(:func:`keyservo.arm.paths.find_rig`). The models folder ``M`` is ``--out DIR``, by default the folder
of the rig file (the rig's own models folder, which :mod:`common.model_paths` searches after
``$KEYSERVO_MODELS``); for a built-in rig, ``models`` in the current folder. The stages:

1. **datagen** into ``M/NAME/data``: the domain-randomised recipe of the shipped Panda detectors, ArUco
   plates on for the labels and the clean twins for the images, in a new random room, light set, camera
   pose and arm material every frame (:mod:`keyservo.data.datagen`; resumable frame by frame);
2. **train** ``M/NAME/detector.pt`` on the clean twins with the ArUco labels
   (:mod:`keyservo.training.detector`; its training state ``M/NAME/train.state.pt`` is written every
   epoch);
3. **eval** on fresh marker-free renders against the sim truth, on the black backdrop, on clutter and in a
   room, with the evaluation seed that no training data uses (:mod:`keyservo.evaluate.detector`);
4. the model card ``M/NAME/detector.md``: the exact command, the data recipe, each stage's wall time, the
   training curve and the accuracy against the acceptance lines (:data:`ACCEPTANCE`).

Each stage's outcome is recorded in ``M/NAME/arm_train.json`` as it ends; running the same command again
(or with ``--resume``) skips what is done, continues the datagen at the first missing frame and the
training at the last whole epoch, and scores again only when the weights changed. A run with another
recipe (frames, config, epochs, seed) in the same folder is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.profiles import PROFILES, Profile
from common.settings import ArgumentParser, SettingsError
from keyservo.arm.paths import find_rig, rigs_dir

PROG = "keyservo arm train"
RECORD = "arm_train.json"
RECORD_FORMAT = "keyservo.ArmTrain/1"
# the default recipe: sized so that the whole run fits 45 minutes on two quiet cores (docs/arm-train.md)
DEFAULT_FRAMES = 3000
DEFAULT_CONFIG = "room-lean-occ3d"
DEFAULT_EPOCHS = 16
DEFAULT_SEED = 31
BACKGROUNDS = ("black", "clutter", "room")
# acceptance of a detector, per background: (within 5 px % at least, mean px at most)
ACCEPTANCE = {"black": (99.0, 1.5), "clutter": (99.0, 2.5), "room": (99.0, 2.5)}
DATAGEN_OPTIONS = {"markers": "on", "removal": "none", "background": "room", "camera_jitter": "on",
                   "light_jitter": "on", "material_jitter": "on"}
# a recipe that reads 3D-occluded twins gets them from the datagen (every twin rendered in 3D: the trainer
# draws its own 2D overlays)
TWIN_OPTIONS = {"occlusion": "on", "render3d_share": 1.0}


def datagen_options(config: str) -> dict[str, Any]:
    """The datagen options of the ``config`` recipe's data."""
    from keyservo.training.detector import RECIPES

    return {**DATAGEN_OPTIONS, **(TWIN_OPTIONS if RECIPES[config].occluded_p > 0 else {})}


class ArmTrainError(SettingsError):
    """A rig, option or earlier run that ``arm train`` cannot use (the message says what to change)."""


@dataclass(frozen=True)
class ArmTrainSettings:
    rig: str
    out: str = ""
    frames: int = DEFAULT_FRAMES
    config: str = DEFAULT_CONFIG
    epochs: int = DEFAULT_EPOCHS
    seed: int = DEFAULT_SEED
    eval_frames: int = 200
    threads: int = 2
    resume: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        from keyservo.training.detector import RECIPES

        if self.config not in RECIPES:
            raise ArmTrainError(f"--config {self.config!r}: choose one of {', '.join(RECIPES)}")
        for name, low in (("frames", 16), ("epochs", 1), ("eval_frames", 1), ("threads", 1)):
            if getattr(self, name) < low:
                raise ArmTrainError(f"--{name.replace('_', '-')} must be at least {low}, got {getattr(self, name)}")
        if self.seed < 0:
            raise ArmTrainError(f"--seed must be >= 0, got {self.seed}")

    def recipe(self) -> dict[str, Any]:
        """What fixes the data and the weights; an earlier run in the same folder must have the same."""
        return {"frames": self.frames, "config": self.config, "epochs": self.epochs, "seed": self.seed,
                **datagen_options(self.config)}


@dataclass(frozen=True)
class Layout:
    """Where a run writes, inside the models folder ``models``."""

    rig: Profile
    models: Path

    @property
    def folder(self) -> Path:
        return self.models / self.rig.name

    @property
    def data(self) -> Path:
        return self.folder / "data"

    @property
    def weights(self) -> Path:
        return self.folder / "detector.pt"

    @property
    def occluded(self) -> Path:
        """The occlusion-trained detector that ``up --inpaint auto`` looks for (``occluded_detector_name``)."""
        from common.model_paths import occluded_detector_name

        return self.models / occluded_detector_name(self.rig.name)

    @property
    def state(self) -> Path:
        return self.folder / "train.state.pt"

    @property
    def record(self) -> Path:
        return self.folder / RECORD


def models_folder(rig: Profile, out: str) -> Path:
    """``--out``, else the rig file's folder, else (a built-in rig) ``models`` in the current folder."""
    if out:
        return Path(out).expanduser().absolute()
    if PROFILES.get(rig.name) is rig:
        return Path("models").absolute()
    return Path(rig.source).parent


# --------------------------------------------------------------------------------------------- the record


def _read_record(layout: Layout, s: ArmTrainSettings) -> dict[str, Any]:
    path = layout.record
    if not path.is_file():
        if s.resume:
            raise ArmTrainError(f"--resume: no earlier run in {layout.folder} ({RECORD} is missing); "
                                "drop --resume to start one")
        return {"format": RECORD_FORMAT, "rig": layout.rig.ref, "recipe": s.recipe(), "stages": {}}
    try:
        rec = json.loads(path.read_text())
    except json.JSONDecodeError:
        raise ArmTrainError(f"{path} is malformed; delete it to start the run's record afresh") from None
    if rec.get("recipe") != s.recipe():
        old = rec.get("recipe") or {}
        diff = next((k for k, v in s.recipe().items() if old.get(k) != v), "recipe")
        raise ArmTrainError(f"{layout.folder} holds a run with another recipe ({diff}: {old.get(diff)!r}, now "
                            f"{s.recipe().get(diff)!r}); pass the same options to continue it, or --out another folder")
    return rec


def _write_record(layout: Layout, rec: dict[str, Any]) -> None:
    from common.dataset import atomic_write_bytes

    atomic_write_bytes(layout.record, (json.dumps(rec, indent=1) + "\n").encode())


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --------------------------------------------------------------------------------------------- stages


def datagen_settings(layout: Layout, s: ArmTrainSettings) -> Any:
    from keyservo.data.datagen import DatagenSettings

    return DatagenSettings(profile=layout.rig.ref, frames=s.frames, seed=s.seed, out=str(layout.data),
                           quiet=not s.progress, **datagen_options(s.config))


def _flag(name: str, value: Any) -> str:
    text = f"{value:g}" if isinstance(value, float) else str(value)
    return f"--{name.replace('_', '-')} {text}"


def datagen_command(layout: Layout, s: ArmTrainSettings) -> str:
    """The ``keyservo datagen`` line the datagen stage runs."""
    return (f"keyservo datagen --profile {layout.rig.ref} --frames {s.frames} --seed {s.seed} --out {layout.data} "
            + " ".join(_flag(k, v) for k, v in datagen_options(s.config).items()))


def train_argv(layout: Layout, s: ArmTrainSettings) -> list[str]:
    """The ``keyservo train detector`` options the training stage runs (``--resume`` added when continuing)."""
    return ["--data", str(layout.data), "--config", s.config, "--variant", "clean", "--labels", "aruco",
            "--epochs", str(s.epochs), "--threads", str(s.threads), "--seed", str(s.seed), "--eval-frames", "0",
            "--out", str(layout.weights), "--state", str(layout.state)]


def _stage_datagen(layout: Layout, s: ArmTrainSettings, rec: dict[str, Any], say: Any) -> None:
    from keyservo.data.datagen import run_datagen

    st = rec["stages"].setdefault("datagen", {"wall_s": 0.0, "done": False})
    if st["done"] and (layout.data / "meta.json").is_file():
        say(f"[1/3] datagen: done ({s.frames} frames in {layout.data})")
        return
    say(f"[1/3] datagen: {s.frames} frames of randomised rooms into {layout.data}")
    t0 = time.perf_counter()
    try:
        summary = run_datagen(datagen_settings(layout, s))
    finally:                                 # an interrupted sitting's time counts too
        st["wall_s"] += time.perf_counter() - t0
        _write_record(layout, rec)
    st.update(done=summary["frames_total"] == s.frames, written=summary["written"],
              s_per_frame=summary["s_per_frame"], command=datagen_command(layout, s))
    _write_record(layout, rec)
    if not st["done"]:
        raise ArmTrainError(f"datagen wrote {summary['frames_total']} of {s.frames} frames; run again to continue")


def _trained_epochs(state: Path) -> int:
    import torch

    if not state.is_file():
        return 0
    return int(torch.load(state, map_location="cpu", weights_only=True).get("epoch", 0))


def _stage_train(layout: Layout, s: ArmTrainSettings, rec: dict[str, Any], say: Any) -> None:
    from keyservo.training.detector import TrainSettings, train

    st = rec["stages"].setdefault("train", {"wall_s": 0.0, "done": False})
    done = _trained_epochs(layout.state)
    if st["done"] and done >= s.epochs and layout.weights.is_file():
        say(f"[2/3] train: done ({s.epochs} epochs, {layout.weights})")
        return
    say(f"[2/3] train: {s.config}, {s.epochs} epochs" + (f", from epoch {done}" if done else ""))
    t0 = time.perf_counter()
    try:
        summary = train(TrainSettings(data=str(layout.data), out=str(layout.weights), state=str(layout.state),
                                      config=s.config, variant="clean", labels="aruco", epochs=s.epochs,
                                      seed=s.seed, resume=done > 0, threads=s.threads, progress=s.progress),
                        train_argv(layout, s))
    finally:                                 # an interrupted sitting's time counts too
        st["wall_s"] += time.perf_counter() - t0
        _write_record(layout, rec)
    st.update(done=True, epochs=summary["epochs"], steps=summary["steps"], final_loss=summary["final_loss"],
              history=summary["history"], params=summary["params"], macs=summary["macs"],
              sha256=_sha256(layout.weights), resumed_from=done or st.get("resumed_from", 0))
    rec["stages"].pop("eval", None)          # new weights: score them again
    _write_record(layout, rec)


def occlusion_trained(config: str) -> bool:
    """Whether the recipe occludes its training frames (and so makes a detector that sees through occluders)."""
    from keyservo.training.detector import RECIPES

    return RECIPES[config].occlude_p > 0 or RECIPES[config].occluded_p > 0


def _occlusion_text(recipe: Any) -> str:
    """How the recipe occludes its training frames, for the model card."""
    if recipe.occluded_p > 0:
        return (f"The recipe reads {recipe.occluded_p:.0%} of the training frames from their 3D-occluded twins "
                "(the same view rendered with 1-4 occluders over the arm) and puts 1-3 2D occluders on "
                f"{recipe.occlude_p:.0%} of the rest")
    return f"The recipe occludes {recipe.occlude_p:.0%} of the training frames with 1-3 2D occluders over the keypoints"


def link_occlusion_model(layout: Layout, s: ArmTrainSettings) -> None:
    """An occlusion-trained detector is the rig's occlusion model too: ``detector_occluded.pt`` links to
    ``detector.pt``, so ``up --inpaint auto`` reads raw frames with it and runs no inpainter; a clean recipe
    removes the link (``auto`` is then the clean detector behind the shipped inpainter)."""
    link = layout.occluded
    if link.is_symlink() or link.exists():
        link.unlink()
    if occlusion_trained(s.config):
        link.symlink_to(layout.weights.name)


def _stage_eval(layout: Layout, s: ArmTrainSettings, rec: dict[str, Any], say: Any) -> None:
    from keyservo.evaluate.detector import EVAL_SEED, EvalSettings, evaluate

    sha = rec["stages"]["train"]["sha256"]
    st = rec["stages"].get("eval")
    if st is None or st.get("sha256") != sha or st.get("frames") != s.eval_frames:
        st = rec["stages"]["eval"] = {"wall_s": 0.0, "sha256": sha, "frames": s.eval_frames, "seed": EVAL_SEED,
                                      "rows": {}}
    for i, bg in enumerate(BACKGROUNDS):
        if bg in st["rows"]:
            continue
        say(f"[3/3] eval {i + 1}/{len(BACKGROUNDS)}: {s.eval_frames} fresh frames on {bg} (seed {EVAL_SEED})")
        t0 = time.perf_counter()
        r = evaluate(EvalSettings(profile=layout.rig.ref, model=str(layout.weights), frames=s.eval_frames,
                                  seed=EVAL_SEED, background=bg, threads=s.threads))
        st["wall_s"] += time.perf_counter() - t0
        st["rows"][bg] = {k: r[k] for k in ("within5_pct", "within10_pct", "mean_px", "rmse_px", "max_px",
                                            "detection_pct", "failure_pct", "ms_p50", "per_keypoint_mean_px")}
        _write_record(layout, rec)


def acceptance(rows: dict[str, dict[str, Any]]) -> dict[str, bool]:
    """Per background: whether the row meets :data:`ACCEPTANCE`."""
    out = {}
    for bg, (within5, mean) in ACCEPTANCE.items():
        r = rows.get(bg)
        out[bg] = bool(r and r["mean_px"] is not None and r["within5_pct"] >= within5 and r["mean_px"] <= mean)
    return out


# --------------------------------------------------------------------------------------------- card and summary


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min"


STAGES = ("datagen", "train", "eval")


def total_s(stages: dict[str, Any]) -> float:
    """The run's wall time: its stages' (every sitting counted)."""
    return sum(stages[k]["wall_s"] for k in STAGES)


def write_card(layout: Layout, s: ArmTrainSettings, rec: dict[str, Any], command: str) -> Path:
    """``M/NAME/detector.md``: the command, the stages and their wall times, the data, the training, the accuracy."""
    from keyservo.training import card
    from keyservo.training.detector import RECIPES

    st = rec["stages"]
    tr, ev, dg = st["train"], st["eval"], st["datagen"]
    recipe = RECIPES[s.config]
    meta = card.read_meta(layout.data)
    rows = ev["rows"]
    ok = acceptance(rows)
    total = total_s(st)
    lines = [
        f"# Keypoint detector: {layout.rig.name}",
        "",
        f"Weights: `{layout.weights.name}` (float16 tensors, {layout.weights.stat().st_size / 1e6:.2f} MB), a "
        f"`services.detect.learned.HeatmapModel` with {len(layout.rig.markers)} keypoints: "
        f"{tr['params'] / 1e6:.2f} M parameters, {tr['macs'] / 1e6:.0f} M multiply-accumulates per frame at "
        f"{recipe.input_size}x{recipe.input_size} input. Rig: `{layout.rig.ref}`. `--detector learned` finds it "
        "in the rig file's folder when it lies there (or under `$KEYSERVO_MODELS`).",
        "",
        *card.command(command),
        "The stages it ran, as commands:",
        "",
        f"    {dg.get('command', datagen_command(layout, s))}",
        f"    {card.command_line('keyservo train detector', train_argv(layout, s))}",
        *(f"    keyservo eval detector --profile {layout.rig.ref} --model {layout.weights} --frames {ev['frames']} "
          f"--seed {ev['seed']} --background {bg} --threads {s.threads}" for bg in BACKGROUNDS),
        "",
        "## Stages",
        "",
        *card.table(["stage", "wall time", "what"], [
            ["datagen", _minutes(dg["wall_s"]), f"{s.frames} frames, {card.fmt(dg.get('s_per_frame'), '.3f')} s a "
             "frame (last sitting)"],
            ["train", _minutes(tr["wall_s"]), f"`{s.config}`, {tr['epochs']} epochs, {tr['steps']} steps of "
             f"{recipe.batch}, loading included"],
            ["eval", _minutes(ev["wall_s"]), f"{ev['frames']} frames on each of {', '.join(BACKGROUNDS)}"],
            ["total", _minutes(total), f"{s.threads} torch thread(s), {card.host()} host with {os.cpu_count()} CPUs"],
        ]),
        "",
        "## Data",
        "",
        f"{s.frames} frames in `{layout.data}`; its meta.json:",
        "",
        "```json",
        json.dumps(meta, indent=1, sort_keys=True),
        "```",
        "",
        "## Training",
        "",
        f"Recipe `{s.config}`, variant `clean`, labels `aruco`, seed {s.seed}:",
        "",
        *([_occlusion_text(recipe) + " and keeps every label, so the detector sees through occluders: it is also "
           f"`{layout.occluded.name}` (a link to `{layout.weights.name}`), which `up --inpaint auto` runs on the "
           "raw frames in place of the inpainter.", ""] if occlusion_trained(s.config) else []),
        "```json",
        json.dumps(dataclasses.asdict(dataclasses.replace(recipe, epochs=s.epochs))),
        "```",
        "",
        *card.table(["epoch", "loss", "heatmap", "offset", "train px", "lr"],
                    [[str(r["epoch"]), f"{r['loss']:.4f}", f"{r['heat']:.4f}", f"{r['offset']:.4f}",
                      f"{r['train_px']:.3f}", f"{r['lr']:.2e}"] for r in tr["history"]], align="---:"),
        "",
        "## Accuracy",
        "",
        f"Fresh marker-free renders at random reachable poses (seed {ev['seed']}, which no training data uses), "
        "against the sim truth. The acceptance line of each row: within 5 px at least "
        + ", ".join(f"{a[0]:g} % and mean at most {a[1]:g} px on {bg}" for bg, a in ACCEPTANCE.items()) + ".",
        "",
        *card.table(["background", "within 5 px %", "within 10 px %", "mean px", "rmse px", "max px", "detection %",
                     "detect p50 ms", "acceptance"],
                    [[bg, card.fmt(r["within5_pct"], ".2f"), card.fmt(r["within10_pct"], ".2f"),
                      card.fmt(r["mean_px"], ".3f"), card.fmt(r["rmse_px"], ".3f"), card.fmt(r["max_px"], ".2f"),
                      card.fmt(r["detection_pct"], ".2f"), card.fmt(r["ms_p50"], ".1f"),
                      "met" if ok[bg] else "not met"] for bg, r in rows.items()], align="---"),
    ]
    return card.write(layout.weights, lines)


def summary_table(layout: Layout, rec: dict[str, Any]) -> str:
    """What the command prints at the end: the stages' wall times, then the accuracy per background."""
    st = rec["stages"]
    rows = st["eval"]["rows"]
    ok = acceptance(rows)
    out = [f"{PROG}: {layout.rig.name} -> {layout.weights}", "",
           f"{'stage':<8} {'wall':>9}"]
    for k in STAGES:
        out.append(f"{k:<8} {_minutes(st[k]['wall_s']):>9}")
    out.append(f"{'total':<8} {_minutes(total_s(st)):>9}")
    out += ["", f"{'background':<10} {'within5 %':>9} {'mean px':>8} {'max px':>7} {'detect %':>8}  acceptance"]
    for bg, r in rows.items():
        limit = ACCEPTANCE[bg]
        mean = r["mean_px"] if r["mean_px"] is not None else float("nan")
        most = r["max_px"] if r["max_px"] is not None else float("nan")
        out.append(f"{bg:<10} {r['within5_pct']:>9.2f} {mean:>8.3f} "
                   f"{most:>7.2f} {r['detection_pct']:>8.2f}  "
                   f"{'met' if ok[bg] else 'NOT met'} (>= {limit[0]:g} %, <= {limit[1]:g} px)")
    out += ["", f"model card: {layout.weights.with_suffix('.md')}"]
    return "\n".join(out)


# --------------------------------------------------------------------------------------------- run


def run(s: ArmTrainSettings, argv: Sequence[str] = ()) -> dict[str, Any]:
    """Every stage not yet done, then the card; returns the run's record (as in ``arm_train.json``)."""
    from keyservo.training import card

    rig = find_rig(s.rig)
    layout = Layout(rig, models_folder(rig, s.out))
    layout.folder.mkdir(parents=True, exist_ok=True)
    rec = _read_record(layout, s)
    _write_record(layout, rec)

    def say(message: str) -> None:
        if s.progress:
            print(message, file=sys.stderr, flush=True)

    _stage_datagen(layout, s, rec, say)
    _stage_train(layout, s, rec, say)
    link_occlusion_model(layout, s)
    _stage_eval(layout, s, rec, say)
    command = card.command_line(PROG, card.reproducing_argv(list(argv)))
    rec["card"] = str(write_card(layout, s, rec, command))
    rec["acceptance"] = acceptance(rec["stages"]["eval"]["rows"])
    _write_record(layout, rec)
    rec["summary"] = summary_table(layout, rec)
    return rec


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="From a rig file to a trained markerless detector: randomised datagen, "
                       "training and the held-out evaluation; re-running continues where a run stopped.")
    p.add_argument("rig", metavar="NAME", help=f"a built-in rig ({', '.join(PROFILES)}), a rig file's path, or the "
                   f"name of a rig in {rigs_dir()} (NAME/NAME.toml)")
    p.add_argument("--out", default="", metavar="DIR", help="the models folder: writes DIR/NAME/detector.pt and its "
                   "card (default: the rig file's folder; for a built-in rig, ./models)")
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help=f"training frames (default {DEFAULT_FRAMES})")
    p.add_argument("--config", default=DEFAULT_CONFIG, metavar="RECIPE",
                   help=f"the train detector recipe (default {DEFAULT_CONFIG})")
    p.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS, help=f"training epochs (default {DEFAULT_EPOCHS})")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"datagen and training seed (default {DEFAULT_SEED})")
    p.add_argument("--eval-frames", type=int, default=200, help="fresh frames per background in the evaluation")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--resume", action="store_true", help="continue the run in the folder (re-running does so too); "
                   "refused when there is none")
    p.add_argument("--no-progress", action="store_true", help="no bars or stage lines")
    p.add_argument("--results", default="", metavar="FILE",
                   help="also write the run as a row of a figure file (e.g. bench/results/arm_train.json)")
    return p


def record_figure(rec: dict[str, Any], rig: str, path: str) -> None:
    """The run as one row, keyed by the rig's name, of the figure file ``path`` (keyservo.evaluate.results)."""
    from keyservo.evaluate.results import record

    st, rows = rec["stages"], rec["stages"]["eval"]["rows"]
    ok = acceptance(rows)
    total = total_s(st)
    cells: dict[str, Any] = {"rig": rig, **{k: _minutes(st[k]["wall_s"]) for k in STAGES},
                             "total": _minutes(total)}
    for bg in BACKGROUNDS:
        r = rows[bg]
        score = f"{r['within5_pct']:.1f} % / {r['mean_px']:.2f} px" if r["mean_px"] is not None else "no detection"
        cells[bg] = score + ("" if ok[bg] else " (not met)")
    record(path, name=Path(path).stem, title="`keyservo arm train`: from a rig file to a scored detector",
           columns=[("rig", "rig"), ("datagen", "datagen"), ("train", "train"), ("eval", "eval"), ("total", "total"),
                    *((bg, f"{bg}: within 5 px / mean") for bg in BACKGROUNDS)],
           rows=[(rig, cells)],
           note="Default options; wall times on the machine named under each row, the accuracy on fresh frames "
                "of a seed no training data uses, against the sim truth. Acceptance: " + ", ".join(
                    f"{bg} ≥ {a[0]:g} % and ≤ {a[1]:g} px" for bg, a in ACCEPTANCE.items()) + ".")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    try:
        s = ArmTrainSettings(rig=args.rig, out=args.out, frames=args.frames, config=args.config, epochs=args.epochs,
                             seed=args.seed, eval_frames=args.eval_frames, threads=args.threads, resume=args.resume,
                             progress=not args.no_progress)
        rec = run(s, argv)
    except ValueError as exc:          # a rig, option, dataset or training state it cannot use
        print(f"{PROG}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    if args.results:
        record_figure(rec, find_rig(args.rig).name, args.results)
    print(rec["summary"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
