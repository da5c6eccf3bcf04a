"""Run time of the occlusion inpainter: one frame in, the same frame with the occluders repainted out.

For a W x H BGR frame I: resize to S x S (``cv2.INTER_AREA``), scale to [−1, 1] (x), run the
generator G. The network is mask-free; the composite keeps the frame's own pixels wherever G
reproduced them, so the unoccluded arm keeps its full resolution::

    c = mean over channels |G(x) − x| · 127.5                     (grey levels, at S x S)
    m = blur(dilate(c > τ, r px))                                 (soft, in [0, 1])
    out = I · (1 − M) + up(G(x)) · M,     M = resize(m, W x H)

with τ = ``change_level`` grey levels and r = ``dilate_px``. ``changed_share`` is the mean of m:
how much of the frame the network repainted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from common.fuse import fuse_batchnorm
from common.model_paths import OCCLUSION_INPAINTER, resolve
from services.inpaint.attention_unet import load_generator

DEVICES = ("auto", "cpu", "cuda")
TRAIN_HINT = "keyservo train inpainter --data DIR"


def inpainter_path(weights: Path | str | None = None) -> Path:
    """The occlusion inpainter to load: ``weights`` when given, else ``occlusion_inpainter.pt`` from
    ``$KEYSERVO_MODELS`` or the installed weights (:mod:`common.model_paths`); a miss raises
    :class:`~common.model_paths.ModelNotFoundError` naming where it looked."""
    return resolve(OCCLUSION_INPAINTER, weights or None, what="occlusion inpainter", flag="--model", train=TRAIN_HINT)


def default_inpainter() -> Path:
    """The default occlusion inpainter, found as :func:`inpainter_path` finds it."""
    return inpainter_path()


def __getattr__(name: str) -> Path:
    # DEFAULT_INPAINTER, the old module constant, keeps working; it is searched for when read
    if name == "DEFAULT_INPAINTER":
        return default_inpainter()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def resolve_device(device: str) -> str:
    """``auto`` → ``cuda`` when this torch sees a CUDA device, else ``cpu``; ``cuda`` (or ``cuda:N``) needs one.

    A CPU-only torch build (the pinned default wheel) has no CUDA device: a GPU host needs a CUDA build of torch.
    """
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cpu":
        return device
    if device == "cuda" or device.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: this torch ({torch.__version__}) sees no CUDA device; use "
                             "--device cpu or auto, or install a CUDA build of torch on this GPU host")
        return device
    raise ValueError(f"--device {device!r}: choose one of {', '.join(DEVICES)} (or cuda:N)")


@dataclass(frozen=True)
class InpainterSettings:
    change_level: float = 24.0   # τ: grey levels of change that count as repainted
    dilate_px: int = 2           # r, at the network's resolution
    device: str = "cpu"          # auto, cpu or cuda[:N]; stored resolved (auto → cuda when torch sees one)

    def __post_init__(self) -> None:
        if not (self.change_level >= 0 and self.dilate_px >= 0):
            raise ValueError("need change_level >= 0 and dilate_px >= 0")
        object.__setattr__(self, "device", resolve_device(self.device))


class OcclusionInpainter:
    """``inpainter(image_bgr) -> image_bgr``; see the module docstring."""

    def __init__(self, weights: Path | str | None = None, settings: InpainterSettings | None = None) -> None:
        self.settings = settings = settings or InpainterSettings()
        self.weights = inpainter_path(weights)
        model, self.meta = load_generator(self.weights)
        self.size = model.config.input_size
        self._net = fuse_batchnorm(model).to(settings.device)
        self.changed_share = 0.0
        self(np.zeros((self.size, self.size, 3), np.uint8))   # warm-up: the first real frame is not slow

    def generate(self, small_bgr: np.ndarray) -> np.ndarray:
        """G on an S x S uint8 BGR image → S x S uint8 BGR."""
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(small_bgr)).permute(2, 0, 1)[None]
            x = x.to(self.settings.device).float() / 127.5 - 1.0
            y = self._net(x)[0].permute(1, 2, 0).cpu().numpy()
        return np.clip((y + 1.0) * 127.5 + 0.5, 0, 255).astype(np.uint8)

    def __call__(self, image_bgr: np.ndarray) -> np.ndarray:
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(f"inpaint needs an (H, W, 3) uint8 BGR image, got {image_bgr.dtype} {image_bgr.shape}")
        h, w = image_bgr.shape[:2]
        s = self.settings
        small = cv2.resize(image_bgr, (self.size, self.size), interpolation=cv2.INTER_AREA)
        gen = self.generate(small)
        change = np.abs(gen.astype(np.int16) - small).mean(axis=2)
        mask = (change > s.change_level).astype(np.uint8)
        if s.dilate_px:
            k = 2 * s.dilate_px + 1
            mask = cv2.dilate(mask, np.ones((k, k), np.uint8))
        soft = cv2.GaussianBlur(mask.astype(np.float32), (5, 5), 0)
        self.changed_share = float(soft.mean())
        if self.changed_share == 0.0:
            return image_bgr
        # blend only inside the box around the repainted pixels (the rest of M is 0)
        ys, xs = np.nonzero(soft)
        sx, sy = w / self.size, h / self.size
        x0, x1 = max(int(xs.min() * sx) - 2, 0), min(int((xs.max() + 1) * sx) + 2, w)
        y0, y1 = max(int(ys.min() * sy) - 2, 0), min(int((ys.max() + 1) * sy) + 2, h)
        big = cv2.resize(soft, (w, h), interpolation=cv2.INTER_LINEAR)[y0:y1, x0:x1, None]
        up = cv2.resize(gen, (w, h), interpolation=cv2.INTER_LINEAR)[y0:y1, x0:x1]
        out = image_bgr.copy()
        roi = out[y0:y1, x0:x1].astype(np.float32)
        out[y0:y1, x0:x1] = (roi + (up - roi) * big + 0.5).astype(np.uint8)
        return out
