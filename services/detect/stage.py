"""The detect service: ``camera/image`` (or ``inpaint/image``) → ``detect/keypoints``.

With ``--input inpaint`` it subscribes to both streams and detects on ``inpaint/image``. When no
inpainted frame has arrived for ``fallback_s`` (0.5 s: the inpainter died, hangs or was never
started) it detects on the raw ``camera/image`` frames instead, and goes back to the inpainted
ones as soon as they return. A frame older than the last one detected (a late inpainted frame
after a fallback) is skipped, so ``detect/keypoints`` never runs backwards in ``seq``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from common import keys
from common.messages import Frame, Keypoints, camera_restarted
from common.profiles import get_profile
from common.service import Service
from services.detect.backends import BACKENDS, make_backend

INPUTS = ("camera", "inpaint")


@dataclass
class DetectSettings:
    profile: str = "panda-3j5kp"
    backend: str = "aruco"
    input: str = "camera"    # camera → camera/image; inpaint → inpaint/image, camera/image while it is silent
    model: str = ""          # weights for learned backends
    fallback_s: float = 0.5  # inpaint input: use camera/image after this long without inpaint/image

    def __post_init__(self) -> None:
        get_profile(self.profile)
        if self.backend not in BACKENDS:
            raise ValueError(f"--backend {self.backend!r}: choose one of {', '.join(BACKENDS)}")
        if self.input not in INPUTS:
            raise ValueError(f"--input {self.input!r}: choose one of {', '.join(INPUTS)}")
        if not self.fallback_s > 0:
            raise ValueError("--fallback-s must be a positive number of seconds")


class InputSelector:
    """Which frames to detect on: inpainted ones, or raw ones while the inpainter is silent.

    The newest raw frame waits in :attr:`pending`; :meth:`due_raw` hands it out once no inpainted
    frame has arrived for ``fallback_s`` (called on every raw frame and on a 20 ms tick, so the
    fallback starts ``fallback_s`` after the last inpainted frame, not a camera period later).
    """

    def __init__(self, fallback_s: float) -> None:
        self.fallback_s = fallback_s
        self._inpaint_at = -float("inf")
        self._last_seq = -1
        self.pending: Frame | None = None
        self.fallbacks = 0            # times detect switched to raw frames
        self.using_raw = False

    def take_inpainted(self, frame: Frame, now: float) -> bool:
        self._inpaint_at = now
        self.using_raw = False
        return self._newer(frame)

    def offer_raw(self, frame: Frame) -> None:
        self.pending = frame

    def due_raw(self, now: float) -> Frame | None:
        if self.pending is None or now - self._inpaint_at <= self.fallback_s:
            return None
        frame, self.pending = self.pending, None
        if not self._newer(frame):
            return None
        if not self.using_raw:
            self.using_raw = True
            self.fallbacks += 1
        return frame

    def _newer(self, frame: Frame) -> bool:
        if frame.seq <= self._last_seq and not camera_restarted(frame.seq, self._last_seq):  # late or repeated
            return False
        self._last_seq = frame.seq
        return True


class DetectStage:
    def __init__(self, settings: DetectSettings) -> None:
        self.settings = settings
        n = len(get_profile(settings.profile).markers)
        self.backend = make_backend(settings.backend, n, profile=settings.profile, model=settings.model)
        self.selector = InputSelector(settings.fallback_s)

    def process(self, frame: Frame) -> Keypoints:
        det = self.backend.detect(frame.image)
        out = Keypoints(seq=frame.seq, stamps=dict(frame.stamps), kind="detect",
                        xy=det.xy, visible=det.visible,
                        confidence=det.confidence)
        out.stamp("detect")
        return out

    def run(self, service: Service) -> None:
        if self.settings.input == "camera":
            service.subscribe(keys.CAMERA_IMAGE, Frame,
                              lambda f: service.publish(keys.DETECT_KEYPOINTS, self.process(f)))
            service.run()
            return

        def on_inpainted(f: Frame) -> None:
            was_raw = self.selector.using_raw
            if self.selector.take_inpainted(f, time.monotonic()):
                service.publish(keys.DETECT_KEYPOINTS, self.process(f))
            if was_raw:
                service.log.info("inpaint/image is back: detecting on inpainted frames again")

        def detect_raw() -> None:
            was_raw = self.selector.using_raw
            f = self.selector.due_raw(time.monotonic())
            if f is not None:
                if not was_raw:
                    service.log.warning("no inpaint/image for %.1f s: detecting on camera/image",
                                        self.settings.fallback_s)
                service.publish(keys.DETECT_KEYPOINTS, self.process(f))

        def on_raw(f: Frame) -> None:
            self.selector.offer_raw(f)
            detect_raw()

        service.subscribe(keys.INPAINT_IMAGE, Frame, on_inpainted)
        service.subscribe(keys.CAMERA_IMAGE, Frame, on_raw)
        service.run(tick=detect_raw, period_s=0.02)
