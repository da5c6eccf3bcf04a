"""The robot_sim service: MuJoCo physics driven by ``servo/command``, publishing ``robot/state``.

It is the reference for a real arm driver: subscribe ``servo/command`` (joint velocities for the
active joints), publish ``robot/state`` at ``state_hz``, and command zero when no command came
for ``watchdog_s`` (0.25 s).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from common import keys
from common.messages import JointCommand, JointState, MessageError
from common.profiles import get_profile
from common.service import Service
from common.settings import SettingsError
from services.robot_sim.sim import ArmSim, CommandError, SimSettings


@dataclass
class RobotSimSettings:
    profile: str = "panda-3j5kp"
    physics_hz: float = 500.0
    state_hz: float = 100.0
    watchdog_s: float = 0.25
    q0: tuple[float, ...] = ()   # start configuration for all joints; empty = the profile's home

    def __post_init__(self) -> None:
        prof = get_profile(self.profile)
        if self.state_hz <= 0:
            raise SettingsError("--state-hz must be positive")
        if self.q0 and len(self.q0) != len(prof.joints):
            raise SettingsError(f"--q0 needs {len(prof.joints)} values ({', '.join(prof.joints)})")
        self.sim_settings()   # the physics' own checks (SimError), here so that a bad flag is refused before a start

    def sim_settings(self) -> SimSettings:
        return SimSettings(physics_hz=self.physics_hz, watchdog_s=self.watchdog_s)


class RobotSimStage:
    def __init__(self, settings: RobotSimSettings) -> None:
        self.settings = settings
        self.profile = get_profile(settings.profile)
        self.sim = ArmSim(self.profile, settings.sim_settings(), q0=settings.q0 or None)
        self._seq = 0

    def on_command(self, cmd: JointCommand) -> None:
        try:
            self.sim.command(cmd.names, cmd.qdot, time.monotonic())
        except CommandError as exc:
            raise MessageError(str(exc)) from None

    def tick(self, service: Service) -> None:
        self.sim.advance(time.monotonic())
        self._seq += 1
        state = JointState(seq=self._seq, names=list(self.profile.joints), q=self.sim.q, qdot=self.sim.qdot)
        state.stamp("robot")
        service.publish(keys.ROBOT_STATE, state)

    def run(self, service: Service) -> None:
        service.subscribe(keys.SERVO_COMMAND, JointCommand, self.on_command)
        service.run(tick=lambda: self.tick(service), period_s=1.0 / self.settings.state_hz)
