"""The robot_sim service: MuJoCo physics driven by ``servo/command``, publishing ``robot/state``.

It is a driver like any other, on the shared driver layer (:mod:`services.driver.layer`: the command rules,
clipping, the 0.25 s watchdog, ``robot/state`` at ``state_hz``, ``robot/status``, stats), with the simulated
arm as its arm. ``--interface velocity`` (the default) is :class:`ArmSim`'s joint-velocity servo;
``--interface position`` is the same arm behind hobby-servo-like position servos
(:mod:`services.robot_sim.position_servo`: a command latency ``servo_latency_s`` and a first-order lag
``servo_lag_s``), driven through the layer's position interface (:mod:`services.driver.position`), which
integrates the servo's velocities into position targets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common.messages import JointCommand
from common.profiles import get_profile
from common.service import Service
from common.settings import SettingsError
from services.driver.layer import DriverLayer, DriverSettings
from services.driver.position import PositionDriven
from services.robot_sim.arm import SimArm
from services.robot_sim.position_servo import SimPositionServo
from services.robot_sim.sim import ArmSim, SimSettings

INTERFACES = ("velocity", "position")


def _opt(default, text: str):
    return field(default=default, metadata={"help": text})


@dataclass
class RobotSimSettings(DriverSettings):
    physics_hz: float = _opt(500.0, "physics steps per second")
    q0: tuple[float, ...] = _opt((), "start configuration of every joint; empty = the profile's home")
    interface: str = _opt("velocity", "velocity: a joint-velocity servo; position: hobby-servo-like position "
                                      "servos driven through the position interface")
    servo_lag_s: float = _opt(0.05, "position interface: the servos' first-order lag, s")
    servo_latency_s: float = _opt(0.02, "position interface: the servos' command latency, s")

    def __post_init__(self) -> None:
        super().__post_init__()
        prof = get_profile(self.profile)
        if self.q0 and len(self.q0) != len(prof.joints):
            raise SettingsError(f"--q0 needs {len(prof.joints)} values ({', '.join(prof.joints)})")
        if self.interface not in INTERFACES:
            raise SettingsError(f"--interface {self.interface!r}: choose one of {', '.join(INTERFACES)}")
        if not (0 < self.servo_lag_s <= 1 and 0 <= self.servo_latency_s <= 1):
            raise SettingsError("--servo-lag-s must be in (0, 1] and --servo-latency-s in [0, 1] seconds")
        self.sim_settings()   # the physics' own checks (SimError), here so that a bad flag is refused before a start

    def sim_settings(self) -> SimSettings:
        # a position servo may run faster than the command limit while it catches up with its target
        speed = self.qdot_max * (2.0 if self.interface == "position" else 1.0)
        return SimSettings(physics_hz=self.physics_hz, watchdog_s=self.watchdog_s, qdot_max=speed)


class RobotSimStage:
    def __init__(self, settings: RobotSimSettings) -> None:
        self.settings = settings
        self.profile = get_profile(settings.profile)
        self.sim = ArmSim(self.profile, settings.sim_settings(), q0=settings.q0 or None)
        self.layer = DriverLayer(self.make_arm(), settings, self.profile)

    def make_arm(self):
        s = self.settings
        if s.interface == "velocity":
            return SimArm(self.sim)
        servo = SimPositionServo(self.sim, lag_s=s.servo_lag_s, latency_s=s.servo_latency_s,
                                 speed_max=self.sim.qdot_max)
        lo, hi = self.sim.joint_range
        act = list(self.profile.active_index)
        return PositionDriven(servo, act, lo[act], hi[act], latency_s=s.servo_latency_s,
                              settle_s=s.servo_lag_s, period_s=1.0 / s.state_hz)

    def on_command(self, cmd: JointCommand) -> None:
        self.layer.on_command(cmd)

    def run(self, service: Service) -> None:
        self.layer.run(service)
