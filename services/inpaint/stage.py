"""The inpaint service: ``camera/image`` → ``inpaint/image``, occluders repainted out of the arm.

Backends: ``net`` (default) runs the mask-free occlusion inpainter
(:class:`services.inpaint.inpainter.OcclusionInpainter`; ``--model`` or the default ``occlusion_inpainter_shift.pt``,
found by :mod:`common.model_paths`);
``copy`` forwards the frame unchanged (the topology and its latency without the network).

Policies (``keyservo up --inpaint on`` runs ``always``, ``--inpaint auto`` runs ``auto``):
``always`` repaints every frame. ``auto`` repaints only while occlusion is likely: for
``auto_hold_s`` after a ``detect/keypoints`` message whose lowest confidence was below
``auto_confidence`` (a keypoint the detector is unsure of, or has lost); other frames are
forwarded unchanged, so detect can read ``inpaint/image`` under both policies. Every output carries
the ``inpaint`` stamp; its ``source`` ends in ``+inpainted`` when the network repainted it.

Goal frames (``goal/image``) get the same policy, on their own: the inpainter's version goes to
``inpaint/goal`` (same ``seq``, the ``inpaint`` stamp), never to ``inpaint/image``, and the live gate
neither opens nor closes for them. ``always`` repaints a goal frame at once; ``auto`` waits for
detect's reading of that goal frame (``detect/goal``, same ``seq``) and repaints it only when that
reading's lowest confidence is below ``auto_confidence``.

Several rigs in one process (``--rig A --rig B``): :meth:`InpaintStage.for_rig` gives each rig its own
gate and goal state on the first stage's network, loaded once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from common import keys
from common.inference import (
    AUTO_THREADS,
    INPAINTER_RUNTIME,
    RUNTIMES,
    THREADS_HELP,
    check_runtime,
    check_threads,
    process_threads,
)
from common.messages import Frame, Keypoints, MessageError
from common.service import Service
from common.settings import SettingsError

if TYPE_CHECKING:
    from services.inpaint.inpainter import OcclusionInpainter

INPAINT_BACKENDS = ("net", "copy")
INPAINT_POLICIES = ("always", "auto")


@dataclass
class InpaintSettings:
    backend: str = "net"
    model: str = ""                # weights; default occlusion_inpainter_shift.pt ($KEYSERVO_MODELS, then the package)
    policy: str = "always"         # always, or auto: only while the detector is unsure
    auto_confidence: float = 0.5   # auto: repaint after a detection whose lowest confidence is below this
    auto_hold_s: float = 2.0       # auto: ... for this long
    threads: int = field(default=AUTO_THREADS, metadata={   # common.inference.network_threads
        "help": THREADS_HELP})
    device: str = field(default="auto", metadata={   # torch's device for the network
        "help": "auto (cuda when this torch sees a GPU, else cpu), cpu, or cuda[:N] (needs a CUDA build of torch)"})
    runtime: str = field(default=INPAINTER_RUNTIME, metadata={   # the network's inference runtime on the CPU
        "help": f"{'|'.join(RUNTIMES)}: what runs the network on the CPU (torch: the fallback; a GPU runs torch)"})

    def __post_init__(self) -> None:
        if self.backend not in INPAINT_BACKENDS:
            raise SettingsError(f"--backend {self.backend!r}: choose one of {', '.join(INPAINT_BACKENDS)}")
        if self.policy not in INPAINT_POLICIES:
            raise SettingsError(f"--policy {self.policy!r}: choose one of {', '.join(INPAINT_POLICIES)}")
        if not 0.0 <= self.auto_confidence <= 1.0 or self.auto_hold_s < 0:
            raise SettingsError("--auto-confidence must be in [0, 1] and --auto-hold-s >= 0")
        if not (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:")):
            raise SettingsError(f"--device {self.device!r}: choose auto, cpu or cuda (cuda:N)")
        check_threads(self.threads)
        check_runtime(self.runtime)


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
    """One rig's inpainting; ``network``: an inpainter already loaded (another rig's), else it loads its own."""

    def __init__(self, settings: InpaintSettings, *, network: OcclusionInpainter | None = None) -> None:
        self.settings = settings
        self.gate = AutoGate(settings)
        self._goal: Frame | None = None              # auto: the newest goal frame, until detect's reading of it
        self._goal_reading: Keypoints | None = None
        self._inpainter = network
        if settings.backend == "net" and network is None:
            from services.inpaint.inpainter import InpainterSettings, OcclusionInpainter

            self._inpainter = OcclusionInpainter(settings.model or None, InpainterSettings(
                device=settings.device, runtime=settings.runtime, threads=settings.threads))

    @property
    def network(self) -> OcclusionInpainter | None:
        """The loaded inpainter (None with the ``copy`` backend)."""
        return self._inpainter

    def for_rig(self) -> InpaintStage:
        """Another rig's stage: its own gate and goal state, this stage's network."""
        return InpaintStage(self.settings, network=self._inpainter)

    def inpaint(self, image: np.ndarray) -> np.ndarray:
        return image if self._inpainter is None else self._inpainter(image)

    def _version(self, frame: Frame, repaint: bool) -> Frame:
        active = self._inpainter is not None and repaint
        image = self.inpaint(frame.image) if active else frame.image
        out = Frame(seq=frame.seq, stamps=dict(frame.stamps), image=image,
                    source=frame.source + ("+inpainted" if active else ""))
        out.stamp("inpaint")
        return out

    def process(self, frame: Frame, now: float | None = None) -> Frame:
        """A live frame's version, per the live gate."""
        return self._version(frame, self.gate.active(time.monotonic() if now is None else now))

    def on_detection(self, kp: Keypoints) -> None:
        self.gate.on_detection(np.asarray(kp.confidence, float), time.monotonic())

    def on_goal_image(self, frame: Frame) -> Frame | None:
        """``always``: the goal frame's version at once. ``auto``: it waits for detect's reading of it."""
        if self.settings.policy == "always":
            return self._version(frame, True)
        self._goal = frame
        return self._goal_due()

    def on_goal_reading(self, kp: Keypoints) -> Frame | None:
        """``auto``: detect's reading of a goal frame; the goal frame's version once both are here."""
        if kp.kind != "goal":
            raise MessageError(f"detect/goal takes kind 'goal', got {kp.kind!r}")
        self._goal_reading = kp
        return self._goal_due()

    def _goal_due(self) -> Frame | None:
        frame, reading = self._goal, self._goal_reading
        if frame is None or reading is None or frame.seq != reading.seq:
            return None
        self._goal = self._goal_reading = None
        gate = AutoGate(self.settings)            # this goal frame's own gate: only its reading counts
        gate.on_detection(np.asarray(reading.confidence, float), now=0.0)
        return self._version(frame, gate.active(now=0.0))

    def run(self, service: Service) -> None:
        self.attach(service)
        service.run()

    def attach(self, service: Service) -> None:
        """Subscribe to the rig's inputs on ``service`` (its run loop then serves them)."""
        if self._inpainter is not None:
            service.log.info("occlusion inpainter: runtime %s (asked: %s), device %s, %d thread(s); process: %s; "
                             "weights %s", self._inpainter.runtime, self.settings.runtime,
                             self._inpainter.settings.device, self._inpainter.threads, process_threads(),
                             self._inpainter.weights)

        def publish_goal(out: Frame | None) -> None:
            if out is not None:
                service.publish(keys.INPAINT_GOAL, out)

        service.subscribe(keys.CAMERA_IMAGE, Frame, lambda f: service.publish(keys.INPAINT_IMAGE, self.process(f)))
        service.subscribe(keys.GOAL_IMAGE, Frame, lambda f: publish_goal(self.on_goal_image(f)))
        if self.settings.policy == "auto":
            service.subscribe(keys.DETECT_KEYPOINTS, Keypoints, self.on_detection)
            service.subscribe(keys.DETECT_GOAL, Keypoints, lambda kp: publish_goal(self.on_goal_reading(kp)))
