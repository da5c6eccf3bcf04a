"""The detector backend interface and the registry that the detect service picks from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Detection:
    """K keypoints: ``xy`` (K, 2) px (NaN where not visible), ``visible`` (K,), ``confidence`` (K,)."""

    xy: np.ndarray
    visible: np.ndarray
    confidence: np.ndarray


class KeypointBackend(Protocol):
    n_keypoints: int

    def detect(self, image_bgr: np.ndarray) -> Detection: ...


BACKENDS = ("aruco", "learned")


def make_backend(name: str, n_keypoints: int, **options: object) -> KeypointBackend:
    """Build a backend by name; raises ValueError naming the valid choices."""
    if name == "aruco":
        from services.detect.aruco import ArucoBackend
        return ArucoBackend(n_keypoints)
    if name == "learned":
        raise ValueError("detector 'learned' needs a trained model; it arrives with the markerless issue. "
                         "Use --backend aruco")
    raise ValueError(f"unknown detector backend {name!r}; choose one of {', '.join(BACKENDS)}")
