"""The WGAN critic of the occlusion inpainter (training only: the service runs the generator alone).

Five downsampling blocks (spectral-normalised 4x4 stride-2 convolution, LeakyReLU 0.2), a padded
3x3 spectral-normalised convolution, instance normalisation, LeakyReLU, and a spectral-normalised
linear layer giving one scalar score per image (not a patch map). Spectral normalisation divides
each weight W by its largest singular value σ(W), so the critic is roughly 1-Lipschitz before the
gradient penalty of :func:`keyservo.training.inpainter.gradient_penalty`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from services.inpaint.attention_unet import InpainterModelError


@dataclass(frozen=True)
class CriticConfig:
    widths: tuple[int, ...] = (8, 16, 32, 64, 64)   # the five downsampling blocks

    def __post_init__(self) -> None:
        if len(self.widths) != 5 or min(self.widths) < 1:
            raise InpainterModelError(f"the critic has five downsampling blocks; widths {self.widths}")


class Critic(nn.Module):
    """(B, 3, S, S) image in [−1, 1] → (B,) realism score; see the module docstring."""

    def __init__(self, config: CriticConfig | None = None, input_size: int = 256) -> None:
        super().__init__()
        self.config = config = config or CriticConfig()
        layers: list[nn.Module] = []
        cin = 3
        for c in config.widths:
            layers += [spectral_norm(nn.Conv2d(cin, c, 4, 2, 1)), nn.LeakyReLU(0.2, inplace=True)]
            cin = c
        layers += [spectral_norm(nn.Conv2d(cin, cin, 3, 1, 1)), nn.InstanceNorm2d(cin, affine=True),
                   nn.LeakyReLU(0.2, inplace=True)]
        self.features = nn.Sequential(*layers)
        side = input_size // 32
        self.linear = spectral_norm(nn.Linear(cin * side * side, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(self.features(x).flatten(1)).squeeze(1)
