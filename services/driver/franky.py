"""A Franka (Panda or FR3) driven through franky, the libfranka protocol: ``keyservo run driver franky --host IP``.

Needs the ``franka`` extra (``pip install 'keyservo[franka]'``, which installs franky-control); without it the
command says so in one line. It runs on the driver layer (:mod:`services.driver.layer`), which holds the rules;
this file is the part that talks to the arm:

* **start pose:** on connecting, a franky position motion (``JointMotion``) to the profile's home (after a lost
  link: to the pose last measured), at ``home_speed`` of the limits below; the layer obeys no velocity until it
  is there and says when it is ready;
* **velocities:** each accepted command becomes a franky velocity motion (``JointVelocityMotion``) that replaces
  the one in force; it holds its target for ``watchdog_s`` once reached and then stops by itself, a second
  watchdog on the arm's side should this process stall. The inactive joints are pulled back to the profile's
  home at ``hold_gain`` (at most ``hold_max``) with every command, against drift;
* **limits:** franky's joint limits are set on every connection to the velocity limit (the profile's, at most
  Franka's) and to ``dynamics`` times Franka's published acceleration and jerk limits
  (:mod:`services.driver.franka_limits`); franky plans every motion within them;
* **state:** the measured q and q̇ (``Robot.state``), read at ``state_hz``; a reading whose arm clock has not
  advanced is not published again, and none for ``link_timeout_s`` is a lost link;
* **faults:** a franky ``ControlException`` or ``CommandException`` (a reflex, an aborted motion) is an
  :class:`ArmFault`: the layer stops and calls :meth:`FrankyArm.recover` (franky's automatic error recovery);
  a ``NetworkException`` (or a lost socket) is :class:`ArmDisconnected`: the layer reconnects;
* **stop:** a velocity motion to zero within the same limits; :meth:`FrankyArm.stop_time` is that stop's
  jerk-limited length plus ``stop_margin_s``, so the layer's watchdog has the arm at rest 0.3 s after the last
  command.

Joint names: the profile's seven ``panda_joint1..7`` are franky's joints 1..7 in order. Angles: the Franka's
are the profile's plus ``joint_offset`` (the Panda profiles' model counts joint 6 from a zero π/2 away from
Franka's), so ``robot/state`` and the start pose are in the profile's angles and the arm stands where the
profile's model shows it.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from common.profiles import get_profile
from common.service import ServiceSpec, run_spec
from common.settings import SettingsError
from services.driver.arm import Arm, ArmDisconnected, ArmFault, Reading
from services.driver.franka_limits import FRANKA, stop_time
from services.driver.layer import DriverLayer, DriverSettings

INSTALL = "franky is not installed: pip install 'keyservo[franka]' (it installs franky-control)"
# The Panda profiles' MJCF (gymnasium-robotics' kitchen_franka) counts joint 6 from a zero π/2 away from
# Franka's: its q6 = 1.5 is the Franka's 3.07 (the links then coincide); the others share Franka's zero.
PANDA_MODEL_OFFSET = (0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2, 0.0)


def _opt(default, text: str):
    return field(default=default, metadata={"help": text})


@dataclass
class FrankySettings(DriverSettings):
    host: str = _opt("", "the arm's FCI address (IP or hostname); required")
    dynamics: float = _opt(0.8, "share of Franka's published joint acceleration and jerk limits motions may use")
    home_speed: float = _opt(0.5, "the motion to the start pose: share of the velocity limit and of the dynamics")
    home_tol: float = _opt(0.01, "rad: the start pose is reached when every joint has settled this close")
    home_settle_s: float = _opt(3.0, "s: how long a joint may take to settle after the motion to the start pose")
    hold_gain: float = _opt(2.0, "1/s: the inactive joints are pulled back to home at this rate")
    hold_max: float = _opt(0.05, "rad/s: at most this fast")
    stop_margin_s: float = _opt(0.05, "added to the computed stop time for the arm's own lag, s")
    link_timeout_s: float = _opt(0.5, "no new state from the arm for this long is a lost link, s")
    realtime: bool = _opt(True, "require a real-time kernel (libfranka's RealtimeConfig.Enforce); "
                                "--no-realtime for a simulator or a machine without one")
    joint_offset: tuple[float, ...] = _opt(PANDA_MODEL_OFFSET, "rad, joints 1..7: the Franka's angle less the "
                                           "profile's (its MJCF's zero); the Panda profiles' joint 6 is π/2 off")

    def __post_init__(self) -> None:
        super().__post_init__()
        prof = get_profile(self.profile)
        if not self.host:
            raise SettingsError("--host is required: the arm's FCI address (IP or hostname)")
        if len(prof.joints) != 7:
            raise SettingsError(f"profile {prof.name} reports {len(prof.joints)} joints, a Franka has 7: use a Panda "
                                "profile, or a rig file whose joints are the Franka's 1..7 in order")
        for name in ("dynamics", "home_speed"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 1):
                raise SettingsError(f"--{name.replace('_', '-')} must be in (0, 1], got {v}")
        if self.qdot_max > min(FRANKA.velocity):
            raise SettingsError(f"--qdot-max {self.qdot_max} is above Franka's joint velocity limit "
                             f"({min(FRANKA.velocity)} rad/s)")
        if len(self.joint_offset) != 7 or not all(math.isfinite(x) and abs(x) <= 2 * math.pi
                                                  for x in self.joint_offset):
            raise SettingsError(f"--joint-offset needs 7 angles within ±2π rad, got {self.joint_offset}")
        if not (math.isfinite(self.link_timeout_s) and self.link_timeout_s > 0):
            raise SettingsError("--link-timeout-s must be a positive number of seconds")
        for name in ("hold_gain", "hold_max", "home_tol", "home_settle_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise SettingsError(f"--{name.replace('_', '-')} must be a number >= 0")
        if not (math.isfinite(self.stop_margin_s) and 0 <= self.stop_margin_s < self.rest_by_s):
            raise SettingsError("--stop-margin-s must be >= 0 and below --rest-by-s")

    @property
    def limits(self):
        """The limits franky plans every motion within: the velocity limit, ``dynamics`` of Franka's others."""
        return FRANKA.scaled(self.qdot_max, self.dynamics)


def _franky():
    try:
        import franky
    except ImportError:
        raise ValueError(INSTALL) from None
    return franky


class FrankyArm(Arm):
    def __init__(self, settings: FrankySettings) -> None:
        self.franky = _franky()
        self.s = settings
        self.profile = get_profile(settings.profile)
        self._active = np.array(self.profile.active_index, np.intp)
        self._inactive = np.array([i for i in range(7) if i not in set(self._active)], np.intp)
        self._home = np.asarray(self.profile.home, float)
        self._off = np.asarray(settings.joint_offset, float)      # Franka's angles = the profile's + this
        lim = settings.limits
        self._acc, self._jerk = np.asarray(lim.acceleration), np.asarray(lim.jerk)
        self._vel = np.asarray(lim.velocity)
        self._hold_ms = max(0, round(settings.watchdog_s * 1000))
        self.robot = None
        self._homing = False
        self._home_target = self._home
        self._home_ended: float | None = None       # when franky's motion to the start pose ended
        self._q: np.ndarray | None = None
        self._t_arm: int | None = None              # the arm's own clock (ms) in the newest reading
        self._t_fresh = 0.0                         # when it last advanced (monotonic s)

    # ---- errors
    def _error(self, exc: Exception) -> ArmFault:
        f = self.franky
        text = " ".join(str(exc).split()) or type(exc).__name__
        lost = isinstance(exc, (f.NetworkException, f.ProtocolException, f.IncompatibleVersionException)) or (
            isinstance(exc, RuntimeError) and "net" in text.lower())
        return ArmDisconnected(text) if lost else ArmFault(text)

    def _call(self, fn, *args, **kw):
        if self.robot is None:
            raise ArmDisconnected("not connected")
        try:
            return fn(*args, **kw)
        except ArmFault:
            raise
        except Exception as exc:  # franky raises its own types, RuntimeError and ValueError from C++
            raise self._error(exc) from None

    # ---- the Arm interface
    def connect(self) -> None:
        f = self.franky
        rt = f.RealtimeConfig.Enforce if self.s.realtime else f.RealtimeConfig.Ignore
        try:
            robot = f.Robot(self.s.host, realtime_config=rt)
        except Exception as exc:
            raise ArmDisconnected(" ".join(str(exc).split()) or type(exc).__name__) from None
        self.robot = robot
        self._call(robot.joint_velocity_limit.set, self._vel)
        self._call(robot.joint_acceleration_limit.set, self._acc)
        self._call(robot.joint_jerk_limit.set, self._jerk)
        if self._call(lambda: robot.has_errors):
            self.recover()

    def start_home(self, q: np.ndarray) -> None:
        self._home_target = np.asarray(q, float) + self._off     # in Franka's angles
        motion = self.franky.JointMotion(self._home_target, relative_dynamics_factor=self.s.home_speed)
        self._call(self.robot.move, motion, asynchronous=True)
        self._homing, self._home_ended = True, None

    def homing(self) -> bool:
        """Under way until franky's motion has ended and every joint has settled within ``home_tol`` of the
        target (a joint still off ``home_settle_s`` after the motion ended is a fault)."""
        if not self._homing:
            return False
        robot = self.robot
        self._call(robot.poll_motion)                  # raises what the motion ran into
        if self._call(lambda: robot.is_in_control):
            return True
        now = time.monotonic()
        self._home_ended = self._home_ended or now
        off = float(np.abs(self._call(lambda: robot.current_joint_positions) - self._home_target).max())
        if off <= self.s.home_tol:
            self._homing = False
        elif now - self._home_ended > self.s.home_settle_s:
            self._homing = False
            raise ArmFault(f"the motion to the start pose ended {off:.3f} rad from it")
        return self._homing

    def read(self) -> Reading:
        st = self._call(lambda: self.robot.state)
        if not self._homing:
            self._call(self.robot.poll_motion)          # raises what the motion under way ran into
        now, t_arm = time.monotonic(), st.time.to_msec()
        fresh = t_arm != self._t_arm
        if fresh or self._t_arm is None:
            self._t_arm, self._t_fresh = t_arm, now
        elif now - self._t_fresh > self.s.link_timeout_s:     # before libfranka's own, longer, UDP timeout
            raise ArmDisconnected(f"no state from the arm for {now - self._t_fresh:.2f} s")
        q, qdot = np.array(st.q, float) - self._off, np.array(st.dq, float)
        self._q = q
        return Reading(q, qdot, fresh, arm_time_ns=int(t_arm) * 1_000_000)     # libfranka's 1 kHz clock, ms

    def send(self, qdot: np.ndarray) -> None:
        v = np.zeros(7)
        v[self._active] = qdot
        if self._q is not None and len(self._inactive):
            pull = self.s.hold_gain * (self._home[self._inactive] - self._q[self._inactive])
            v[self._inactive] = np.clip(pull, -self.s.hold_max, self.s.hold_max)
        self._move(v, self._hold_ms)

    def stop(self) -> None:
        if self.robot is None:
            return
        try:
            self._move(np.zeros(7), 0)
        except ArmDisconnected:
            raise
        except ArmFault:              # after a reflex the arm has stopped itself and takes no motion
            pass

    def _move(self, v: np.ndarray, hold_ms: int) -> None:
        f = self.franky
        motion = f.JointVelocityMotion(v, duration=f.Duration(hold_ms))
        self._call(self.robot.move, motion, asynchronous=True)

    def recover(self) -> None:
        if not self._call(self.robot.recover_from_errors):
            raise ArmFault("franky's automatic error recovery did not clear the error")

    def close(self) -> None:
        self.robot, self._homing, self._t_arm = None, False, None   # franky closes the link when the Robot goes

    def stop_time(self, qdot: np.ndarray) -> float:
        t = stop_time(qdot, self._acc[self._active], self._jerk[self._active])
        return t + self.s.stop_margin_s if t > 0 else 0.0


class FrankyDriver:
    def __init__(self, settings: FrankySettings) -> None:
        self.layer = DriverLayer(FrankyArm(settings), settings)

    def run(self, service) -> None:
        self.layer.run(service)


SPEC = ServiceSpec("robot_sim", "A Franka (Panda or FR3) through franky, on the shared driver layer.", FrankySettings,
                   FrankyDriver, prog="keyservo run driver franky")


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
