"""``keyservo train marker-inpainter``: train the marker inpainter on marker-free robot images.

Data: ``DIR/images/*.png`` from ``keyservo datagen --markers off`` (BGR, black background). Every
20th image is held out for validation. Each training sample is a ``crop x crop`` window centred
(± crop/4) on a random arm pixel, with a random hole mask from :func:`keyservo.data.masks.random_mask`
(marker quads centred on arm pixels, LaMa strokes, LaMa boxes).

Loss, with ``Î`` the network output, ``I`` the target, ``M`` the hole, ``C = M Î + (1 − M) I`` the
composite and ``D`` the hole dilated by 2 px::

    L = w_hole · Σ M |Î − I| / Σ M  +  w_valid · Σ (1 − M) |Î − I| / Σ (1 − M)
        + w_grad · Σ D |∇C − ∇I| / Σ D  +  w_mse · Σ M (Î − I)² / Σ M

(per-pixel means over the three channels; ``∇`` is the forward difference along x and y, which
weights the silhouettes and plate edges that Telea smears). Adam, cosine learning rate with a
linear warm-up. One checkpoint per epoch (model, optimiser, step, history, wall time); the
data order of epoch ``e`` depends only on ``(seed, e)``, so ``--resume`` gives the same weights as
an uninterrupted run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from common.model_paths import MARKER_INPAINTER
from keyservo.data.marker_net import InpainterConfig, MarkerInpainter
from keyservo.data.marker_removal import MarkerRemover
from keyservo.data.masks import MaskSettings, random_mask
from keyservo.evaluate.image_metrics import psnr_from_mse
from keyservo.evaluate.marker_removal import evaluate, format_table
from keyservo.torch_io import save_marker_inpainter
from keyservo.torch_threads import torch_threads
from keyservo.training import card
from keyservo.training.skeleton import (
    Checkpoint,
    Progress,
    TrainError,
    TrainResult,
    add_resume_args,
    count_parameters,
    run_cli,
    set_lr,
    smooth,
    trainer_parser,
    warmup_cosine,
)

DEFAULT_OUT = Path("models") / MARKER_INPAINTER   # the training output, under the current folder
FOREGROUND_LEVEL = 10        # a pixel whose largest channel exceeds this is arm, not background
VAL_EVERY = 20               # every 20th image is a validation image
PROG = "keyservo train marker-inpainter"
LOOSE = ("epochs", "threads")    # config entries that may change between a run and its resumption

@dataclass(frozen=True)
class TrainConfig:
    name: str = "default"
    widths: tuple[int, ...] = (8, 16, 32, 64, 96)
    ffc_blocks: int = 2
    crop: int = 96
    epochs: int = 10
    crops_per_epoch: int = 5120
    batch: int = 16
    lr: float = 1e-3
    lr_final: float = 0.02          # final learning rate as a share of lr
    warmup_steps: int = 100
    w_hole: float = 6.0
    w_valid: float = 1.0
    w_grad: float = 3.0
    w_mse: float = 0.0
    max_images: int = 0             # 0: every image in DIR/images
    val_crops: int = 256
    threads: int = 2
    masks: MaskSettings = field(default_factory=MaskSettings)

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.crops_per_epoch < 1 or self.batch < 1 or self.val_crops < 1:
            raise TrainError("need epochs >= 0, crops_per_epoch >= 1, batch >= 1, val_crops >= 1")
        if not (self.lr > 0 and 0 < self.lr_final <= 1):
            raise TrainError("need lr > 0 and 0 < lr_final <= 1")
        if not 1 <= self.threads <= 2:
            raise TrainError(f"threads must be 1 or 2 (the CPU is shared), got {self.threads}")
        self.model_config()  # validates widths / crop

    def model_config(self) -> InpainterConfig:
        return InpainterConfig(widths=tuple(self.widths), ffc_blocks=self.ffc_blocks, crop=self.crop)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["widths"] = list(self.widths)
        return d


CONFIGS: dict[str, TrainConfig] = {
    # a few seconds: the test suite's recipe
    "smoke": TrainConfig(name="smoke", widths=(8, 16, 32), ffc_blocks=1, crop=64, epochs=2, crops_per_epoch=96,
                         batch=8, warmup_steps=2, max_images=0, val_crops=16, lr=3e-3,
                         masks=MaskSettings(quad_min=12.0, quad_max=28.0, max_len=20.0, max_width=10,
                                            box_min=6, box_max=20)),
    # the committed weights: about 20 minutes on 2 cores
    "default": TrainConfig(),
}


# --------------------------------------------------------------------------------------------- data


@dataclass
class ArmImage:
    """The arm's bounding box of one image (outside it the frame is black) and its arm pixels."""

    pixels: np.ndarray      # (h, w, 3) uint8, the bounding-box crop
    x0: int
    y0: int
    fg: np.ndarray          # (N, 2) int32 (x, y) frame coordinates of arm pixels


def load_arm_images(paths: list[Path]) -> list[ArmImage]:
    """Read images and keep only their arm bounding boxes (lossless on a black background)."""
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise TrainError(f"cannot read {p}")
        fg = img.max(axis=2) > FOREGROUND_LEVEL
        ys, xs = np.nonzero(fg)
        if len(ys) == 0:
            continue
        y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
        box = img[y0:y1, x0:x1]
        inside = (img.sum(axis=2) > 0)
        if inside[:y0].any() or inside[y1:].any() or inside[:, :x0].any() or inside[:, x1:].any():
            box, y0, x0 = img, 0, 0    # not a black background: keep the whole frame
        out.append(ArmImage(np.ascontiguousarray(box), x0, y0, np.column_stack([xs, ys]).astype(np.int32)))
    return out


def extract(image: ArmImage, cx: int, cy: int, size: int) -> np.ndarray:
    """The ``size x size`` frame window with top-left (cx - size/2, cy - size/2); black outside the box."""
    out = np.zeros((size, size, 3), np.uint8)
    x, y = cx - size // 2, cy - size // 2
    h, w = image.pixels.shape[:2]
    sx0, sy0 = max(x, image.x0), max(y, image.y0)
    sx1, sy1 = min(x + size, image.x0 + w), min(y + size, image.y0 + h)
    if sx0 < sx1 and sy0 < sy1:
        out[sy0 - y:sy1 - y, sx0 - x:sx1 - x] = image.pixels[sy0 - image.y0:sy1 - image.y0,
                                                            sx0 - image.x0:sx1 - image.x0]
    return out


def sample_batch(images: list[ArmImage], rng: np.random.Generator, n: int, size: int,
                 masks: MaskSettings) -> tuple[np.ndarray, np.ndarray]:
    """``n`` crops (n, size, size, 3) uint8 centred near random arm pixels and their masks (n, size, size)."""
    crops = np.empty((n, size, size, 3), np.uint8)
    holes = np.empty((n, size, size), np.uint8)
    for i in range(n):
        im = images[int(rng.integers(len(images)))]
        cx, cy = im.fg[int(rng.integers(len(im.fg)))] + rng.integers(-size // 4, size // 4 + 1, 2)
        crops[i] = extract(im, int(cx), int(cy), size)
        holes[i] = random_mask(rng, (size, size), masks, foreground=crops[i].max(axis=2) > FOREGROUND_LEVEL)
    return crops, holes


def to_tensors(crops: np.ndarray, holes: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.from_numpy(crops).permute(0, 3, 1, 2).float().div_(255.0)
    m = torch.from_numpy(holes).unsqueeze(1).float()
    return x.contiguous(memory_format=torch.channels_last), m.contiguous(memory_format=torch.channels_last)


def split_images(data: Path, max_images: int) -> tuple[list[Path], list[Path]]:
    folder = data / "images"
    paths = sorted(folder.glob("*.png"))
    if not paths:
        raise TrainError(f"{folder} has no PNG images; make them with `keyservo datagen --markers off --out {data}`")
    meta = data / "meta.json"
    if meta.is_file():
        markers = json.loads(meta.read_text()).get("markers")
        if markers not in (None, "off"):
            raise TrainError(f"{data} was made with markers {markers!r}; train on a `--markers off` folder")
    if max_images:
        paths = paths[:max_images]
    val = paths[::VAL_EVERY]
    train = [p for i, p in enumerate(paths) if i % VAL_EVERY]
    if not train:
        raise TrainError(f"{folder}: need at least 2 images (one is held out for validation)")
    return train, val


# --------------------------------------------------------------------------------------------- loss


def inpaint_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                 cfg: TrainConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted loss of the module docstring and its parts."""
    eps = 1e-6
    valid = 1.0 - mask
    err = (pred - target).abs().mean(dim=1, keepdim=True)
    hole = (err * mask).sum() / (mask.sum() + eps)
    rest = (err * valid).sum() / (valid.sum() + eps)
    comp = mask * pred + valid * target
    near = F.max_pool2d(mask, 5, stride=1, padding=2)
    gx = ((comp[..., :, 1:] - comp[..., :, :-1]) - (target[..., :, 1:] - target[..., :, :-1])).abs().mean(1, True)
    gy = ((comp[..., 1:, :] - comp[..., :-1, :]) - (target[..., 1:, :] - target[..., :-1, :])).abs().mean(1, True)
    grad = ((gx * near[..., :, 1:]).sum() + (gy * near[..., 1:, :]).sum()) / (2 * near.sum() + eps)
    sq = (((pred - target) ** 2).mean(dim=1, keepdim=True) * mask).sum() / (mask.sum() + eps)
    total = cfg.w_hole * hole + cfg.w_valid * rest + cfg.w_grad * grad + cfg.w_mse * sq
    return total, {"hole": hole.item(), "valid": rest.item(), "grad": grad.item(), "mse": sq.item()}


# --------------------------------------------------------------------------------------------- validation


@dataclass
class ValSet:
    crops: np.ndarray
    holes: np.ndarray
    telea_psnr: float


def make_val_set(images: list[ArmImage], cfg: TrainConfig, seed: int) -> ValSet:
    """Fixed validation crops with marker-quad masks only (the run-time case) and Telea's score on them."""
    quads = replace(cfg.masks, p_quads=1.0, p_strokes=0.0, p_boxes=0.0, max_quads=2)
    crops, holes = sample_batch(images, np.random.default_rng([seed, 1_000_003]), cfg.val_crops, cfg.crop, quads)
    se, n = 0.0, 0
    for c, h in zip(crops, holes):
        t = cv2.inpaint(c, h, 3, cv2.INPAINT_TELEA)
        d = t[h > 0].astype(np.float64) - c[h > 0]
        se += float((d * d).sum())
        n += d.size
    return ValSet(crops, holes, psnr_from_mse(se / max(n, 1)))


@torch.inference_mode()
def validate(model: MarkerInpainter, val: ValSet, batch: int) -> dict[str, float]:
    """Pooled PSNR inside the holes of the fixed validation crops (8-bit rounding as at run time)."""
    model.eval()
    se, n, l1 = 0.0, 0, 0.0
    for i in range(0, len(val.crops), batch):
        x, m = to_tensors(val.crops[i:i + batch], val.holes[i:i + batch])
        pred = model(x, m).mul(255.0).round().clamp(0, 255)
        d = (pred - x * 255.0) * m
        se += float((d * d).sum())
        l1 += float(d.abs().sum())
        n += int(m.sum()) * 3
    model.train()
    return {"val_psnr": psnr_from_mse(se / max(n, 1)), "val_l1": l1 / max(n, 1), "val_telea_psnr": val.telea_psnr}


# --------------------------------------------------------------------------------------------- training


def train(data: Path | str, cfg: TrainConfig, *, out: Path | str = DEFAULT_OUT, seed: int = 0,
          resume: bool = False, checkpoint: Path | str | None = None, progress: bool = True,
          command: str = "", eval_dirs: Sequence[Path | str] = (), stop_after: int | None = None) -> TrainResult:
    """Train, checkpoint every epoch, write the weights and their model card; optionally evaluate.

    ``stop_after`` ends this call after that many epochs of ``cfg.epochs`` (as an interruption
    would; the learning-rate schedule still spans ``cfg.epochs``), to be continued with ``resume``.
    Uses ``cfg.threads`` torch threads while it runs (the caller's count is restored).
    """
    data, out, shown = Path(data), Path(out), Progress(progress)
    with torch_threads(cfg.threads):
        torch.manual_seed(seed)
        train_paths, val_paths = split_images(data, cfg.max_images)
        images = load_arm_images(train_paths)
        val_images = load_arm_images(val_paths) or images
        if not images:
            raise TrainError(f"{data}/images: no image shows the arm (all pixels black)")
        model = MarkerInpainter(cfg.model_config()).to(memory_format=torch.channels_last)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(0.9, 0.99))
        ckpt = Checkpoint.for_weights(out, checkpoint, {"model": model, "optimizer": opt})
        state = ckpt.resume({"config": cfg.to_dict(), "seed": seed}, loose=LOOSE) if resume else None
        if state is not None:
            shown.note(f"resuming from {ckpt.path} after epoch {state['epoch']}")
        history, wall = _epochs(model, opt, images, make_val_set(val_images, cfg, seed), cfg, seed, ckpt, state,
                                end=cfg.epochs if stop_after is None else min(cfg.epochs, stop_after),
                                progress=shown)
        model = model.to(memory_format=torch.contiguous_format).eval()
        meta = {"train_config": cfg.to_dict(), "seed": seed, "data": str(data), "train_images": len(images),
                "val_images": len(val_paths), "wall_s": round(wall, 1), "history": history, "command": command,
                "torch": torch.__version__, "params": count_parameters(model)}
        save_marker_inpainter(out, model, meta)
        evaluations = []
        if eval_dirs:
            remover = MarkerRemover(model)
            evaluations = [evaluate(d, weights=out, remover=remover, progress=progress) for d in eval_dirs]
            meta["evaluations"] = evaluations
            save_marker_inpainter(out, model, meta)
        write_model_card(out, meta, data)
        return TrainResult(out, history, wall, count_parameters(model), evaluations)


def _epochs(model: MarkerInpainter, opt: torch.optim.Optimizer, images: list[ArmImage], val: ValSet,
            cfg: TrainConfig, seed: int, ckpt: Checkpoint, state: dict[str, Any] | None, *, end: int,
            progress: Progress) -> tuple[list[dict[str, float]], float]:
    """Epochs up to ``end`` (from the resumed ``state``, if any), each validated and checkpointed; (history, wall)."""
    start_epoch, step, wall, history = (state["epoch"], state["step"], state["wall_s"], state["history"]) \
        if state is not None else (0, 0, 0.0, [])
    wall_at_start = wall
    if not history:                       # the untrained network's score, for comparison
        history.append({"epoch": 0, **validate(model, val, cfg.batch), "wall_s": 0.0})
    model.train()
    for epoch in range(start_epoch, end):
        t0 = time.perf_counter()
        running, step = _epoch(model, opt, images, cfg, np.random.default_rng([seed, epoch]), step,
                               progress.bar(_steps_per_epoch(cfg), f"epoch {epoch + 1}/{cfg.epochs}"))
        wall += time.perf_counter() - t0
        metrics = {"epoch": epoch + 1, "loss": running.get("loss", float("nan")),
                   "hole_l1": running.get("hole", float("nan")), **validate(model, val, cfg.batch),
                   "wall_s": round(wall, 1)}
        history.append(metrics)
        left = (end - epoch - 1) * (wall - wall_at_start) / (epoch + 1 - start_epoch)
        progress.note(f"epoch {epoch + 1}: loss {metrics['loss']:.4f}  val PSNR in holes {metrics['val_psnr']:.2f} "
                      f"dB (Telea {metrics['val_telea_psnr']:.2f})  wall {wall:.0f} s  eta {left:.0f} s")
        ckpt.save(epoch=epoch + 1, step=step, wall_s=wall, history=history, config=cfg.to_dict(), seed=seed)
    return history, wall


def _steps_per_epoch(cfg: TrainConfig) -> int:
    return math.ceil(cfg.crops_per_epoch / cfg.batch)


def _epoch(model: MarkerInpainter, opt: torch.optim.Optimizer, images: list[ArmImage], cfg: TrainConfig,
           rng: np.random.Generator, step: int, bar: Any) -> tuple[dict[str, float], int]:
    """One epoch of steps on fresh crops (lr: :func:`warmup_cosine`); (running losses, the step count after it)."""
    total_steps = _steps_per_epoch(cfg) * cfg.epochs
    running: dict[str, float] = {}
    for _ in range(_steps_per_epoch(cfg)):
        set_lr(opt, warmup_cosine(step, total_steps, cfg.lr, cfg.lr_final, cfg.warmup_steps))
        crops, holes = sample_batch(images, rng, cfg.batch, cfg.crop, cfg.masks)
        x, m = to_tensors(crops, holes)
        loss, parts = inpaint_loss(model.raw(x, m), x, m, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        smooth(running, {"loss": loss.item(), **parts})
        bar.update(1)
        bar.set_postfix(loss=f"{running['loss']:.4f}", hole=f"{running['hole']:.4f}",
                        lr=f"{opt.param_groups[0]['lr']:.1e}")
    bar.close()
    return running, step


# --------------------------------------------------------------------------------------------- model card


def write_model_card(weights: Path, meta: dict[str, Any], data: Path) -> Path:
    """``<weights>.md`` next to the weights: command, data recipe, config, wall time, scores."""
    cfg = meta["train_config"]
    lines = [
        f"# Model card: {weights.name}",
        "",
        "Marker inpainter: removes the ArUco plates from data-collection renders (the paper's LaMa step).",
        "Mask-based: input = image with the hole zeroed + the hole mask; output = the image, pasted back inside the "
        "mask only. Code: `keyservo/data/marker_net.py` and "
        "`keyservo/data/marker_removal.py`, training: `keyservo/training/marker_inpainter.py`.",
        "",
        *card.command(meta["command"] or "(called from Python)"),
        *_card_data(meta, data),
        "",
        "## Network",
        "",
        f"- U-Net widths {cfg['widths']}, {cfg['ffc_blocks']} FFC (Fourier) residual blocks at the bottleneck",
        f"- {meta['params']:,} parameters, {weights.stat().st_size / 1024:.0f} KiB on disk (float32 state_dict "
        "+ config, no pickled model)",
        "",
        *_card_training(meta),
    ]
    for i, ev in enumerate(meta.get("evaluations", [])):
        recipe = card.read_meta(Path(ev["dataset"]))
        lines += ["", f"## Evaluation {i + 1} (inside the masks, against the clean twin)", "",
                  f"Data: `{card.datagen_command(recipe, Path(ev['dataset']))}`", "", format_table(ev)]
    if meta.get("evaluations"):
        lines += ["", "PSNR mean = mean of per-frame PSNR; pooled = PSNR of the MSE over all masked pixels of all "
                  "frames; SSIM: Gaussian 11x11, sigma 1.5, per channel, averaged over the masked pixels."]
    return card.write(weights, lines)


def _card_data(meta: dict[str, Any], data: Path) -> list[str]:
    cfg, data_meta = meta["train_config"], card.read_meta(data)
    return [
        "## Data",
        "",
        f"- folder: `{meta['data']}`; {meta['train_images']} training images, {meta['val_images']} held out "
        f"(every {VAL_EVERY}th)",
        f"- made with: `{card.datagen_command(data_meta, data)}`",
        f"- its meta.json: `{json.dumps({k: v for k, v in data_meta.items() if k != 'last_run'}, sort_keys=True)}`",
        f"- crops {cfg['crop']} px centred (± crop/4) on random arm pixels; masks: keyservo.data.masks.random_mask "
        "(marker quads on the arm, LaMa strokes and boxes)",
    ]


def _card_training(meta: dict[str, Any]) -> list[str]:
    cfg = meta["train_config"]
    last = meta["history"][-1] if meta["history"] else {}
    rows = [[str(h["epoch"]), f"{h['loss']:.4f}" if "loss" in h else "- (untrained)", f"{h['val_psnr']:.2f}",
             f"{h['val_telea_psnr']:.2f}", f"{h.get('wall_s', 0.0):.0f}"] for h in meta["history"]]
    return [
        "## Training",
        "",
        f"- config `{cfg['name']}`: {cfg['epochs']} epochs x {cfg['crops_per_epoch']} crops, batch {cfg['batch']}, "
        f"Adam lr {cfg['lr']} (cosine to x{cfg['lr_final']}, warm-up {cfg['warmup_steps']} steps)",
        f"- loss weights: hole L1 {cfg['w_hole']}, valid L1 {cfg['w_valid']}, edge/gradient L1 {cfg['w_grad']}, "
        f"hole MSE {cfg['w_mse']}",
        f"- seed {meta['seed']}, torch {meta['torch']}, {cfg['threads']} CPU thread{'s' if cfg['threads'] > 1 else ''} "
        f"({card.host()})",
        f"- wall time: {meta['wall_s'] / 60:.1f} min",
        f"- final epoch: loss {last.get('loss', float('nan')):.4f}; validation crops (marker quads): PSNR in the holes "
        f"{last.get('val_psnr', float('nan')):.2f} dB vs Telea {last.get('val_telea_psnr', float('nan')):.2f} dB",
        "",
        *card.table(["epoch", "train loss", "val PSNR in holes (dB)", "Telea on the same crops (dB)", "wall (s)"],
                    rows),
    ]


# --------------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = trainer_parser(PROG, "train the marker inpainter on marker-free images",
                       "a `keyservo datagen --markers off` folder", DEFAULT_OUT)
    p.add_argument("--epochs", type=int, default=None, help="override the config's epoch count")
    p.add_argument("--config", choices=sorted(CONFIGS), default="default")
    add_resume_args(p)
    p.add_argument("--threads", type=int, choices=(1, 2), default=None,
                   help="torch CPU threads (default: the config's, 2); 1 is faster on a busy machine")
    p.add_argument("--eval", type=Path, action="append", default=[], metavar="DIR",
                   help="score Telea and the net on a `--markers on` datagen folder afterwards (repeatable)")
    p.add_argument("--json", action="store_true", help="print each evaluation as one JSON line")
    return p


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), _run, argv)


def _run(args: argparse.Namespace, argv: list[str]) -> int:
    cfg = replace(CONFIGS[args.config], **{k: v for k, v in (("epochs", args.epochs), ("threads", args.threads))
                                          if v is not None})
    result = train(args.data, cfg, out=args.out, seed=args.seed, resume=args.resume, checkpoint=args.checkpoint,
                   command=card.command_line(PROG, argv), eval_dirs=args.eval)
    print(result.line())
    for ev in result.evaluations:
        print(json.dumps(ev) if args.json else format_table(ev))
    return 0


if __name__ == "__main__":
    sys.exit(main())
