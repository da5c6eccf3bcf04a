"""The detector backend interface and the registry that the detect service picks from."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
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


MODELS_DIR = Path(__file__).resolve().parents[2] / "models"


def default_model_path(profile: str) -> Path:
    """``models/<profile>/detector.pt``: a profile's committed detector (training writes it, the backend reads it)."""
    return MODELS_DIR / profile / "detector.pt"


def make_backend(name: str, n_keypoints: int, *, profile: str = "", model: str = "") -> KeypointBackend:
    """Build a backend by name; raises ValueError naming the valid choices or the missing model."""
    if name == "aruco":
        from services.detect.aruco import ArucoBackend
        return ArucoBackend(n_keypoints)
    if name == "learned":
        from services.detect.learned import LearnedBackend
        path = Path(model) if model else default_model_path(profile)
        if not path.is_file():
            raise ValueError(f"no detector model at {path}; train one with `keyservo train detector` "
                             "or pass --model PATH")
        return LearnedBackend(n_keypoints, path)
    raise ValueError(f"unknown detector backend {name!r}; choose one of {', '.join(BACKENDS)}")
