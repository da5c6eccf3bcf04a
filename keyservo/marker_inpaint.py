"""Marker removal: a small mask-based inpainting network, OpenCV Telea as the baseline, and their scores.

The network (:class:`MarkerInpainter`) is a U-Net whose bottleneck is a stack of LaMa-style fast
Fourier convolution blocks. Its input is the image with the hole zeroed plus the hole mask,
``x_in = [I ⊙ (1 − M), M]`` (I in [0, 1], BGR; M = 1 in the hole); its output ``Î = clamp(f(x_in), 0, 1)``
is a full image, and only the hole is kept::

    I_out = M ⊙ Î + (1 − M) ⊙ I

A Fourier unit turns a feature map ``x`` (C channels) into
``irfft2(φ(W · [Re F, Im F]))`` with ``F = rfft2(x)``, ``W`` a 1x1 convolution over the 2C
stacked real and imaginary parts and ``φ`` a ReLU: one layer whose receptive field is the whole
crop, so a hole larger than the convolutions' reach still sees the arm's far silhouette.

At run time the network only sees crops: each connected component of the union mask gets a
``crop x crop`` window (larger, in steps of 16, when the component needs it) centred on its
bounding box, all windows go through the network as one batch, and each result is pasted back
inside its own component only. Pixels outside the mask are never written.

Scores (:func:`evaluate`) are taken inside the masks against the clean twin:

* ``PSNR = 10 log10(255² / MSE)``, MSE over the masked pixels and the three channels
  (``inf`` for identical images);
* SSIM (Wang et al. 2004) with an 11x11 Gaussian window, σ = 1.5, ``C1 = (0.01·255)²``,
  ``C2 = (0.03·255)²``, computed per channel over the whole frame; the map is averaged over the
  channels and then over the masked pixels.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from common.dataset import atomic_torch_save
from keyservo.torch_threads import torch_threads

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "models" / "marker_inpainter.pt"
FORMAT = "keyservo.marker_inpainter/1"
_SSIM_SIGMA = 1.5
_SSIM_WIN = 11


class MarkerInpaintError(ValueError):
    """Bad inpainter configuration, weights file, image/mask pair or dataset folder."""


# --------------------------------------------------------------------------------------------- model


@dataclass(frozen=True)
class InpainterConfig:
    widths: tuple[int, ...] = (16, 32, 64, 96)   # channels per U-Net level; len - 1 downsamplings
    ffc_blocks: int = 3                          # Fourier residual blocks at the bottleneck
    crop: int = 128                              # training crop and run-time window (px)
    margin: int = 16                             # least context (px) around a component in its window

    def __post_init__(self) -> None:
        if len(self.widths) < 2 or any(int(w) < 4 for w in self.widths):
            raise MarkerInpaintError(f"widths needs at least two levels of >= 4 channels, got {self.widths}")
        if self.ffc_blocks < 0 or self.margin < 0:
            raise MarkerInpaintError("ffc_blocks and margin must be >= 0")
        if self.crop < 16 or self.crop % self.multiple:
            raise MarkerInpaintError(f"crop must be a multiple of {self.multiple} (2^levels), got {self.crop}")

    @property
    def multiple(self) -> int:
        """Window sides must be multiples of this (one halving per level below the top)."""
        return 2 ** (len(self.widths) - 1)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["widths"] = list(self.widths)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> InpainterConfig:
        known = {k: d[k] for k in ("widths", "ffc_blocks", "crop", "margin") if k in d}
        if "widths" in known:
            known["widths"] = tuple(int(w) for w in known["widths"])
        return cls(**known)


class FourierUnit(nn.Module):
    """``x ↦ irfft2(ReLU(W [Re rfft2 x, Im rfft2 x]))``, W a 1x1 convolution (2C → 2C)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2 * channels, 2 * channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        f = torch.fft.rfft2(x, norm="ortho")
        y = F.relu(self.conv(torch.cat([f.real, f.imag], dim=1)))
        re, im = y.chunk(2, dim=1)
        return torch.fft.irfft2(torch.complex(re, im), s=(h, w), norm="ortho")


class FFCBlock(nn.Module):
    """Residual fast-Fourier-convolution block: ``x + W_o [ReLU(conv3x3 x), FourierUnit(x)]``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.local = nn.Conv2d(channels, channels, 3, padding=1)
        self.spectral = FourierUnit(channels)
        self.out = nn.Conv2d(2 * channels, channels, 1)
        nn.init.zeros_(self.out.weight)      # each block starts as the identity
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.out(torch.cat([F.relu(self.local(x)), self.spectral(x)], dim=1))


def _conv(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2), nn.LeakyReLU(0.2, inplace=True))


class MarkerInpainter(nn.Module):
    """U-Net (stride-2 encoder, bilinear-upsampling decoder with skips) with FFC blocks at the bottom.

    ``forward(image, mask)``: image (B, 3, H, W) in [0, 1], mask (B, 1, H, W) in {0, 1};
    returns the predicted image (B, 3, H, W) in [0, 1]. H and W must be multiples of
    ``config.multiple``. The hole is zeroed inside, so the input pixels under the mask never
    reach the output.
    """

    def __init__(self, config: InpainterConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or InpainterConfig()
        w = [int(c) for c in config.widths]
        self.stem = nn.Sequential(_conv(4, w[0], 5), _conv(w[0], w[0]))
        self.down = nn.ModuleList(nn.Sequential(_conv(w[i], w[i + 1], 3, 2), _conv(w[i + 1], w[i + 1]))
                                  for i in range(len(w) - 1))
        self.bottleneck = nn.Sequential(*(FFCBlock(w[-1]) for _ in range(config.ffc_blocks)))
        self.up = nn.ModuleList(nn.Sequential(_conv(w[i + 1] + w[i], w[i]), _conv(w[i], w[i]))
                                for i in reversed(range(len(w) - 1)))
        self.head = nn.Conv2d(w[0], 3, 3, padding=1)
        nn.init.constant_(self.head.bias, 0.5)

    def forward(self, image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The predicted image, clamped to [0, 1] (see :meth:`raw` for the unclamped output)."""
        return self.raw(image, mask).clamp(0.0, 1.0)

    def raw(self, image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The unclamped linear output; training uses it so no pixel's gradient ever vanishes."""
        m = self.config.multiple
        if image.ndim != 4 or image.shape[1] != 3 or mask.shape != (image.shape[0], 1, *image.shape[2:]):
            raise MarkerInpaintError(f"need image (B, 3, H, W) and mask (B, 1, H, W), got {tuple(image.shape)} "
                                     f"and {tuple(mask.shape)}")
        if image.shape[2] % m or image.shape[3] % m:
            raise MarkerInpaintError(f"H and W must be multiples of {m}, got {tuple(image.shape[2:])}")
        x = self.stem(torch.cat([image * (1.0 - mask), mask], dim=1))
        skips = []
        for down in self.down:
            skips.append(x)
            x = down(x)
        x = self.bottleneck(x)
        for up, skip in zip(self.up, reversed(skips)):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = up(torch.cat([x, skip], dim=1))
        return self.head(x)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def save_weights(path: Path | str, model: MarkerInpainter, meta: dict[str, Any] | None = None) -> Path:
    """Write ``{"format", "config", "state_dict", "meta"}`` (tensors only, no pickled classes)."""
    payload = {"format": FORMAT, "config": model.config.to_dict(),
               "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
               "meta": json.loads(json.dumps(meta or {}))}
    return atomic_torch_save(path, payload)


def load_model(path: Path | str | None = None) -> tuple[MarkerInpainter, dict[str, Any]]:
    """The network in eval mode and the meta dict saved with it (default: the committed weights)."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise MarkerInpaintError(f"no marker-inpainter weights at {path}; train them with "
                                 "`keyservo train marker-inpainter --data DIR` or pass a weights path")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise MarkerInpaintError(f"{path} is not a {FORMAT} weights file")
    model = MarkerInpainter(InpainterConfig.from_dict(payload["config"]))
    model.load_state_dict(payload["state_dict"])
    model.eval()
    return model, dict(payload.get("meta", {}))


# --------------------------------------------------------------------------------------------- inference


def _check_pair(image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
        raise MarkerInpaintError(f"image must be (H, W, 3) uint8 BGR, got {image_bgr.dtype} {image_bgr.shape}")
    if mask.shape != image_bgr.shape[:2]:
        raise MarkerInpaintError(f"mask must be (H, W) = {image_bgr.shape[:2]}, got {mask.shape}")
    return np.ascontiguousarray(mask > 0, np.uint8)


@dataclass(frozen=True)
class Window:
    """One network window: top-left (x, y) in frame pixels, its side, and the component it serves."""

    x: int
    y: int
    size: int
    label: int


def plan_windows(union: np.ndarray, config: InpainterConfig) -> tuple[list[Window], np.ndarray]:
    """One window per connected component of ``union`` (8-connectivity) and the component labels."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(union, connectivity=8)
    windows = []
    m = config.multiple
    for lab in range(1, n):
        x, y, w, h = (int(v) for v in stats[lab, :4])
        need = max(w, h) + 2 * config.margin
        size = max(config.crop, int(math.ceil(need / m)) * m)
        cx, cy = x + w / 2.0, y + h / 2.0
        windows.append(Window(int(round(cx - size / 2)), int(round(cy - size / 2)), size, lab))
    return windows, labels


class MarkerRemover:
    """Runs the network on padded windows around each masked region and pastes the result inside the mask."""

    def __init__(self, model: MarkerInpainter | None = None, *, weights: Path | str | None = None,
                 threads: int | None = 1) -> None:
        """``threads``: torch's (process-wide) CPU thread count during a call (restored after); None: as is.

        One thread is the default: on a 2-core machine shared with other processes, two threads
        measured ~20x slower (65 ms vs 1.2 s a frame) from thread oversubscription.
        """
        if model is None:
            model, _ = load_model(weights)
        self.model = model.eval()
        self.config = model.config
        self.threads = threads

    @torch.inference_mode()
    def __call__(self, image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
        union = _check_pair(image_bgr, mask)
        out = image_bgr.copy()
        if not union.any():
            return out
        with torch_threads(self.threads):
            self._paint(image_bgr, union, out)
        return out

    def _paint(self, image_bgr: np.ndarray, union: np.ndarray, out: np.ndarray) -> None:
        windows, labels = plan_windows(union, self.config)
        h, w = union.shape
        pad = max(win.size for win in windows)
        img = cv2.copyMakeBorder(image_bgr, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
        hole = cv2.copyMakeBorder(union, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
        by_size: dict[int, list[Window]] = {}
        for win in windows:
            by_size.setdefault(win.size, []).append(win)
        for size, group in by_size.items():
            crops = np.stack([img[win.y + pad:win.y + pad + size, win.x + pad:win.x + pad + size] for win in group])
            holes = np.stack([hole[win.y + pad:win.y + pad + size, win.x + pad:win.x + pad + size] for win in group])
            x = torch.from_numpy(crops).permute(0, 3, 1, 2).float().div_(255.0)
            m = torch.from_numpy(holes).unsqueeze(1).float()
            pred = self.model(x, m).mul_(255.0).round_().clamp_(0, 255).byte().permute(0, 2, 3, 1).numpy()
            for win, p in zip(group, pred):
                x0, y0 = max(win.x, 0), max(win.y, 0)
                x1, y1 = min(win.x + size, w), min(win.y + size, h)
                sel = labels[y0:y1, x0:x1] == win.label
                region = out[y0:y1, x0:x1]
                region[sel] = p[y0 - win.y:y1 - win.y, x0 - win.x:x1 - win.x][sel]


@lru_cache(maxsize=4)
def _cached_remover(path: str) -> MarkerRemover:
    return MarkerRemover(weights=path)


def remove_markers(image_bgr: np.ndarray, mask_uint8: np.ndarray, *, weights: Path | str | None = None) -> np.ndarray:
    """The image with every pixel where ``mask_uint8 > 0`` repainted by the network; others untouched.

    Uses the committed weights (``models/marker_inpainter.pt``) unless ``weights`` names a file;
    the loaded network is kept for later calls.
    """
    return _cached_remover(str(Path(weights) if weights is not None else DEFAULT_WEIGHTS))(image_bgr, mask_uint8)


def telea(image_bgr: np.ndarray, mask: np.ndarray, radius: float = 3.0) -> np.ndarray:
    """OpenCV's fast-marching inpainting (Telea 2004) of the pixels where ``mask > 0``."""
    union = _check_pair(image_bgr, mask)
    return cv2.inpaint(image_bgr, union, radius, cv2.INPAINT_TELEA)


# --------------------------------------------------------------------------------------------- metrics


def _region(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    if a.shape != b.shape:
        raise MarkerInpaintError(f"images differ in shape: {a.shape} vs {b.shape}")
    if mask is not None and mask.shape != a.shape[:2]:
        raise MarkerInpaintError(f"mask must be {a.shape[:2]}, got {mask.shape}")
    return np.ones(a.shape[:2], bool) if mask is None else np.asarray(mask) > 0


def mse(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean squared difference over the masked pixels (all channels); nan for an empty mask."""
    sel = _region(a, b, mask)
    if not sel.any():
        return float("nan")
    d = a[sel].astype(np.float64) - b[sel].astype(np.float64)
    return float(np.mean(d * d))


def psnr_from_mse(value: float, peak: float = 255.0) -> float:
    if math.isnan(value):
        return float("nan")
    return float("inf") if value == 0 else 10.0 * math.log10(peak * peak / value)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """``10 log10(255² / MSE)`` over the masked pixels; inf when they are identical."""
    return psnr_from_mse(mse(a, b, mask))


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) SSIM map: Gaussian window (11x11, σ = 1.5), per channel, averaged over channels."""
    if a.shape != b.shape:
        raise MarkerInpaintError(f"images differ in shape: {a.shape} vs {b.shape}")
    x = a.astype(np.float64)
    y = b.astype(np.float64)
    if x.ndim == 2:
        x, y = x[:, :, None], y[:, :, None]
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2

    def blur(z: np.ndarray) -> np.ndarray:
        out = cv2.GaussianBlur(z, (_SSIM_WIN, _SSIM_WIN), _SSIM_SIGMA, borderType=cv2.BORDER_REFLECT)
        return out.reshape(z.shape)

    mx, my = blur(x), blur(y)
    vx = blur(x * x) - mx * mx
    vy = blur(y * y) - my * my
    cxy = blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s.mean(axis=2)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean of :func:`ssim_map` over the masked pixels (the whole image without a mask)."""
    sel = _region(a, b, mask)
    if not sel.any():
        return float("nan")
    # Only pixels within the window radius of the mask matter: crop to its padded bounding box
    # (exact: a masked pixel's window never reaches the crop's cut edges, and frame edges are kept).
    ys, xs = np.nonzero(sel)
    r = _SSIM_WIN // 2 + 1
    y0, y1 = max(int(ys.min()) - r, 0), min(int(ys.max()) + r + 1, sel.shape[0])
    x0, x1 = max(int(xs.min()) - r, 0), min(int(xs.max()) + r + 1, sel.shape[1])
    return float(ssim_map(a[y0:y1, x0:x1], b[y0:y1, x0:x1])[sel[y0:y1, x0:x1]].mean())


# --------------------------------------------------------------------------------------------- evaluation


@dataclass
class MethodScore:
    name: str
    psnr_mean: float = 0.0        # mean of per-frame PSNR (dB)
    psnr_pooled: float = 0.0      # PSNR of the MSE pooled over every masked pixel of every frame
    ssim_mean: float = 0.0        # mean of per-frame masked SSIM
    ms_p50: float = 0.0           # time per frame (ms)
    frames_won: int = 0           # frames where this method has the best PSNR
    per_frame_psnr: list[float] = field(default_factory=list, repr=False)


def _frame_ids(root: Path) -> list[str]:
    for sub in ("raw", "masks", "clean"):
        if not (root / sub).is_dir():
            raise MarkerInpaintError(f"{root} has no {sub}/ folder; evaluate a `keyservo datagen --markers on` "
                                     "folder (raw/, masks/, clean/)")
    ids = sorted(p.stem for p in (root / "masks").glob("*.png"))
    missing = [i for i in ids if not all((root / sub / f"{i}.png").is_file() for sub in ("raw", "clean"))]
    if missing:
        raise MarkerInpaintError(f"{root}: frames {missing[:5]} have a mask but no raw/ or clean/ image")
    if not ids:
        raise MarkerInpaintError(f"{root}/masks has no PNG frames")
    return ids


def evaluate(dataset_dir: Path | str, *, weights: Path | str | None = None, frames: int | None = None,
             remover: MarkerRemover | None = None, progress: bool = False) -> dict[str, Any]:
    """PSNR and SSIM inside the masks against the clean twin, for Telea and the network.

    Returns ``{"dataset", "frames", "masked_px", "weights", "methods": {"none"|"telea"|"net":
    {psnr_mean, psnr_pooled, ssim_mean, ms_p50, frames_won}}}``; "none" scores the raw render
    (markers still there). Frames without a mask are skipped; ``frames`` caps the count.
    """
    root = Path(dataset_dir)
    ids = _frame_ids(root)
    remover = remover or MarkerRemover(weights=weights)
    names = ("none", "telea", "net")
    sq = {k: 0.0 for k in names}
    per_psnr: dict[str, list[float]] = {k: [] for k in names}
    per_ssim: dict[str, list[float]] = {k: [] for k in names}
    times: dict[str, list[float]] = {k: [] for k in names}
    count, used = 0, 0
    iterator: Any = ids
    if progress:
        from tqdm import tqdm
        iterator = tqdm(ids, desc="evaluate", unit="frame")
    for fid in iterator:
        if frames is not None and used >= frames:
            break
        mask = cv2.imread(str(root / "masks" / f"{fid}.png"), cv2.IMREAD_UNCHANGED)
        if mask is None or mask.ndim != 2:
            raise MarkerInpaintError(f"{root}/masks/{fid}.png is not a single-channel label image")
        union = mask > 0
        if not union.any():
            continue
        raw = cv2.imread(str(root / "raw" / f"{fid}.png"), cv2.IMREAD_COLOR)
        clean = cv2.imread(str(root / "clean" / f"{fid}.png"), cv2.IMREAD_COLOR)
        outs = {"none": raw}
        times["none"].append(0.0)
        t = time.perf_counter()
        outs["telea"] = cv2.inpaint(raw, union.astype(np.uint8), 3, cv2.INPAINT_TELEA)
        times["telea"].append(1e3 * (time.perf_counter() - t))
        t = time.perf_counter()
        outs["net"] = remover(raw, mask)
        times["net"].append(1e3 * (time.perf_counter() - t))
        n_px = int(union.sum()) * 3
        for k in names:
            e = mse(outs[k], clean, union)
            sq[k] += e * n_px
            per_psnr[k].append(psnr_from_mse(e))
            per_ssim[k].append(ssim(outs[k], clean, union))
        count += n_px
        used += 1
    if used == 0:
        raise MarkerInpaintError(f"{root}: no frame has a marker mask")
    best = [max(("telea", "net"), key=lambda k: per_psnr[k][i]) for i in range(used)]
    methods = {}
    for k in names:
        finite = [v for v in per_psnr[k] if math.isfinite(v)]
        methods[k] = MethodScore(
            name=k, psnr_mean=statistics.fmean(finite) if finite else float("inf"),
            psnr_pooled=psnr_from_mse(sq[k] / count), ssim_mean=statistics.fmean(per_ssim[k]),
            ms_p50=statistics.median(times[k]), frames_won=sum(b == k for b in best) if k != "none" else 0)
    return {"dataset": str(root), "frames": used, "masked_px": count // 3,
            "weights": str(weights) if weights is not None else None,
            "methods": {k: {f: _finite(getattr(v, f)) for f in ("psnr_mean", "psnr_pooled", "ssim_mean", "ms_p50",
                                                               "frames_won")}
                        for k, v in methods.items()}}


def _finite(v: float | int) -> float | int | None:
    """JSON-safe number: inf/nan become None."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return round(v, 4) if isinstance(v, float) else v


def format_table(result: dict[str, Any]) -> str:
    """A Markdown table of :func:`evaluate`'s result."""
    lines = [f"frames: {result['frames']}, masked pixels: {result['masked_px']} ({result['dataset']})", "",
             "| method | PSNR mean (dB) | PSNR pooled (dB) | SSIM mean | ms/frame p50 | frames won |",
             "|---|---|---|---|---|---|"]
    labels = {"none": "no removal (raw)", "telea": "Telea (cv2.inpaint r=3)", "net": "marker inpainter (net)"}
    for k, v in result["methods"].items():
        def fmt(x: Any, nd: int) -> str:
            return "inf" if x is None else f"{x:.{nd}f}"
        won = "-" if k == "none" else str(v["frames_won"])
        lines.append(f"| {labels.get(k, k)} | {fmt(v['psnr_mean'], 2)} | {fmt(v['psnr_pooled'], 2)} | "
                     f"{fmt(v['ssim_mean'], 4)} | {fmt(v['ms_p50'], 1)} | {won} |")
    return "\n".join(lines)
