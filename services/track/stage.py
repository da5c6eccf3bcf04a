"""The track service: ``detect/keypoints`` → ``track/keypoints``, one filter per keypoint.

Each frame advances the filters by the interval between its ``capture`` stamp and the previous frame's
(docs/servo-and-tracker.md, section "Tracker timing"): a ``seq`` gap is frames missed upstream, and the
filters predict across the time they spanned. A missing or implausible stamp falls back to seq step · dt;
those frames are counted in :attr:`TrackStage.stamp_fallbacks` and warned about at a limited rate.
Several rigs in one process: each rig has its own stage (:meth:`TrackStage.for_rig`), so its own filters.
"""

from __future__ import annotations

from dataclasses import dataclass

from common import keys
from common.messages import Keypoints, MessageError, camera_restarted
from common.profiles import get_profile
from common.service import Service
from services.track.filters import KeypointTracker, TrackSettings, frame_interval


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
        self._last_capture: int | None = None
        self.stamp_fallbacks = 0     # frames whose capture interval was replaced by seq step · dt

    def for_rig(self) -> TrackStage:
        """Another rig's stage: the same settings, its own filters."""
        return TrackStage(self.settings)

    def process(self, kp: Keypoints) -> Keypoints:
        if kp.kind != "detect":
            raise MessageError(f"track takes detect keypoints, got kind {kp.kind!r}")
        if len(kp.xy) != self.n_keypoints:
            raise MessageError(f"{len(kp.xy)} keypoints, profile {self.settings.profile} has {self.n_keypoints}")
        capture = kp.stamps.get("capture")
        dt = None
        if camera_restarted(kp.seq, self._last_seq, capture, self._last_capture) or self._last_seq < 0:  # new stream
            if self._last_seq >= 0:
                self.tracker.reset()
        else:
            dt, measured = frame_interval(self._last_capture, capture, kp.seq - self._last_seq,
                                          self.settings.dt, self.settings.stamp_tolerance)
            self.stamp_fallbacks += not measured
        self._last_seq = kp.seq
        self._last_capture = capture
        res = self.tracker.update(kp.xy, kp.visible, kp.confidence, image_wh=kp.image_size, dt=dt)
        out = Keypoints(seq=kp.seq, stamps=dict(kp.stamps), kind="track", xy=res.xy, visible=res.visible,
                        confidence=kp.confidence, status=res.status, image_size=kp.image_size)
        out.stamp("track")
        return out

    def run(self, service: Service) -> None:
        self.attach(service)
        service.run()

    def attach(self, service: Service) -> None:
        """Subscribe to the rig's inputs on ``service`` (its run loop then serves them)."""

        def on_detect(kp: Keypoints) -> None:
            seen = self.stamp_fallbacks
            out = self.process(kp)
            if self.stamp_fallbacks > seen:
                service.limited.warn("stamps", f"frame {kp.seq}: capture stamp missing or implausible; predicted "
                                               f"over seq step · dt ({self.stamp_fallbacks} so far)")
            service.publish(keys.TRACK_KEYPOINTS, out)

        service.subscribe(keys.DETECT_KEYPOINTS, Keypoints, on_detect)
