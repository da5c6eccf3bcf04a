"""The arm's measured dynamics in a recording: per joint, the largest acceleration and jerk in ``robot/state``.

Finite differences of the reported joint velocities over the arm's own clock (``arm_time_ns``, when every
state carries it), else over the driver's ``robot`` stamps (the time each reading arrived): q̈ = Δq̇/Δt
between neighbouring states, q⃛ = Δq̈/Δt between neighbouring accelerations (each placed at the middle of its
interval). The arm's clock matters: a reading that arrives a few ms late on a loaded host carries the
velocity of its own instant, and over arrival times one interval looks short and the next long, so the
accelerations alternate high and low about the true one. At the driver's 100 Hz this sees the motion the
servo commands; a transient shorter than the state period (a few ms) is averaged over it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import keys
from common.mcap_io import read_messages, read_metadata
from common.messages import JointState, MessageError


@dataclass(frozen=True)
class ArmDynamics:
    names: tuple[str, ...]
    max_acc: np.ndarray        # rad/s², per joint
    max_jerk: np.ndarray       # rad/s³, per joint
    states: int
    rate_hz: float             # 1 / the median interval between states
    clock: str = "robot"       # the intervals' clock: "arm" (the arm's own) or "robot" (arrival stamps)

    def worst(self, limit_acc, limit_jerk) -> tuple[float, float]:
        """The largest share of its acceleration and of its jerk limit any joint used (1.0 = at the limit)."""
        return (float(np.max(self.max_acc / np.asarray(limit_acc, float))),
                float(np.max(self.max_jerk / np.asarray(limit_jerk, float))))


def from_states(t: np.ndarray, qdot: np.ndarray, names: tuple[str, ...], clock: str = "robot") -> ArmDynamics:
    """From stamps ``t`` (s, increasing) and velocities ``qdot`` (one row per state)."""
    t, qdot = np.asarray(t, float), np.asarray(qdot, float)
    keep = np.concatenate([[True], np.diff(t) > 1e-4])        # a repeated stamp adds no interval
    t, qdot = t[keep], qdot[keep]
    if len(t) < 4:
        raise ValueError(f"{len(t)} robot/state messages: too few for accelerations")
    dt = np.diff(t)
    acc = np.diff(qdot, axis=0) / dt[:, None]
    tm = 0.5 * (t[1:] + t[:-1])
    jerk = np.diff(acc, axis=0) / np.diff(tm)[:, None]
    return ArmDynamics(tuple(names), np.abs(acc).max(axis=0), np.abs(jerk).max(axis=0), len(t),
                       float(1.0 / np.median(dt)), clock)


def arm_dynamics(mcap: str | Path) -> ArmDynamics:
    """The recording's ``robot/state`` (its rig's) as :class:`ArmDynamics`."""
    rig = read_metadata(mcap).get("rig", keys.DEFAULT_RIG)
    topic = keys.key(rig, keys.ROBOT_STATE)
    t, arm_t, qd, names = [], [], [], None
    for m in read_messages(mcap):
        if m.topic != topic:
            continue
        try:
            st = JointState.decode(m.payload)
        except MessageError:
            continue
        if "robot" not in st.stamps:
            continue
        names = names or tuple(st.names)
        t.append(st.stamps["robot"] / 1e9)
        arm_t.append(None if st.arm_time_ns is None else st.arm_time_ns / 1e9)
        qd.append(st.qdot)
    if names is None:
        raise ValueError(f"{mcap}: no robot/state on {topic}")
    order = np.argsort(t, kind="stable")
    t_arr, qd_arr = np.asarray(t)[order], np.asarray(qd)[order]
    if all(a is not None for a in arm_t):
        return from_states_arm(np.asarray(arm_t, float)[order], t_arr, qd_arr, names)
    return from_states(t_arr, qd_arr, names)


def from_states_arm(arm_t: np.ndarray, robot_t: np.ndarray, qdot: np.ndarray, names: tuple[str, ...]) -> ArmDynamics:
    """:func:`from_states` over the arm's clock ``arm_t`` (s), states in arrival order ``robot_t``. The arm's
    clock restarts with the arm (a reconnection, a restarted server): each stretch where it runs forward is
    differentiated on its own, and the worst of the stretches is kept."""
    breaks = np.flatnonzero(np.diff(arm_t) < 0) + 1
    parts = [p for p in np.split(np.arange(len(arm_t)), breaks) if len(p) >= 4]
    if not parts:
        raise ValueError(f"{len(arm_t)} robot/state messages: too few for accelerations")
    each = [from_states(arm_t[p], qdot[p], names, clock="arm") for p in parts]
    return ArmDynamics(tuple(names), np.max([d.max_acc for d in each], axis=0),
                       np.max([d.max_jerk for d in each], axis=0), len(arm_t),
                       float(1.0 / np.median(np.diff(robot_t))), "arm")
