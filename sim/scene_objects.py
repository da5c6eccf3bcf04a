"""Visual-only scene objects: occluders between the camera and the arm, and the clutter backdrop.

Every object is placed in the camera's own frame, so one definition fits every profile. A point
at image position (u, v) (shares of the image width and height) and depth ``Z = d · Z₀``, with
``Z₀`` the depth of the world origin (the arm's base) along the optical axis and
``f = (H/2) / tan(fovy/2)``, is at::

    p = o + R · (X, −Y, −Z),      X = (u − ½) · W · Z / f,      Y = (v − ½) · H · Z / f

(``o`` the camera position, ``R`` its MuJoCo axes: right, up, back). An object ``s`` image heights
tall at depth Z is ``s · H · Z / f`` metres tall. Occluders have contype = conaffinity = 0 and no
mass: the camera sees them, the physics and the truth do not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

HIDDEN_POS = (0.0, 0.0, -50.0)   # where a pooled occluder waits, far below the floor


@dataclass(frozen=True)
class OccluderSpec:
    """One occluder of a static or moving set, in image terms."""

    shape: str                     # "box" | "cylinder" | "sphere"
    u: float                       # centre, share of the image width
    v: float                       # centre, share of the image height
    w: float                       # width, share of the image height
    h: float                       # height, share of the image height
    depth: float                   # Z / Z₀: 0 at the camera, 1 at the arm's base
    rgb: tuple[float, float, float]
    yaw_deg: float = 0.0           # box: turn about the image's vertical axis, so two faces show
    sweep: float = 0.0             # moving: horizontal amplitude, share of the image width
    period_s: float = 0.0          # moving: one full back-and-forth


# The sets of ``--occluder``, drawn for the 480 x 480 side view of the Panda profiles (the arm spans
# u 0.11..0.83, v 0.30..0.86 at home). small: a can and a box over the links, each about the size of
# a link's width; large: a box over the elbow and a can over the wrist, each covering about two
# keypoints' neighbourhood; moving: a box sliding across the arm and back every 8 s.
OCCLUDER_SETS: dict[str, tuple[OccluderSpec, ...]] = {
    "none": (),
    "small": (OccluderSpec("cylinder", 0.45, 0.47, 0.075, 0.15, 0.55, (0.75, 0.18, 0.12)),
              OccluderSpec("box", 0.68, 0.56, 0.07, 0.08, 0.55, (0.20, 0.30, 0.75), yaw_deg=30.0)),
    "large": (OccluderSpec("box", 0.46, 0.46, 0.19, 0.26, 0.55, (0.22, 0.55, 0.28), yaw_deg=25.0),
              OccluderSpec("cylinder", 0.71, 0.55, 0.12, 0.22, 0.5, (0.85, 0.72, 0.18))),
    "moving": (OccluderSpec("box", 0.50, 0.47, 0.13, 0.18, 0.55, (0.70, 0.25, 0.60), yaw_deg=20.0,
                            sweep=0.28, period_s=8.0),),
}


@dataclass(frozen=True)
class CameraFrame:
    """The fixed camera's pose and intrinsics, as the placement formula needs them."""

    pos: np.ndarray        # o
    rot: np.ndarray        # R: columns right, up, back
    focal_px: float
    width: int
    height: int

    @property
    def base_depth(self) -> float:
        """Z₀: the depth of the world origin along the optical axis (−back)."""
        return float(-self.pos @ -self.rot[:, 2])

    def point(self, u: float, v: float, depth: float) -> np.ndarray:
        z = depth * self.base_depth
        x = (u - 0.5) * self.width * z / self.focal_px
        y = (v - 0.5) * self.height * z / self.focal_px
        return self.pos + self.rot @ np.array([x, -y, -z])

    def metres(self, share: float, depth: float) -> float:
        """The world size of ``share`` image heights at ``depth``."""
        return share * self.height * depth * self.base_depth / self.focal_px

    def quat(self, shape: str, yaw_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
        """Orientation: boxes face the camera (turned by ``yaw`` about its up axis, ``roll`` about its
        optical axis); cylinders and capsules stand along the image's vertical axis."""
        right, up, back = self.rot.T
        if shape in ("cylinder", "capsule"):
            axes = np.column_stack([right, -back, up])
        else:
            axes = self.rot
        a, b = math.radians(yaw_deg), math.radians(roll_deg)
        yaw = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        roll = np.array([[math.cos(b), -math.sin(b), 0], [math.sin(b), math.cos(b), 0], [0, 0, 1]])
        mat = axes @ yaw @ roll if shape not in ("cylinder", "capsule") else axes @ roll
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, mat.ravel())
        return q


POOL_SHAPES = ("box", "cylinder", "box", "sphere", "capsule")   # pool geom i has shape POOL_SHAPES[i % 5]
GEOM_TYPES = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
              "sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE}


def geom_size(shape: str, w: float, h: float, depth_m: float) -> list[float]:
    """MuJoCo ``size`` of a shape ``w`` x ``h`` metres on screen (boxes ``depth_m`` deep)."""
    if shape == "box":
        return [w / 2, h / 2, depth_m / 2]
    if shape == "sphere":
        return [w / 2, 0.0, 0.0]
    if shape == "capsule":
        return [w / 2, max(h - w, 1e-3) / 2, 0.0]
    return [w / 2, h / 2, 0.0]


def occluder_pose(cam: CameraFrame, spec: OccluderSpec, t: float = 0.0) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """(pos, quat, size) of ``spec`` at time ``t`` s: u(t) = u + sweep · sin(2π t / period)."""
    u = spec.u + (spec.sweep * math.sin(2 * math.pi * t / spec.period_s) if spec.period_s > 0 else 0.0)
    w, h = cam.metres(spec.w, spec.depth), cam.metres(spec.h, spec.depth)
    return cam.point(u, spec.v, spec.depth), cam.quat(spec.shape, spec.yaw_deg), geom_size(spec.shape, w, h, w)


def random_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    """Grey levels (the arm's own colours, the hard case) 40 % of the time, else a random saturated colour."""
    if rng.random() < 0.4:
        g = float(rng.uniform(0.15, 0.95))
        return (g, g, g)
    c = rng.uniform(0.05, 0.95, 3)
    c[rng.integers(3)] = rng.uniform(0.6, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))
