"""The detector backend interface and the registry that the detect service picks from."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from common.model_paths import detector_name, resolve
from common.profiles import get_profile


@dataclass
class Detection:
    """K keypoints: ``xy`` (K, 2) px, ``visible`` (K,), ``confidence`` (K,).

    ``xy`` is NaN where not visible, except for a learned backend's *weak* peaks (``detect(…, weak=True)``):
    not visible, but with the peak's position and its low confidence, for track to carry a fading keypoint on.
    """

    xy: np.ndarray
    visible: np.ndarray
    confidence: np.ndarray


class KeypointBackend(Protocol):
    n_keypoints: int

    def detect(self, image_bgr: np.ndarray) -> Detection: ...


BACKENDS = ("aruco", "learned")


TRAIN_HINT = "keyservo train detector --data DIR"


def model_path(profile: str, model: str = "") -> Path:
    """The detector weights to load: ``model`` when given, else ``<rig name>/detector.pt`` from
    ``$KEYSERVO_MODELS`` or the installed weights (:mod:`common.model_paths`); a miss raises
    :class:`~common.model_paths.ModelNotFoundError` naming where it looked. ``profile``: a built-in
    name or a rig file's path."""
    name = detector_name(get_profile(profile).name)
    return resolve(name, model or None, what="detector model", flag="--model", train=TRAIN_HINT)


def default_model_path(profile: str) -> Path:
    """A profile's default detector (``<profile>/detector.pt``, found as :func:`model_path` finds it)."""
    return model_path(profile)


def make_backend(name: str, n_keypoints: int, *, profile: str = "", model: str = "") -> KeypointBackend:
    """Build a backend by name; raises ValueError naming the valid choices or the missing model."""
    if name == "aruco":
        from services.detect.aruco import ArucoBackend
        return ArucoBackend(n_keypoints)
    if name == "learned":
        from services.detect.learned import LearnedBackend
        return LearnedBackend(n_keypoints, model_path(profile, model))
    raise ValueError(f"unknown detector backend {name!r}; choose one of {', '.join(BACKENDS)}")
