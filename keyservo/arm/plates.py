"""The ArUco plates of the labelling protocol, one at each keypoint, placed at the home pose.

A plate lies tangent to its link: its normal is the surface normal at the keypoint, which faces the camera
there (keypoint candidates face it by at least :data:`keyservo.arm.keypoints.FACE_HOME`). Its edges follow the
image axes as the camera sees them (plate x along image right), so the marker is upright in the home image.
A ``GRID x GRID`` bundle of rays along the normal over the plate's footprint finds the link's surface under it;
the plate's front face stands ``GAP`` plus the plate's thickness in front of the highest point of that surface,
so that the plate clears its link. The keypoint is the centre of that front face. ``coverage`` is the share of
the footprint's rays that meet the plate's own body.

Plate side: ``PLATE_PX`` (32 px: 4 px a marker cell, 8 cells with the white ring, as the Panda profiles' plates
appear) at the median depth of the arm's visual geometry at home.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.profiles import MarkerSpec
from sim.model import ARM_VISUAL_GROUP
from sim.scene import PLATE_THICKNESS

from .keypoints import Candidate

PLATE_PX = 32.0
GAP = 0.002
GRID = 7


@dataclass(frozen=True)
class Plate:
    body: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    coverage: float


def plate_size(depths: np.ndarray, focal_px: float) -> float:
    """The plate side (m) that spans ``PLATE_PX`` at the median depth, rounded to a millimetre."""
    return max(round(float(np.median(depths)) * PLATE_PX / focal_px, 3), 0.005)


def place(scene, cand: Candidate, size: float) -> Plate:
    """The plate of side ``size`` at ``cand`` in the scene's current pose (the rules above)."""
    m, d = scene.model, scene.data
    rb, xb = d.xmat[cand.body].reshape(3, 3), d.xpos[cand.body]
    p = xb + rb @ cand.local
    n = rb @ cand.normal
    right = d.cam_xmat[scene.camera_id].reshape(3, 3)[:, 0]
    ex = right - n * float(right @ n)
    if np.linalg.norm(ex) < 1e-6:
        ex = np.cross(n, [0.0, 0.0, 1.0])
    ex /= np.linalg.norm(ex)
    ey = np.cross(n, ex)
    group = np.zeros(6, np.uint8)
    group[ARM_VISUAL_GROUP] = 1
    geom = np.zeros(1, np.int32)
    weld = m.body_weldid[cand.body]
    heights, hits = [0.0], 0
    offsets = np.linspace(-size / 2, size / 2, GRID)
    for du in offsets:
        for dv in offsets:
            origin = p + n * size + du * ex + dv * ey
            t = mujoco.mj_ray(m, d, origin, -n, group, 1, -1, geom)
            if t >= 0 and m.body_weldid[m.geom_bodyid[geom[0]]] == weld:
                hits += 1
                heights.append(size - t)
    front = p + n * (max(heights) + GAP + PLATE_THICKNESS)
    rot = np.column_stack([ex, ey, n])
    qw, inv, qb = np.zeros(4), np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(qw, rot.ravel())
    mujoco.mju_negQuat(inv, d.xquat[cand.body])
    mujoco.mju_mulQuat(qb, inv, qw)
    qb /= np.linalg.norm(qb)
    pos = rb.T @ (front - xb)
    return Plate(m.body(cand.body).name, tuple(round(float(v), 6) for v in pos),
                 tuple(float(v) for v in qb), hits / GRID ** 2)


def marker(i: int, plate: Plate, size: float, name: str) -> MarkerSpec:
    return MarkerSpec(i, plate.body, plate.pos, plate.quat, size, name)
