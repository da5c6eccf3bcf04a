"""Writing torch files: atomic saves, and the weights files of the three networks (their readers sit with the networks).

Every file holds tensors and plain containers only, so each reader loads it with ``torch.load(weights_only=True)``:

* detector, read by :func:`services.detect.learned.load_model`: ``{"format", "config", "state_dict"}``,
  floating-point tensors as float16 unless ``half=False`` (they load back as float32);
* occlusion inpainter (the generator), read by :func:`services.inpaint.attention_unet.load_generator`:
  ``{"format", "config", "state_dict" (float16), "meta"}``;
* marker inpainter, read by :func:`keyservo.data.marker_net.load_model`:
  ``{"format", "config", "state_dict" (float32), "meta" (JSON values only)}``.

The services only read weights; writing them is the training side's job, so these writers live here.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from common.dataset import atomic_write_bytes

if TYPE_CHECKING:      # imported where used: keyservo.data may import this module
    from keyservo.data.marker_net import MarkerInpainter
    from services.detect.learned import HeatmapModel
    from services.inpaint.attention_unet import AttentionUNet


def atomic_torch_save(path: str | Path, obj: Any) -> Path:
    """``torch.save(obj)`` to ``path`` (parents made) through :func:`common.dataset.atomic_write_bytes`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _tensors(model: nn.Module, half: bool) -> dict[str, torch.Tensor]:
    """The state dict, detached copies; floating-point tensors as float16 when ``half``."""
    def store(v: torch.Tensor) -> torch.Tensor:
        v = v.detach().clone()
        return v.half() if half and v.is_floating_point() else v
    return {k: store(v) for k, v in model.state_dict().items()}


def save_detector(path: str | Path, model: HeatmapModel, *, half: bool = True) -> Path:
    """Write a :class:`services.detect.learned.HeatmapModel` weights file atomically (float16 unless ``half=False``)."""
    from services.detect.learned import CHECKPOINT_FORMAT

    return atomic_torch_save(path, {"format": CHECKPOINT_FORMAT, "config": model.config.to_dict(),
                                    "state_dict": _tensors(model, half)})


def save_generator(path: str | Path, model: AttentionUNet, meta: dict[str, Any] | None = None) -> Path:
    """Write a :class:`services.inpaint.attention_unet.AttentionUNet` (float16) with its config and ``meta``."""
    from services.inpaint.attention_unet import CHECKPOINT_FORMAT

    return atomic_torch_save(path, {"format": CHECKPOINT_FORMAT, "config": model.config.to_dict(),
                                    "state_dict": _tensors(model, True), "meta": meta or {}})


def save_marker_inpainter(path: str | Path, model: MarkerInpainter, meta: dict[str, Any] | None = None) -> Path:
    """Write a :class:`keyservo.data.marker_net.MarkerInpainter` (float32) with its config and ``meta``."""
    from keyservo.data.marker_net import FORMAT

    return atomic_torch_save(path, {"format": FORMAT, "config": model.config.to_dict(),
                                    "state_dict": _tensors(model, False), "meta": json.loads(json.dumps(meta or {}))})
