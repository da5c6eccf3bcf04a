"""The mask-free occlusion inpainter: the Attention U-Net generator (its training critic: keyservo.training.critic).

Generator (the paper's "Attention U-Net", after Oktay et al.). Eight encoder stages (n ≤ 8 in
general), each two 3x3 conv-BN-ReLU at its resolution (its output e_k is the skip) followed by 2x2
max pooling; a bottleneck conv-BN-ReLU at S/2ⁿ (S/2ⁿ⁺¹ with the stem below); n decoder stages that
mirror them. Decoder stage k upsamples the deeper decoder feature with a 2x2 transposed
convolution to g_k (c_k channels), gates the skip with the attention coefficient of the paper::

    α(i, j) = σ(wᵀ [e_k(i, j); g_k(i, j)] + b),      e'_k = α · e_k

(a 1x1 convolution over the concatenation, one coefficient per pixel), and runs two 3x3
conv-BN-ReLU on [e'_k; g_k]. A final 1x1 convolution and tanh give the RGB image in [−1, 1];
that convolution also sees the input image itself, ``out = tanh(W [d_1; x] + b)``, a long skip
that makes the identity (an unoccluded pixel stays as it is) cheap to learn, so the stages spend
their width on what to paint. With ``stem=2`` a stride-2 3x3 conv-BN-ReLU comes first, so
stage 1 runs at S/2 (a quarter of the pixels), and d_1 is upsampled back to S x S (bilinear) for
that output convolution, which still sees x at full resolution. The input x is the occluded image in
[−1, 1] (BGR, S x S); no mask is given: the coefficients α act as learned soft masks.
"""

from __future__ import annotations

import dataclasses
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

CHECKPOINT_FORMAT = "keyservo.OcclusionInpainter/1"   # the weights file: {"format", "config", "state_dict", "meta"}
STAGES = 8


class InpainterModelError(ValueError):
    """A bad inpainter configuration, or a weights file that is missing, corrupt or foreign."""


@dataclass(frozen=True)
class GeneratorConfig:
    """Architecture of :class:`AttentionUNet` (saved in every weights file)."""

    input_size: int = 256                                   # S: frames are resized to S x S
    widths: tuple[int, ...] = (4, 16, 32, 64, 96, 96, 96, 96)  # channels c_1..c_n of the n stages (n ≤ 8)
    bottleneck: int = 96
    stem: int = 1                 # 1: stage 1 runs at S x S; 2: a stride-2 conv first, stage 1 at S/2 x S/2

    def __post_init__(self) -> None:
        if not 1 <= len(self.widths) <= STAGES or min(self.widths) < 1 or self.bottleneck < 1:
            raise InpainterModelError(f"widths needs 1 to {STAGES} positive entries (one per stage), "
                                      f"got {self.widths}")
        if self.stem not in (1, 2):
            raise InpainterModelError(f"stem must be 1 (full resolution) or 2 (a stride-2 conv first), "
                                      f"got {self.stem!r}")
        reach = self.stem * 2 ** len(self.widths)
        if not (isinstance(self.input_size, int) and self.input_size >= reach and self.input_size % reach == 0):
            raise InpainterModelError(f"input_size must be a multiple of {reach} (stem {self.stem}, then "
                                      f"{len(self.widths)} 2x2 poolings), got {self.input_size!r}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["widths"] = list(self.widths)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GeneratorConfig:
        try:
            return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
        except TypeError as exc:
            raise InpainterModelError(f"inpainter config {d} does not fit this keyservo ({exc}); retrain with "
                                      "`keyservo train inpainter`") from None


def _conv_bn_relu(cin: int, cout: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


def _double_conv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(*_conv_bn_relu(cin, cout), *_conv_bn_relu(cout, cout))


class AttentionGate(nn.Module):
    """e' = σ(wᵀ[e; g] + b) · e, one coefficient per pixel."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.score = nn.Conv2d(2 * channels, 1, 1)

    def coefficients(self, e: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.score(torch.cat([e, g], dim=1)))

    def forward(self, e: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return e * self.coefficients(e, g)


class AttentionUNet(nn.Module):
    """(B, 3, S, S) occluded image in [−1, 1] → (B, 3, S, S) inpainted image in [−1, 1]; see the module docstring."""

    def __init__(self, config: GeneratorConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or GeneratorConfig()
        w, n = config.widths, len(config.widths)
        self.stem = (nn.Sequential(nn.Conv2d(3, w[0], 3, 2, 1, bias=False), nn.BatchNorm2d(w[0]), nn.ReLU(inplace=True))
                     if config.stem == 2 else None)
        first = 3 if self.stem is None else w[0]
        self.encoder = nn.ModuleList(_double_conv(first if k == 0 else w[k - 1], w[k]) for k in range(n))
        self.pool = nn.MaxPool2d(2)
        self.bottleneck = nn.Sequential(*_conv_bn_relu(w[-1], config.bottleneck))
        deeper = [*w[1:], config.bottleneck]
        self.up = nn.ModuleList(nn.ConvTranspose2d(deeper[k], w[k], 2, 2) for k in range(n))
        self.gates = nn.ModuleList(AttentionGate(w[k]) for k in range(n))
        self.decoder = nn.ModuleList(_double_conv(2 * w[k], w[k]) for k in range(n))
        self.out = nn.Conv2d(w[0] + 3, 3, 1)
        with torch.no_grad():                 # start near the identity: out ≈ tanh(2 x)
            self.out.weight[:, w[0]:, 0, 0] = 2.0 * torch.eye(3)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x, skips = (image if self.stem is None else self.stem(image)), []
        for stage in self.encoder:
            x = stage(x)
            skips.append(x)
            x = self.pool(x)
        x = self.bottleneck(x)
        for k in reversed(range(len(self.encoder))):
            g = self.up[k](x)
            x = self.decoder[k](torch.cat([self.gates[k](skips[k], g), g], dim=1))
        if self.stem is not None:
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return torch.tanh(self.out(torch.cat([x, image], dim=1)))


# --------------------------------------------------------------------------------------------- files


def load_generator(path: Path | str) -> tuple[AttentionUNet, dict[str, Any]]:
    """An eval-mode :class:`AttentionUNet` and the meta saved with it; :class:`InpainterModelError` if unusable."""
    path = Path(path)
    if not path.is_file():
        raise InpainterModelError(f"no occlusion inpainter at {path}; train one with `keyservo train inpainter` "
                                  "or pass --model PATH")
    try:
        ckpt = torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise InpainterModelError(f"{path} is not a readable torch checkpoint ({type(exc).__name__}); "
                                  "retrain it with `keyservo train inpainter`") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InpainterModelError(f"{path} is not a keyservo occlusion inpainter (format {CHECKPOINT_FORMAT!r})")
    model = AttentionUNet(GeneratorConfig.from_dict(dict(ckpt.get("config") or {})))
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()})
    except (RuntimeError, KeyError) as exc:
        raise InpainterModelError(f"{path}: weights do not fit its config ({str(exc)[:160]})") from None
    return model.eval(), dict(ckpt.get("meta") or {})
