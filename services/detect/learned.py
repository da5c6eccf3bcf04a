"""The learned keypoint backend: a compact heatmap CNN with sub-pixel offsets, for batch-1 CPU inference.

Pipeline for one BGR frame of W x H pixels (OpenCV convention: pixel centres at integers):

1. letterbox into S x S (S = ``input_size``, :class:`Letterbox`): resize with ``cv2.INTER_AREA`` so that the
   longer side fills S, keeping the aspect ratio, and pad the shorter side on both halves; a square frame is a
   plain resize to S x S (no pad);
2. scale to [0, 1], normalise per channel, and run :class:`HeatmapModel`, which gives, at output stride r
   (h = w = S / r cells), K heatmap logits and 2K offsets (step 2 runs as :class:`DetectorGraph`, in an
   inference runtime);
3. decode each keypoint at its heatmap peak with the offsets (sub-pixel), map back to the frame.

Coordinates. The frame of W x H px sits in the network input scaled by s_x = w'/W, s_y = h'/H (w', h' the
scaled size: the longer side is S, s_x = s_y up to rounding the shorter one) at offset (p_x, p_y) px. An image
coordinate x (px), the input coordinate x_in and the continuous cell coordinate c of the output grid (cell j
has its centre at c = j) are related per axis by::

    x_in = (x + 0.5) · s_x − 0.5 + p_x,       x = (x_in − p_x + 0.5) / s_x − 0.5
    c = (x_in + 0.5) / r − 0.5,                so  x = (c + 0.5 − p_x / r) · r · W / w' − 0.5

(the same with y, H, h', p_y). This keeps pixel areas aligned through the resize. For a square frame
w' = S, p = 0: ``x = (c + 0.5) · r · W / S − 0.5``, computed exactly as before letterboxing was added.
"""

from __future__ import annotations

import dataclasses
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from scipy.special import expit
from torch import nn

from common.fuse import fuse_batchnorm
from common.inference import (
    AUTO_THREADS,
    DETECTOR_RUNTIME,
    ExportCache,
    Net,
    Tolerance,
    check_runtime,
    check_threads,
    compile_net,
    file_sha256,
    network_threads,
)
from common.views import FIT, FITS, PAD_VALUE, AreaResize, InputView, pad_colour, plan_views, resize_frame
from services.detect.backends import Detection

CHECKPOINT_FORMAT = "keyservo.HeatmapDetector/1"   # the weights file; written by keyservo.torch_io.save_detector


class ModelError(ValueError):
    """A detector checkpoint that is missing, corrupt, or does not fit the rig it is used on."""


# --------------------------------------------------------------------------------------------- config


def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a :class:`HeatmapModel` and to use it (saved in each weights file)."""

    n_keypoints: int
    input_size: int = 256                    # S: frames are resized to S x S
    image_size: tuple[int, int] = (480, 480)  # (W, H) of the frames it was trained on
    widths: tuple[int, ...] = (16, 32, 48, 64, 96)   # stem (/2), then stages at /4, /8, /16, /32
    blocks: tuple[int, ...] = (1, 2, 2, 1)   # residual blocks in the stages at /4, /8, /16, /32
    fpn_width: int = 48                      # channels of the top-down path
    head_width: int = 32                     # channels of the prediction head at /4
    sigma: float = 1.0                       # heatmap target width (cells); training only
    mean: tuple[float, float, float] = (0.1, 0.1, 0.1)   # per channel (B, G, R), on [0, 1] intensities
    std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    profile: str = ""
    labels: str = ""                         # which labels trained it: "aruco" or "truth"

    stride = 4                               # output stride r (fixed by the architecture)

    def __post_init__(self) -> None:
        if not (isinstance(self.n_keypoints, int) and 1 <= self.n_keypoints <= 64):
            raise ModelError(f"n_keypoints must be an integer in 1..64, got {self.n_keypoints!r}")
        if not (isinstance(self.input_size, int) and self.input_size >= 32 and self.input_size % 32 == 0):
            raise ModelError(f"input_size must be a multiple of 32 (>= 32), got {self.input_size!r}")
        if len(self.widths) != 5 or len(self.blocks) != 4 or min(self.widths) < 1 or min(self.blocks) < 0:
            raise ModelError(f"widths needs 5 positive entries and blocks 4 (>= 0), got {self.widths}, {self.blocks}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ModelError(f"image_size must be (W, H), got {self.image_size}")
        if self.sigma <= 0 or len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ModelError("sigma and std must be positive, mean and std need 3 entries")

    @property
    def grid(self) -> int:
        """Cells per side of the output heatmaps."""
        return self.input_size // self.stride

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ModelError(f"checkpoint config has unknown field(s) {unknown}; it was written by a newer "
                             "keyservo: update this checkout or retrain with `keyservo train detector`")
        try:
            return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
        except TypeError as exc:
            raise ModelError(f"checkpoint config is incomplete ({exc}); retrain with `keyservo train detector`") \
                from None


# --------------------------------------------------------------------------------------------- model


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Residual(nn.Module):
    """Basic residual block: x + BN(conv(ReLU(BN(conv(x))))), then ReLU."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.a = _conv_bn_relu(c, c)
        self.b = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.b(self.a(x)))


class HeatmapModel(nn.Module):
    """Keypoint heatmaps with sub-pixel offsets at output stride 4 (a CenterNet-style head on a small FPN).

    Layout: a stride-2 stem, four residual stages at strides 4, 8, 16 and 32, and a top-down path
    (1x1 lateral convolutions, nearest upsampling, addition) back to stride 4, where a 3x3 head
    predicts, per keypoint k and cell (i, j):

    * a heatmap logit z_k,ij, with H_k,ij = σ(z_k,ij);
    * an offset (ox, oy)_k,ij in cells, towards the keypoint.

    Training targets, for the keypoint at continuous cell coordinates (cx, cy) (see the module
    docstring for the frame ↔ cell map): the Gaussian ``Y_ij = exp(−((j − cx)² + (i − cy)²) / 2σ²)``
    with the nearest cell set to exactly 1 (penalty-reduced focal loss on H, as in CenterNet), and
    ``(ox, oy)_ij = (cx − j, cy − i)`` (L1 loss) on the 3x3 cells around the nearest cell. A
    keypoint outside the frame has an all-zero target: no peak.

    Decoding (:func:`decode`): the peak (i*, j*) = argmax H_k; every cell n of the 3x3 around it
    votes for ``(j_n + ox_n, i_n + oy_n)``; the estimate is the H-weighted mean of the votes, and
    the keypoint's confidence is H_k,i*j* ∈ [0, 1].

    Input: (B, 3, S, S) normalised BGR; output: (B, K, S/4, S/4) logits and (B, 2K, S/4, S/4) offsets,
    channels (ox_0, oy_0, ox_1, oy_1, ...).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        w, nb, f, k = config.widths, config.blocks, config.fpn_width, config.n_keypoints
        self.stem = _conv_bn_relu(3, w[0], 2)
        self.stages = nn.ModuleList(
            nn.Sequential(_conv_bn_relu(w[i], w[i + 1], 2), *[_Residual(w[i + 1]) for _ in range(nb[i])])
            for i in range(4))
        self.lateral = nn.ModuleList(nn.Conv2d(w[i + 1], f, 1) for i in range(4))
        self.head = nn.Sequential(_conv_bn_relu(f, config.head_width), nn.Conv2d(config.head_width, 3 * k, 1))
        nn.init.constant_(self.head[-1].bias[:k], -4.0)      # start with H ≈ 0.02: few false peaks
        nn.init.zeros_(self.head[-1].bias[k:])
        nn.init.normal_(self.head[-1].weight, std=1e-3)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feats = []
        x = self.stem(x)
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        p = self.lateral[3](feats[3])
        for i in (2, 1, 0):
            p = F.interpolate(p, size=feats[i].shape[-2:], mode="nearest") + self.lateral[i](feats[i])
        out = self.head(p)
        k = self.config.n_keypoints
        return out[:, :k], out[:, k:]


def count_macs(model: HeatmapModel) -> int:
    """Multiply-accumulates of the convolutions for one S x S input."""
    total = [0]

    def hook(mod: nn.Module, _inp: Any, out: torch.Tensor) -> None:
        assert isinstance(mod, nn.Conv2d)
        total[0] += out.numel() * mod.in_channels // mod.groups * mod.kernel_size[0] * mod.kernel_size[1]

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    s = model.config.input_size
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        model(torch.zeros(1, 3, s, s))
    model.train(was_training)
    for h in handles:
        h.remove()
    return total[0]


# --------------------------------------------------------------------------------------------- geometry


def frame_to_cells(xy: np.ndarray, config: ModelConfig, image_wh: tuple[int, int]) -> np.ndarray:
    """Image px (..., 2) → continuous output-cell coordinates, through the letterbox view (a square frame:
    c = (x + 0.5)·S/(W·r) − 0.5)."""
    return plan_views(image_wh, config.input_size, "letterbox")[0].frame_to_cells(xy, config.stride)


def cells_to_frame(c: np.ndarray, config: ModelConfig, image_wh: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`frame_to_cells` (a square frame: x = (c + 0.5)·r·W/S − 0.5)."""
    return plan_views(image_wh, config.input_size, "letterbox")[0].cells_to_frame(c, config.stride)


def decode(logits: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel peaks: (B, K, h, w) logits, (B, 2K, h, w) offsets → cells (B, K, 2) as (cx, cy), confidence (B, K).

    See :class:`HeatmapModel`: the H-weighted mean of the 3x3 votes (j_n + ox_n, i_n + oy_n) around the
    argmax, H = σ(logits); confidence = H at the argmax. σ is monotonic, so the argmax is taken on the
    logits and σ is evaluated on the 9 cells only (numpy: a frame's decode costs tens of µs).
    """
    logits, offsets = np.asarray(logits), np.asarray(offsets)
    b, k, h, w = logits.shape
    flat = logits.reshape(b, k, h * w)
    idx = flat.argmax(axis=-1)
    d = np.arange(-1, 2)
    ii = np.clip((idx // w)[..., None, None] + d[:, None], 0, h - 1)         # (B, K, 3, 1)
    jj = np.clip((idx % w)[..., None, None] + d[None, :], 0, w - 1)          # (B, K, 1, 3)
    lin = (ii * w + jj).reshape(b, k, 9)                                     # lin[..., 4] is the argmax
    wts = expit(np.take_along_axis(flat, lin, axis=-1).astype(np.float64))   # σ, without exp's overflow
    off = offsets.reshape(b, k, 2, h * w)
    vx = lin % w + np.take_along_axis(off[:, :, 0], lin, axis=-1)
    vy = lin // w + np.take_along_axis(off[:, :, 1], lin, axis=-1)
    norm = np.maximum(wts.sum(axis=-1), 1e-12)
    cells = np.stack([(wts * vx).sum(axis=-1) / norm, (wts * vy).sum(axis=-1) / norm], axis=-1)
    return cells, wts[..., 4].astype(np.float32)


def resize_input(image_bgr: np.ndarray, size: int, pad: tuple[int, int, int] | int = 0) -> np.ndarray:
    """(H, W, 3) uint8 → (size, size, 3) uint8: the letterbox view (:func:`plan_views`; ``cv2.INTER_AREA``, the
    training images' resize); a square frame is a plain resize, a non-square one is padded with ``pad``."""
    view = plan_views((image_bgr.shape[1], image_bgr.shape[0]), size, "letterbox")[0]
    return view.take(resize_frame(image_bgr, view), pad)


class DetectorGraph(nn.Module):
    """What an inference runtime runs: (1, S, S, 3) uint8 BGR → logits (1, K, h, w) and offsets (1, 2K, h, w).

    The network with its input normalisation, ``(x − 255·mean) / (255·std)`` per channel, and the HWC → CHW
    permute folded in, so that the caller hands over the resized frame as it is (no float copy in numpy).
    """

    def __init__(self, net: nn.Module, config: ModelConfig) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("mean", torch.tensor(config.mean, dtype=torch.float32).view(1, 3, 1, 1) * 255.0)
        self.register_buffer("inv_std", 1.0 / (torch.tensor(config.std, dtype=torch.float32).view(1, 3, 1, 1)
                                               * 255.0))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = image.permute(0, 3, 1, 2).float()
        return self.net((x - self.mean) * self.inv_std)


# --------------------------------------------------------------------------------------------- files


def load_model(path: str | Path, n_keypoints: int | None = None) -> HeatmapModel:
    """Load a weights file (``torch.load(weights_only=True)``) into an eval-mode :class:`HeatmapModel`.

    Raises :class:`ModelError` (a ValueError) for a missing or corrupt file, a file that is not a
    keyservo detector, or (when ``n_keypoints`` is given) a model for a different keypoint count.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"no detector model at {path}; train one with `keyservo train detector --data DIR "
                         f"--out {path}` or pass --model PATH")
    try:
        ckpt = torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise ModelError(f"{path} is not a readable torch checkpoint ({type(exc).__name__}: {str(exc)[:120]}); "
                         "retrain it with `keyservo train detector` or restore the file") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT or "state_dict" not in ckpt:
        raise ModelError(f"{path} is not a keyservo detector checkpoint (expected format {CHECKPOINT_FORMAT!r}); "
                         "weights files come from `keyservo train detector`")
    config = ModelConfig.from_dict(dict(ckpt.get("config") or {}))
    if n_keypoints is not None and config.n_keypoints != n_keypoints:
        raise ModelError(f"{path} detects {config.n_keypoints} keypoints (profile {config.profile or '?'}) but "
                         f"this rig has {n_keypoints}; pass the model trained for this profile "
                         f"(<profile>/detector.pt; `keyservo models` lists them) or retrain")
    model = HeatmapModel(config)
    try:
        model.load_state_dict(ckpt["state_dict"])
    except (RuntimeError, KeyError, TypeError) as exc:
        raise ModelError(f"{path}: weights do not fit the architecture in its config ({str(exc)[:160]}); "
                         "retrain with `keyservo train detector`") from None
    return model.eval()


TILE_CONFIDENCE = 0.3   # a tile's estimate counts as seen at σ ≥ this (the default visibility threshold)


def merge_views(views: tuple[InputView, ...], xy: np.ndarray, conf: np.ndarray,
                threshold: float = TILE_CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
    """Tiles' estimates (V, K, 2) frame px and confidences (V, K) → one per keypoint.

    Confident: c_vk ≥ ``threshold``. First, per keypoint, the tile with the largest c_vk + 2·[c_vk ≥
    threshold and v owns the estimate] (its owned part holds it, away from its cut edges; a faint peak in a
    tile's own part is no better than any other: a cut arm gives such peaks hundreds of px off). Those
    estimates r_k place the arm: the *framing* tile f is the one whose input holds every confident r_k with
    the largest least margin to its edges. It sees the arm whole, with every keypoint's context, as the training
    frames did, so each keypoint confident in f comes from f, and the rest keep their first pick (all of them
    do where no tile holds every r_k).
    """
    s = views[0].size
    confident = conf >= threshold
    owns = np.zeros(conf.shape, bool)
    for i, view in enumerate(views):
        u0, u1, v0, v1 = view.owned
        uv = view.to_input(xy[i]) - np.array(view.offset_xy, np.float64)     # resized-frame px
        owns[i] = (uv[:, 0] >= u0 - 0.5) & (uv[:, 0] < u1 - 0.5) & (uv[:, 1] >= v0 - 0.5) & (uv[:, 1] < v1 - 0.5)
    score = np.where(owns & confident, conf.astype(np.float64) + 2.0, conf.astype(np.float64))
    k = np.arange(conf.shape[1])
    pick = np.argmax(score, axis=0)
    placed = confident[pick, k]
    if placed.any():
        ref = xy[pick, k][placed]
        margins = [np.minimum(xin + 0.5, s - 0.5 - xin).min() for xin in (v.to_input(ref) for v in views)]
        framing = int(np.argmax(margins))
        if margins[framing] > 0:                            # no tile holds the whole arm: the first picks stand
            pick = np.where(confident[framing], framing, pick)
    return xy[pick, k], conf[pick, k]


# --------------------------------------------------------------------------------------------- backend


START_CHECK = Tolerance(f32=1e-3, bf16=0.5)   # logits and offsets (cells) against torch, on a noise image


@dataclass(frozen=True)
class LearnedSettings:
    threshold: float = 0.3     # visible = confidence >= threshold
    weak_floor: float = 0.1    # detect(weak=True): below threshold, xy is kept (a weak detection) from here up
    fuse: bool = True          # fold each BatchNorm into its convolution (same outputs, faster)
    warmup: int = 2            # frames run at start-up so the first real frame is not slow
    runtime: str = DETECTOR_RUNTIME  # common.inference.RUNTIMES; the fastest that keeps the accuracy (torch: fallback)
    threads: int = AUTO_THREADS  # the runtime's and the resize's threads (network_threads; torch's own count is
    #                              the process's: its entry point sets it)
    cache_dir: str = ""        # exported graphs; default common.inference.ExportCache's folder
    fit: str = FIT             # non-square frames: "tiles" (the training scale) or "letterbox" (plan_views)
    pad: str | int = PAD_VALUE  # a letterbox's pad: "mean" (255·mean, normalised 0) or a grey level 0..255

    def __post_init__(self) -> None:
        if self.fit not in FITS:
            raise ModelError(f"fit {self.fit!r}: choose one of {', '.join(FITS)}")
        if not (self.pad == "mean" or (isinstance(self.pad, int) and not isinstance(self.pad, bool)
                                       and 0 <= self.pad <= 255)):
            raise ModelError(f"pad must be 'mean' or a grey level 0..255, got {self.pad!r}")
        if not 0.0 <= self.threshold <= 1.0:
            raise ModelError(f"threshold must be in [0, 1], got {self.threshold}")
        if not 0.0 < self.weak_floor <= 1.0:
            raise ModelError(f"weak_floor must be in (0, 1], got {self.weak_floor}")
        check_runtime(self.runtime)
        check_threads(self.threads)


class LearnedBackend:
    """:class:`~services.detect.backends.KeypointBackend` for a :class:`HeatmapModel` weights file.

    ``detect`` runs the whole chain for one frame at batch 1 (resize, normalise, network, decode);
    ``visible`` is confidence ≥ ``settings.threshold`` and ``xy`` is NaN where a keypoint is not visible;
    with ``weak=True`` a keypoint below the threshold keeps its peak in ``xy`` when its confidence is ≥
    ``settings.weak_floor`` (a *weak* detection: still not visible; only the tracker's weak-detection
    rules use it, ``services.track.filters``). Ask for them only where a faint peak means something:
    on a frame the inpainter repainted (the arm restored, the keypoint partly seen), not on a raw frame
    whose occluder hides the keypoint (there the faint peak is a guess on the occluder, often far off;
    on a repainted frame it is much rarer).

    The network runs in ``settings.runtime`` (:mod:`common.inference`: ONNX Runtime by default, faster
    than eager torch on a CPU at the same accuracy; torch when the runtime cannot start, with a
    warning; :attr:`runtime` says which) as :class:`DetectorGraph`; decoding is numpy (:func:`decode`).
    The runtime and the frame's resize (:class:`~common.views.AreaResize`) get
    :func:`~common.inference.network_threads` threads (two by default); torch's (process-wide) count is left
    to the process's entry point: the detect service gives torch one thread unless ``--threads`` names more
    (``services.detect.__main__``), as its OpenMP stalls at barriers while another process holds the second core.
    """

    def __init__(self, n_keypoints: int, model_path: str | Path, settings: LearnedSettings | None = None) -> None:
        self.settings = settings = settings or LearnedSettings()
        self.n_keypoints = n_keypoints
        self.weights = Path(model_path)
        self.model = load_model(model_path, n_keypoints)
        self.config = cfg = self.model.config
        graph = DetectorGraph(fuse_batchnorm(self.model) if settings.fuse else self.model, cfg).eval()
        s = cfg.input_size
        example = np.random.default_rng(0).integers(0, 256, (1, s, s, 3), dtype=np.uint8)
        self.threads = network_threads(settings.threads, settings.runtime)   # the runtime's and the resize's
        self.resize = AreaResize(self.threads)
        self._net = compile_net(graph, [example], settings.runtime, threads=self.threads,
                                weights_sha256=file_sha256(model_path), tag=f"DetectorGraph/1 fuse={settings.fuse}",
                                cache=ExportCache(settings.cache_dir or None), tolerance=START_CHECK,
                                what=f"detector {Path(model_path).name}")
        self.runtime = self._net.runtime   # what runs: settings.runtime, or torch after a fallback
        self._pad = pad_colour(cfg.mean) if settings.pad == "mean" else int(settings.pad)
        blank = np.zeros((cfg.image_size[1], cfg.image_size[0], 3), np.uint8)
        for _ in range(settings.warmup):
            self.detect(blank)

    @property
    def net(self) -> Net:
        """The compiled network: (1, S, S, 3) uint8 → logits, offsets (what benchmarks time on its own)."""
        return self._net

    def predict(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One frame → xy (K, 2) frame px and confidence (K,) float32, for every keypoint (no threshold)."""
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(f"detect needs an (H, W, 3) uint8 BGR image, got {image_bgr.dtype} {image_bgr.shape}")
        h, w = image_bgr.shape[:2]
        if h < 1 or w < 1:
            raise ValueError(f"detect needs a non-empty image, got {image_bgr.shape}")
        views = plan_views((w, h), self.config.input_size, self.settings.fit, centred=True)
        scaled = resize_frame(image_bgr, views[0], self.resize)
        xys, confs = [], []
        for view in views:
            cells, conf = decode(*self._net(np.ascontiguousarray(view.take(scaled, self._pad))[None]))
            xys.append(view.cells_to_frame(cells[0], self.config.stride))
            confs.append(conf[0])                                            # σ: in [0, 1]
        if len(views) == 1:
            return xys[0], confs[0]
        return merge_views(views, np.stack(xys), np.stack(confs))

    def detect(self, image_bgr: np.ndarray, *, weak: bool = False) -> Detection:
        xy, conf = self.predict(image_bgr)
        visible = conf >= self.settings.threshold
        xy[~visible & ((conf < self.settings.weak_floor) | (not weak))] = np.nan
        return Detection(xy=xy, visible=visible, confidence=conf)

