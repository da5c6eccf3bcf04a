"""Where ``arm add`` puts the camera: the viewing direction from the joint axes, the pose from a framing rule.

Viewing direction. Hinge joints are grouped by axis direction at the reference pose (parallel within
5 degrees), each group counted by its distinct axis lines (two parallel axes closer than 2 % of the arm's
length are one line). The camera looks along the axis of the group with the most distinct lines, so that
those joints move the arm in the image plane (the side view of the Panda profiles, which look along the common
axis of joints 2, 4 and 6). Image up is world +z seen from the camera (world +x when the axis is vertical).
Of the two sides of the arm the camera takes the one the scene's key light shines from (it looks the way
the light shines), so that it sees the lit side.

Framing rule. The camera keeps a 42-degree vertical field of view and a 480 x 480 image; it is aimed at
the middle of the image region that the arm's visual geometry covers over the goal box's poses, from the
distance at which that region's larger side spans ``FILL`` (80 %) of the image, leaving a tenth of the
frame on each side. The shipped Panda profiles frame their arms by the same rule.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

FOVY = 42.0
IMAGE = 480
FILL = 0.8
PARALLEL_COS = math.cos(math.radians(5.0))


def distinct_lines(axes: np.ndarray, anchors: np.ndarray, group: list[int], length: float) -> int:
    """How many distinct lines the parallel axes of ``group`` lie on (closer than 2 % of ``length``: one)."""
    d = axes[group[0]]
    kept: list[np.ndarray] = []
    for i in group:
        off = anchors[i] - d * float(anchors[i] @ d)
        if all(np.linalg.norm(off - k) > 0.02 * length for k in kept):
            kept.append(off)
    return len(kept)


def axis_groups(axes: np.ndarray, anchors: np.ndarray, length: float) -> list[list[int]]:
    """Indices of the hinge axes grouped by direction, the group with the most distinct lines first."""
    groups: list[list[int]] = []
    for i, a in enumerate(axes):
        for g in groups:
            if abs(float(axes[g[0]] @ a)) >= PARALLEL_COS:
                g.append(i)
                break
        else:
            groups.append([i])
    return sorted(groups, key=lambda g: (-distinct_lines(axes, anchors, g, length), g[0]))


def view_axes(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(right, up) of a camera looking along ``direction`` (unit), up as near world +z as it can be."""
    d = direction / np.linalg.norm(direction)
    hint = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    up = hint - d * float(hint @ d)
    up /= np.linalg.norm(up)
    right = np.cross(d, up)
    return right, up


def project(points: np.ndarray, pos: np.ndarray, right: np.ndarray, up: np.ndarray, fovy: float = FOVY,
            size: int = IMAGE) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV pixels (N, 2) and depths (N,) of world points for a camera at ``pos`` with these axes."""
    fwd = np.cross(up, right)                           # the viewing direction
    rel = points - pos
    z = rel @ fwd
    f = 0.5 * size / math.tan(math.radians(fovy) / 2)
    u = f * (rel @ right) / z + (size - 1) / 2
    v = -f * (rel @ up) / z + (size - 1) / 2
    return np.stack([u, v], axis=1), z


def frame(points: np.ndarray, direction: np.ndarray, fill: float = FILL, fovy: float = FOVY,
          size: int = IMAGE) -> np.ndarray:
    """The camera position (looking along ``direction``) at which ``points`` (N, 3) span ``fill`` of the
    image's side, centred: the framing rule above."""
    right, up = view_axes(direction)
    d = np.cross(up, right)
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = (lo + hi) / 2
    extent = float(np.linalg.norm(hi - lo))
    f = 0.5 * size / math.tan(math.radians(fovy) / 2)
    dist = f * extent / (fill * size) + extent
    pos = centre - d * dist
    for _ in range(30):
        uv, z = project(points, pos, right, up, fovy, size)
        if z.min() <= 0.05 * extent:                    # points behind or at the camera: back off
            pos = pos - d * extent
            continue
        span = float(max(np.ptp(uv[:, 0]), np.ptp(uv[:, 1])))
        mid = (uv.min(axis=0) + uv.max(axis=0)) / 2 - (size - 1) / 2
        zc = float(np.median(z))
        pos = pos + right * (mid[0] * zc / f) - up * (mid[1] * zc / f) - d * (zc * (span / (fill * size) - 1.0))
    return pos


def set_camera(model: mujoco.MjModel, data: mujoco.MjData, cam: int, pos: np.ndarray, direction: np.ndarray,
               fovy: float = FOVY) -> tuple[np.ndarray, np.ndarray]:
    """Put the model's camera ``cam`` at ``pos`` looking along ``direction``; returns (right, up)."""
    right, up = view_axes(direction)
    mat = np.column_stack([right, up, np.cross(right, up)])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.ravel())
    model.cam_pos[cam] = pos
    model.cam_quat[cam] = quat
    model.cam_fovy[cam] = fovy
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    return right, up


def arm_points(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray, per_geom: int = 150) -> np.ndarray:
    """World points on the surface of ``geoms`` in ``data``'s pose: mesh vertices (at most ``per_geom`` each),
    or the corners of a primitive's bounding box."""
    out = []
    for g in geoms:
        pos, rot = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mid = int(model.geom_dataid[g])
            a, n = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
            verts = model.mesh_vert[a:a + n][:: max(1, n // per_geom)]
        else:
            c, h = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
            verts = np.array([c + h * np.array([sx, sy, sz]) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        out.append(pos + verts @ rot.T)
    return np.concatenate(out) if out else np.zeros((0, 3))
