"""Run time of the occlusion inpainter: one frame in, the same frame with the occluders repainted out.

For a W x H BGR frame I: cut it into S x S inputs x_v (:func:`services.detect.learned.plan_views`, the
detector's geometry: a square frame is one plain ``cv2.INTER_AREA`` resize to S x S; a non-square one is
resized once to w' x h' and tiled, or letterboxed with a pad), scale each to [−1, 1], run the generator G on
each. The network is mask-free; the composite keeps the frame's own pixels wherever G reproduced them, so the
unoccluded arm keeps its full resolution::

    c_v = mean over channels |G(x_v) − x_v| · 127.5               (grey levels, at S x S)
    b_v = dilate(c_v > τ, r px)                                   (binary)
    g = the views' G(x_v), each on the part of the resized frame it owns (w' x h')
    m = blur(b), b = ∧ over the views that see a pixel of b_v     (soft, in [0, 1])
    out = I · (1 − M) + up(g) · M,     M = up(m),  up = resize to W x H (``cv2.INTER_LINEAR``)

with τ = ``change_level`` grey levels and r = ``dilate_px``; a letterbox's pad is not the frame: its changes
are dropped before dilating. ``changed_share`` is the mean of m: how much of the frame the network
repainted. A square frame has one view that owns all of it: g = G(x), m = blur(b). Tiles follow the
detector's centred plan, and a pixel is repainted only where every tile that sees it repaints it: G is not
shift-equivariant (it was trained on the fixed camera's frames only), and a tile that sees the arm away from
where the training frames had it erases parts of it, while an occluder is repainted in every tile that sees
it, so the agreement keeps the arm and removes the occluder.

G runs, with its input and output scaling, as :class:`GeneratorGraph` in ``InpainterSettings.runtime``
(:mod:`common.inference`; ONNX Runtime by default on a CPU, torch on a CUDA device or when the runtime
cannot start); the mask and the composite are OpenCV calls on uint8 images.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from common.fuse import fuse_batchnorm
from common.inference import (
    AUTO_THREADS,
    INPAINTER_RUNTIME,
    ExportCache,
    Tolerance,
    check_runtime,
    check_threads,
    compile_net,
    file_sha256,
    network_threads,
)
from common.model_paths import OCCLUSION_INPAINTER, resolve
from common.settings import SettingsError
from common.views import FIT, FITS, AreaResize, plan_views, resize_frame
from services.inpaint.attention_unet import load_generator

DEVICES = ("auto", "cpu", "cuda")
TRAIN_HINT = "keyservo train inpainter --data DIR"


def inpainter_path(weights: Path | str | None = None) -> Path:
    """The occlusion inpainter to load: ``weights`` when given, else ``occlusion_inpainter_shift.pt`` from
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
            raise SettingsError(f"--device {device}: this torch ({torch.__version__}) sees no CUDA device; use "
                             "--device cpu or auto, or install a CUDA build of torch on this GPU host")
        return device
    raise SettingsError(f"--device {device!r}: choose one of {', '.join(DEVICES)} (or cuda:N)")


class GeneratorGraph(nn.Module):
    """What an inference runtime runs: (1, S, S, 3) uint8 BGR → (1, S, S, 3) float32 grey levels in [0, 255].

    G with its input scaling (x / 127.5 − 1), the HWC ↔ CHW permutes and the output scaling
    ((y + 1) · 127.5 + 0.5, clipped) folded in; the caller truncates to uint8 (that is, rounds).
    """

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.permute(0, 3, 1, 2).float() / 127.5 - 1.0
        y = self.net(x).permute(0, 2, 3, 1)
        return ((y + 1.0) * 127.5 + 0.5).clamp(0.0, 255.0)


START_CHECK = Tolerance(f32=0.5, bf16=64.0)   # grey levels against torch, on a noise image


@dataclass(frozen=True)
class InpainterSettings:
    change_level: float = 24.0   # τ: grey levels of change that count as repainted
    dilate_px: int = 2           # r, at the network's resolution
    device: str = "cpu"          # auto, cpu or cuda[:N]; stored resolved (auto → cuda when torch sees one)
    runtime: str = INPAINTER_RUNTIME  # common.inference.RUNTIMES (CPU); a CUDA device always runs torch
    threads: int = AUTO_THREADS  # the runtime's and the resize's threads (network_threads; torch's own count is
    #                              the process's: its entry point sets it)
    cache_dir: str = ""          # exported graphs; default common.inference.ExportCache's folder
    fit: str = FIT               # non-square frames: "tiles" (the training scale) or "letterbox" (plan_views)
    pad: int = 0                 # a letterbox's pad (grey level; G's changes there are dropped)

    def __post_init__(self) -> None:
        if not (self.change_level >= 0 and self.dilate_px >= 0):
            raise ValueError("need change_level >= 0 and dilate_px >= 0")
        if self.fit not in FITS:
            raise ValueError(f"fit {self.fit!r}: choose one of {', '.join(FITS)}")
        if isinstance(self.pad, bool) or not isinstance(self.pad, int) or not 0 <= self.pad <= 255:
            raise ValueError(f"pad must be a grey level 0..255, got {self.pad!r}")
        check_runtime(self.runtime)
        check_threads(self.threads)
        object.__setattr__(self, "device", resolve_device(self.device))


def soften(mask: np.ndarray) -> np.ndarray:
    """m = blur(b): the binary change mask as float32 in [0, 1], a 5x5 Gaussian (its soft edge)."""
    return cv2.GaussianBlur(mask.astype(np.float32), (5, 5), 0)


def upscale_window(src: np.ndarray, size: tuple[int, int], box: tuple[int, int, int, int]) -> np.ndarray:
    """``cv2.resize(src, size, interpolation=INTER_LINEAR)[y0:y1, x0:x1]`` for ``box`` = (x0, x1, y0, y1), from
    only the part of ``src`` the box needs.

    Per axis, n source px → N output px with n/N = p/q in lowest terms: output px x samples the source at
    (x + ½)·p/q − ½, so a window of whole periods (p source px ↔ q output px) resizes on the whole image's
    grid. The window is the box's periods grown by one a side (the interpolation's neighbours), clipped at the
    image's edges, where both clamp alike. Bit for bit the whole resize cut to the box
    (``tests/test_inpaint_stage.py``: uint8 and float32, seven sizes, 32 boxes each).
    """
    def periods(lo: int, hi: int, n: int, big: int) -> tuple[int, int, int, int]:
        g = math.gcd(n, big)
        p, q = n // g, big // g
        k0, k1 = max(lo // q - 1, 0), min(-(-hi // q) + 1, g)
        return k0 * p, k1 * p, k0 * q, k1 * q

    x0, x1, y0, y1 = box
    (h, w), (big_w, big_h) = src.shape[:2], size
    a0, a1, ox0, ox1 = periods(x0, x1, w, big_w)
    b0, b1, oy0, oy1 = periods(y0, y1, h, big_h)
    part = cv2.resize(src[b0:b1, a0:a1], (ox1 - ox0, oy1 - oy0), interpolation=cv2.INTER_LINEAR)
    return part[y0 - oy0:y1 - oy0, x0 - ox0:x1 - ox0]


class OcclusionInpainter:
    """``inpainter(image_bgr) -> image_bgr``; see the module docstring."""

    def __init__(self, weights: Path | str | None = None, settings: InpainterSettings | None = None) -> None:
        self.settings = settings = settings or InpainterSettings()
        self.weights = inpainter_path(weights)
        model, self.meta = load_generator(self.weights)
        self.size = s = model.config.input_size
        graph = GeneratorGraph(fuse_batchnorm(model)).eval()
        self.threads = network_threads(settings.threads, settings.runtime)   # the runtime's and the resize's
        self.resize = AreaResize(self.threads)
        if settings.device != "cpu":
            self._net, self.runtime = graph.to(settings.device), "torch"
        else:
            example = np.random.default_rng(0).integers(0, 256, (1, s, s, 3), dtype=np.uint8)
            self._net = compile_net(graph, [example], settings.runtime, threads=self.threads,
                                    weights_sha256=file_sha256(self.weights), tag="GeneratorGraph/1",
                                    cache=ExportCache(settings.cache_dir or None), tolerance=START_CHECK,
                                    what=f"inpainter {self.weights.name}")
            self.runtime = self._net.runtime   # what runs: settings.runtime, or torch after a fallback
        self.changed_share = 0.0
        self(np.zeros((self.size, self.size, 3), np.uint8))   # warm-up: the first real frame is not slow

    @property
    def net(self) -> Any:
        """The compiled network (a :class:`~common.inference.Net`; a torch module on a CUDA device)."""
        return self._net

    def generate(self, small_bgr: np.ndarray) -> np.ndarray:
        """G on an S x S uint8 BGR image → S x S uint8 BGR."""
        x = np.ascontiguousarray(small_bgr)[None]
        if self.settings.device != "cpu":
            with torch.inference_mode():
                y = self._net(torch.from_numpy(x).to(self.settings.device))[0].cpu().numpy()
        else:
            y = self._net(x)[0][0]
        return y.astype(np.uint8)

    def _change_mask(self, small: np.ndarray, gen: np.ndarray,
                     frame_box: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """b_v: the dilated binary change mask of one view's S x S input and output; changes outside
        ``frame_box`` (x0, x1, y0, y1: the input px that hold the frame) are dropped before dilating."""
        s = self.settings
        # mean over channels |G(x) − x| > τ, as the channel sum > 3τ (integers: no float pass over the image)
        diff = cv2.absdiff(gen, small)
        change = diff[..., 0].astype(np.uint16) + diff[..., 1] + diff[..., 2]   # 7x faster than .sum(axis=2)
        mask = (change > 3.0 * s.change_level).astype(np.uint8)
        if frame_box is not None:
            x0, x1, y0, y1 = frame_box
            keep = np.zeros_like(mask)
            keep[y0:y1, x0:x1] = mask[y0:y1, x0:x1]
            mask = keep
        if s.dilate_px:
            k = 2 * s.dilate_px + 1
            mask = cv2.dilate(mask, np.ones((k, k), np.uint8))
        return mask

    def __call__(self, image_bgr: np.ndarray) -> np.ndarray:
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8 or 0 in image_bgr.shape:
            raise ValueError(f"inpaint needs an (H, W, 3) uint8 BGR image, got {image_bgr.dtype} {image_bgr.shape}")
        h, w = image_bgr.shape[:2]
        views = plan_views((w, h), self.size, self.settings.fit, centred=True)
        scaled = resize_frame(image_bgr, views[0], self.resize)   # the frame itself when it is S x S already
        if views[0].plain:
            gen = self.generate(scaled)
            mask = self._change_mask(scaled, gen)
        else:   # tiles or a letterbox: G from the view that owns a pixel, b where every view that sees it agrees
            gen = np.empty_like(scaled)
            mask = np.ones(scaled.shape[:2], np.uint8)
            for view in views:
                small = view.take(scaled, self.settings.pad)
                g = self.generate(small)
                b = self._change_mask(small, g, view.frame_in_input())
                (u0, u1, v0, v1), (x0, x1, y0, y1) = view.owned, view.owned_in_input()
                gen[v0:v1, u0:u1] = g[y0:y1, x0:x1]
                (x0, x1, y0, y1), (ox, oy) = view.frame_in_input(), view.offset_xy
                mask[y0 - oy:y1 - oy, x0 - ox:x1 - ox] &= b[y0:y1, x0:x1]
        soft = soften(mask)
        self.changed_share = float(soft.mean())
        if self.changed_share == 0.0:
            return image_bgr
        # blend only inside the box around the repainted pixels (the rest of M is 0): the mask's box grown by
        # the blur's radius (2), where its positive 5x5 kernel makes soft non-zero, mapped to the frame
        gh, gw = mask.shape
        bx, by, bw, bh = cv2.boundingRect(mask)
        sx, sy = w / gw, h / gh
        x0, x1 = max(int(max(bx - 2, 0) * sx) - 2, 0), min(int(min(bx + bw + 2, gw) * sx) + 2, w)
        y0, y1 = max(int(max(by - 2, 0) * sy) - 2, 0), min(int(min(by + bh + 2, gh) * sy) + 2, h)
        big = upscale_window(soft, (w, h), (x0, x1, y0, y1))
        up = upscale_window(gen, (w, h), (x0, x1, y0, y1))
        out = image_bgr.copy()
        # I·(1 − M) + up·M in one pass, rounded (within 1 grey level of float blending; exact where M is 0)
        out[y0:y1, x0:x1] = cv2.blendLinear(np.ascontiguousarray(out[y0:y1, x0:x1]), np.ascontiguousarray(up),
                                            1.0 - big, np.ascontiguousarray(big))
        return out
