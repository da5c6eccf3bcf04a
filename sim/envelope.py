"""The arm's envelope: where the arm can be, so that a random room never stands between it and the camera.

:class:`ArmEnvelope` holds the world corners of the bounding box of every visible arm geom (the plates
included) over configurations spanning the profile's goal box widened by :data:`ENVELOPE_WIDEN` of its
width a side (clipped to the joint ranges): ``ENVELOPE_SAMPLES`` uniform draws, the box's corners and
home. :meth:`ArmEnvelope.depth_grid` rasterises those boxes for one camera into the largest arm depth
per image cell (:data:`GRID` cells a side over image shares ``[−GRID_MARGIN, 1 + GRID_MARGIN]``; a box
covers the cells of its projected corners' bounding rectangle, clipped to the grid, so it is
conservative). A sphere (c, r) at depth ``Z_c`` is clear (:meth:`DepthGrid.clear`) when ``Z_c − r ≥
NEAR_M`` and ``Z_c − r`` exceeds the arm depth by ``MARGIN_M`` in every cell its footprint, a square of
half-side ``f r / (Z_c − r)`` px about its projected centre, touches: no arm point is then behind it.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.profiles import Profile
from sim.model import ARM_VISUAL_GROUP, MARKER_GROUP, SceneView, joint_addresses
from sim.scene_objects import CameraFrame

MARGIN_M = 0.05               # clearance between the arm's envelope and any room element
ENVELOPE_WIDEN = 0.25         # the envelope's joint box: the goal box widened by this share of its width a side
ENVELOPE_SAMPLES = 96         # random configurations in the envelope (plus home and the box's corners)
GRID = 40                     # depth-grid cells a side
GRID_MARGIN = 0.25            # the grid spans image shares [−margin, 1 + margin]
NEAR_M = 0.25                 # a distractor keeps this far from the camera


@dataclass
class DepthGrid:
    """The largest arm depth (m, along the optical axis) per image cell; −inf where the arm never is."""

    depth: np.ndarray            # (GRID, GRID): rows v, columns u
    cam: CameraFrame

    def _cells(self, share: np.ndarray) -> np.ndarray:
        return np.clip(np.floor((share + GRID_MARGIN) / (1 + 2 * GRID_MARGIN) * GRID), 0, GRID - 1).astype(int)

    def clear(self, centre: np.ndarray, radius: float) -> bool:
        """True when a sphere (centre, radius) is nearer than NEAR_M to nothing and behind no arm point:
        every cell its image footprint touches has its arm depth below ``Z_c − r − MARGIN_M``."""
        x, y, z = camera_coords(self.cam, np.asarray(centre, float)[None])[0]
        front = z - radius
        if front < NEAR_M:
            return False
        f = self.cam.focal_px
        du, dv = f * radius / front / self.cam.width, f * radius / front / self.cam.height
        u, v = f * x / z / self.cam.width + 0.5, f * y / z / self.cam.height + 0.5
        (j0, j1), (i0, i1) = self._cells(np.array([u - du, u + du])), self._cells(np.array([v - dv, v + dv]))
        return bool(self.depth[i0:i1 + 1, j0:j1 + 1].max() < front - MARGIN_M)


def camera_coords(cam: CameraFrame, points: np.ndarray) -> np.ndarray:
    """World points (N, 3) → OpenCV camera coordinates (right, down, forward) of ``cam``."""
    c = (points - cam.pos) @ cam.rot
    return c * np.array([1.0, -1.0, -1.0])


@dataclass
class ArmEnvelope:
    """World corners (B, 8, 3) of the bounding box of every visible arm geom (plates included) over
    configurations spanning the goal box widened by ENVELOPE_WIDEN a side, the box's corners and home."""

    corners: np.ndarray

    @property
    def points(self) -> np.ndarray:
        return self.corners.reshape(-1, 3)

    @classmethod
    def of(cls, scene: SceneView) -> ArmEnvelope:
        return cls.of_model(scene.model, scene.profile)

    @classmethod
    def of_model(cls, m: mujoco.MjModel, p: Profile) -> ArmEnvelope:
        """The envelope of rig ``p`` in the compiled model ``m``."""
        d = mujoco.MjData(m)
        qadr, _ = joint_addresses(m, p.joints)
        geoms = [g for g in range(m.ngeom) if m.geom_group[g] in (ARM_VISUAL_GROUP, MARKER_GROUP)]
        idx = list(p.active_index)
        lo, hi = np.asarray(p.goal_low, float), np.asarray(p.goal_high, float)
        lo, hi = lo - ENVELOPE_WIDEN * (hi - lo), hi + ENVELOPE_WIDEN * (hi - lo)
        for k, name in enumerate(p.active):
            jid = m.joint(name).id
            if m.jnt_limited[jid]:
                lo[k], hi[k] = max(lo[k], m.jnt_range[jid][0]), min(hi[k], m.jnt_range[jid][1])
        rng = np.random.default_rng(0)
        corners_box = np.array(np.meshgrid(*[(a, b) for a, b in zip(lo, hi)], indexing="ij")).reshape(len(lo), -1).T
        samples = np.vstack([rng.uniform(lo, hi, (ENVELOPE_SAMPLES, len(lo))), corners_box])
        home = np.asarray(p.home, float)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        aabb = m.geom_aabb[geoms]
        local = aabb[:, None, :3] + aabb[:, None, 3:] * signs[None]          # (G, 8, 3)
        out = []
        for s in [None, *samples]:
            q = home.copy()
            if s is not None:
                q[idx] = s
            d.qpos[qadr] = q
            mujoco.mj_kinematics(m, d)
            rot = d.geom_xmat[geoms].reshape(-1, 3, 3)
            out.append(d.geom_xpos[geoms][:, None, :] + np.einsum("gij,gcj->gci", rot, local))
        return cls(np.concatenate(out))

    def depth_grid(self, cam: CameraFrame) -> DepthGrid:
        c = camera_coords(cam, self.points).reshape(-1, 8, 3)
        z = np.maximum(c[..., 2], 0.05)
        u = cam.focal_px * c[..., 0] / z / cam.width + 0.5
        v = cam.focal_px * c[..., 1] / z / cam.height + 0.5
        grid = DepthGrid(np.full((GRID, GRID), -np.inf), cam)
        j0, j1 = grid._cells(u.min(axis=1)), grid._cells(u.max(axis=1))
        i0, i1 = grid._cells(v.min(axis=1)), grid._cells(v.max(axis=1))
        zmax = c[..., 2].max(axis=1)
        cells = np.arange(GRID)
        cols = (cells[:, None] >= j0[None]) & (cells[:, None] <= j1[None])          # (GRID, B)
        for i in range(GRID):
            rows = (i0 <= i) & (i1 >= i)
            if rows.any():
                grid.depth[i] = np.where(cols[:, rows], zmax[rows][None], -np.inf).max(axis=1)
        return grid
