"""The track service: ``detect/keypoints`` → ``track/keypoints``, one filter per keypoint."""

from __future__ import annotations

from dataclasses import dataclass

from common import keys
from common.messages import Keypoints, MessageError, camera_restarted
from common.profiles import get_profile
from common.service import Service
from services.track.filters import KeypointTracker, TrackSettings


@dataclass
class TrackServiceSettings(TrackSettings):
    profile: str = "panda-3j5kp"

    def __post_init__(self) -> None:
        get_profile(self.profile)
        parent = getattr(super(), "__post_init__", None)
        if parent is not None:
            parent()


class TrackStage:
    def __init__(self, settings: TrackServiceSettings) -> None:
        self.settings = settings
        self.n_keypoints = len(get_profile(settings.profile).markers)
        self.tracker = KeypointTracker(self.n_keypoints, settings)
        self._last_seq = -1

    def process(self, kp: Keypoints) -> Keypoints:
        if kp.kind != "detect":
            raise MessageError(f"track takes detect keypoints, got kind {kp.kind!r}")
        if len(kp.xy) != self.n_keypoints:
            raise MessageError(f"{len(kp.xy)} keypoints, profile {self.settings.profile} has {self.n_keypoints}")
        if camera_restarted(kp.seq, self._last_seq):  # a new stream: the filters start over
            self.tracker.reset()
        self._last_seq = kp.seq
        res = self.tracker.update(kp.xy, kp.visible, kp.confidence, image_wh=kp.image_size)
        out = Keypoints(seq=kp.seq, stamps=dict(kp.stamps), kind="track", xy=res.xy, visible=res.visible,
                        confidence=kp.confidence, status=res.status, image_size=kp.image_size)
        out.stamp("track")
        return out

    def run(self, service: Service) -> None:
        service.subscribe(keys.DETECT_KEYPOINTS, Keypoints,
                          lambda kp: service.publish(keys.TRACK_KEYPOINTS, self.process(kp)))
        service.run()
