"""The driver layer: what every arm driver does, around the small part that talks to its arm (:class:`Arm`).

On the rig it

* subscribes ``servo/command`` and obeys each valid command at once (:mod:`services.driver.commands`): a NaN or
  infinite velocity, or a joint the profile does not drive, refuses the command with a counted, rate-limited
  warning (``refused_nonfinite``, ``refused_joint`` in ``stats/robot_sim``); a velocity over the limit is clipped
  (``clipped``); a command that comes while the arm cannot move (connecting, moving to its start pose, after a
  failed recovery) is dropped and counted (``refused_not_ready``);
* publishes ``robot/state`` (the arm's measured q and q̇ of every profile joint, stamped ``robot`` when the
  reading arrives) every ``1/state_hz`` s while it has a link to the arm, when the arm has sent a new state
  (``stale_readings`` counts the ticks it had not);
* keeps the watchdog: when no valid command has come for ``watchdog_s`` (0.25 s) it commands zero velocity. An
  arm that needs time to stop (:meth:`Arm.stop_time`) is told earlier, so that it is at rest ``rest_by_s``
  (0.3 s) after the last command; ``watchdog_stops`` counts the stops;
* publishes ``robot/status`` (:class:`~common.messages.RobotStatus`) on every change and every
  ``status_every_s``: ``hold`` while it connects and moves the arm to its start pose, then ``ready``;
  ``moving`` while a non-zero command is in force; ``ready`` again after a zero command or the watchdog;
* on a fault the arm reports (:class:`ArmFault`: a reflex, an aborted motion) stops the arm, calls its recovery
  and holds, with the fault as the reason, until the next valid command; when the recovery fails it reports
  ``fault`` and tries again with the back-off below (``faults`` counts the faults);
* on a lost link (:class:`ArmDisconnected`) holds and reconnects with a bounded back-off (``reconnect_min_s``,
  doubling to ``reconnect_max_s``), logging each attempt (``reconnects`` counts the links made again); once
  connected it moves the arm back to the pose it last measured (the inactive joints to the profile's home) and
  holds until the next valid command;
* on SIGINT or SIGTERM stops the arm and waits (up to ``exit_wait_s``) until it is at rest, then exits.

The first link moves the arm to the profile's home with a position motion (:meth:`Arm.start_home`; a simulator
starts there and skips it) before any velocity command is obeyed; the layer logs when it is ready.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common import keys
from common.messages import AnyValueJointCommand, JointCommand, JointState, RobotStatus
from common.profiles import Profile, get_profile
from common.service import Service
from common.settings import SettingsError
from services.driver.arm import Arm, ArmDisconnected, ArmFault, Reading
from services.driver.commands import CommandFilter

STILL_RAD_S = 0.01          # |q̇| at or below this counts as at rest (the conformance check's threshold)


def _opt(default, text: str):
    return field(default=default, metadata={"help": text})


@dataclass
class DriverSettings:
    """What every driver takes (a driver's own settings dataclass extends this one)."""

    profile: str = _opt("panda-3j5kp", "rig profile: the joints reported and driven, the home pose, the limit")
    state_hz: float = _opt(100.0, "robot/state rate, Hz")
    watchdog_s: float = _opt(0.25, "zero velocity when no valid command came for this long, s")
    rest_by_s: float = _opt(0.3, "an arm that needs time to stop is told early enough to rest this long after "
                                 "the last command, s")
    qdot_max: float = _opt(0.0, "velocity limit per joint, rad/s; 0 = the profile's")
    status_every_s: float = _opt(1.0, "robot/status is repeated this often, s")
    reconnect_min_s: float = _opt(0.5, "first wait before reconnecting (or recovering again), s; it doubles")
    reconnect_max_s: float = _opt(5.0, "longest wait between two attempts, s")
    exit_wait_s: float = _opt(3.0, "on exit, how long to wait for the arm to come to rest, s")

    def __post_init__(self) -> None:
        prof = get_profile(self.profile)
        if self.qdot_max == 0.0:
            self.qdot_max = prof.qdot_max
        for name in ("state_hz", "watchdog_s", "rest_by_s", "qdot_max", "status_every_s", "reconnect_min_s",
                     "reconnect_max_s", "exit_wait_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SettingsError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
        if self.rest_by_s < self.watchdog_s:
            raise SettingsError(f"--rest-by-s ({self.rest_by_s}) must be at least --watchdog-s ({self.watchdog_s})")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise SettingsError("--reconnect-max-s must be at least --reconnect-min-s")


class Backoff:
    """Waits between attempts: ``min_s``, doubling up to ``max_s``; :meth:`reset` after a success."""

    def __init__(self, min_s: float, max_s: float) -> None:
        self.min_s, self.max_s = min_s, max_s
        self.attempts = 0

    def next_delay(self) -> float:
        delay = min(self.max_s, self.min_s * 2.0 ** self.attempts)
        self.attempts += 1
        return delay

    def reset(self) -> None:
        self.attempts = 0


# The layer's phases; each maps to a robot/status state.
CONNECTING, HOMING, READY, MOVING, HOLD, FAULT = "connecting", "homing", "ready", "moving", "hold", "fault"
_STATUS = {CONNECTING: "hold", HOMING: "hold", READY: "ready", MOVING: "moving", HOLD: "hold", FAULT: "fault"}


class DriverLayer:
    """One arm on one rig: :meth:`run` serves it until SIGINT or SIGTERM, then stops the arm."""

    def __init__(self, arm: Arm, settings: DriverSettings, profile: Profile | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.arm = arm
        self._clock = clock
        self.settings = settings
        self.profile = profile or get_profile(settings.profile)
        self.filter = CommandFilter(self.profile.active, settings.qdot_max)
        self._active = np.array(self.profile.active_index, np.intp)
        self._backoff = Backoff(settings.reconnect_min_s, settings.reconnect_max_s)
        self.phase, self.reason = CONNECTING, "connecting to the arm"
        self._service: Service | None = None
        self._next_attempt = 0.0             # monotonic time of the next connect or recovery attempt
        self._connected_once = False
        self._last: Reading | None = None    # the newest reading
        self._v = np.zeros(len(self.profile.active))   # the velocity in force (active joints)
        self._t_cmd = -math.inf              # monotonic time of the last valid command
        self._state_seq = self._status_seq = 0
        self._status_at = -math.inf
        self._fault = ""                     # the fault being recovered from
        self._attempt = 0                    # connection attempts since the link was last up
        self._home: np.ndarray | None = None  # the target of the position motion under way, if any

    # ---- the service -------------------------------------------------------------------------
    def run(self, service: Service) -> None:
        self._service = service
        service.subscribe(keys.SERVO_COMMAND, AnyValueJointCommand, self.on_command)
        service.every(1.0 / self.settings.state_hz, self.tick)
        self._publish_status()
        try:
            service.run()
        finally:
            self.shutdown()

    def _count(self, name: str) -> None:
        if self._service is not None:
            self._service.count(name)

    def _warn(self, key: str, text: str) -> None:
        if self._service is not None:
            self._service.limited.warn(key, text)

    def _log(self, text: str, *args: object) -> None:
        if self._service is not None:
            self._service.log.info(text, *args)

    # ---- phases and status -------------------------------------------------------------------
    def _enter(self, phase: str, reason: str = "") -> None:
        if (phase, reason) != (self.phase, self.reason):
            self.phase, self.reason = phase, reason
            self._publish_status()

    def _publish_status(self) -> None:
        self._status_at = self._clock()
        if self._service is None:
            return
        self._status_seq += 1
        msg = RobotStatus(seq=self._status_seq, state=_STATUS[self.phase], reason=self.reason[:500])
        msg.stamp("robot")
        self._service.publish(keys.ROBOT_STATUS, msg)

    @property
    def status(self) -> str:
        """The robot/status state now: ready, moving, hold or fault."""
        return _STATUS[self.phase]

    # ---- commands ----------------------------------------------------------------------------
    def on_command(self, cmd: JointCommand) -> None:
        verdict = self.filter.check(cmd)
        if verdict.refused:
            self._count(f"refused_{verdict.refused}")
            self._warn(f"refused:{verdict.refused}", f"refused a command: {verdict.reason}")
            return
        if self.phase not in (READY, MOVING, HOLD):
            self._count("refused_not_ready")
            self._warn("not_ready", f"dropped a command: the arm is not ready ({self.reason})")
            return
        if verdict.clipped:
            self._count("clipped")
        v = verdict.qdot
        try:
            self.arm.send(v)
        except ArmFault as exc:
            self._on_fault(exc)
            return
        self._v, self._t_cmd = v, self._clock()
        if v.any():
            self._enter(MOVING)
        else:
            self._enter(READY, "commanded zero")

    # ---- the periodic work -------------------------------------------------------------------
    def tick(self) -> None:
        now = self._clock()
        try:
            if self.phase == CONNECTING:
                self._try_connect(now)
            elif self.phase == FAULT:
                self._try_recover(now)
            if self.phase in (HOMING, READY, MOVING, HOLD, FAULT):
                self._publish_state()
            if self.phase == HOMING and not self.arm.homing():
                self._homed()
            if self.phase == MOVING:
                self._watchdog(now)
        except ArmFault as exc:
            self._on_fault(exc)
        if self._clock() - self._status_at >= self.settings.status_every_s:
            self._publish_status()

    def _publish_state(self) -> None:
        try:
            reading = self.arm.read()
        except ArmFault:
            if self.phase == FAULT:        # already stopped and reported; keep trying to recover
                return
            raise
        stamp = time.time_ns()
        self._last = reading
        if not reading.fresh:
            self._count("stale_readings")
            return
        if self._service is None:
            return
        self._state_seq += 1
        msg = JointState(seq=self._state_seq, names=list(self.profile.joints), q=reading.q, qdot=reading.qdot,
                         arm_time_ns=reading.arm_time_ns)
        msg.stamp("robot", stamp)
        self._service.publish(keys.ROBOT_STATE, msg)

    def _watchdog(self, now: float) -> None:
        s = self.settings
        deadline = self._t_cmd + s.watchdog_s
        stop_time = self.arm.stop_time(self._v)
        if stop_time > 0.0:       # an arm that takes time to stop is told early enough to rest by rest_by_s
            deadline = min(deadline, self._t_cmd + s.rest_by_s - stop_time - 1.0 / s.state_hz)
        if now >= deadline:
            self._v = np.zeros_like(self._v)
            self.arm.send(self._v)
            self._count("watchdog_stops")
            self._enter(READY, f"watchdog: no command for {now - self._t_cmd:.2f} s")

    # ---- connecting, homing, faults -----------------------------------------------------------
    def _try_connect(self, now: float) -> None:
        if now < self._next_attempt:
            return
        self._attempt += 1
        attempt = self._attempt
        try:
            self.arm.connect()
        except ArmFault as exc:
            delay = self._backoff.next_delay()
            self._next_attempt = self._clock() + delay
            if self._service is not None:
                self._service.log.warning("connecting to the arm, attempt %d: %s; next attempt in %.1f s",
                                          attempt, exc, delay)
            self._enter(CONNECTING, f"cannot reach the arm ({exc}); attempt {attempt + 1} in {delay:.1f} s")
            return
        self._backoff.reset()
        self._attempt = 0
        if self._connected_once:
            self._count("reconnects")
        self._log("connected to the arm (attempt %d)", attempt)
        self._v, self._t_cmd = np.zeros_like(self._v), -math.inf
        target = np.asarray(self.profile.home, float).copy()
        if self._connected_once and self._last is not None:     # back to where it was when the link broke
            target[self._active] = self._last.q[self._active]
        self._home = target
        self.arm.start_home(target)
        self._enter(HOMING, "moving to the pose it last measured" if self._connected_once else
                    "moving to the profile's home")

    def _homed(self) -> None:
        self._home = None
        if self._connected_once:
            self._log("back at the pose before the link was lost: resumes on the next valid command")
            self._enter(HOLD, "reconnected; resumes on the next valid command")
            return
        self._connected_once = True
        rig = self._service.rig if self._service is not None else keys.DEFAULT_RIG
        self._log("ready: at the profile's home, taking velocity commands on %s", keys.key(rig, keys.SERVO_COMMAND))
        self._enter(READY, "at the profile's home")

    def _on_fault(self, exc: ArmFault) -> None:
        self._v, self._t_cmd = np.zeros_like(self._v), -math.inf
        if isinstance(exc, ArmDisconnected):
            if self._service is not None:
                self._service.log.warning("lost the link to the arm: %s; reconnecting", exc)
            self._count("disconnects")
            self._close()
            self._backoff.reset()
            delay = self._backoff.next_delay()
            self._next_attempt = self._clock() + delay
            self._enter(CONNECTING, f"lost the link to the arm ({exc}); reconnecting in {delay:.1f} s")
            return
        self._count("faults")
        if self._service is not None:
            self._service.log.warning("arm fault: %s; stopping and recovering", exc)
        self._stop_quietly()
        self._backoff.reset()
        self._recover(f"{exc}")

    def _try_recover(self, now: float) -> None:
        if now >= self._next_attempt:
            self._recover(self._fault)

    def _recover(self, fault: str) -> None:
        self._fault = fault
        try:
            self.arm.recover()
            if self._home is not None:           # the fault interrupted the motion to the start pose: go on with it
                self.arm.start_home(self._home)
        except ArmDisconnected as exc:
            self._on_fault(exc)
            return
        except ArmFault as exc:
            delay = self._backoff.next_delay()
            self._next_attempt = self._clock() + delay
            if self._service is not None:
                self._service.log.warning("recovery failed: %s; next attempt in %.1f s", exc, delay)
            self._enter(FAULT, f"{fault}; recovery failed ({exc}), next attempt in {delay:.1f} s")
            return
        self._backoff.reset()
        if self._home is not None:
            self._log("recovered from: %s; moving to the start pose again", fault)
            self._enter(HOMING, f"recovered from a fault ({fault}); moving to the start pose again")
            return
        self._log("recovered from: %s; resumes on the next valid command", fault)
        self._enter(HOLD, f"stopped after a fault ({fault}); recovered, resumes on the next valid command")

    def _stop_quietly(self) -> None:
        try:
            self.arm.stop()
        except ArmFault as exc:
            if self._service is not None:
                self._service.log.warning("stopping the arm: %s", exc)

    def _close(self) -> None:
        try:
            self.arm.close()
        except ArmFault:
            pass

    # ---- exit ------------------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Stop the arm and wait until it is at rest (at most ``exit_wait_s``), then release it."""
        if self.phase != CONNECTING:
            self._log("stopping the arm before exit")
            self._stop_quietly()
            for _ in range(math.ceil(self.settings.exit_wait_s * self.settings.state_hz)):
                try:
                    self._publish_state()
                except ArmFault:
                    break
                if self._last is not None and np.abs(self._last.qdot).max() <= STILL_RAD_S:
                    break
                time.sleep(1.0 / self.settings.state_hz)
            self._enter(HOLD, "stopped: the driver is exiting")
        self._close()
