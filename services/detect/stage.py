"""The detect service: ``camera/image`` (or ``inpaint/image``) → ``detect/keypoints``."""

from __future__ import annotations

from dataclasses import dataclass

from common import keys
from common.messages import Frame, Keypoints
from common.profiles import get_profile
from common.service import Service
from services.detect.backends import BACKENDS, make_backend

INPUTS = ("camera", "inpaint")


@dataclass
class DetectSettings:
    profile: str = "panda-3j5kp"
    backend: str = "aruco"
    input: str = "camera"    # camera → camera/image; inpaint → inpaint/image
    model: str = ""          # weights for learned backends

    def __post_init__(self) -> None:
        get_profile(self.profile)
        if self.backend not in BACKENDS:
            raise ValueError(f"--backend {self.backend!r}: choose one of {', '.join(BACKENDS)}")
        if self.input not in INPUTS:
            raise ValueError(f"--input {self.input!r}: choose one of {', '.join(INPUTS)}")


class DetectStage:
    def __init__(self, settings: DetectSettings) -> None:
        self.settings = settings
        n = len(get_profile(settings.profile).markers)
        self.backend = make_backend(settings.backend, n, profile=settings.profile, model=settings.model)

    def process(self, frame: Frame) -> Keypoints:
        det = self.backend.detect(frame.image)
        out = Keypoints(seq=frame.seq, stamps=dict(frame.stamps), kind="detect",
                        xy=det.xy, visible=det.visible,
                        confidence=det.confidence)
        out.stamp("detect")
        return out

    def run(self, service: Service) -> None:
        stream = keys.CAMERA_IMAGE if self.settings.input == "camera" else keys.INPAINT_IMAGE
        service.subscribe(stream, Frame, lambda f: service.publish(keys.DETECT_KEYPOINTS, self.process(f)))
        service.run()
