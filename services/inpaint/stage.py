"""The inpaint service: ``camera/image`` → ``inpaint/image``, occluders repainted out of the arm.

Backends: ``net`` (default) runs the mask-free occlusion inpainter
(:class:`services.inpaint.inpainter.OcclusionInpainter`, ``models/occlusion_inpainter.pt``);
``copy`` forwards the frame unchanged (the topology and its latency without the network).

Policies (``keyservo up --inpaint on`` runs ``always``, ``--inpaint auto`` runs ``auto``):
``always`` repaints every frame. ``auto`` repaints only while occlusion is likely: for
``auto_hold_s`` after a ``detect/keypoints`` message whose lowest confidence was below
``auto_confidence`` (a keypoint the detector is unsure of, or has lost); other frames are
forwarded unchanged, so detect can read ``inpaint/image`` under both policies. Every output carries
the ``inpaint`` stamp; its ``source`` ends in ``+inpainted`` when the network repainted it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common import keys
from common.messages import Frame, Keypoints
from common.service import Service

INPAINT_BACKENDS = ("net", "copy")
INPAINT_POLICIES = ("always", "auto")


@dataclass
class InpaintSettings:
    backend: str = "net"
    model: str = ""                # weights; default models/occlusion_inpainter.pt
    policy: str = "always"         # always, or auto: only while the detector is unsure
    auto_confidence: float = 0.5   # auto: repaint after a detection whose lowest confidence is below this
    auto_hold_s: float = 2.0       # auto: ... for this long
    threads: int = 1
    device: str = "cpu"            # cuda on a GPU host (with a CUDA build of torch)

    def __post_init__(self) -> None:
        if self.backend not in INPAINT_BACKENDS:
            raise ValueError(f"--backend {self.backend!r}: choose one of {', '.join(INPAINT_BACKENDS)}")
        if self.policy not in INPAINT_POLICIES:
            raise ValueError(f"--policy {self.policy!r}: choose one of {', '.join(INPAINT_POLICIES)}")
        if not 0.0 <= self.auto_confidence <= 1.0 or self.auto_hold_s < 0:
            raise ValueError("--auto-confidence must be in [0, 1] and --auto-hold-s >= 0")


class AutoGate:
    """Whether to repaint: ``always``; or ``auto``, within ``auto_hold_s`` of the last unsure detection."""

    def __init__(self, settings: InpaintSettings) -> None:
        self.settings = settings
        self._unsure_at = -np.inf

    def on_detection(self, confidence: np.ndarray, now: float) -> None:
        if len(confidence) and float(np.min(confidence)) < self.settings.auto_confidence:
            self._unsure_at = now

    def active(self, now: float) -> bool:
        return self.settings.policy == "always" or now - self._unsure_at <= self.settings.auto_hold_s


class InpaintStage:
    def __init__(self, settings: InpaintSettings) -> None:
        self.settings = settings
        self.gate = AutoGate(settings)
        self._inpainter = None
        if settings.backend == "net":
            from services.inpaint.inpainter import InpainterSettings, OcclusionInpainter

            self._inpainter = OcclusionInpainter(settings.model or None,
                                                 InpainterSettings(threads=settings.threads, device=settings.device))

    def inpaint(self, image: np.ndarray) -> np.ndarray:
        return image if self._inpainter is None else self._inpainter(image)

    def process(self, frame: Frame, now: float | None = None) -> Frame:
        now = time.monotonic() if now is None else now
        active = self._inpainter is not None and self.gate.active(now)
        image = self.inpaint(frame.image) if active else frame.image
        out = Frame(seq=frame.seq, stamps=dict(frame.stamps), image=image,
                    source=frame.source + ("+inpainted" if active else ""))
        out.stamp("inpaint")
        return out

    def on_detection(self, kp: Keypoints) -> None:
        self.gate.on_detection(np.asarray(kp.confidence, float), time.monotonic())

    def run(self, service: Service) -> None:
        service.subscribe(keys.CAMERA_IMAGE, Frame, lambda f: service.publish(keys.INPAINT_IMAGE, self.process(f)))
        if self.settings.policy == "auto":
            service.subscribe(keys.DETECT_KEYPOINTS, Keypoints, self.on_detection)
        service.run()
