"""Marker removal: the protocol every remover follows, the built-in ones, and loading one by name.

A remover is a callable ``(image_bgr, mask) -> image_bgr``: ``image_bgr`` is (H, W, 3) uint8 BGR,
``mask`` (H, W) with the pixels to repaint ``> 0`` (datagen passes 0/255), and it returns a new
(H, W, 3) uint8 image. A removal is named by a target:

* ``telea``: OpenCV's fast-marching inpainting (Telea 2004), radius :data:`TELEA_RADIUS_PX`;
* ``none``: the image as it is;
* ``MODULE:FUNC``: any importable callable. When it names a class, :func:`load_remover` makes one
  instance with no arguments and hands it to the caller, which owns it (and whatever it loaded):
  ``keyservo.data.marker_removal:MarkerRemover`` is the trained network with the committed weights.

Targets from before a module moved (they stand in committed model cards and in datasets' meta.json)
keep working through :data:`MOVED_CALLABLES` and :data:`MOVED_MODULES`. Nothing here imports torch:
the network's module is imported only when a target names it.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable

import cv2
import numpy as np

from keyservo.data.errors import RemovalError

Remover = Callable[[np.ndarray, np.ndarray], np.ndarray]

BUILTIN_REMOVALS = ("telea", "none")
TELEA_RADIUS_PX = 3.0            # neighbourhood OpenCV's Telea inpainting draws from, px
NET_TARGET = "keyservo.data.marker_removal:MarkerRemover"
# Old names of moved removals: whole targets first, then module renames (MODULE:FUNC -> NEW_MODULE:FUNC).
MOVED_CALLABLES = {
    "keyservo.marker_inpaint:remove_markers": NET_TARGET,
    "keyservo.data.marker_removal:remove_markers": NET_TARGET,
}
MOVED_MODULES = {"keyservo.marker_inpaint": "keyservo.data.marker_removal"}
_TARGET_RE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")


def check_pair(image_bgr: np.ndarray, mask: np.ndarray, error: type[ValueError] = RemovalError) -> np.ndarray:
    """The (H, W) uint8 0/1 union of ``mask > 0``, after checking the image is (H, W, 3) uint8 and the mask (H, W)."""
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
        raise error(f"image must be (H, W, 3) uint8 BGR, got {image_bgr.dtype} {image_bgr.shape}")
    if mask.shape != image_bgr.shape[:2]:
        raise error(f"mask must be (H, W) = {image_bgr.shape[:2]}, got {mask.shape}")
    return np.ascontiguousarray(mask > 0, np.uint8)


def telea(image_bgr: np.ndarray, mask: np.ndarray, radius: float = TELEA_RADIUS_PX) -> np.ndarray:
    """OpenCV's fast-marching inpainting (Telea 2004) of the pixels where ``mask > 0``."""
    return cv2.inpaint(image_bgr, check_pair(image_bgr, mask), radius, cv2.INPAINT_TELEA)


def no_removal(image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The ``none`` removal: the image, markers and all."""
    return image_bgr


def parse_removal(spec: str, *, default_name: str) -> tuple[str, str]:
    """``telea`` | ``none`` | ``MODULE:FUNC`` | ``NAME=MODULE:FUNC`` → (name, target)."""
    name, _, target = spec.rpartition("=")
    if target in BUILTIN_REMOVALS:
        return name or target, target
    if not _TARGET_RE.match(target):
        raise RemovalError(f"marker removal {spec!r}: use telea, none, MODULE:FUNC or NAME=MODULE:FUNC "
                           f"(e.g. net={NET_TARGET})")
    return name or default_name, target


def resolve_target(target: str) -> str:
    """``target`` with a moved module or callable replaced by its present name."""
    if target in MOVED_CALLABLES:
        return MOVED_CALLABLES[target]
    module, sep, attr = target.partition(":")
    return MOVED_MODULES.get(module, module) + sep + attr


def load_remover(target: str) -> Remover:
    """``telea``, ``none`` or ``MODULE:FUNC`` (a class: a new instance, which the caller owns) as a remover."""
    if target == "telea":
        return telea
    if target == "none":
        return no_removal
    module, _, attr = resolve_target(target).partition(":")
    try:
        obj = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError, ValueError) as exc:
        raise RemovalError(f"marker removal {target!r}: cannot load it ({exc}); "
                           "check the module path or use --removal telea") from None
    if isinstance(obj, type):
        try:
            obj = obj()
        except (ValueError, OSError) as exc:       # e.g. the network's weights are missing
            raise RemovalError(f"marker removal {target!r}: {attr}() failed: {exc}") from exc
    if not callable(obj):
        raise RemovalError(f"marker removal {target!r} is not callable")
    return obj


def apply_remover(fn: Remover, name: str, raw: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Run ``fn`` on a copy of ``raw`` with the binary union mask (0/255) and check what comes back."""
    try:
        out = np.asarray(fn(raw.copy(), (mask > 0).astype(np.uint8) * 255))
    except (ValueError, OSError) as exc:       # e.g. a bad image/mask pair, or a file the remover reads
        raise RemovalError(f"marker removal {name!r} failed: {exc}") from exc
    if out.shape != raw.shape or out.dtype != np.uint8:
        raise RemovalError(f"marker removal {name!r} returned {out.dtype} {out.shape}; "
                           f"it must return uint8 BGR {raw.shape}")
    return out
