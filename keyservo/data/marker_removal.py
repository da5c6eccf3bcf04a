"""Marker removal by the network: :class:`MarkerRemover` runs it on windows around each mask component.

The network only sees crops: each connected component of the union mask gets a ``crop x crop``
window (larger, in steps of 16, when the component needs it) centred on its bounding box, all
windows go through the network as one batch, and each result is pasted back inside its component.

As a removal target (:mod:`keyservo.data.removal`) this is ``keyservo.data.marker_removal:MarkerRemover``:
the loader makes one instance, which loads the weights once and belongs to its caller (no module-level
cache). ``telea`` is :func:`keyservo.data.removal.telea`, importable from here too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from keyservo.data.marker_net import InpainterConfig, MarkerInpainter, MarkerInpaintError, load_model
from keyservo.data.removal import check_pair, telea
from keyservo.torch_threads import torch_threads

__all__ = ["MarkerRemover", "Window", "plan_windows", "telea"]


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
    """Runs the network on padded windows around each masked region and pastes the result inside the mask.

    ``MarkerRemover()`` loads the committed weights (``models/marker_inpainter.pt``), ``weights=`` another
    file, ``model=`` takes a network as it is. The instance keeps its network for every later call.
    """

    def __init__(self, model: MarkerInpainter | None = None, *, weights: Path | str | None = None,
                 threads: int | None = 1) -> None:
        """``threads``: torch's (process-wide) CPU thread count during a call (restored after); None: as is.

        One thread is the default: on a 2-core machine shared with other processes, more threads
        oversubscribe the cores and run many times slower.
        """
        if model is None:
            model, _ = load_model(weights)
        self.model = model.eval()
        self.config = model.config
        self.threads = threads

    @torch.inference_mode()
    def __call__(self, image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
        union = check_pair(image_bgr, mask, MarkerInpaintError)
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
