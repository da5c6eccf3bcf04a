"""Fault injection for the franky driver: franky-sim's server that raises a reflex on SIGUSR1.

The simulator is franky-sim's own (``MujocoSimulator``, ``SimulationServer``, its robot server and protocol), run
as ``franky-sim -s mujoco`` runs it. franky-sim does not simulate errors, so this adds one: on SIGUSR1 the motion
under way is aborted as a real Franka's reflex aborts it (the Move command answers ``kReflexAborted``, the arm
holds where it is) and the robot state reports ``RobotMode.kReflex`` with the ``joint_reflex`` error until the
client runs franky's automatic error recovery. Run as ``python -m tests.drivers.franky_sim_faults --hostname H``.
"""

from __future__ import annotations

import argparse
import signal
import sys

import franky_sim
import franky_sim.simulation_server as simulation_server
from franky_sim.franka_robot_protocol import (
    AutomaticErrorRecoveryCommand,
    BaseCommand,
    MoveStatus,
    RobotCommand,
    RobotMode,
)
from franky_sim.franka_robot_server import FrankaRobotServer
from franky_sim.mujoco_simulator import MujocoSimulator

JOINT_REFLEX = 6       # libfranka's Errors: joint_position_limits, cartesian_position_limits, self_collision,
                       # joint_velocity, cartesian_velocity, force_control_safety, joint_reflex, ...


class ReflexServer(FrankaRobotServer):
    pending = False    # a SIGUSR1 came
    reflex = False     # in reflex until an automatic error recovery

    def inject(self) -> None:
        ReflexServer.pending = False
        self.reflex = True
        motion = self.current_motion_id
        self.stop_motion(send_preemption_signal=False)
        if motion:
            BaseCommand.send_response(self._tcp_socket, RobotCommand.kMove, motion, MoveStatus.kReflexAborted)
            self.reset_current_motion_id()

    @property
    def robot_state(self):
        state = super().robot_state
        if not self.reflex:
            return state
        flags = tuple(i == JOINT_REFLEX for i in range(41))
        return state.replace(robot_mode=RobotMode.kReflex, errors=flags, reflex_reason=flags)


_recover = AutomaticErrorRecoveryCommand.handle


def _recover_and_clear(self, server) -> None:
    server.reflex = False
    _recover(self, server)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hostname", required=True)
    args = ap.parse_args()
    simulation_server.FrankaRobotServer = ReflexServer          # the one robot server it makes
    AutomaticErrorRecoveryCommand.handle = _recover_and_clear
    signal.signal(signal.SIGUSR1, lambda *_: setattr(ReflexServer, "pending", True))
    with MujocoSimulator() as sim:
        robot = sim.add_robot()
        with franky_sim.SimulationServer(sim, hostname_candidates=[args.hostname]) as server:
            print(f"Connect to the server using '{robot.hostname}' as the robot IP address", flush=True)
            print("Press Ctrl+C to stop the server", flush=True)
            server.running = True
            while server.running:
                if ReflexServer.pending:
                    for rs in server.robot_servers:
                        rs.inject()
                server.run_once(True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
