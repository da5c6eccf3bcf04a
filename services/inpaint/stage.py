"""The inpaint service: republishes each ``camera/image`` as ``inpaint/image``.

Backends: ``copy`` forwards the frame unchanged, adding its ``inpaint`` stamp; it is what
``--inpaint on`` runs until the occlusion model lands, so the topology (and its latency) is
already the one a GPU inpainter will use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import keys
from common.messages import Frame
from common.service import Service

INPAINT_BACKENDS = ("copy",)


@dataclass
class InpaintSettings:
    backend: str = "copy"

    def __post_init__(self) -> None:
        if self.backend not in INPAINT_BACKENDS:
            raise ValueError(f"--backend {self.backend!r}: choose one of {', '.join(INPAINT_BACKENDS)}")


class InpaintStage:
    def __init__(self, settings: InpaintSettings) -> None:
        self.settings = settings

    def inpaint(self, image: np.ndarray) -> np.ndarray:
        return image

    def process(self, frame: Frame) -> Frame:
        out = Frame(seq=frame.seq, stamps=dict(frame.stamps), image=self.inpaint(frame.image), source=frame.source)
        out.stamp("inpaint")
        return out

    def run(self, service: Service) -> None:
        service.subscribe(keys.CAMERA_IMAGE, Frame, lambda f: service.publish(keys.INPAINT_IMAGE, self.process(f)))
        service.run()
