"""Keypoint candidates on the arm's surface, what the camera sees of them over the goal box, and the choice of K.

Candidates: rays from the camera through a grid of pixels at the home pose hit the arm's visual geometry; a
hit is a candidate when its body moves with an active joint and its surface faces the camera (the cosine
between its normal and the direction to the camera at least ``FACE_HOME``); one candidate (the most squarely
facing) is kept per ``CELL_PX`` square of the image.

Visibility of a point in a pose: it is at least ``MARGIN_PX`` inside the image (the margin that
:func:`sim.scene.sample_goal` asks of goals), its surface faces the camera with a cosine of at least
``FACE_MIN`` (the plates' own limit there), and the ray from the camera reaches it before any of the arm's
geometry. A candidate is usable when it is visible in at least ``VIS_MIN`` of the sampled goal-box poses.

Choice of K (:func:`select`): first one keypoint per link, from the end effector back along the chain: on
each link the usable candidate farthest from the axis of the last active joint that moves it (the link's far
end); then, one at a time, the usable candidate that most raises the median
(over the sampled poses) of the smallest singular value of the stacked image Jacobian of the active joints,
at most ``MAX_PER_BODY`` on one body, none within ``sep_px`` of a chosen one in any sampled pose. It stops at
the first K of at least ``max(3, n + 1)`` (one more keypoint than joints) whose median condition number is at
most ``KAPPA_MAX`` (the shipped Panda profiles are so conditioned), or at ``n + 3``. No two chosen keypoints
come closer than ``sep_px`` in any sampled pose (one and a half plate sides: ArUco needs each plate's white ring
clear; :mod:`keyservo.arm.add` then replaces one that comes within two detector cells over the final box).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from sim.model import ARM_VISUAL_GROUP

FACE_HOME = 0.8
FACE_MIN = 0.6
MARGIN_PX = 40.0
VIS_MIN = 0.9
CELL_PX = 12
KAPPA_MAX = 20.0
MAX_PER_BODY = 2
LIFT = 0.003          # m: the point tested stands this far off the surface (a plate's front face is there)


@dataclass(frozen=True)
class Candidate:
    body: int
    local: np.ndarray          # surface point, body frame
    normal: np.ndarray         # outward unit normal, body frame
    tangent: np.ndarray        # the plate's x axis (image right at home, in the tangent plane), body frame


@dataclass
class Views:
    """What the camera sees of candidates over sampled poses."""

    visible: np.ndarray        # (P, C) bool
    uv: np.ndarray             # (P, C, 2) OpenCV px
    jac: np.ndarray            # (P, C, 2, n) d uv / d q_active, px/rad (or px/m)

    def fraction(self) -> np.ndarray:
        return self.visible.mean(axis=0)


def _group() -> np.ndarray:
    g = np.zeros(6, np.uint8)
    g[ARM_VISUAL_GROUP] = 1
    return g


def _cam(scene) -> tuple[np.ndarray, np.ndarray]:
    return scene.data.cam_xpos[scene.camera_id].copy(), scene.data.cam_xmat[scene.camera_id].reshape(3, 3).copy()


def surface_candidates(scene, bodies: set[int], step_px: int = 3) -> list[Candidate]:
    """The candidates of the current pose (see the module docstring)."""
    m, d = scene.model, scene.data
    origin, rot = _cam(scene)
    w, h, f = scene.settings.width, scene.settings.height, scene.focal_px
    us, vs = np.meshgrid(np.arange(0, w, step_px, dtype=float), np.arange(0, h, step_px, dtype=float))
    x = (us.ravel() - (w - 1) / 2) / f
    y = -(vs.ravel() - (h - 1) / 2) / f
    vec = np.stack([x, y, -np.ones_like(x)], axis=1) @ rot.T
    vec /= np.linalg.norm(vec, axis=1, keepdims=True)
    n = len(vec)
    geom, dist, normal = np.full(n, -1, np.int32), np.full(n, -1.0), np.zeros(3 * n)
    mujoco.mj_multiRay(m, d, origin, vec.ravel(), _group(), 1, -1, geom, dist, normal, n, 1e3)
    normal = normal.reshape(-1, 3)
    best: dict[tuple[int, int], tuple[float, Candidate]] = {}
    for i in np.flatnonzero(geom >= 0):
        body = int(m.geom_bodyid[geom[i]])
        if body not in bodies:
            continue
        nrm = normal[i] / max(np.linalg.norm(normal[i]), 1e-12)
        face = float(-(nrm @ vec[i]))
        if face < FACE_HOME:
            continue
        cell = (int(us.ravel()[i] // CELL_PX), int(vs.ravel()[i] // CELL_PX))
        if cell in best and best[cell][0] >= face:
            continue
        p = origin + vec[i] * dist[i]
        br = d.xmat[body].reshape(3, 3)
        ex = rot[:, 0] - nrm * float(rot[:, 0] @ nrm)
        ex /= max(np.linalg.norm(ex), 1e-12)
        best[cell] = (face, Candidate(body, br.T @ (p - d.xpos[body]), br.T @ nrm, br.T @ ex))
    return [c for _, c in best.values()]


def world(scene, cands: list[Candidate], lift: float = LIFT) -> tuple[np.ndarray, np.ndarray]:
    """(C, 3) points (``lift`` off the surface) and (C, 3) normals in the current pose."""
    d = scene.data
    pts = np.array([d.xpos[c.body] + d.xmat[c.body].reshape(3, 3) @ (c.local + lift * c.normal) for c in cands])
    nrm = np.array([d.xmat[c.body].reshape(3, 3) @ c.normal for c in cands])
    return pts.reshape(-1, 3), nrm.reshape(-1, 3)


def corners(scene, cands: list[Candidate], size: float, lift: float = LIFT) -> np.ndarray:
    """(C, 4, 3) the corners of a plate of side ``size`` at each candidate, in the current pose."""
    d = scene.data
    out = []
    for c in cands:
        r = d.xmat[c.body].reshape(3, 3)
        centre = d.xpos[c.body] + r @ (c.local + lift * c.normal)
        ex, ey = r @ c.tangent, r @ np.cross(c.normal, c.tangent)
        out.append([centre + size / 2 * (sx * ex + sy * ey) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return np.array(out).reshape(-1, 4, 3)


def look(scene, cands: list[Candidate], dof: np.ndarray, size: float = 0.0,
         margin: float = MARGIN_PX) -> tuple[np.ndarray, ...]:
    """Visible (C,), uv (C, 2) and Jacobian (C, 2, n) of the candidates in the scene's current pose; with ``size``,
    a candidate is occluded when the arm hides its plate's centre or a corner (as
    :meth:`sim.scene.Scene.marker_occluded` tests)."""
    m, d = scene.model, scene.data
    origin, rot = _cam(scene)
    pts, nrm = world(scene, cands)
    uv = scene.project(pts)
    w, h = scene.settings.width, scene.settings.height
    inside = (uv[:, 0] >= margin) & (uv[:, 0] <= w - 1 - margin) & (uv[:, 1] >= margin) & (uv[:, 1] <= h - 1 - margin)
    to_cam = origin - pts
    dist = np.linalg.norm(to_cam, axis=1)
    facing = np.einsum("ij,ij->i", nrm, to_cam) / dist >= FACE_MIN
    n = len(pts)
    tests = pts[:, None, :] if size <= 0 else np.concatenate([pts[:, None, :], corners(scene, cands, size)], axis=1)
    ray = tests.reshape(-1, 3) - origin
    far = np.linalg.norm(ray, axis=1)
    ray /= far[:, None]
    geom, hit = np.full(len(ray), -1, np.int32), np.full(len(ray), -1.0)
    mujoco.mj_multiRay(m, d, origin, ray.ravel(), _group(), 1, -1, geom, hit, None, len(ray), float(far.max() + 1))
    clear = ~((hit >= 0) & (hit < far - 1e-3)).reshape(n, -1).any(axis=1)
    f = scene.focal_px
    cam_rows = np.diag([1.0, -1.0, -1.0]) @ rot.T
    c = (pts - origin) @ rot * np.array([1.0, -1.0, -1.0])
    jac = np.zeros((n, 2, len(dof)))
    jacp = np.zeros((3, m.nv))
    for k, cand in enumerate(cands):
        mujoco.mj_jac(m, d, jacp, None, pts[k], cand.body)
        x, y, z = c[k]
        dproj = np.array([[f / z, 0.0, -f * x / z ** 2], [0.0, f / z, -f * y / z ** 2]])
        jac[k] = dproj @ cam_rows @ jacp[:, dof]
    return inside & facing & clear, uv, jac


def observe(scene, cands: list[Candidate], poses: np.ndarray, dof: np.ndarray, size: float = 0.0) -> Views:
    """:func:`look` at each of ``poses`` (P, reported joints); the scene's pose is restored."""
    saved = scene.q
    vis, uvs, jacs = [], [], []
    try:
        for q in poses:
            scene.set_q(q)
            v, uv, j = look(scene, cands, dof, size)
            vis.append(v)
            uvs.append(uv)
            jacs.append(j)
    finally:
        scene.set_q(saved)
    return Views(np.array(vis), np.array(uvs), np.array(jacs))


def min_sep(uv: np.ndarray, a: int, others: list[int]) -> np.ndarray:
    """(len(others),) the smallest image distance over the poses between candidate ``a`` and each of ``others``."""
    if not others:
        return np.zeros(0)
    return np.linalg.norm(uv[:, others] - uv[:, a:a + 1], axis=2).min(axis=0)


def kappa(jac: np.ndarray, chosen: list[int]) -> tuple[float, float]:
    """Median over poses of (smallest singular value, condition number) of the stacked Jacobian of ``chosen``."""
    j = jac[:, chosen].reshape(jac.shape[0], 2 * len(chosen), jac.shape[-1])
    s = np.linalg.svd(j, compute_uv=False)
    smin = s[:, -1]
    return float(np.median(smin)), float(np.median(s[:, 0] / np.maximum(smin, 1e-12)))


def select(views: Views, cands: list[Candidate], lever: np.ndarray, depth: list[int], sep_px: float,
           n_joints: int, k: int = 0, excluded: frozenset[int] = frozenset()) -> tuple[list[int], float]:
    """The chosen candidates (indices) and their median condition number; ``k`` > 0 fixes K.

    ``lever`` (C,): each candidate's distance from the axis of the last active joint that moves it; ``depth``
    (C,): its body's place along the chain (the end effector's bodies deepest)."""
    frac = views.fraction()
    usable = [i for i in range(len(cands)) if frac[i] >= VIS_MIN and i not in excluded]
    if not usable:
        return [], math.inf
    k_min = k or max(3, n_joints + 1)

    def apart(i: int, chosen: list[int]) -> bool:
        return bool((min_sep(views.uv, i, chosen) >= sep_px).all())

    chosen: list[int] = []
    for level in sorted({depth[i] for i in usable}, reverse=True):        # one per link, from the tip back
        pool = [i for i in usable if depth[i] == level and apart(i, chosen)]
        if pool and (not k or len(chosen) < k):
            chosen.append(max(pool, key=lambda i: (lever[i], frac[i])))
    k_max = k or max(n_joints + 3, len(chosen))
    _, cond = kappa(views.jac, chosen)
    while len(chosen) < k_max and not (len(chosen) >= k_min and (k or cond <= KAPPA_MAX)):
        per_body: dict[int, int] = {}
        for i in chosen:
            per_body[cands[i].body] = per_body.get(cands[i].body, 0) + 1
        pool = [i for i in usable if i not in chosen and per_body.get(cands[i].body, 0) < MAX_PER_BODY
                and apart(i, chosen)]
        if not pool:
            break
        j = views.jac
        stacked = np.stack([j[:, chosen + [i]].reshape(j.shape[0], -1, j.shape[-1]) for i in pool])
        score = np.median(np.linalg.svd(stacked, compute_uv=False)[:, :, -1], axis=1)
        chosen.append(pool[int(np.argmax(score))])
        _, cond = kappa(views.jac, chosen)
    return chosen, cond
