"""The servo service: ``track/keypoints`` + ``servo/goal`` → ``servo/command`` + ``servo/status``.

Features are the profile's control keypoints, flattened p = [x0, y0, x1, y1, …]. The servo never reads
``robot/state``: the loop is encoder-free. It never servos blind (docs/servo-and-tracker.md, section "Hold
rules"): it commands zero and reports phase ``hold``, with the reason on ``servo/status``, when

* the newest tracked keypoints are older than ``stale_s`` (the chain has stopped);
* fewer than ``min_measured`` control keypoints were *measured* (track status ``measured``) in the last
  ``measured_within_s``; the default ⌈N/2⌉ is the fewest whose two rows each can see all N joints;
* a control keypoint is not visible (the tracker lost it past its coast bound);
* the arm's driver says ``hold`` or ``fault`` on ``robot/status`` (reconnecting, moving the arm to its start
  pose, stopped after a fault): its arm does not follow commands, so nothing may be learnt from that time. The
  hold's zero commands are valid commands, which a driver holding for the next valid one waits for; it then
  says ``ready`` and the servo resumes (``robot/status`` is the driver's state, not the arm's joints).

It resumes by itself on the first frame where none of these holds (Ĵ kept, a fresh data pair).

Timing (section "Data pairs and stamp timing"): each step gets the frame's ``capture`` stamp (camera clock)
and the servo's own clock at receipt, which is also the command's send time; every command, holds included,
is recorded on that clock, so an offset between the hosts' clocks cancels. A bad or missing capture stamp is
counted and warned about at a limited rate. ``clock`` (ns) is injectable for tests of a skewed host.

The control law's own hold (section "Re-excitation and unreachable goal") lasts until a *different* goal
arrives on ``servo/goal`` (a repeat of the same goal does not re-arm it); it is logged once, as a warning.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common import keys
from common.messages import KP_MEASURED, JointCommand, Keypoints, MessageError, RobotStatus, ServoStatus
from common.profiles import Profile, get_profile
from common.service import Service
from services.servo.ibvs import AdaptiveIBVS, ServoSettings


@dataclass
class ServoServiceSettings(ServoSettings):
    profile: str = "panda-3j5kp"
    stale_s: float = 0.5
    watch_hz: float = 20.0
    min_measured: int = 0            # control keypoints measured recently to servo; 0: ⌈active joints / 2⌉
    measured_within_s: float = 0.5

    def __post_init__(self) -> None:
        profile = get_profile(self.profile)
        if self.stale_s <= 0 or self.watch_hz <= 0 or self.measured_within_s <= 0:
            raise ValueError("--stale-s, --watch-hz and --measured-within-s must be positive")
        if self.min_measured == 0:
            self.min_measured = math.ceil(len(profile.active) / 2)
        if not 1 <= self.min_measured <= len(profile.control):
            raise ValueError(f"--min-measured {self.min_measured}: use 1..{len(profile.control)} (the control "
                             f"keypoints of {profile.name}), or 0 for ⌈active joints / 2⌉")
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
    def __init__(self, settings: ServoServiceSettings, clock: Callable[[], int] = time.time_ns) -> None:
        self.settings = settings
        self._clock = clock                # the servo host's wall clock, ns
        self._fallbacks_seen = 0
        self.profile = get_profile(settings.profile)
        n_features = 2 * len(self.profile.control)
        self.ibvs = AdaptiveIBVS(len(self.profile.active), n_features, settings)
        self.goal: np.ndarray | None = None
        self._last_track_t = 0.0
        self._last_seq = 0
        self._measured_at = np.full(len(self.profile.control), -np.inf)  # monotonic s of each control kp
        self._holding = False
        self._ibvs_reason = ""   # the control law's own hold (an unreachable goal), as last logged
        self._last_error_px = 0.0
        self._driver: RobotStatus | None = None   # the arm driver's newest robot/status

    def on_robot_status(self, st: RobotStatus) -> None:
        self._driver = st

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
        t_recv = self._clock()
        now = self._last_track_t = time.monotonic()
        self._last_seq = kp.seq
        if len(kp.status) == len(self.profile.markers):
            self._measured_at[kp.status[list(self.profile.control)] == KP_MEASURED] = now
        if self.goal is None:
            return
        if self._driver is not None and self._driver.state in ("hold", "fault"):
            self._hold(service, kp.seq, dict(kp.stamps),
                       f"the arm's driver says {self._driver.state}: {self._driver.reason or 'no reason given'}")
            return
        fresh = int(np.sum(now - self._measured_at <= self.settings.measured_within_s))
        try:
            p = control_features(self.profile, kp)
        except MessageError as exc:
            self._hold(service, kp.seq, dict(kp.stamps), str(exc))
            return
        if fresh < self.settings.min_measured:
            self._hold(service, kp.seq, dict(kp.stamps),
                       f"{fresh} of {len(self._measured_at)} control keypoints measured in the last "
                       f"{self.settings.measured_within_s:g} s; {self.settings.min_measured} needed")
            return
        if self._holding:
            service.log.info("resume: %d control keypoints measured", fresh)
        self._holding = False
        capture = kp.stamps.get("capture")
        seen = np.repeat(kp.status[list(self.profile.control)] == KP_MEASURED, 2)   # per row of p
        step = self.ibvs.step(p, t_capture=None if capture is None else capture / 1e9, t_now=t_recv / 1e9,
                              measured=seen)
        if self.ibvs.stamp_fallbacks > self._fallbacks_seen:
            self._fallbacks_seen = self.ibvs.stamp_fallbacks
            service.limited.warn("stamps", f"frame {kp.seq}: capture stamp missing or out of order; timed by its "
                                           f"receive time ({self._fallbacks_seen} so far)")
        if step.fitted:
            service.log.info("Ĵ fitted: loop delay L̂ = %.0f ms, κ(Ĵ) = %.1f, gain λ = %.2f 1/s",
                             1e3 * self.ibvs.delay_s, step.cond, self.ibvs.gain)
            if self.ibvs.delay_at_bound:
                service.log.warning("the loop delay fit reached --max-delay-s (%g s): the loop is slower than "
                                    "that; raise --max-delay-s", self.settings.max_delay_s)
        if step.reason and step.reason != self._ibvs_reason:
            service.log.warning("hold: %s", step.reason)
        self._ibvs_reason = step.reason
        self._last_error_px = step.error_px
        cmd = JointCommand(seq=kp.seq, stamps=dict(kp.stamps), names=list(self.profile.active), qdot=step.qdot)
        cmd.stamp("servo", self._clock())
        service.publish(keys.SERVO_COMMAND, cmd)
        service.publish(keys.SERVO_STATUS, ServoStatus(
            seq=kp.seq, stamps=dict(cmd.stamps), phase=step.phase, error_px=step.error_px, cond=step.cond,
            jhat=self.ibvs.jhat, dq=step.qdot, feature_error=step.error, reason=step.reason))

    def _hold(self, service: Service, seq: int, stamps: dict[str, int], why: str) -> None:
        if not self._holding:
            service.log.warning("hold: %s", why)
        self._holding = True
        t_ns = self._clock()
        qdot = self.ibvs.hold(t_ns / 1e9)
        cmd = JointCommand(seq=seq, stamps=stamps, names=list(self.profile.active), qdot=qdot)
        cmd.stamp("servo", t_ns)
        service.publish(keys.SERVO_COMMAND, cmd)
        service.publish(keys.SERVO_STATUS, ServoStatus(seq=seq, stamps=dict(cmd.stamps), phase="hold",
                                                       error_px=self._last_error_px, cond=self.ibvs.cond,
                                                       dq=qdot, reason=why))

    def watch(self, service: Service) -> None:
        """Hold when the tracked keypoints are stale.

        The hold carries the ``seq`` of the last frame the servo saw, and only its own stamp: it was not
        caused by that frame, so it must not count as that frame's (late) end-to-end latency.
        """
        if self.goal is not None and time.monotonic() - self._last_track_t > self.settings.stale_s:
            self._hold(service, self._last_seq, {}, f"tracked keypoints older than {self.settings.stale_s} s")

    def run(self, service: Service) -> None:
        service.subscribe(keys.SERVO_GOAL, Keypoints, lambda kp: self.on_goal(service, kp))
        service.subscribe(keys.TRACK_KEYPOINTS, Keypoints, lambda kp: self.on_track(service, kp))
        service.subscribe(keys.ROBOT_STATUS, RobotStatus, self.on_robot_status)
        service.run(tick=lambda: self.watch(service), period_s=1.0 / self.settings.watch_hz)
