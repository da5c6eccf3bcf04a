"""``keyservo train detector``: train the heatmap keypoint detector (:mod:`services.detect.learned`) on a dataset.

The data, the removal decoys and refills and the per-step augmentation are in
:mod:`keyservo.training.detector_data`; this module holds the recipes, the targets and loss, the
training run, the model card and the CLI.

Loss (targets in :class:`services.detect.learned.HeatmapModel`): L = L_focal + λ_off·L_offset, with
L_focal the penalty-reduced focal loss (α = 2, β = 4) over every cell, normalised by the number of
present keypoints, and L_offset the mean L1 offset error (cells) over the 3x3 cells at each present
keypoint. AdamW with a one-cycle (warm-up then cosine) learning rate.

Every epoch writes the weights (``--out``, float16 tensors) and a training state (weights,
optimiser, scheduler, epoch, RNG states, loss history; ``--state``) so ``--resume`` continues
bit-for-bit. A model card (``<out stem>.md``) records the command, the dataset's meta.json, the
wall time, the final loss and, with ``--eval-frames N``, the figures of ``keyservo eval detector``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from common.model_paths import detector_name
from common.settings import ArgumentParser
from keyservo.torch_io import save_detector
from keyservo.torch_threads import torch_threads
from keyservo.training import card
from keyservo.training.detector_data import TrainingSet, augment, load_training_set
from keyservo.training.skeleton import Checkpoint, NumpyRng, Progress, TorchRng, TrainError, count_parameters, run_cli
from services.detect.learned import HeatmapModel, ModelConfig, cells_to_frame, count_macs, decode, frame_to_cells

LABELS = ("aruco", "truth")
STATE_FORMAT = "keyservo.HeatmapDetectorTraining/1"
PROG = "keyservo train detector"

# --------------------------------------------------------------------------------------------- recipes


@dataclass(frozen=True)
class Recipe:
    """One training configuration: the model's shape and the optimisation and augmentation settings."""

    input_size: int = 256         # frames resized to S x S
    widths: tuple[int, ...] = (16, 32, 48, 64, 96)
    blocks: tuple[int, ...] = (1, 2, 2, 1)
    fpn_width: int = 48
    head_width: int = 32
    sigma: float = 1.0            # heatmap target width, cells
    epochs: int = 10              # 10 epochs of 3000 frames: ~1900 steps
    batch: int = 16
    lr: float = 3e-3              # peak one-cycle learning rate
    weight_decay: float = 1e-4
    warmup: float = 0.05          # share of the steps spent warming up
    offset_weight: float = 1.0    # λ_off
    shift_px: int = 8             # translation jitter, input px
    shift_p: float = 0.7
    gain: float = 0.25            # g ∈ [1 − gain, 1 + gain]
    contrast: float = 0.2         # c ∈ [1 − contrast, 1 + contrast]
    bias: float = 0.04            # b ∈ [−bias, bias]
    channel_gain: float = 0.04    # per channel, ∈ [1 − x, 1 + x]
    blur_p: float = 0.3
    blur_sigma: float = 1.0       # σ ∈ [0.3, blur_sigma] input px
    noise: float = 0.02           # noise std ∈ [0, noise]
    jpeg_p: float = 0.0           # chance of a JPEG round trip
    jpeg_quality: tuple[int, int] = (30, 90)
    decoys: float = 1.0           # removal decoys per frame ~ U{0..round(decoys·K)} (marker-removed variants)
    refill_p: float = 0.5         # chance that a marker's removal region is refilled (marker-removed variants)
    occlude_p: float = 0.0        # chance of 1-3 2D occluders over the keypoints, labels kept (keypoint-space recovery)
    occluded_p: float = 0.0       # chance a frame is read from its 3D-occluded twin (datagen --occlusion on)

    def model_config(self, n_keypoints: int, image_wh: tuple[int, int], profile: str, labels: str) -> ModelConfig:
        return ModelConfig(n_keypoints=n_keypoints, input_size=self.input_size, image_size=image_wh,
                           widths=self.widths, blocks=self.blocks, fpn_width=self.fpn_width,
                           head_width=self.head_width, sigma=self.sigma, profile=profile, labels=labels)


# randomised scenes (datagen --background room): a camera's own effects on top of the scene's variety
ROOM = Recipe(epochs=10, channel_gain=0.12, noise=0.03, blur_p=0.4, blur_sigma=1.5, jpeg_p=0.3)
# `room` on a narrower, shallower net: 145 M multiply-accumulates at 256² against 328 M (half the time a frame)
ROOM_FAST = replace(ROOM, widths=(16, 24, 32, 48, 64), blocks=(1, 1, 1, 1), fpn_width=32, head_width=24)
RECIPES: dict[str, Recipe] = {
    "default": Recipe(),
    # planar3-sized smoke test: a tiny net at 128 px that learns in seconds on one core
    "smoke": Recipe(input_size=128, widths=(8, 16, 24, 32, 32), blocks=(1, 1, 1, 1), fpn_width=24, head_width=16,
                    epochs=16, batch=8, lr=4e-3, shift_px=4, blur_p=0.2),
    "room": ROOM,
    "room-fast": ROOM_FAST,
    # the default panda-3j5kp detector: `room-fast` with `room`'s 32-channel head, trained twice as long
    # (155 M multiply-accumulates at 256²)
    "room-lean": replace(ROOM_FAST, head_width=32, epochs=20),
    # `room-lean` that also sees through occluders: 2D overlays on 40 % of the frames, every label kept, so one
    # network reads clean and occluded frames (the default of `keyservo arm train`)
    "room-lean-occ": replace(ROOM_FAST, head_width=32, epochs=20, occlude_p=0.4),
    # `room-lean` on a dataset with 3D-occluded twins (datagen --markers on --occlusion on): 40 % of the frames are
    # read from the twin the scene rendered with occluders over the arm, and 2D overlays go on 30 % of the rest
    # (the default of `keyservo arm train`)
    "room-lean-occ3d": replace(ROOM_FAST, head_width=32, epochs=20, occlude_p=0.3, occluded_p=0.4),
}


@dataclass(frozen=True)
class TrainSettings:
    data: str
    out: str = ""                 # default models/<profile>/detector.pt under the current folder
    state: str = ""               # default runs/train_detector/<profile>-<out stem>.state.pt
    config: str = "default"
    variant: str = "images"
    labels: str = "aruco"
    decoy_removal: str = "auto"   # the removal that paints decoys: auto, none, telea or MODULE:FUNC
    refill: bool = True           # refill removal regions (recipe.refill_p) on marker-removed variants
    epochs: int | None = None     # default: the recipe's
    seed: int = 0
    resume: bool = False
    stop_after: int | None = None  # train at most this many epochs in this run (--resume continues)
    eval_frames: int = 0
    threads: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        if self.config not in RECIPES:
            raise TrainError(f"--config {self.config!r}: choose one of {', '.join(RECIPES)}")
        if self.labels not in LABELS:
            raise TrainError(f"--labels {self.labels!r}: choose one of {', '.join(LABELS)}")
        if self.epochs is not None and self.epochs < 1:
            raise TrainError(f"--epochs must be at least 1, got {self.epochs}")
        if self.stop_after is not None and self.stop_after < 1:
            raise TrainError(f"--stop-after must be at least 1, got {self.stop_after}")
        if self.variant in ("", ".", "..") or "/" in self.variant:
            raise TrainError(f"--variant {self.variant!r} must name an image folder of the dataset")


# --------------------------------------------------------------------------------------------- targets and loss


def make_targets(xy: np.ndarray, known: np.ndarray, config: ModelConfig, image_wh: tuple[int, int]
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Heatmap and offset targets for labels (B, K, 2) frame px.

    Returns (heat (B, K, h, w), channel mask (B, K): label known, present (B, K): inside the frame,
    centre cell coordinates (B, K, 2), nearest cell (B, K, 2) int). A known keypoint outside the frame
    gets an all-zero heatmap; an unknown one is masked out of the loss.
    """
    n = config.grid
    w, h = image_wh
    inside = known & (xy[..., 0] >= -0.5) & (xy[..., 0] <= w - 0.5) & (xy[..., 1] >= -0.5) & (xy[..., 1] <= h - 0.5)
    c = frame_to_cells(np.where(inside[..., None], xy, 0.0), config, image_wh)
    near = np.clip(np.rint(c), 0, n - 1).astype(np.int64)
    ct = torch.from_numpy(c).float()
    g = torch.arange(n, dtype=torch.float32)
    gx = torch.exp(-(g.view(1, 1, n) - ct[..., 0:1]) ** 2 / (2 * config.sigma ** 2))       # (B, K, n)
    gy = torch.exp(-(g.view(1, 1, n) - ct[..., 1:2]) ** 2 / (2 * config.sigma ** 2))
    heat = gy[..., :, None] * gx[..., None, :]
    pres = torch.from_numpy(inside)
    heat = heat * pres[..., None, None]
    nt = torch.from_numpy(near)
    bi, ki = torch.nonzero(pres, as_tuple=True)
    heat[bi, ki, nt[bi, ki, 1], nt[bi, ki, 0]] = 1.0
    return heat, torch.from_numpy(known), pres, ct, nt


def focal_loss(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, n_pos: torch.Tensor) -> torch.Tensor:
    """Penalty-reduced focal loss (CenterNet): −Σ[(1−p)² log p at peaks; (1−Y)⁴ p² log(1−p) elsewhere] / n_pos."""
    logp = F.logsigmoid(logits)
    log1mp = F.logsigmoid(-logits)
    p = logp.exp()
    pos = target.eq(1.0).float()
    loss = pos * (1 - p) ** 2 * logp + (1 - pos) * (1 - target) ** 4 * p ** 2 * log1mp
    loss = loss * mask[..., None, None]
    return -loss.sum() / n_pos.clamp_min(1.0)


def offset_loss(offsets: torch.Tensor, centre: torch.Tensor, near: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """Mean L1 (cells) of the predicted offsets against (cx − j, cy − i) on the 3x3 cells at each present keypoint."""
    b, k2, h, w = offsets.shape
    bi, ki = torch.nonzero(present, as_tuple=True)
    if bi.numel() == 0:
        return offsets.sum() * 0.0
    d = torch.arange(-1, 2)
    ii = (near[bi, ki, 1][:, None, None] + d[None, :, None]).clamp(0, h - 1).expand(-1, 3, 3)
    jj = (near[bi, ki, 0][:, None, None] + d[None, None, :]).clamp(0, w - 1).expand(-1, 3, 3)
    bb, kk = bi[:, None, None].expand(-1, 3, 3), ki[:, None, None].expand(-1, 3, 3)
    ox = offsets[bb, 2 * kk, ii, jj]
    oy = offsets[bb, 2 * kk + 1, ii, jj]
    tx = centre[bi, ki, 0][:, None, None] - jj.float()
    ty = centre[bi, ki, 1][:, None, None] - ii.float()
    return ((ox - tx).abs() + (oy - ty).abs()).mean() / 2.0


# --------------------------------------------------------------------------------------------- training


def _normalise(batch: np.ndarray, config: ModelConfig) -> torch.Tensor:
    x = torch.from_numpy(batch).permute(0, 3, 1, 2)
    mean = torch.tensor(config.mean).view(1, 3, 1, 1)
    std = torch.tensor(config.std).view(1, 3, 1, 1)
    return ((x - mean) / std).contiguous()


def batch_loss(net: HeatmapModel, batch: np.ndarray, labels: np.ndarray, known: np.ndarray,
               image_wh: tuple[int, int], offset_weight: float) -> tuple[torch.Tensor, float, float, np.ndarray]:
    """(loss, heatmap term, offset term, px errors) on an augmented batch.

    The px errors are the decoded estimates against the labels (frame px) of the present keypoints.
    """
    config = net.config
    heat, mask, present, centre, near = make_targets(labels, known, config, image_wh)
    logits, offsets = net(_normalise(batch, config))
    lh = focal_loss(logits, heat, mask.float(), present.sum().float())
    lo = offset_loss(offsets, centre, near, present)
    with torch.no_grad():
        cells, _ = decode(logits.detach().numpy(), offsets.detach().numpy())
        err = np.linalg.norm(cells_to_frame(cells, config, image_wh) - labels, axis=-1)
        pres = present.numpy()
    return lh + offset_weight * lo, lh.item(), lo.item(), err[pres]


@dataclass
class Plan:
    """What a run works on: the recipe, the epoch count, the frames, the model config and where it writes."""

    recipe: Recipe
    epochs: int
    ds: TrainingSet
    config: ModelConfig
    out: Path
    state: Path

    @property
    def steps_per_epoch(self) -> int:
        return len(self.ds.xy) // self.recipe.batch


def make_plan(settings: TrainSettings) -> Plan:
    """Read the dataset (:func:`~keyservo.training.detector_data.load_training_set`) and settle the output paths."""
    recipe = RECIPES[settings.config]
    ds = load_training_set(settings.data, settings.variant, settings.labels, recipe.input_size,
                           decoys=recipe.decoys, decoy_removal=settings.decoy_removal,
                           keep_masks=recipe.refill_p > 0 and settings.refill,
                           occluded=recipe.occluded_p > 0, seed=settings.seed, progress=settings.progress)
    n, k = ds.xy.shape[:2]
    if n < recipe.batch:
        raise TrainError(f"{settings.data} has {n} frames; the {settings.config!r} recipe needs at least "
                         f"{recipe.batch} (one batch)")
    profile = ds.profile
    if not settings.out and not profile:
        raise TrainError(f"{settings.data} has no meta.json naming its profile; pass --out PATH for the weights")
    out = Path(settings.out) if settings.out else Path("models") / detector_name(profile)
    state = Path(settings.state) if settings.state else \
        Path("runs") / "train_detector" / f"{profile or 'unknown'}-{out.stem}.state.pt"
    config = recipe.model_config(k, ds.image_wh, profile, settings.labels)
    return Plan(recipe, settings.epochs or recipe.epochs, ds, config, out, state)


@dataclass
class Fit:
    """The network, its optimiser and schedule and the numpy RNG of the data order and augmentation."""

    model: HeatmapModel
    opt: torch.optim.Optimizer
    sched: Any
    rng: np.random.Generator

    @classmethod
    def build(cls, plan: Plan, seed: int) -> Fit:
        r = plan.recipe
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        model = HeatmapModel(plan.config)
        opt = torch.optim.AdamW(model.parameters(), lr=r.lr, weight_decay=r.weight_decay)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=r.lr, total_steps=plan.epochs * plan.steps_per_epoch,
                                                    pct_start=r.warmup, anneal_strategy="cos",
                                                    div_factor=20.0, final_div_factor=200.0)
        return cls(model, opt, sched, rng)

    def checkpoint(self, path: Path) -> Checkpoint:
        """The training state file: weights, optimiser, scheduler and both RNG states."""
        return Checkpoint(path, {"model": self.model, "optimizer": self.opt, "scheduler": self.sched,
                                 "numpy_rng": NumpyRng(self.rng), "torch_rng": TorchRng()})


def train(settings: TrainSettings, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Train (or resume) and write the weights, the training state and the model card; returns a summary.

    Uses ``settings.threads`` torch threads while it runs (the caller's count is restored).
    """
    with torch_threads(settings.threads):
        return _train(settings, argv)


def _train(settings: TrainSettings, argv: Sequence[str] | None) -> dict[str, Any]:
    t_start = time.perf_counter()
    plan = make_plan(settings)
    fit = Fit.build(plan, settings.seed)
    ckpt = fit.checkpoint(plan.state)
    start_epoch, history, wall_before = 0, [], 0.0
    if settings.resume:
        st = ckpt.resume({"format": STATE_FORMAT, "config": plan.config.to_dict(), "epochs": plan.epochs},
                         missing=f"--resume: no training state at {plan.state}; drop --resume to start afresh "
                                 "or pass --state PATH", mismatch=_another_recipe)
        assert st is not None                 # a missing file raised
        start_epoch, history, wall_before = st["epoch"], st["history"], st["wall_s"]
    spe = plan.steps_per_epoch
    bar = Progress(settings.progress).bar(plan.epochs * spe, f"train {plan.ds.profile or 'detector'}",
                                          initial=start_epoch * spe)
    t_run = time.perf_counter()
    last = plan.epochs if settings.stop_after is None else min(plan.epochs, start_epoch + settings.stop_after)
    for epoch in range(start_epoch, last):
        history.append(_epoch(fit, plan, epoch, bar))
        wall = wall_before + time.perf_counter() - t_run
        save_detector(plan.out, fit.model, half=True)
        ckpt.save(format=STATE_FORMAT, config=plan.config.to_dict(), epoch=epoch + 1, epochs=plan.epochs,
                  history=history, wall_s=wall)
    bar.close()
    summary = _summary(plan, fit.model, history, wall_before + time.perf_counter() - t_run, t_run - t_start)
    if settings.eval_frames > 0:
        from keyservo.evaluate.detector import EvalSettings, evaluate
        if not plan.ds.profile:
            raise TrainError("--eval-frames needs the dataset's meta.json to name its profile")
        summary["eval"] = evaluate(EvalSettings(profile=dataset_rig(plan.ds.meta), model=str(plan.out),
                                                frames=settings.eval_frames, threads=settings.threads))
    write_model_card(plan.out, settings, plan.recipe, plan.ds.meta, summary, argv)
    return summary


def dataset_rig(meta: dict[str, Any]) -> str:
    """What ``--profile`` takes for a dataset's rig: its built-in name, or the rig file that datagen recorded in
    meta.json's ``rig`` (a rig that is not built in); TrainError when that file is gone."""
    from common.profiles import PROFILES

    name, rig = str(meta.get("profile", "")), meta.get("rig")
    if name in PROFILES and not rig:
        return name
    if not rig:
        raise TrainError(f"the dataset's rig {name!r} is not built in and its meta.json names no rig file; "
                         "evaluate with keyservo eval detector --profile RIG.toml instead")
    if not Path(rig).is_file():
        raise TrainError(f"the dataset's rig file {rig} (meta.json's rig) is gone; put it back or evaluate with "
                         "keyservo eval detector --profile RIG.toml")
    return str(rig)


def _another_recipe(path: Path, state: dict[str, Any]) -> str:
    return (f"--resume: {path} was made with another model config or epoch count ({state.get('epochs')} epochs); "
            "use the same --config/--epochs or drop --resume")


def _epoch(fit: Fit, plan: Plan, epoch: int, bar: Any) -> dict[str, float]:
    """One pass over the frames in a fresh order; the epoch's mean losses, train px error and final lr."""
    recipe, ds, n = plan.recipe, plan.ds, plan.steps_per_epoch
    fit.model.train()
    order = fit.rng.permutation(len(ds.xy))
    sums = dict.fromkeys(("loss", "heat", "offset"), 0.0)
    errs: list[np.ndarray] = []
    for step in range(n):
        idx = order[step * recipe.batch:(step + 1) * recipe.batch]
        batch, labels = augment(ds.images[idx], ds.xy[idx], ds.known[idx], recipe, ds.image_wh, fit.rng,
                                None if ds.masks is None else ds.masks[idx],
                                None if ds.occluded is None else ds.occluded[idx])
        loss, lh, lo, err = batch_loss(fit.model, batch, labels, ds.known[idx], ds.image_wh, recipe.offset_weight)
        errs.append(err)
        fit.opt.zero_grad(set_to_none=True)
        loss.backward()
        fit.opt.step()
        fit.sched.step()
        sums["loss"] += loss.item()
        sums["heat"] += lh
        sums["offset"] += lo
        bar.update(1)
        bar.set_postfix(epoch=f"{epoch + 1}/{plan.epochs}", loss=f"{loss.item():.4f}",
                        px=f"{np.concatenate(errs).mean():.2f}")
    rec = {key: v / n for key, v in sums.items()}
    rec.update(epoch=epoch + 1, train_px=float(np.concatenate(errs).mean()), lr=float(fit.sched.get_last_lr()[0]))
    return rec


def _summary(plan: Plan, model: HeatmapModel, history: list[dict[str, float]], wall_s: float,
             load_s: float) -> dict[str, Any]:
    n, k = plan.ds.xy.shape[:2]
    return {
        "out": str(plan.out), "state": str(plan.state), "frames": n, "keypoints": k, "epochs": plan.epochs,
        "steps": plan.epochs * plan.steps_per_epoch, "wall_s": wall_s, "load_s": load_s,
        "params": count_parameters(model), "macs": count_macs(model),
        "final_loss": history[-1]["loss"] if history else None, "history": history,
        "decoy_removal": plan.ds.decoy_removal, "refill": plan.ds.masks is not None,
    }


# --------------------------------------------------------------------------------------------- model card


def write_model_card(out: Path, settings: TrainSettings, recipe: Recipe, meta: dict[str, Any],
                     summary: dict[str, Any], argv: Sequence[str] | None) -> Path:
    """``<out stem>.md``: the weights, the command and recipe, the data, the training and (if run) the accuracy."""
    cmd = card.command_line(PROG, card.reproducing_argv(argv or []))
    lines = [
        f"# Keypoint detector: {meta.get('profile', '?')}",
        "",
        f"Weights: `{out.name}` (float16 tensors, {out.stat().st_size / 1e6:.2f} MB), "
        f"a `services.detect.learned.HeatmapModel` with {summary['keypoints']} keypoints: "
        f"{summary['params'] / 1e6:.2f} M parameters, {summary['macs'] / 1e6:.0f} M multiply-accumulates "
        f"per frame at {recipe.input_size}x{recipe.input_size} input.",
        "",
        *card.command(cmd.strip()),
        f"Recipe `{settings.config}`, variant `{settings.variant}`, labels `{settings.labels}`, seed {settings.seed}, "
        f"{summary['epochs']} epochs of {summary['frames'] // recipe.batch} steps (batch {recipe.batch}), "
        f"peak lr {recipe.lr}. Removal decoys: "
        + (f"up to {round(recipe.decoys * summary['keypoints'])} a frame, painted by `{summary['decoy_removal']}`."
           if summary["decoy_removal"] != "none" else "none.")
        + (f" Removal regions refilled with chance {recipe.refill_p}." if summary["refill"] else ""),
        "",
        "```json",
        json.dumps(dataclasses.asdict(recipe)),
        "```",
        "",
        "## Data",
        "",
        f"{summary['frames']} frames from `{settings.data}`; its meta.json:",
        "",
        "```json",
        json.dumps(meta, indent=1, sort_keys=True),
        "```",
        "",
        *_card_training(settings, summary),
        *_card_accuracy(out, summary.get("eval")),
    ]
    return card.write(out, lines)


def _card_training(settings: TrainSettings, summary: dict[str, Any]) -> list[str]:
    h = summary["history"]
    rows = [[str(r["epoch"]), f"{r['loss']:.4f}", f"{r['heat']:.4f}", f"{r['offset']:.4f}", f"{r['train_px']:.3f}",
             f"{r['lr']:.2e}"] for r in h]
    return [
        "## Training",
        "",
        f"Wall time {summary['wall_s'] / 60:.1f} min training ({summary['load_s']:.0f} s loading) on "
        f"{settings.threads} CPU threads (torch {torch.__version__}). Final training loss "
        f"{summary['final_loss']:.4f}; final mean training error {h[-1]['train_px']:.3f} px "
        "(augmented batches, against the labels).",
        "",
        "Per epoch, on the augmented training batches: the loss, its heatmap and offset (cells) terms,",
        "and the mean px error of the decoded keypoints against the labels.",
        "",
        *card.table(["epoch", "loss", "heatmap", "offset", "train px", "lr"], rows, align="---:"),
    ]


def _card_accuracy(out: Path, ev: dict[str, Any] | None) -> list[str]:
    """The ``## Accuracy`` section from ``keyservo eval detector``'s figures (nothing without them)."""
    if not ev:
        return []
    figures = [card.fmt(ev[key], spec) for key, spec in (
        ("within5_pct", ".2f"), ("within10_pct", ".2f"), ("mean_px", ".3f"), ("rmse_px", ".3f"), ("max_px", ".2f"),
        ("detection_pct", ".2f"), ("failure_pct", ".2f"), ("ms_p50", ".1f"))]
    return [
        "",
        "## Accuracy",
        "",
        f"`keyservo eval detector --profile {ev['profile']} --model {out} --frames {ev['frames']} "
        f"--seed {ev['seed']}`: fresh marker-free renders at random reachable poses, against the sim truth.",
        "",
        *card.table(["within 5 px %", "within 10 px %", "mean px", "rmse px", "max px", "detection %", "failure %",
                "detect p50 ms"], [figures], align="---:"),
        "",
        "Mean px per keypoint: " + ", ".join(card.fmt(v, ".3f") for v in ev["per_keypoint_mean_px"]) + ".",
    ]


# --------------------------------------------------------------------------------------------- CLI


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Train the heatmap keypoint detector.")
    p.add_argument("--data", required=True, metavar="DIR", help="a `keyservo datagen` folder")
    p.add_argument("--out", default="", metavar="PATH",
                   help="weights file (default models/<profile>/detector.pt in the current folder)")
    p.add_argument("--state", default="", metavar="PATH",
                   help="training state for --resume (default runs/train_detector/<profile>-<out stem>.state.pt)")
    p.add_argument("--config", default="default", choices=sorted(RECIPES))
    p.add_argument("--variant", default="images", help="image folder: images, clean, removed_telea, ...")
    p.add_argument("--labels", default="aruco", choices=LABELS,
                   help="aruco: the dataset's keypoints (v=0 ignored); truth: the sim truth")
    p.add_argument("--decoy-removal", default="auto", metavar="SPEC",
                   help="removal that paints decoy traces: auto (the variant's own), none, telea or MODULE:FUNC")
    p.add_argument("--no-refill", action="store_true", help="do not refill the removal regions")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from the training state")
    p.add_argument("--stop-after", type=int, default=None, metavar="N",
                   help="train at most N epochs in this run; --resume continues")
    p.add_argument("--eval-frames", type=int, default=0, metavar="N",
                   help="after training, score N fresh frames (keyservo eval detector) into the model card")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(_parser(), _run, argv)


def _run(args: argparse.Namespace, argv: list[str]) -> int:
    settings = TrainSettings(data=args.data, out=args.out, state=args.state, config=args.config,
                             variant=args.variant, labels=args.labels, decoy_removal=args.decoy_removal,
                             refill=not args.no_refill, epochs=args.epochs, seed=args.seed,
                             resume=args.resume, stop_after=args.stop_after, eval_frames=args.eval_frames,
                             threads=args.threads, progress=not args.no_progress)
    summary = train(settings, argv)
    line = (f"wrote {summary['out']} ({summary['epochs']} epochs, {summary['wall_s'] / 60:.1f} min, "
            f"final loss {summary['final_loss']:.4f})")
    if "eval" in summary:
        ev = summary["eval"]
        line += (f"; eval {ev['frames']} frames: within5 {card.fmt(ev['within5_pct'], '.2f')} % within10 "
                 f"{card.fmt(ev['within10_pct'], '.2f')} % mean {card.fmt(ev['mean_px'], '.3f')} px")
    print(line)
    return 0


__all__ = ["LABELS", "RECIPES", "Recipe", "TrainError", "TrainSettings", "batch_loss", "focal_loss", "main",
           "make_targets", "offset_loss", "train"]


if __name__ == "__main__":
    sys.exit(main())
