"""Folding BatchNorm into the convolution before it, for inference (shared by the detect and inpaint services)."""

from __future__ import annotations

import copy

from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


def fuse_batchnorm(model: nn.Module) -> nn.Module:
    """An eval-mode copy in which every Conv2d followed by a BatchNorm2d is one Conv2d.

    With BN(z) = γ (z − μ) / √(σ² + ε) + β the fused weights are W' = W γ/√(σ² + ε) and
    b' = (b − μ) γ/√(σ² + ε) + β: the same function with one pass over the activations fewer.
    """
    fused = copy.deepcopy(model).eval()
    for mod in fused.modules():
        if isinstance(mod, nn.Sequential):
            for i in range(len(mod) - 1):
                if isinstance(mod[i], nn.Conv2d) and isinstance(mod[i + 1], nn.BatchNorm2d):
                    mod[i] = fuse_conv_bn_eval(mod[i], mod[i + 1])
                    mod[i + 1] = nn.Identity()
    return fused
