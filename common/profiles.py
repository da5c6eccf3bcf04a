"""Rig profiles: which arm, which joints the servo drives, where the markers sit, where the camera is.

A profile names one robot-and-camera setup. Everything in it is a constant, so a run is fully
described by the profile's name (plus the scene options and a seed).

Conventions
-----------
* ``joints``: every arm hinge joint that ``robot/state`` reports, in chain order.
* ``active``: the joints the servo drives (a subset of ``joints``, in chain order). The others are
  held at their ``home`` value.
* ``markers[i].id == i``: an ArUco DICT_4X4_50 id is also the keypoint index.
* ``control``: keypoint indices used as servo features; the feature vector is
  ``p = [x_c0, y_c0, x_c1, y_c1, ...]`` over ``control`` in that order. The last one is the
  end effector (the "ee" control metrics use it).
* ``goal_low`` / ``goal_high``: the random-goal sampling box, one entry per **active** joint, in
  **absolute** joint angles (rad), not offsets from home.
* A marker plate is a square of side ``size`` metres: a 6x6-cell ArUco marker inside a one-cell
  white ring (8x8 cells in all). ``pos`` is the centre of its front face (the keypoint) and
  ``quat`` (w, x, y, z) the plate frame, both in the frame of ``body``; the plate frame's +z is the
  outward normal, which points at the camera in the home pose.
* The camera is a MuJoCo camera: ``xyaxes`` gives its image-right and image-up axes in the world
  frame, it looks along -z, and ``fovy`` is the vertical field of view in degrees.
"""

from __future__ import annotations

import math
import types
from collections.abc import Mapping
from dataclasses import dataclass

ARM_KINDS = ("panda", "planar3")


class ProfileError(ValueError):
    """An unknown profile name, or a profile whose fields disagree."""


@dataclass(frozen=True)
class MarkerSpec:
    """One ArUco plate: ``id`` (== keypoint index), the body it is fixed to, its pose there, its side."""

    id: int
    body: str
    pos: tuple[float, float, float]                      # front-face centre in the body frame (m)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # plate frame in the body frame
    size: float = 0.08                                   # side of the whole plate, white ring included (m)


@dataclass(frozen=True)
class CameraSpec:
    """A fixed eye-to-hand pinhole camera (world frame)."""

    pos: tuple[float, float, float]
    xyaxes: tuple[float, float, float, float, float, float]
    fovy: float                                          # vertical field of view, degrees


@dataclass(frozen=True)
class Profile:
    name: str
    arm: str                                             # "panda" | "planar3"
    joints: tuple[str, ...]
    active: tuple[str, ...]
    markers: tuple[MarkerSpec, ...]
    control: tuple[int, ...]
    home: tuple[float, ...]
    goal_low: tuple[float, ...]                          # absolute, one per active joint (rad)
    goal_high: tuple[float, ...]
    qdot_max: float                                      # rad/s, per joint
    camera: CameraSpec

    def __post_init__(self) -> None:
        where = f"profile {self.name!r}"
        if self.arm not in ARM_KINDS:
            raise ProfileError(f"{where}: arm {self.arm!r} must be one of {', '.join(ARM_KINDS)}")
        if len(set(self.joints)) != len(self.joints) or not self.joints:
            raise ProfileError(f"{where}: joints must be unique and non-empty")
        order = [self.joints.index(j) for j in self.active if j in self.joints]
        if len(order) != len(self.active) or not self.active:
            raise ProfileError(f"{where}: active joints {self.active} must be a non-empty subset of {self.joints}")
        if order != sorted(set(order)):
            raise ProfileError(f"{where}: list active joints once each, in chain order")
        if len(self.home) != len(self.joints):
            raise ProfileError(f"{where}: home has {len(self.home)} values for {len(self.joints)} joints")
        n = len(self.active)
        if len(self.goal_low) != n or len(self.goal_high) != n:
            raise ProfileError(f"{where}: goal_low/goal_high need one value per active joint ({n})")
        if any(lo >= hi for lo, hi in zip(self.goal_low, self.goal_high)):
            raise ProfileError(f"{where}: every goal_low must be below its goal_high")
        ids = [m.id for m in self.markers]
        if ids != list(range(len(self.markers))) or not ids:
            raise ProfileError(f"{where}: marker ids must be 0..K-1 in order, got {ids}")
        if len(self.markers) > 50:
            raise ProfileError(f"{where}: DICT_4X4_50 has only 50 ids")
        if not self.control or len(set(self.control)) != len(self.control) or \
                any(not 0 <= c < len(self.markers) for c in self.control):
            raise ProfileError(f"{where}: control {self.control} must be distinct marker ids")
        if not (self.qdot_max > 0 and math.isfinite(self.qdot_max)):
            raise ProfileError(f"{where}: qdot_max must be a positive number of rad/s")
        for m in self.markers:
            if abs(sum(c * c for c in m.quat) - 1.0) > 1e-6 or m.size <= 0:
                raise ProfileError(f"{where}: marker {m.id} needs a unit quaternion and a positive size")

    @property
    def active_index(self) -> tuple[int, ...]:
        """Positions of the active joints within ``joints``."""
        return tuple(self.joints.index(j) for j in self.active)

    @property
    def home_active(self) -> tuple[float, ...]:
        return tuple(self.home[i] for i in self.active_index)


# ---------------------------------------------------------------------------------------------
# planar3: three capsule links on hinges about world y, links along +z at q = 0.

PLANAR3_JOINTS = ("planar_joint1", "planar_joint2", "planar_joint3")
PLANAR3_LINKS = (0.40, 0.32, 0.24)                        # link lengths (m)
PLANAR3_RADIUS = 0.04                                     # capsule radius (m)
_FACE = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)        # plate +z along body -y (towards the camera)
_PLANAR3_PLATE_Y = -(PLANAR3_RADIUS + 0.004)

PLANAR3 = Profile(
    name="planar3",
    arm="planar3",
    joints=PLANAR3_JOINTS,
    active=PLANAR3_JOINTS,
    markers=(
        MarkerSpec(0, "planar_link1", (0.0, _PLANAR3_PLATE_Y, 0.22), _FACE, 0.08),
        MarkerSpec(1, "planar_link2", (0.0, _PLANAR3_PLATE_Y, 0.08), _FACE, 0.08),
        MarkerSpec(2, "planar_link2", (0.0, _PLANAR3_PLATE_Y, 0.24), _FACE, 0.08),
        MarkerSpec(3, "planar_link3", (0.0, _PLANAR3_PLATE_Y, 0.08), _FACE, 0.08),
        MarkerSpec(4, "planar_link3", (0.0, _PLANAR3_PLATE_Y, 0.20), _FACE, 0.08),
    ),
    control=(0, 1, 2, 3, 4),
    home=(0.3, 0.9, 0.7),
    goal_low=(0.0, 0.4, 0.2),
    goal_high=(0.7, 1.4, 1.2),
    qdot_max=0.5,
    camera=CameraSpec(pos=(0.38, -1.55, 0.52), xyaxes=(1.0, 0.0, 0.0, 0.0, 0.0, 1.0), fovy=42.0),
)

# ---------------------------------------------------------------------------------------------
# Panda (Franka Emika; MJCF from gymnasium-robotics' kitchen_franka assets, joints renamed
# panda_joint1..7, bodies panda_link0..7). With joints 1, 3, 5 at zero, joints 2, 4 and 6 all turn
# about the world y axis, so the arm moves in the x-z plane; the camera looks along +y at it.

PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
PANDA_HOME = (0.0, 0.3, 0.0, -1.9, 0.0, 1.5, 0.785398)
PANDA_CAMERA = CameraSpec(pos=(0.36, -1.75, 0.46), xyaxes=(1.0, 0.0, 0.0, 0.0, 0.0, 1.0), fovy=42.0)
# Goal boxes (absolute rad). Joint 1 (out of plane) is kept within +-0.5 rad so the plates, which
# face -y, stay well inside 53 degrees (cos 0.6) of the camera direction.
PANDA_GOAL_BOX: Mapping[str, tuple[float, float]] = types.MappingProxyType({
    "panda_joint1": (-0.5, 0.5), "panda_joint2": (-0.1, 0.7), "panda_joint4": (-2.4, -1.4),
    "panda_joint6": (0.9, 2.1)})

# Plate poses made by ``common.scene.place_plate`` at PANDA_HOME (anchors on the arm's centre
# plane: shoulder column, joint-2 housing, mid upper arm, elbow housing, forearm at 35 % and 62 %,
# wrist housing, hand), for a 0.09 m plate (the planar rigs) and a 0.06 m plate (the out-of-plane
# rig): (body, front-face centre, plate quaternion), body frame. Out of plane, a keypoint's sideways
# shift under joint 1 shows only on the housing under its own plate, so a marker-removed training
# image must leave most of it visible (0.10 m plates: 3.9 px mean error, 0.06 m: see the model card).
_PlatePose = tuple[str, tuple[float, float, float], tuple[float, float, float, float]]
_PANDA_PLATES: Mapping[str, _PlatePose] = types.MappingProxyType({
    "base_9": ("panda_link1", (0.0, -0.074925, -0.133), (0.707107, 0.707107, 0.0, 0.0)),
    "shoulder_9": ("panda_link1", (0.0, -0.134382, 0.0), (0.707107, 0.707107, 0.0, 0.0)),
    "upper_9": ("panda_link2", (0.0, -0.1738, -0.059997), (0.0, 0.988771, -0.149438, 0.0)),
    "elbow_9": ("panda_link4", (0.0, 0.0, 0.116042), (0.453596, 0.0, 0.0, 0.891207)),
    "fore1_9": ("panda_link5", (0.053625, -0.059835, -0.2496), (0.320741, 0.320741, -0.630179, 0.630179)),
    "fore2_9": ("panda_link5", (0.03135, -0.050314, -0.14592), (0.320741, 0.320741, -0.630179, 0.630179)),
    "wrist_9": ("panda_link6", (-0.000003, 0.000048, 0.060761), (0.90687, -0.000348, -0.000193, -0.42141)),
    "hand_9": ("panda_link7", (0.084502, 0.000005, 0.07443), (0.242748, -0.664146, 0.242711, -0.664134)),
    "base_6": ("panda_link1", (0.0, -0.06853, -0.133), (0.707107, 0.707107, 0.0, 0.0)),
    "shoulder_6": ("panda_link1", (0.0, -0.13433, 0.0), (0.707107, 0.707107, 0.0, 0.0)),
    "upper_6": ("panda_link2", (0.0, -0.1738, -0.060174), (0.0, 0.988771, -0.149438, 0.0)),
    "elbow_6": ("panda_link4", (0.0, 0.0, 0.115916), (0.453596, 0.0, 0.0, 0.891207)),
    "fore1_6": ("panda_link5", (0.053625, -0.058595, -0.2496), (0.320741, 0.320741, -0.630179, 0.630179)),
    "fore2_6": ("panda_link5", (0.03135, -0.031251, -0.14592), (0.320741, 0.320741, -0.630179, 0.630179)),
    "wrist_6": ("panda_link6", (-3e-06, 4.8e-05, 0.060759), (0.90687, -0.000348, -0.000193, -0.42141)),
    "hand_6": ("panda_link7", (0.083723, 5e-06, 0.07443), (0.242748, -0.664146, 0.242711, -0.664134)),
})


def _unit(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _panda(name: str, active: tuple[int, ...], places: tuple[str, ...], control: tuple[int, ...],
           size: float) -> Profile:
    joints = tuple(f"panda_joint{i}" for i in active)
    tag = f"_{round(size * 100)}"
    markers = []
    for i, place in enumerate(places):
        body, pos, quat = _PANDA_PLATES[place + tag]
        markers.append(MarkerSpec(i, body, pos, _unit(quat), size))
    return Profile(name=name, arm="panda", joints=PANDA_JOINTS, active=joints, markers=tuple(markers),
                   control=control, home=PANDA_HOME,
                   goal_low=tuple(PANDA_GOAL_BOX[j][0] for j in joints),
                   goal_high=tuple(PANDA_GOAL_BOX[j][1] for j in joints),
                   qdot_max=0.5, camera=PANDA_CAMERA)


PANDA_2J3KP = _panda("panda-2j3kp", (2, 4), ("upper", "elbow", "fore2", "hand"), (1, 2, 3), 0.09)
PANDA_3J5KP = _panda("panda-3j5kp", (2, 4, 6), ("upper", "elbow", "fore2", "wrist", "hand"), (0, 1, 2, 3, 4), 0.09)
PANDA_4J6KP = _panda("panda-4j6kp", (1, 2, 4, 6),
                     ("base", "shoulder", "upper", "elbow", "fore1", "fore2", "wrist", "hand"),
                     (2, 3, 4, 5, 6, 7), 0.06)

_ALL: tuple[Profile, ...] = (PLANAR3, PANDA_2J3KP, PANDA_3J5KP, PANDA_4J6KP)

PROFILES: Mapping[str, Profile] = types.MappingProxyType({p.name: p for p in _ALL})


def get_profile(name: str) -> Profile:
    """The profile called ``name``; :class:`ProfileError` lists the valid names otherwise."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        raise ProfileError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}") from None
