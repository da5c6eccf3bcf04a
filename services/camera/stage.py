"""The camera service.

* ``sim``: renders the MuJoCo scene at ``rate_hz`` from the newest ``robot/state`` and publishes
  ``camera/image`` plus ``camera/truth`` (the marker-centre projections and the true composite
  Jacobian ∂p/∂q, used only for scoring).
* ``video``: reads a file or a device index through ``cv2.VideoCapture`` and publishes
  ``camera/image`` only. This is also how a real camera plugs in.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from common import keys
from common.messages import Frame, JointState, Keypoints, MessageError
from common.service import Service
from common.settings import SettingsError
from sim.scene import Scene, SceneSettings, parse_camera_offset

CAMERA_BACKENDS = ("sim", "video")


@dataclass
class CameraSettings:
    backend: str = "sim"
    profile: str = "panda-3j5kp"
    rate_hz: float = 10.0
    markers: bool = True
    background: str = "black"  # black | clutter | room | skimage:NAME | PATH (sim.scene.check_background)
    light_scale: float = 1.0
    camera_offset: str = ""   # DX,DY,DZ,ROLL,PITCH,YAW (m, deg) from the profile's camera (sim.scene_options)
    occluder: str = "none"    # none | small | large | moving (the moving one follows seq / rate_hz)
    scene_seed: int = 0       # the clutter layout, and the room of --background room
    source: str = ""          # video backend: a file path or a device index such as "0"
    loop: bool = False        # video backend: rewind at the end of a file

    def __post_init__(self) -> None:
        if self.backend not in CAMERA_BACKENDS:
            raise SettingsError(f"--backend {self.backend!r}: choose one of {', '.join(CAMERA_BACKENDS)}")
        if self.rate_hz <= 0:
            raise SettingsError("--rate-hz must be positive")
        if self.backend == "video" and not self.source:
            raise SettingsError("the video backend needs --source FILE_OR_DEVICE_INDEX")
        self.scene_settings()   # the scene's own checks (profile, background, offset, occluder, light), before a start

    def scene_settings(self) -> SceneSettings:
        return SceneSettings(profile=self.profile, markers=self.markers, background=self.background,
                             light_scale=self.light_scale, occluder=self.occluder, seed=self.scene_seed,
                             camera_offset=parse_camera_offset(self.camera_offset))


class SimCamera:
    """Renders the newest joint state; publishes nothing until a state arrives."""

    def __init__(self, settings: CameraSettings) -> None:
        self.settings = settings
        self.scene = Scene(settings.scene_settings())
        self.profile = self.scene.profile
        self.state: JointState | None = None
        self.seq = 0

    def on_state(self, state: JointState) -> None:
        missing = set(self.profile.joints) - set(state.names)
        if missing:
            raise MessageError(f"robot/state lacks joints {sorted(missing)}")
        self.state = state

    def capture(self) -> tuple[Frame, Keypoints] | None:
        if self.state is None:
            return None
        t_capture = time.time_ns()
        by_name = dict(zip(self.state.names, self.state.q))
        self.scene.set_q(np.array([by_name[j] for j in self.profile.joints]))
        self.scene.set_time(self.seq / self.settings.rate_hz)
        image = self.scene.render()
        self.seq += 1
        stamps = {"capture": t_capture}
        truth = Keypoints(seq=self.seq, stamps=dict(stamps), kind="truth", xy=self.scene.truth(),
                          jacobian=self.scene.jacobian())
        frame = Frame(seq=self.seq, stamps=stamps, image=image, source="sim")
        frame.stamp("camera")
        truth.stamp("camera")
        return frame, truth

    def run(self, service: Service) -> None:
        def tick() -> None:
            out = self.capture()
            if out is not None:
                service.publish(keys.CAMERA_IMAGE, out[0])
                service.publish(keys.CAMERA_TRUTH, out[1])

        service.subscribe(keys.ROBOT_STATE, JointState, self.on_state)
        try:
            service.run(tick=tick, period_s=1.0 / self.settings.rate_hz)
        finally:
            self.scene.close()


class VideoCamera:
    """Frames from ``cv2.VideoCapture``: a file, or a device given by its index."""

    def __init__(self, settings: CameraSettings) -> None:
        self.settings = settings
        src: int | str = int(settings.source) if settings.source.isdigit() else settings.source
        self.cap = cv2.VideoCapture(src)
        if not self.cap.isOpened():
            raise SettingsError(f"--source {settings.source}: cannot open it as a video file or camera index")
        self.seq = 0

    def capture(self) -> Frame | None:
        t_capture = time.time_ns()
        ok, image = self.cap.read()
        if not ok and self.settings.loop:
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = self.cap.read()
        if not ok:
            return None
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        self.seq += 1
        frame = Frame(seq=self.seq, stamps={"capture": t_capture}, image=image, source=self.settings.source)
        frame.stamp("camera")
        return frame

    def run(self, service: Service) -> None:
        def tick() -> None:
            frame = self.capture()
            if frame is None:
                service.log.info("end of video after %d frames", self.seq)
                service.stop()
                return
            service.publish(keys.CAMERA_IMAGE, frame)

        try:
            service.run(tick=tick, period_s=1.0 / self.settings.rate_hz)
        finally:
            self.cap.release()


def make_camera(settings: CameraSettings) -> SimCamera | VideoCamera:
    return SimCamera(settings) if settings.backend == "sim" else VideoCamera(settings)
