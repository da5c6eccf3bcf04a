"""``keyservo train detector``: train the heatmap keypoint detector (:mod:`services.detect.learned`) on a dataset.

Data: a ``keyservo datagen`` folder (layout in the README) or a KPDataGenerator folder, read with
:func:`common.dataset.load_dataset`; the images of ``--variant`` (``images``: markers removed or
marker-free renders; ``clean``: the clean twins; ``removed_<method>``: other marker removals), labels
from ``--labels`` (``aruco``: the ``keypoints`` [x, y, v] entries, v = 0 entries ignored; ``truth``:
the sim truth). Every image is resized once to the model's S x S input (``cv2.INTER_AREA``, as at run
time) and kept in memory as uint8.

Removal decoys. A marker-removed image carries a removal trace (a smeared patch that bends the arm's
outline) at every keypoint, and run-time frames have none, so a detector trained on such images
learns "trace = keypoint" and misses on clean frames (measured on panda-3j5kp, Telea, no decoys:
25 % within 5 px, 4.8 px mean). Before resizing, each frame therefore gets
n ~ U{0..round(decoys·K)} copies of its own marker masks moved to other places on the arm (never
on a mask or a keypoint) and repainted by the same removal (``--decoy-removal``, default: the one
that made the variant), so a trace marks no keypoint and the network has to use the arm's shape.
During training each marker's removal region is also refilled, with chance ``refill_p``, by a blur,
a flat grey, black or OpenCV's Telea (:func:`refill_masks`): what lies inside a region then carries
no information, and the keypoint has to be placed from the arm around it, the part that looks the
same at run time.

Per step, a batch is augmented with labels kept consistent:

* translation by a whole number of input pixels (|d| ≤ ``shift_px``, zero fill: the backdrop is black),
  the labels moved by d·W/S frame px; a keypoint moved off the frame becomes "absent" (no peak);
* light: I ← clip(g·c·(I − m) + g·m + b), gain g, contrast c about the image mean m, bias b, plus a
  small per-channel gain; Gaussian blur (σ drawn per image, with probability ``blur_p``); Gaussian noise.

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

import dataclasses
import json
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from common.dataset import atomic_torch_save
from common.settings import ArgumentParser
from keyservo.data.marker_net import count_parameters
from keyservo.data.marker_removal import telea
from keyservo.torch_threads import torch_threads
from services.detect.learned import (
    HeatmapModel,
    ModelConfig,
    cells_to_frame,
    count_macs,
    decode,
    default_model_path,
    frame_to_cells,
    resize_input,
    save_model,
)

LABELS = ("aruco", "truth")
STATE_FORMAT = "keyservo.HeatmapDetectorTraining/1"


class TrainError(ValueError):
    """A dataset, option or training state the trainer cannot use (the message says what to change)."""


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
    decoys: float = 1.0           # removal decoys per frame ~ U{0..round(decoys·K)} (marker-removed variants)
    refill_p: float = 0.5         # chance that a marker's removal region is refilled (marker-removed variants)

    def model_config(self, n_keypoints: int, image_wh: tuple[int, int], profile: str, labels: str) -> ModelConfig:
        return ModelConfig(n_keypoints=n_keypoints, input_size=self.input_size, image_size=image_wh,
                           widths=self.widths, blocks=self.blocks, fpn_width=self.fpn_width,
                           head_width=self.head_width, sigma=self.sigma, profile=profile, labels=labels)


RECIPES: dict[str, Recipe] = {
    "default": Recipe(),
    # planar3-sized smoke test: a tiny net at 128 px that learns in seconds on one core
    "smoke": Recipe(input_size=128, widths=(8, 16, 24, 32, 32), blocks=(1, 1, 1, 1), fpn_width=24, head_width=16,
                    epochs=16, batch=8, lr=4e-3, shift_px=4, blur_p=0.2),
}


@dataclass(frozen=True)
class TrainSettings:
    data: str
    out: str = ""                 # default models/<profile>/detector.pt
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


# --------------------------------------------------------------------------------------------- data


@dataclass
class TrainingSet:
    """Images resized to S x S (N, S, S, 3) uint8 BGR; labels ``xy`` (N, K, 2) frame px (NaN where unknown)."""

    images: np.ndarray
    xy: np.ndarray
    known: np.ndarray
    image_wh: tuple[int, int]
    profile: str
    meta: dict[str, Any]
    decoy_removal: str = "none"   # the removal that painted decoys ("none": no decoys)
    masks: np.ndarray | None = None  # (N, S, S) uint8 marker-mask labels at the model's input size, or None


def load_samples(data: str | Path, variant: str, labels: str
                 ) -> tuple[list[Path], np.ndarray, np.ndarray, dict[str, Any]]:
    """(image paths, label xy (N, K, 2), known (N, K), meta.json or {}) of a dataset folder.

    Read with :func:`common.dataset.load_dataset` (keyservo or KPDataGenerator layout).

    ``known`` is False where a label is missing: ``aruco`` labels with v = 0, or (``truth``) no truth entry.
    """
    from common.dataset import load_dataset

    ds = load_dataset(data, variant=variant)
    paths, xys, knowns = [], [], []
    for s in ds:
        if labels == "truth":
            if s.truth is None:
                raise TrainError(f"{s.label_path or s.image_path} has no sim 'truth'; use --labels aruco for "
                                 "datasets without it (real images)")
            xy = np.asarray(s.truth, np.float64)
            known = np.isfinite(xy).all(-1)
        else:
            xy = np.asarray(s.keypoints, np.float64)
            known = np.asarray(s.visible, bool)
        paths.append(Path(s.image_path))
        xys.append(xy)
        knowns.append(known)
    return paths, np.array(xys), np.array(knowns), dict(ds.meta or {})


KNOWN_REMOVALS = {"telea": "telea", "net": "keyservo.data.marker_removal:remove_markers"}  # removed_<name> variants


def is_marker_removed(meta: dict[str, Any], variant: str) -> bool:
    """Whether ``variant`` of a dataset with this meta.json holds marker-removed images (``images``, ``removed_*``)."""
    return meta.get("markers") == "on" and (variant == "images" or variant.startswith("removed_"))


def decoy_remover_spec(meta: dict[str, Any], variant: str, spec: str) -> str:
    """The marker removal to paint decoys with: ``spec`` unless it is ``auto``.

    ``auto``: none for a dataset without markers or a variant that is not marker-removed (``clean``,
    ``raw``); the dataset's own ``removal`` for ``images``; for ``removed_<name>`` the removal that
    ``keyservo datagen --also-removed`` names so (:data:`KNOWN_REMOVALS`: telea, net). Other names
    need ``--decoy-removal MODULE:FUNC`` (meta.json records only the name).
    """
    if spec != "auto":
        return spec
    if not is_marker_removed(meta, variant):
        return "none"
    if variant == "images":
        return str(meta.get("removal", "none")).rpartition("=")[2]
    name = variant.removeprefix("removed_")
    if name in KNOWN_REMOVALS:
        return KNOWN_REMOVALS[name]
    raise TrainError(f"--variant {variant}: say which removal made it, --decoy-removal MODULE:FUNC "
                     "(e.g. keyservo.data.marker_removal:remove_markers), or turn decoys off with --decoy-removal none")


def decoy_mask(markers: np.ndarray, image: np.ndarray, xy: np.ndarray, count: int, rng: np.random.Generator,
               *, tries: int = 40, arm_level: int = 30, cover: float = 0.5) -> np.ndarray:
    """A 0/255 mask of up to ``count`` decoys: copies of this frame's marker masks moved elsewhere on the arm.

    ``markers`` is the frame's mask label image (0 none, i+1 marker i). A copy of marker i's mask is
    moved so its centroid lands on a random arm pixel (grey > ``arm_level``: the backdrop is black),
    and kept when at least ``cover`` of it lies on the arm, it touches no marker mask or other decoy,
    and its centroid is at least the mask's radius from every keypoint in ``xy``.
    """
    h, w = markers.shape
    out = np.zeros((h, w), np.uint8)
    ids = [int(i) for i in np.unique(markers) if i > 0]
    arm = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) > arm_level
    ay, ax = np.nonzero(arm)
    if not ids or count < 1 or len(ax) == 0:
        return out
    taken = cv2.dilate((markers > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    pts = xy[np.isfinite(xy).all(-1)]
    for _ in range(count):
        ys, xs = np.nonzero(markers == ids[int(rng.integers(len(ids)))])
        cy, cx = ys.mean(), xs.mean()
        radius = max(np.ptp(xs), np.ptp(ys)) / 2 + 1
        for _ in range(tries):
            j = int(rng.integers(len(ax)))
            dx, dy = int(round(ax[j] - cx)), int(round(ay[j] - cy))
            ny, nx = ys + dy, xs + dx
            if ny.min() < 0 or nx.min() < 0 or ny.max() >= h or nx.max() >= w:
                continue
            if taken[ny, nx].any() or arm[ny, nx].mean() < cover:
                continue
            if len(pts) and np.hypot(pts[:, 0] - ax[j], pts[:, 1] - ay[j]).min() < radius:
                continue
            out[ny, nx] = 255
            taken[ny, nx] = True
            taken |= cv2.dilate(out, np.ones((5, 5), np.uint8)) > 0
            break
    return out


def load_training_set(data: str | Path, variant: str, labels: str, input_size: int, *, decoys: float = 0.0,
                      decoy_removal: str = "auto", keep_masks: bool = False, seed: int = 0,
                      progress: bool = False) -> TrainingSet:
    """Read every image once and resize it to the model's input (``cv2.INTER_AREA``, as at run time).

    With ``decoys`` > 0 on a marker-removed variant, each frame first gets n ~ U{0..round(decoys·K)}
    decoys (:func:`decoy_mask`) painted by the same removal as the real markers, so that removal
    traces mark no keypoint: run-time frames have none (``default_rng(seed)``, fixed per dataset).
    With ``keep_masks`` on a marker-removed variant the marker masks are kept too, resized to S x S
    (nearest) and grown by one pixel, for :func:`refill_masks`.
    """
    data = Path(data)
    paths, xy, known, meta = load_samples(data, variant, labels)
    images = np.empty((len(paths), input_size, input_size, 3), np.uint8)
    remover = None
    target = decoy_remover_spec(meta, variant, decoy_removal) if decoys > 0 else "none"
    if target != "none":
        from keyservo.data.datagen import load_remover
        remover = load_remover(target)
    rng = np.random.default_rng([seed, 7])
    n_max = int(round(decoys * xy.shape[1]))
    masks = (np.zeros((len(paths), input_size, input_size), np.uint8)
             if keep_masks and is_marker_removed(meta, variant) else None)
    wh: tuple[int, int] | None = None
    it: Any = paths
    if progress:
        from tqdm import tqdm
        it = tqdm(paths, desc="load", unit="img", leave=False)
    for i, p in enumerate(it):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise TrainError(f"cannot read image {p}; re-run datagen for this frame or delete its label")
        if wh is None:
            wh = (img.shape[1], img.shape[0])
        elif (img.shape[1], img.shape[0]) != wh:
            raise TrainError(f"{p} is {img.shape[1]}x{img.shape[0]}, the others {wh[0]}x{wh[1]}; one size per dataset")
        markers = None
        if remover is not None or masks is not None:
            mpath = data / "masks" / p.name
            markers = cv2.imread(str(mpath), cv2.IMREAD_UNCHANGED)
            if markers is None:
                raise TrainError(f"decoys and refills need the marker masks: {mpath} is missing; pass "
                                 "--decoy-removal none --no-refill")
        if masks is not None and markers is not None:
            small = cv2.resize(markers, (input_size, input_size), interpolation=cv2.INTER_NEAREST)
            masks[i] = cv2.dilate(small, np.ones((3, 3), np.uint8))
        if remover is not None and markers is not None:
            mask = decoy_mask(markers, img, np.where(known[i][:, None], xy[i], np.nan),
                              int(rng.integers(0, n_max + 1)), rng)
            if mask.any():
                img = np.ascontiguousarray(remover(img, mask))
        images[i] = resize_input(img, input_size)
    assert wh is not None
    xy = np.where(known[..., None], xy, np.nan)
    return TrainingSet(images, xy, known, wh, str(meta.get("profile", "")), meta, target, masks)


# --------------------------------------------------------------------------------------------- augmentation


REFILLS = ("blur", "flat", "black", "telea")


def refill_masks(image: np.ndarray, markers: np.ndarray, p: float, rng: np.random.Generator) -> np.ndarray:
    """Repaint each marker's removal region (label i+1 of ``markers``) with chance ``p``, in one of four ways.

    ``blur`` (Gaussian, σ 2-4 px), ``flat`` (a grey in 150..255), ``black``, or ``telea`` (OpenCV's
    inpainting at this size). What lies inside a removal region then says nothing about the keypoint,
    so the network learns to place it from the arm around the region, the only part that looks the
    same at run time (where the region shows the arm itself).
    """
    ids = [int(i) for i in np.unique(markers) if i > 0]
    out = image
    for i in ids:
        if rng.random() >= p:
            continue
        region = markers == i
        how = REFILLS[int(rng.integers(len(REFILLS)))]
        if out is image:
            out = image.copy()
        if how == "blur":
            fill = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(2.0, 4.0)))
            out[region] = fill[region]
        elif how == "flat":
            out[region] = int(rng.integers(150, 256))
        elif how == "black":
            out[region] = 0
        else:
            out = telea(out, region.astype(np.uint8) * 255)
    return out


def shift_image(a: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """``a`` (H, W, ...) moved by (dx, dy) px, zero (False) where it moved in from outside."""
    h, w = a.shape[:2]
    out = np.zeros_like(a)
    out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = a[max(-dy, 0):h + min(-dy, 0),
                                                                  max(-dx, 0):w + min(-dx, 0)]
    return out


def augment(images: np.ndarray, xy: np.ndarray, known: np.ndarray, recipe: Recipe, image_wh: tuple[int, int],
            rng: np.random.Generator, masks: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A float32 (B, S, S, 3) batch in [0, 1] and its labels (B, K, 2) frame px after the augmentations above.

    Labels that are not ``known`` stay NaN. With ``masks`` (B, S, S) marker-mask labels, the removal
    regions are first refilled (:func:`refill_masks`, chance ``recipe.refill_p`` each).
    """
    b, s = images.shape[0], images.shape[1]
    out = np.zeros(images.shape, np.float32)
    labels = xy.copy()
    px = np.array([image_wh[0] / s, image_wh[1] / s])
    for i in range(b):
        img = images[i]
        if masks is not None and recipe.refill_p > 0:
            img = refill_masks(img, masks[i], recipe.refill_p, rng)
        if recipe.shift_px > 0 and rng.random() < recipe.shift_p:
            dx, dy = (int(v) for v in rng.integers(-recipe.shift_px, recipe.shift_px + 1, size=2))
            img = shift_image(img, dx, dy)
            labels[i] += np.array([dx, dy]) * px
        f = img.astype(np.float32) * (1.0 / 255.0)
        if rng.random() < recipe.blur_p:
            f = cv2.GaussianBlur(f, (0, 0), float(rng.uniform(0.3, recipe.blur_sigma)))
        g = rng.uniform(1 - recipe.gain, 1 + recipe.gain)
        c = rng.uniform(1 - recipe.contrast, 1 + recipe.contrast)
        m = float(f.mean())
        ch = rng.uniform(1 - recipe.channel_gain, 1 + recipe.channel_gain, size=3).astype(np.float32)
        f = (g * c * (f - m) + g * m) * ch + rng.uniform(-recipe.bias, recipe.bias)
        if recipe.noise > 0:
            f += rng.normal(0.0, rng.uniform(0, recipe.noise), size=f.shape).astype(np.float32)
        out[i] = np.clip(f, 0.0, 1.0)
    return out, labels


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
        cells, _ = decode(logits.detach(), offsets.detach())
        err = np.linalg.norm(cells_to_frame(cells.double().numpy(), config, image_wh) - labels, axis=-1)
        pres = present.numpy()
    return lh + offset_weight * lo, lh.item(), lo.item(), err[pres]


def train(settings: TrainSettings, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Train (or resume) and write the weights, the training state and the model card; returns a summary.

    Uses ``settings.threads`` torch threads while it runs (the caller's count is restored).
    """
    with torch_threads(settings.threads):
        return _train(settings, argv)


def _train(settings: TrainSettings, argv: Sequence[str] | None) -> dict[str, Any]:
    recipe = RECIPES[settings.config]
    epochs = settings.epochs or recipe.epochs
    t_start = time.perf_counter()
    ds = load_training_set(settings.data, settings.variant, settings.labels, recipe.input_size,
                           decoys=recipe.decoys, decoy_removal=settings.decoy_removal,
                           keep_masks=recipe.refill_p > 0 and settings.refill, seed=settings.seed,
                           progress=settings.progress)
    n, k = ds.xy.shape[:2]
    if n < recipe.batch:
        raise TrainError(f"{settings.data} has {n} frames; the {settings.config!r} recipe needs at least "
                         f"{recipe.batch} (one batch)")
    profile = ds.profile
    if not settings.out and not profile:
        raise TrainError(f"{settings.data} has no meta.json naming its profile; pass --out PATH for the weights")
    out = Path(settings.out) if settings.out else default_model_path(profile)
    state_path = Path(settings.state) if settings.state else \
        Path("runs") / "train_detector" / f"{profile or 'unknown'}-{out.stem}.state.pt"
    config = recipe.model_config(k, ds.image_wh, profile, settings.labels)

    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    model = HeatmapModel(config)
    opt = torch.optim.AdamW(model.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    steps_per_epoch = n // recipe.batch
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=recipe.lr, total_steps=epochs * steps_per_epoch,
                                                pct_start=recipe.warmup, anneal_strategy="cos",
                                                div_factor=20.0, final_div_factor=200.0)
    history: list[dict[str, float]] = []
    start_epoch, wall_before = 0, 0.0
    if settings.resume:
        if not state_path.is_file():
            raise TrainError(f"--resume: no training state at {state_path}; drop --resume to start afresh "
                             "or pass --state PATH")
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        if st.get("format") != STATE_FORMAT or st.get("config") != config.to_dict() or st.get("epochs") != epochs:
            raise TrainError(f"--resume: {state_path} was made with another model config or epoch count "
                             f"({st.get('epochs')} epochs); use the same --config/--epochs or drop --resume")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        rng.bit_generator.state = st["numpy_rng"]
        torch.set_rng_state(st["torch_rng"])
        start_epoch, history, wall_before = st["epoch"], st["history"], st["wall_s"]

    from tqdm import tqdm

    total = epochs * steps_per_epoch
    bar = tqdm(total=total, initial=start_epoch * steps_per_epoch, desc=f"train {profile or 'detector'}",
               unit="step", disable=not settings.progress, dynamic_ncols=True)
    t_run = time.perf_counter()
    last = epochs if settings.stop_after is None else min(epochs, start_epoch + settings.stop_after)
    for epoch in range(start_epoch, last):
        model.train()
        order = rng.permutation(n)
        sums = dict.fromkeys(("loss", "heat", "offset"), 0.0)
        errs: list[np.ndarray] = []
        for step in range(steps_per_epoch):
            idx = order[step * recipe.batch:(step + 1) * recipe.batch]
            batch, labels = augment(ds.images[idx], ds.xy[idx], ds.known[idx], recipe, ds.image_wh, rng,
                                    None if ds.masks is None else ds.masks[idx])
            loss, lh, lo, err = batch_loss(model, batch, labels, ds.known[idx], ds.image_wh, recipe.offset_weight)
            errs.append(err)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            sums["loss"] += loss.item()
            sums["heat"] += lh
            sums["offset"] += lo
            bar.update(1)
            bar.set_postfix(epoch=f"{epoch + 1}/{epochs}", loss=f"{loss.item():.4f}",
                            px=f"{np.concatenate(errs).mean():.2f}")
        rec = {key: v / steps_per_epoch for key, v in sums.items()}
        rec.update(epoch=epoch + 1, train_px=float(np.concatenate(errs).mean()), lr=float(sched.get_last_lr()[0]))
        history.append(rec)
        wall = wall_before + time.perf_counter() - t_run
        save_model(model, out, half=True)
        _save_state(state_path, model, opt, sched, rng, epoch + 1, epochs, history, wall, config)
    bar.close()
    wall_s = wall_before + time.perf_counter() - t_run
    load_s = t_run - t_start
    summary: dict[str, Any] = {
        "out": str(out), "state": str(state_path), "frames": n, "keypoints": k, "epochs": epochs,
        "steps": epochs * steps_per_epoch, "wall_s": wall_s, "load_s": load_s,
        "params": count_parameters(model), "macs": count_macs(model),
        "final_loss": history[-1]["loss"] if history else None, "history": history,
        "decoy_removal": ds.decoy_removal, "refill": ds.masks is not None,
    }
    if settings.eval_frames > 0:
        from keyservo.evaluate.detector import EvalSettings, evaluate
        if not profile:
            raise TrainError("--eval-frames needs the dataset's meta.json to name its profile")
        summary["eval"] = evaluate(EvalSettings(profile=profile, model=str(out), frames=settings.eval_frames,
                                                threads=settings.threads))
    write_model_card(out, settings, recipe, ds.meta, summary, argv)
    return summary


def _save_state(path: Path, model: HeatmapModel, opt: torch.optim.Optimizer, sched: Any,
                rng: np.random.Generator, epoch: int, epochs: int, history: list[dict[str, float]], wall_s: float,
                config: ModelConfig) -> None:
    atomic_torch_save(path, {"format": STATE_FORMAT, "config": config.to_dict(), "epoch": epoch, "epochs": epochs,
                             "model": model.state_dict(), "optimizer": opt.state_dict(),
                             "scheduler": sched.state_dict(), "numpy_rng": rng.bit_generator.state,
                             "torch_rng": torch.get_rng_state(), "history": history, "wall_s": wall_s})


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def model_card_path(out: Path) -> Path:
    return out.with_suffix(".md")


def reproducing_argv(argv: Sequence[str]) -> list[str]:
    """``argv`` without ``--resume`` and ``--stop-after N``: resuming is bit-for-bit, so one run reproduces it."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--stop-after":
            skip = True
        elif a != "--resume" and not a.startswith("--stop-after="):
            out.append(a)
    return out


def write_model_card(out: Path, settings: TrainSettings, recipe: Recipe, meta: dict[str, Any],
                     summary: dict[str, Any], argv: Sequence[str] | None) -> Path:
    cmd = "keyservo train detector " + " ".join(shlex.quote(a) for a in reproducing_argv(argv or []))
    h = summary["history"]
    lines = [
        f"# Keypoint detector: {meta.get('profile', '?')}",
        "",
        f"Weights: `{out.name}` (float16 tensors, {out.stat().st_size / 1e6:.2f} MB), "
        f"a `services.detect.learned.HeatmapModel` with {summary['keypoints']} keypoints: "
        f"{summary['params'] / 1e6:.2f} M parameters, {summary['macs'] / 1e6:.0f} M multiply-accumulates "
        f"per frame at {recipe.input_size}x{recipe.input_size} input.",
        "",
        "## Command",
        "",
        f"    {cmd.strip()}",
        "",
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
        "| epoch | loss | heatmap | offset | train px | lr |",
        "|---:|---:|---:|---:|---:|---:|",
        *[f"| {r['epoch']} | {r['loss']:.4f} | {r['heat']:.4f} | {r['offset']:.4f} | {r['train_px']:.3f} | "
          f"{r['lr']:.2e} |" for r in h],
    ]
    ev = summary.get("eval")
    if ev:
        lines += [
            "",
            "## Accuracy",
            "",
            f"`keyservo eval detector --profile {ev['profile']} --model {out} --frames {ev['frames']} "
            f"--seed {ev['seed']}`: fresh marker-free renders at random reachable poses, against the sim truth.",
            "",
            "| within 5 px % | within 10 px % | mean px | rmse px | max px | detection % | failure % | detect p50 ms |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|",
            "| " + " | ".join(_fmt(ev[key], spec) for key, spec in (
                ("within5_pct", ".2f"), ("within10_pct", ".2f"), ("mean_px", ".3f"), ("rmse_px", ".3f"),
                ("max_px", ".2f"), ("detection_pct", ".2f"), ("failure_pct", ".2f"), ("ms_p50", ".1f"))) + " |",
            "",
            "Mean px per keypoint: " + ", ".join(_fmt(v, ".3f") for v in ev["per_keypoint_mean_px"]) + ".",
        ]
    path = model_card_path(out)
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------------------------- CLI


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog="keyservo train detector", description="Train the heatmap keypoint detector.")
    p.add_argument("--data", required=True, metavar="DIR", help="a `keyservo datagen` folder")
    p.add_argument("--out", default="", metavar="PATH", help="weights file (default models/<profile>/detector.pt)")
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
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    try:
        settings = TrainSettings(data=args.data, out=args.out, state=args.state, config=args.config,
                                 variant=args.variant, labels=args.labels, decoy_removal=args.decoy_removal,
                                 refill=not args.no_refill, epochs=args.epochs, seed=args.seed,
                                 resume=args.resume, stop_after=args.stop_after, eval_frames=args.eval_frames,
                                 threads=args.threads,
                                 progress=not args.no_progress)
        summary = train(settings, argv)
    except ValueError as exc:
        print(f"keyservo train detector: error: {exc}", file=sys.stderr)
        return 2
    line = (f"wrote {summary['out']} ({summary['epochs']} epochs, {summary['wall_s'] / 60:.1f} min, "
            f"final loss {summary['final_loss']:.4f})")
    if "eval" in summary:
        ev = summary["eval"]
        line += (f"; eval {ev['frames']} frames: within5 {_fmt(ev['within5_pct'], '.2f')} % within10 "
                 f"{_fmt(ev['within10_pct'], '.2f')} % mean {_fmt(ev['mean_px'], '.3f')} px")
    print(line)
    return 0


__all__ = ["LABELS", "RECIPES", "Recipe", "TrainError", "TrainSettings", "TrainingSet", "augment", "focal_loss",
           "batch_loss", "load_samples", "load_training_set", "main", "make_targets", "offset_loss", "train"]


if __name__ == "__main__":
    sys.exit(main())
