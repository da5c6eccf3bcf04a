"""The marker-removal network: a small mask-based inpainter (U-Net with LaMa-style Fourier blocks).

The network (:class:`MarkerInpainter`) is a U-Net whose bottleneck is a stack of LaMa-style fast
Fourier convolution blocks. Its input is the image with the hole zeroed plus the hole mask,
``x_in = [I ⊙ (1 − M), M]`` (I in [0, 1], BGR; M = 1 in the hole); its output ``Î = clamp(f(x_in), 0, 1)``
is a full image, and only the hole is kept::

    I_out = M ⊙ Î + (1 − M) ⊙ I

A Fourier unit turns a feature map ``x`` (C channels) into
``irfft2(φ(W · [Re F, Im F]))`` with ``F = rfft2(x)``, ``W`` a 1x1 convolution over the 2C
stacked real and imaginary parts and ``φ`` a ReLU: one layer whose receptive field is the whole
crop, so a hole larger than the convolutions' reach still sees the arm's far silhouette.

Weights files (``{"format", "config", "state_dict", "meta"}``) are read by :func:`load_model` and
written by :func:`keyservo.torch_io.save_marker_inpainter`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from common.model_paths import MARKER_INPAINTER, ModelNotFoundError, resolve

FORMAT = "keyservo.marker_inpainter/1"
TRAIN_HINT = "keyservo train marker-inpainter --data DIR"


class MarkerInpaintError(ValueError):
    """Bad inpainter configuration, weights file, image/mask pair or dataset folder."""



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


def default_weights() -> Path:
    """The committed marker inpainter: ``marker_inpainter.pt`` from ``$KEYSERVO_MODELS`` or the installed weights
    (:mod:`common.model_paths`); :class:`MarkerInpaintError` names where it looked when neither has it."""
    try:
        return resolve(MARKER_INPAINTER, what="marker-inpainter weights", flag="weights=", train=TRAIN_HINT)
    except ModelNotFoundError as exc:
        raise MarkerInpaintError(str(exc)) from None


def load_model(path: Path | str | None = None) -> tuple[MarkerInpainter, dict[str, Any]]:
    """The network in eval mode and the meta dict saved with it (default: :func:`default_weights`)."""
    path = Path(path) if path is not None else default_weights()
    if not path.is_file():
        raise MarkerInpaintError(f"no marker-inpainter weights at {path}; train them with `{TRAIN_HINT}` "
                                 "or pass a weights path")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise MarkerInpaintError(f"{path} is not a {FORMAT} weights file")
    model = MarkerInpainter(InpainterConfig.from_dict(payload["config"]))
    model.load_state_dict(payload["state_dict"])
    model.eval()
    return model, dict(payload.get("meta", {}))
