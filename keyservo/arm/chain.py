"""The joints of an arm's kinematic chain, read from its MJCF (no names or numbers of any one arm).

Rules:

- **The chain** is the path from the root body to a leaf body that passes the most hinge and slide
  joints (ties: the longer path, in metres, at the reference pose). Free and ball joints are not chain
  joints; the scene removes every joint the rig does not report, so they hold still.
- **Gripper joints are held still**: the joints at or below the first body on the chain that has two or more
  child subtrees with joints (two fingers), trailing slide joints after the chain's last hinge (parallel
  fingers), and trailing joints whose name holds a gripper word (gripper, finger, jaw, claw, grasp,
  knuckle, pinch, thumb).
- **Ranges**: the joint's own range when it is limited, else [-π, π].
- **Reference pose**: every joint at 0, clipped into its range.
- **Base**: the parent of the first body that a chain joint moves (``arm.base`` of the rig file).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import mujoco
import numpy as np

from common.profiles import ProfileError
from sim.scene import read_mjcf

ONE_DOF = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
GRIPPER_WORDS = re.compile(r"gripper|finger|jaw|claw|grasp|knuckle|pinch|thumb", re.IGNORECASE)
UNLIMITED = (-math.pi, math.pi)


class ArmError(ProfileError):
    """An arm that ``keyservo arm add`` cannot make a rig for; the message says why and what to change."""


@dataclass(frozen=True)
class Chain:
    """The arm's joints as ``arm add`` reads them from the model."""

    joints: tuple[str, ...]                          # the chain's joints, root first, grippers left out
    ranges: tuple[tuple[float, float], ...]          # one per joint (rad or m)
    limited: tuple[bool, ...]                        # whether the model limits it (else UNLIMITED)
    held: tuple[str, ...]                            # gripper and side-branch 1-DOF joints held still
    base: str                                        # the body the arm is mounted on
    tip: str                                         # the chain's last body (the end effector)
    path: tuple[str, ...]                            # the bodies from the base's child to the tip

    @property
    def q_ref(self) -> np.ndarray:
        """Every joint at 0, clipped into its range."""
        return np.array([min(max(0.0, lo), hi) for lo, hi in self.ranges])


def load_model(mjcf: str) -> mujoco.MjModel:
    """The MJCF as MuJoCo compiles it, every joint kept; :class:`ArmError` in one line when it does not load."""
    spec = read_mjcf(mjcf, f"--mjcf {mjcf}")
    try:
        return spec.compile()
    except ValueError as exc:
        raise ArmError(f"--mjcf {mjcf}: does not compile ({' '.join(str(exc).split())}); fix the file") from None


def _joint_ids(m: mujoco.MjModel, body: int) -> list[int]:
    return [int(m.body_jntadr[body]) + k for k in range(int(m.body_jntnum[body]))]


def read_chain(m: mujoco.MjModel, mjcf: str = "the model", joints: tuple[str, ...] = ()) -> Chain:
    """The chain of ``m`` by the rules above, or the given ``joints`` (``--joints``: names of hinge or slide
    joints, in chain order)."""
    children: dict[int, list[int]] = {b: [] for b in range(m.nbody)}
    for b in range(1, m.nbody):
        children[int(m.body_parentid[b])].append(b)
    one_dof = {j for j in range(m.njnt) if m.jnt_type[j] in ONE_DOF}
    if not one_dof:
        raise ArmError(f"--mjcf {mjcf}: the model has no hinge or slide joint, so no chain to servo; "
                       "give the MJCF of an arm")
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)

    def dofs(b: int) -> int:
        return sum(1 for j in _joint_ids(m, b) if j in one_dof)

    def subtree_dofs(b: int) -> int:
        return dofs(b) + sum(subtree_dofs(c) for c in children[b])

    def best_path(b: int) -> tuple[int, float, list[int]]:
        options = [best_path(c) for c in children[b]]
        if not options:
            return dofs(b), 0.0, [b]
        n, length, path = max(options, key=lambda o: (o[0], o[1]))
        step = float(np.linalg.norm(data.xpos[path[0]] - data.xpos[b]))
        return n + dofs(b), length + step, [b, *path]

    if joints:
        names = [m.joint(j).name for j in range(m.njnt)]
        for j in joints:
            if j not in names or names.index(j) not in one_dof:
                raise ArmError(f"--joints {j!r} is not a hinge or slide joint of {mjcf}; its hinge and slide "
                               f"joints are {', '.join(names[k] for k in sorted(one_dof))}")
        ids = [names.index(j) for j in joints]
        bodies = [int(m.jnt_bodyid[j]) for j in ids]
        if bodies != sorted(bodies) or any(not _is_ancestor(m, a, b) for a, b in zip(bodies, bodies[1:])):
            raise ArmError(f"--joints {', '.join(joints)}: list joints of one chain, root first")
        _, _, tail = best_path(bodies[-1])
        path = [*_ancestors(m, bodies[-1]), *tail]
        chain_ids = ids
    else:
        _, _, path = best_path(0)
        on_path = [j for b in path for j in _joint_ids(m, b) if j in one_dof]
        chain_ids = _drop_gripper(m, path, on_path, children, subtree_dofs)
        if not chain_ids:
            raise ArmError(f"--mjcf {mjcf}: no hinge chain (only gripper joints); give --joints")
    first = int(m.jnt_bodyid[chain_ids[0]])
    base = int(m.body_parentid[first])
    kept = set(chain_ids)
    ranges, limited = [], []
    for j in chain_ids:
        lim = bool(m.jnt_limited[j]) and m.jnt_range[j][0] < m.jnt_range[j][1]
        limited.append(lim)
        ranges.append((float(m.jnt_range[j][0]), float(m.jnt_range[j][1])) if lim else UNLIMITED)
    start = path.index(first)
    return Chain(joints=tuple(m.joint(j).name for j in chain_ids), ranges=tuple(ranges), limited=tuple(limited),
                 held=tuple(m.joint(j).name for j in sorted(one_dof - kept)), base=m.body(base).name,
                 tip=m.body(path[-1]).name, path=tuple(m.body(b).name for b in path[start:]))


def _ancestors(m: mujoco.MjModel, b: int) -> list[int]:
    out = []
    while b > 0:
        b = int(m.body_parentid[b])
        out.append(b)
    return out[::-1]


def _is_ancestor(m: mujoco.MjModel, a: int, b: int) -> bool:
    return a == b or a in _ancestors(m, b)


def _drop_gripper(m: mujoco.MjModel, path: list[int], on_path: list[int], children: dict[int, list[int]],
                  subtree_dofs) -> list[int]:
    """``on_path`` less the gripper joints (the rules in the module docstring)."""
    keep = list(on_path)
    for b in path:
        if sum(1 for c in children[b] if subtree_dofs(c) > 0) >= 2:      # fingers branch off here
            keep = [j for j in keep if path.index(int(m.jnt_bodyid[j])) <= path.index(b)]
            break
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    while keep:
        j = keep[-1]
        slide_after_hinge = m.jnt_type[j] != hinge and any(m.jnt_type[k] == hinge for k in keep[:-1])
        if slide_after_hinge or GRIPPER_WORDS.search(m.joint(j).name):
            keep.pop()
            continue
        break
    return keep


def joint_axes(m: mujoco.MjModel, data: mujoco.MjData, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world axis directions and (N, 3) anchor points of the named joints in ``data``'s pose."""
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
    return data.xaxis[ids].copy(), data.xanchor[ids].copy()
