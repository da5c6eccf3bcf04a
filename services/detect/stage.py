"""The detect service: ``camera/image`` (or ``inpaint/image``) → ``detect/keypoints``; ``goal/image`` → ``servo/goal``.

Live frames. With ``--input inpaint`` it subscribes to both streams and detects on ``inpaint/image``.
When no inpainted frame has arrived for ``fallback_s`` (0.5 s: the inpainter died, hangs or was never
started) it detects on the raw ``camera/image`` frames instead, and goes back to the inpainted ones as
soon as they return. A frame older than the last one detected (a late inpainted frame after a
fallback) is skipped, so ``detect/keypoints`` never runs backwards in ``seq``.

Goal frames. A ``goal/image`` Frame is a picture of the arm at the goal; detect answers it on
``servo/goal`` with a ``Keypoints`` of kind ``goal`` whose ``seq`` and stamps are the goal frame's.
Goal frames never enter ``detect/keypoints`` and never move the live frames' ``seq`` order. With
``--input camera`` detect reads the goal frame itself. With ``--input inpaint`` the goal frame takes
the live frames' way: detect publishes its reading of the goal frame itself on ``detect/goal`` (the
inpainter's ``auto`` policy decides from its confidence whether to repaint, as it does from
``detect/keypoints``) and answers from the inpainter's version on ``inpaint/goal``. It answers from
the goal frame itself when no inpainted version has come ``goal_wait_s`` after it, or at once while
the live frames are on ``camera/image`` (the inpainter silent); a late inpainted version then still
answers, as long as no newer goal frame has come. Every arrival is answered (goal tools republish
until the servo has the goal; the servo ignores repeats). A goal frame in which a control keypoint
was not found is answered all the same, with that keypoint not visible, so that the goal tool can
say why; the servo refuses such a goal.

Several rigs in one process (``--rig A --rig B``): :meth:`DetectStage.for_rig` gives each rig its own
input and goal selectors on the first stage's backend (the network loaded once); each rig's goal frames
are answered on that rig's ``servo/goal``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from common import keys
from common.inference import (
    AUTO_THREADS,
    DETECTOR_RUNTIME,
    RUNTIMES,
    THREADS_HELP,
    check_runtime,
    check_threads,
    process_threads,
)
from common.messages import Frame, Keypoints, camera_restarted
from common.profiles import get_profile
from common.service import Service
from common.settings import SettingsError
from services.detect.backends import BACKENDS, KeypointBackend, make_backend, model_path

INPUTS = ("camera", "inpaint")
TICK_S = 0.02   # --input inpaint: how often the fallbacks (raw frames, raw goal readings) are looked at


@dataclass
class DetectSettings:
    profile: str = "panda-3j5kp"
    backend: str = "aruco"
    input: str = "camera"    # camera → camera/image; inpaint → inpaint/image, camera/image while it is silent
    model: str = ""          # weights for learned backends
    fallback_s: float = 0.5  # inpaint input: use camera/image after this long without inpaint/image
    goal_wait_s: float = 2.0  # inpaint input: answer a goal frame from goal/image after this long without inpaint/goal
    threads: int = field(default=AUTO_THREADS, metadata={   # common.inference.network_threads
        "help": THREADS_HELP})
    runtime: str = field(default=DETECTOR_RUNTIME, metadata={   # the learned detector's inference runtime
        "help": f"{'|'.join(RUNTIMES)}: what runs the learned detector's network (torch: the fallback)"})

    def __post_init__(self) -> None:
        get_profile(self.profile)
        if self.backend not in BACKENDS:
            raise SettingsError(f"--backend {self.backend!r}: choose one of {', '.join(BACKENDS)}")
        if self.input not in INPUTS:
            raise SettingsError(f"--input {self.input!r}: choose one of {', '.join(INPUTS)}")
        if self.backend == "aruco" and self.input == "inpaint":
            raise SettingsError("--backend aruco cannot read --input inpaint: the inpainter removes the markers "
                             "that ArUco detects; use --input camera, or --backend learned")
        if not self.fallback_s > 0:
            raise SettingsError("--fallback-s must be a positive number of seconds")
        if not self.goal_wait_s > 0:
            raise SettingsError("--goal-wait-s must be a positive number of seconds")
        check_threads(self.threads)
        check_runtime(self.runtime)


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
        self._last_capture: int | None = None   # the capture stamp of the last frame handed out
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
        capture = frame.stamps.get("capture")
        if frame.seq <= self._last_seq and not camera_restarted(frame.seq, self._last_seq, capture,
                                                                self._last_capture):  # late or repeated
            return False
        self._last_seq, self._last_capture = frame.seq, capture
        return True


class GoalSelector:
    """Which reading answers a goal frame (``--input inpaint``): the inpainter's version's, else the frame's own.

    :meth:`offer_raw` keeps detect's reading of the newest goal frame itself; :meth:`take_inpainted`
    says whether an inpainted goal frame belongs to the newest goal frame (and then drops the waiting
    raw reading); :meth:`due_raw` hands the raw reading out once ``wait_s`` has passed since its goal
    frame first came, or at once when ``inpainter_silent``. A repeat of the waiting goal frame does not
    restart the wait.
    """

    def __init__(self, wait_s: float) -> None:
        self.wait_s = wait_s
        self.pending: Keypoints | None = None
        self._since = 0.0
        self._seq: int | None = None  # the newest goal frame's seq
        self.fallbacks = 0            # goal frames answered from goal/image

    def offer_raw(self, reading: Keypoints, now: float) -> None:
        if self.pending is None or self.pending.seq != reading.seq:
            self._since = now
        self.pending, self._seq = reading, reading.seq

    def take_inpainted(self, frame: Frame) -> bool:
        if self._seq is not None and frame.seq != self._seq:   # an older goal frame's late version
            return False
        self._seq, self.pending = frame.seq, None
        return True

    def due_raw(self, now: float, inpainter_silent: bool = False) -> Keypoints | None:
        if self.pending is None or (not inpainter_silent and now - self._since <= self.wait_s):
            return None
        reading, self.pending = self.pending, None
        self.fallbacks += 1
        return reading


class DetectStage:
    """One rig's detection; ``backend``: a backend already loaded (another rig's), else it loads its own."""

    def __init__(self, settings: DetectSettings, *, backend: KeypointBackend | None = None) -> None:
        self.settings = settings
        self.profile = get_profile(settings.profile)
        n = len(self.profile.markers)
        if backend is not None:
            self.backend = backend
        elif settings.backend == "learned":
            from services.detect.learned import LearnedBackend, LearnedSettings

            self.backend = LearnedBackend(n, model_path(settings.profile, settings.model),
                                          LearnedSettings(runtime=settings.runtime, threads=settings.threads))
        else:
            self.backend = make_backend(settings.backend, n, profile=settings.profile, model=settings.model)
        self.selector = InputSelector(settings.fallback_s)
        self.goals = GoalSelector(settings.goal_wait_s)

    def for_rig(self) -> DetectStage:
        """Another rig's stage: its own input and goal selectors, this stage's backend."""
        return DetectStage(self.settings, backend=self.backend)

    def _keypoints(self, frame: Frame, kind: str) -> Keypoints:
        """The backend's keypoints of ``frame``. On a frame the inpainter repainted, a learned backend also
        sends its weak peaks (not visible, with a position and a low confidence) for track to carry a fading
        keypoint on; on raw frames a weak peak may sit on the occluder, so none is sent."""
        if self.settings.backend == "learned" and frame.source.endswith("+inpainted"):
            det = self.backend.detect(frame.image, weak=True)
        else:
            det = self.backend.detect(frame.image)
        h, w = frame.image.shape[:2]
        out = Keypoints(seq=frame.seq, stamps=dict(frame.stamps), kind=kind, xy=det.xy, visible=det.visible,
                        confidence=det.confidence, image_size=(w, h))
        out.stamp("detect")
        return out

    def process(self, frame: Frame) -> Keypoints:
        """A live frame's keypoints (kind ``detect``)."""
        return self._keypoints(frame, "detect")

    def read_goal(self, frame: Frame) -> Keypoints:
        """A goal frame's keypoints (kind ``goal``, the goal frame's ``seq`` and stamps)."""
        return self._keypoints(frame, "goal")

    def missing_control(self, kp: Keypoints) -> list[int]:
        return [i for i in self.profile.control if not kp.visible[i]]

    def _answer(self, service: Service, kp: Keypoints) -> None:
        missing = self.missing_control(kp)
        if missing:
            service.limited.warn("goal", f"goal frame {kp.seq}: control keypoint(s) {missing} not found; "
                                         "servo/goal says so and the servo will refuse it")
        service.publish(keys.SERVO_GOAL, kp)

    def run(self, service: Service) -> None:
        self.attach(service)
        service.run()

    def attach(self, service: Service) -> None:
        """Subscribe to the rig's inputs on ``service`` and set its fallback timer (its run loop then serves them)."""
        if self.settings.backend == "learned":
            service.log.info("learned detector: runtime %s (asked: %s), %d thread(s); process: %s; weights %s",
                             self.backend.runtime, self.settings.runtime, self.backend.threads, process_threads(),
                             self.backend.weights)
        if self.settings.input == "camera":
            service.subscribe(keys.CAMERA_IMAGE, Frame,
                              lambda f: service.publish(keys.DETECT_KEYPOINTS, self.process(f)))
            service.subscribe(keys.GOAL_IMAGE, Frame, lambda f: self._answer(service, self.read_goal(f)))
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

        def answer_raw_goal() -> None:
            reading = self.goals.due_raw(time.monotonic(), inpainter_silent=self.selector.using_raw)
            if reading is not None:
                service.log.warning("no inpaint/goal for goal frame %d: answering it from goal/image", reading.seq)
                self._answer(service, reading)

        def on_goal(f: Frame) -> None:
            reading = self.read_goal(f)
            service.publish(keys.DETECT_GOAL, reading)
            self.goals.offer_raw(reading, time.monotonic())
            answer_raw_goal()

        def on_inpainted_goal(f: Frame) -> None:
            if self.goals.take_inpainted(f):
                self._answer(service, self.read_goal(f))

        def tick() -> None:
            detect_raw()
            answer_raw_goal()

        service.subscribe(keys.INPAINT_IMAGE, Frame, on_inpainted)
        service.subscribe(keys.CAMERA_IMAGE, Frame, on_raw)
        service.subscribe(keys.GOAL_IMAGE, Frame, on_goal)          # before inpaint/goal: one batch offers, then takes
        service.subscribe(keys.INPAINT_GOAL, Frame, on_inpainted_goal)
        service.every(TICK_S, tick)
