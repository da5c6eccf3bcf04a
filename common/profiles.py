"""Rig profiles: which arm, which joints the servo drives, where the markers sit, where the camera is.

A profile names one robot-and-camera setup. Everything in it is a constant, so a run is fully
described by the profile's name (plus the scene options and a seed).

Conventions
-----------
* ``joints``: every arm hinge joint that ``robot/state`` reports, in chain order.
* ``active``: the joints the servo drives (a subset of ``joints``, in chain order). The others are
  held at their ``home`` value.
* ``markers[i].id == i``: an ArUco DICT_4X4_50 id is also the keypoint index. Each marker also has a
  ``name`` that starts with the link it sits on (``link4_elbow`` on ``panda_link4``); the profiles
  below place their markers and choose their control keypoints by these names (``marker_names``,
  ``control_names``, ``marker_index(name)``), and the index tuples are derived from them.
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

from common.settings import SettingsError

ARM_KINDS = ("panda", "planar3")


class ProfileError(SettingsError):
    """An unknown profile name, or a profile whose fields disagree."""


@dataclass(frozen=True)
class MarkerSpec:
    """One ArUco plate: ``id`` (== keypoint index), the body it is fixed to, its pose there, its side, its name."""

    id: int
    body: str
    pos: tuple[float, float, float]                      # front-face centre in the body frame (m)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # plate frame in the body frame
    size: float = 0.08                                   # side of the whole plate, white ring included (m)
    name: str = ""                                       # the link it sits on and where, e.g. "link4_elbow"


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
        named = [m.name for m in self.markers if m.name]
        if len(set(named)) != len(named):
            raise ProfileError(f"{where}: marker names {named} repeat")

    @property
    def marker_names(self) -> tuple[str, ...]:
        """Each keypoint's name (``kp<id>`` for a marker without one), by keypoint index."""
        return tuple(m.name or f"kp{m.id}" for m in self.markers)

    @property
    def control_names(self) -> tuple[str, ...]:
        """The names of the control keypoints, in feature order."""
        return tuple(self.marker_names[c] for c in self.control)

    def marker_index(self, name: str) -> int:
        """The keypoint index (== ArUco id) of the marker called ``name``."""
        return _index(self.markers, name, f"profile {self.name!r}")

    @property
    def active_index(self) -> tuple[int, ...]:
        """Positions of the active joints within ``joints``."""
        return tuple(self.joints.index(j) for j in self.active)

    @property
    def home_active(self) -> tuple[float, ...]:
        return tuple(self.home[i] for i in self.active_index)


def _index(markers: tuple[MarkerSpec, ...], name: str, where: str) -> int:
    for m in markers:
        if (m.name or f"kp{m.id}") == name:
            return m.id
    raise ProfileError(f"{where}: no marker called {name!r}; the markers are "
                       f"{', '.join(m.name or f'kp{m.id}' for m in markers)}")


def _control(markers: tuple[MarkerSpec, ...], names: tuple[str, ...], where: str) -> tuple[int, ...]:
    """The keypoint indices of the control keypoints called ``names``, in that order."""
    return tuple(_index(markers, n, where) for n in names)


# ---------------------------------------------------------------------------------------------
# planar3: three capsule links on hinges about world y, links along +z at q = 0.

PLANAR3_JOINTS = ("planar_joint1", "planar_joint2", "planar_joint3")
PLANAR3_LINKS = (0.40, 0.32, 0.24)                        # link lengths (m)
PLANAR3_RADIUS = 0.04                                     # capsule radius (m)
PLANAR3_PLATE_M = 0.08                                    # plate side (m)
_FACE = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)        # plate +z along body -y (towards the camera)
_PLANAR3_PLATE_Y = -(PLANAR3_RADIUS + 0.004)
# marker name: (link body, distance of the plate centre along the link from its joint, m); in keypoint order
_PLANAR3_PLATES: Mapping[str, tuple[str, float]] = types.MappingProxyType({
    "link1_mid": ("planar_link1", 0.22),
    "link2_near": ("planar_link2", 0.08),
    "link2_far": ("planar_link2", 0.24),
    "link3_near": ("planar_link3", 0.08),
    "link3_far": ("planar_link3", 0.20),
})
PLANAR3_MARKERS = tuple(MarkerSpec(i, body, (0.0, _PLANAR3_PLATE_Y, along), _FACE, PLANAR3_PLATE_M, name)
                        for i, (name, (body, along)) in enumerate(_PLANAR3_PLATES.items()))

PLANAR3 = Profile(
    name="planar3",
    arm="planar3",
    joints=PLANAR3_JOINTS,
    active=PLANAR3_JOINTS,
    markers=PLANAR3_MARKERS,
    control=_control(PLANAR3_MARKERS, ("link1_mid", "link2_near", "link2_far", "link3_near", "link3_far"),
                     "profile 'planar3'"),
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

# Plate poses made by ``common.scene.place_plate`` at PANDA_HOME, for a 0.09 m plate (the planar
# rigs) and a 0.06 m plate (the out-of-plane rig): marker name -> (body, front-face centre, plate
# quaternion), body frame. The anchors lie on the arm's centre plane: link1_column (the shoulder
# column), link1_shoulder (the joint-2 housing), link2_upper_arm (mid upper arm), link4_elbow (the
# elbow housing), link5_forearm35 and link5_forearm62 (the forearm at 35 % and 62 %), link6_wrist
# (the wrist housing), link7_hand. Out of plane, a keypoint's sideways shift under joint 1 shows
# only on the housing under its own plate, so a marker-removed training image must leave most of it
# visible (0.10 m plates: 3.9 px mean error, 0.06 m: see the model card).
PANDA_PLANAR_PLATE_M = 0.09                               # plate side on the planar Panda rigs (m)
PANDA_3D_PLATE_M = 0.06                                   # plate side on the out-of-plane rig (m)
_PlatePose = tuple[str, tuple[float, float, float], tuple[float, float, float, float]]
_PANDA_PLATES: Mapping[float, Mapping[str, _PlatePose]] = types.MappingProxyType({
    PANDA_PLANAR_PLATE_M: types.MappingProxyType({
        "link1_column": ("panda_link1", (0.0, -0.074925, -0.133), (0.707107, 0.707107, 0.0, 0.0)),
        "link1_shoulder": ("panda_link1", (0.0, -0.134382, 0.0), (0.707107, 0.707107, 0.0, 0.0)),
        "link2_upper_arm": ("panda_link2", (0.0, -0.1738, -0.059997), (0.0, 0.988771, -0.149438, 0.0)),
        "link4_elbow": ("panda_link4", (0.0, 0.0, 0.116042), (0.453596, 0.0, 0.0, 0.891207)),
        "link5_forearm35": ("panda_link5", (0.053625, -0.059835, -0.2496),
                            (0.320741, 0.320741, -0.630179, 0.630179)),
        "link5_forearm62": ("panda_link5", (0.03135, -0.050314, -0.14592),
                            (0.320741, 0.320741, -0.630179, 0.630179)),
        "link6_wrist": ("panda_link6", (-0.000003, 0.000048, 0.060761), (0.90687, -0.000348, -0.000193, -0.42141)),
        "link7_hand": ("panda_link7", (0.084502, 0.000005, 0.07443), (0.242748, -0.664146, 0.242711, -0.664134)),
    }),
    PANDA_3D_PLATE_M: types.MappingProxyType({
        "link1_column": ("panda_link1", (0.0, -0.06853, -0.133), (0.707107, 0.707107, 0.0, 0.0)),
        "link1_shoulder": ("panda_link1", (0.0, -0.13433, 0.0), (0.707107, 0.707107, 0.0, 0.0)),
        "link2_upper_arm": ("panda_link2", (0.0, -0.1738, -0.060174), (0.0, 0.988771, -0.149438, 0.0)),
        "link4_elbow": ("panda_link4", (0.0, 0.0, 0.115916), (0.453596, 0.0, 0.0, 0.891207)),
        "link5_forearm35": ("panda_link5", (0.053625, -0.058595, -0.2496),
                            (0.320741, 0.320741, -0.630179, 0.630179)),
        "link5_forearm62": ("panda_link5", (0.03135, -0.031251, -0.14592),
                            (0.320741, 0.320741, -0.630179, 0.630179)),
        "link6_wrist": ("panda_link6", (-3e-06, 4.8e-05, 0.060759), (0.90687, -0.000348, -0.000193, -0.42141)),
        "link7_hand": ("panda_link7", (0.083723, 5e-06, 0.07443), (0.242748, -0.664146, 0.242711, -0.664134)),
    }),
})


def _unit(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _panda(name: str, active: tuple[str, ...], markers: tuple[str, ...], control: tuple[str, ...],
           plate_m: float) -> Profile:
    """A Panda profile: ``markers`` and ``control`` by marker name (keypoint ids in ``markers`` order)."""
    plates = _PANDA_PLATES[plate_m]
    specs = tuple(MarkerSpec(i, plates[m][0], plates[m][1], _unit(plates[m][2]), plate_m, m)
                  for i, m in enumerate(markers))
    return Profile(name=name, arm="panda", joints=PANDA_JOINTS, active=active, markers=specs,
                   control=_control(specs, control, f"profile {name!r}"), home=PANDA_HOME,
                   goal_low=tuple(PANDA_GOAL_BOX[j][0] for j in active),
                   goal_high=tuple(PANDA_GOAL_BOX[j][1] for j in active),
                   qdot_max=0.5, camera=PANDA_CAMERA)


PANDA_2J3KP = _panda("panda-2j3kp", ("panda_joint2", "panda_joint4"),
                     markers=("link2_upper_arm", "link4_elbow", "link5_forearm62", "link7_hand"),
                     control=("link4_elbow", "link5_forearm62", "link7_hand"), plate_m=PANDA_PLANAR_PLATE_M)
PANDA_3J5KP = _panda("panda-3j5kp", ("panda_joint2", "panda_joint4", "panda_joint6"),
                     markers=("link2_upper_arm", "link4_elbow", "link5_forearm62", "link6_wrist", "link7_hand"),
                     control=("link2_upper_arm", "link4_elbow", "link5_forearm62", "link6_wrist", "link7_hand"),
                     plate_m=PANDA_PLANAR_PLATE_M)
PANDA_4J6KP = _panda("panda-4j6kp", ("panda_joint1", "panda_joint2", "panda_joint4", "panda_joint6"),
                     markers=("link1_column", "link1_shoulder", "link2_upper_arm", "link4_elbow", "link5_forearm35",
                              "link5_forearm62", "link6_wrist", "link7_hand"),
                     control=("link2_upper_arm", "link4_elbow", "link5_forearm35", "link5_forearm62", "link6_wrist",
                              "link7_hand"),
                     plate_m=PANDA_3D_PLATE_M)

_ALL: tuple[Profile, ...] = (PLANAR3, PANDA_2J3KP, PANDA_3J5KP, PANDA_4J6KP)

PROFILES: Mapping[str, Profile] = types.MappingProxyType({p.name: p for p in _ALL})


def get_profile(name: str) -> Profile:
    """The profile called ``name``; :class:`ProfileError` lists the valid names otherwise."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        raise ProfileError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}") from None
