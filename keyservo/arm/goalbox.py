"""The home pose and the goal box: poses inside the joint ranges that keep the keypoints seen and the arm free.

A pose is **free** when MuJoCo finds no contact in it (``mj_forward``, then ``data.ncon``: the arm against
itself or the floor; MuJoCo leaves out a body's contacts with its parent and the bodies welded to it).

Home (:func:`choose_home`): ``HOME_SAMPLES`` poses are drawn for the in-plane joints, each within ``HOME_SPAN``
of a quarter turn either side of the middle of its range (of the reference pose when the range is wider than
a half turn; within the range when it is narrower), the other joints at the reference pose. Home is the free
one, with the end effector between ``REACH`` (a half and 0.85) of the chain's length from the first in-plane
joint (bent, neither folded nor stretched), whose chain is best conditioned in the image plane: the largest
ratio of smallest to largest singular value of the Jacobian of the chain's body origins and centres of mass,
projected on the plane the camera sees.

Goal box (:func:`fit_box`): centred on home, each active joint's half-width starts at
``min(HALF_MAX, HALF_SHARE x its range)`` and stays ``EDGE`` (a tenth of a narrower range) inside the range;
each joint alone is then walked outward from home in ``STEP`` steps until a pose fails the check (free and,
once keypoints exist, every keypoint visible), and the box as a whole shrinks about home until at least
``PASS_MIN`` of ``n`` poses drawn in it pass.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

HOME_SAMPLES = 400
REACH = (0.5, 0.85)
HOME_SPAN = 0.7
HALF_MAX = 0.5
HALF_SHARE = 0.2
EDGE = 0.02
STEP = 0.05
PASS_MIN = 0.9
SHRINK = 0.85


def free(scene, q: np.ndarray) -> bool:
    scene.set_q(q)
    return not scene.in_collision()


def draw(rng: np.random.Generator, home: np.ndarray, idx: list[int], lo: np.ndarray, hi: np.ndarray,
         n: int) -> np.ndarray:
    """``n`` poses (P, reported joints): ``home`` with the joints ``idx`` drawn uniformly in [lo, hi]."""
    q = np.repeat(home[None, :], n, axis=0)
    q[:, idx] = rng.uniform(lo, hi, size=(n, len(idx)))
    return q


def choose_home(scene, q_ref: np.ndarray, ranges: np.ndarray, plane_idx: list[int], plane_dofs: np.ndarray,
                bodies: list[int], view: np.ndarray, floor_z: float, anchors: np.ndarray, tip: int,
                rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """The home pose (the rule above) and its conditioning ratio (-1 when no pose qualifies).

    ``anchors``: the in-plane joints' anchor points at any pose (their spacing does not change); ``tip``: the
    end effector's body."""
    import mujoco

    m, d = scene.model, scene.data
    length = float(np.linalg.norm(np.diff(anchors, axis=0), axis=1).sum())
    wide = (ranges[:, 1] - ranges[:, 0]) > math.pi
    mid = np.where(wide, q_ref, ranges.mean(axis=1))
    half = np.minimum((ranges[:, 1] - ranges[:, 0]) / 2, math.pi / 2) * HOME_SPAN
    lo, hi = (mid - half)[plane_idx], (mid + half)[plane_idx]
    proj = np.eye(3) - np.outer(view, view)
    jacp = np.zeros((3, m.nv))
    best, best_score = q_ref.copy(), -1.0
    for q in np.concatenate([q_ref[None, :], draw(rng, q_ref, plane_idx, lo, hi, HOME_SAMPLES)]):
        if not free(scene, q):
            continue
        if min(float(d.xpos[b][2]) for b in bodies) < floor_z:
            continue
        j0 = int(m.jnt_dofadr.tolist().index(int(plane_dofs[0])))
        last = int(m.jnt_dofadr.tolist().index(int(plane_dofs[-1])))
        chain_len = length + float(np.linalg.norm(d.xipos[tip] - d.xanchor[last]))
        reach = d.xipos[tip] - d.xanchor[j0]
        reach = float(np.linalg.norm(reach - view * float(reach @ view))) / max(chain_len, 1e-9)
        if not REACH[0] <= reach <= REACH[1]:
            continue
        rows = []
        for b in bodies:
            for point in (d.xpos[b], d.xipos[b]):
                mujoco.mj_jac(m, d, jacp, None, point, b)
                rows.append(proj @ jacp[:, plane_dofs])
        s = np.linalg.svd(np.concatenate(rows), compute_uv=False)
        score = float(s[-1] / s[0]) if s[0] > 0 else 0.0
        if score > best_score:
            best, best_score = q.copy(), score
    scene.set_q(best)
    return best, best_score


def start_box(home: np.ndarray, ranges: np.ndarray, idx: list[int]) -> tuple[np.ndarray, np.ndarray]:
    width = ranges[idx, 1] - ranges[idx, 0]
    half = np.minimum(HALF_MAX, HALF_SHARE * width)
    edge = np.minimum(EDGE, 0.1 * width)
    lo = np.maximum(home[idx] - half, ranges[idx, 0] + edge)
    hi = np.minimum(home[idx] + half, ranges[idx, 1] - edge)
    return lo, hi


def fit_box(ok: Callable[[np.ndarray], bool], home: np.ndarray, idx: list[int], lo: np.ndarray, hi: np.ndarray,
            rng: np.random.Generator, n: int = 64) -> tuple[np.ndarray, np.ndarray, float]:
    """The box (the rule above) and the share of ``n`` poses drawn in it that pass ``ok``."""
    lo, hi = lo.copy(), hi.copy()
    for k, j in enumerate(idx):
        for side, bound in ((-1, lo), (1, hi)):
            reach = abs(bound[k] - home[j])
            t = STEP
            while t <= reach + 1e-9:
                q = home.copy()
                q[j] = home[j] + side * min(t, reach)
                if not ok(q):
                    bound[k] = home[j] + side * max(t - STEP, STEP / 2)
                    break
                t += STEP
    h = home[idx]
    rate = 0.0
    for _ in range(12):
        poses = draw(rng, home, idx, lo, hi, n)
        rate = float(np.mean([ok(q) for q in poses]))
        if rate >= PASS_MIN:
            break
        lo, hi = h - (h - lo) * SHRINK, h + (hi - h) * SHRINK
    return lo, hi, rate
