"""How ``keyservo datagen`` labels a frame: plate quads, keypoints from ArUco corners, masks, boxes, statistics.

A keypoint is the diagonal intersection of its detected ArUco quad; its mask is that quad scaled
``×mask_scale`` about the keypoint; its box is the paper's fixed square (planar rigs) or the tight
box around the quad (3D motion). The statistics summarise a dataset's labels for meta.json.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np

from common.dataset import LABELS_DIR, DatasetError, frame_id, parse_label
from keyservo.data.errors import DatagenError

ARUCO_QUAD_SHARE = 6 / 8          # detected quad (black border) / whole plate (white ring included)
MASK_SHIFT_BITS = 4               # fractional bits of the corners cv2.fillConvexPoly rasterises (1/16 px)
STAT_DECIMALS = 4                 # px decimals of the label-error statistics in meta.json


def plate_quads(scene: Any, share: float = 1.0) -> np.ndarray:
    """(K, 4, 2) px: each plate's corners (the whole plate scaled by ``share`` about its centre)."""
    quads = []
    for m in scene.profile.markers:
        sid = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, f"kp{m.id}")
        rot = scene.data.site_xmat[sid].reshape(3, 3)
        h = share * m.size / 2
        local = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        quads.append(scene.project(scene.data.site_xpos[sid] + local @ rot.T))
    return np.asarray(quads)


def scale_quad(quad: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    """``centre + scale·(corner − centre)`` for each corner of a (4, 2) quad."""
    return centre + scale * (np.asarray(quad, float) - centre)


def marker_masks(shape: tuple[int, int], quads: dict[int, np.ndarray]) -> np.ndarray:
    """(H, W) uint8 label image: 0 = no marker, i + 1 inside the (already scaled) quad of marker i."""
    mask = np.zeros(shape, np.uint8)
    for i in sorted(quads):
        pts = np.round(np.asarray(quads[i], float) * (1 << MASK_SHIFT_BITS)).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillConvexPoly(mask, pts, i + 1, lineType=cv2.LINE_8, shift=MASK_SHIFT_BITS)
    return mask


def square_boxes(xy: np.ndarray, size: float) -> np.ndarray:
    """(K, 4): ``[x − size/2, y − size/2, x + size/2, y + size/2]`` (the paper's planar boxes)."""
    xy = np.asarray(xy, float)
    return np.hstack([xy - size / 2, xy + size / 2])


def tight_box(quad: np.ndarray) -> np.ndarray:
    """(4,): the axis-aligned box ``[x_min, y_min, x_max, y_max]`` around a quad (the paper's 3D boxes)."""
    q = np.asarray(quad, float)
    return np.concatenate([q.min(axis=0), q.max(axis=0)])


@dataclass
class ArucoLabels:
    """Labels of one frame from its detected quads: keypoints, visibility, boxes, and the scaled mask quads."""

    xy: np.ndarray                    # (K, 2) px, zero where not detected
    visible: np.ndarray               # (K,) bool: detected
    boxes: np.ndarray                 # (K, 4), zero where not detected
    mask_quads: dict[int, np.ndarray] = field(default_factory=dict)   # marker id -> quad scaled ×mask_scale


def aruco_labels(corners: dict[int, np.ndarray], k: int, *, tight: bool, bb_size: float,
                 mask_scale: float) -> ArucoLabels:
    """Label each detected quad (``corners``: marker id → (4, 2) corners) at its diagonal intersection."""
    from services.detect.aruco import diagonal_intersection

    out = ArucoLabels(np.zeros((k, 2)), np.zeros(k, bool), np.zeros((k, 4)))
    for mid, quad in corners.items():
        c = diagonal_intersection(quad)
        out.xy[mid], out.visible[mid] = c, True
        out.boxes[mid] = tight_box(quad) if tight else square_boxes(c[None], bb_size)[0]
        out.mask_quads[mid] = scale_quad(quad, c, mask_scale)
    return out


# --------------------------------------------------------------------------------------------- statistics


def undetected_counts(visible: np.ndarray) -> dict[str, int]:
    """Per keypoint id, the number of frames where it is not visible. ``visible`` is (F, K) bool."""
    v = np.asarray(visible, bool)
    if v.ndim != 2:
        raise DatagenError(f"visible must be (frames, keypoints), got shape {v.shape}")
    return {str(k): int((~v[:, k]).sum()) for k in range(v.shape[1])}


def label_error_stats(xy: np.ndarray, visible: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """‖label − truth‖ (px) over visible keypoints: n, mean, median, p95, max, and the mean per keypoint.

    ``xy`` and ``truth`` are (F, K, 2), ``visible`` (F, K).
    """
    xy, truth, v = np.asarray(xy, float), np.asarray(truth, float), np.asarray(visible, bool)
    err = np.linalg.norm(xy - truth, axis=-1)
    e = err[v]
    if e.size == 0:
        return {"n": 0, "mean": None, "median": None, "p95": None, "max": None, "per_keypoint_mean": {}}

    def r(x: float) -> float:
        return round(float(x), STAT_DECIMALS)

    per = {str(k): (r(err[v[:, k], k].mean()) if v[:, k].any() else None) for k in range(v.shape[1])}
    return {"n": int(e.size), "mean": r(e.mean()), "median": r(np.median(e)), "p95": r(np.percentile(e, 95)),
            "max": r(e.max()), "per_keypoint_mean": per}


def read_labels(out: Path, n_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(xy (F, K, 2), visible (F, K), truth (F, K, 2) | None) of the label files of frames 0..n−1 present."""
    xs, vs, ts = [], [], []
    for i in range(n_frames):
        path = out / LABELS_DIR / f"{frame_id(i)}.json"
        if not path.is_file():
            continue
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{path}: malformed JSON ({exc})") from None
        xy, vis, _, truth = parse_label(path, data)
        xs.append(xy)
        vs.append(vis)
        ts.append(truth)
    if not xs:
        return np.zeros((0, 0, 2)), np.zeros((0, 0), bool), None
    truth_arr = None if any(t is None for t in ts) else np.asarray(ts)
    return np.asarray(xs), np.asarray(vs), truth_arr
