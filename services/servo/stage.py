"""The servo service: ``track/keypoints`` + ``servo/goal`` → ``servo/command`` + ``servo/status``.

Features are the profile's control keypoints, flattened p = [x0, y0, x1, y1, …]. The servo
never reads ``robot/state``: the loop is encoder-free. When the newest tracked keypoints are
older than ``stale_s`` the servo commands zero and reports phase ``hold``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common import keys
from common.messages import JointCommand, Keypoints, MessageError, ServoStatus
from common.profiles import Profile, get_profile
from common.service import Service
from services.servo.ibvs import AdaptiveIBVS, ServoSettings


@dataclass
class ServoServiceSettings(ServoSettings):
    profile: str = "panda-3j5kp"
    stale_s: float = 0.5
    watch_hz: float = 20.0

    def __post_init__(self) -> None:
        get_profile(self.profile)
        if self.stale_s <= 0 or self.watch_hz <= 0:
            raise ValueError("--stale-s and --watch-hz must be positive")
        parent = getattr(super(), "__post_init__", None)
        if parent is not None:
            parent()


def control_features(profile: Profile, kp: Keypoints) -> np.ndarray:
    """Flattened xy of the control keypoints; MessageError if one is missing."""
    idx = list(profile.control)
    if len(kp.xy) != len(profile.markers):
        raise MessageError(f"{len(kp.xy)} keypoints, profile {profile.name} has {len(profile.markers)}")
    if not kp.visible[idx].all():
        raise MessageError(f"control keypoint(s) {[i for i in idx if not kp.visible[i]]} not visible")
    return kp.xy[idx].reshape(-1)


class ServoStage:
    def __init__(self, settings: ServoServiceSettings) -> None:
        self.settings = settings
        self.profile = get_profile(settings.profile)
        n_features = 2 * len(self.profile.control)
        self.ibvs = AdaptiveIBVS(len(self.profile.active), n_features, settings)
        self.goal: np.ndarray | None = None
        self._last_track_t = 0.0
        self._holding = False
        self._last_error_px = 0.0

    def on_goal(self, service: Service, kp: Keypoints) -> None:
        if kp.kind != "goal":
            raise MessageError(f"servo/goal takes kind 'goal', got {kp.kind!r}")
        p_star = control_features(self.profile, kp)
        if self.goal is not None and np.array_equal(p_star, self.goal):
            return  # the same goal published again: keep going
        self.goal = p_star
        self.ibvs.set_goal(p_star)
        service.log.info("new goal (seq %d)", kp.seq)

    def on_track(self, service: Service, kp: Keypoints) -> None:
        if kp.kind != "track":
            raise MessageError(f"servo takes track keypoints, got kind {kp.kind!r}")
        self._last_track_t = time.monotonic()
        if self.goal is None:
            return
        try:
            p = control_features(self.profile, kp)
        except MessageError as exc:
            self._hold(service, kp.seq, dict(kp.stamps), str(exc))
            return
        self._holding = False
        step = self.ibvs.step(p)
        self._last_error_px = step.error_px
        cmd = JointCommand(seq=kp.seq, stamps=dict(kp.stamps), names=list(self.profile.active), qdot=step.qdot)
        cmd.stamp("servo")
        service.publish(keys.SERVO_COMMAND, cmd)
        service.publish(keys.SERVO_STATUS, ServoStatus(
            seq=kp.seq, stamps=dict(cmd.stamps), phase=step.phase, error_px=step.error_px, cond=step.cond,
            jhat=self.ibvs.jhat, dq=step.qdot, feature_error=step.error))

    def _hold(self, service: Service, seq: int, stamps: dict[str, int], why: str) -> None:
        if not self._holding:
            service.log.warning("hold: %s", why)
        self._holding = True
        qdot = self.ibvs.hold()
        cmd = JointCommand(seq=seq, stamps=stamps, names=list(self.profile.active), qdot=qdot)
        cmd.stamp("servo")
        service.publish(keys.SERVO_COMMAND, cmd)
        service.publish(keys.SERVO_STATUS, ServoStatus(seq=seq, stamps=dict(cmd.stamps), phase="hold",
                                                       error_px=self._last_error_px, cond=self.ibvs.cond,
                                                       dq=qdot))

    def watch(self, service: Service) -> None:
        """Hold when the tracked keypoints are stale."""
        if self.goal is not None and time.monotonic() - self._last_track_t > self.settings.stale_s:
            self._hold(service, 0, {}, f"tracked keypoints older than {self.settings.stale_s} s")

    def run(self, service: Service) -> None:
        service.subscribe(keys.SERVO_GOAL, Keypoints, lambda kp: self.on_goal(service, kp))
        service.subscribe(keys.TRACK_KEYPOINTS, Keypoints, lambda kp: self.on_track(service, kp))
        service.run(tick=lambda: self.watch(service), period_s=1.0 / self.settings.watch_hz)
