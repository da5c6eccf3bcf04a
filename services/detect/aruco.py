"""ArUco baseline: the centre of marker ``i`` is keypoint ``i``.

Corners come from OpenCV's ``ArucoDetector`` (DICT_4X4_50) refined to sub-pixel accuracy with
``cv2.cornerSubPix``. The centre is the intersection of the quad's diagonals: for corners
c0..c3 solve ``c0 + s (c2 − c0) = c1 + t (c3 − c1)``. Under a pinhole camera that point is the
exact projection of the plate centre (a projective map keeps incidence), unlike the corner mean.
"""

from __future__ import annotations

import cv2
import numpy as np

from services.detect.backends import Detection

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
# A 5x5 search window: larger ones reach the marker's inner cells and pull corners off
# (tests/test_detect_aruco.py checks the centres against the sim truth).
_SUBPIX_WIN = (2, 2)


def diagonal_intersection(corners: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals c0–c2 and c1–c3 of a (4, 2) quad."""
    c = np.asarray(corners, np.float64).reshape(4, 2)
    d1, d2 = c[2] - c[0], c[3] - c[1]
    a = np.column_stack([d1, -d2])
    det = np.linalg.det(a)
    if abs(det) < 1e-9:
        return c.mean(axis=0)
    s, _ = np.linalg.solve(a, c[1] - c[0])
    return c[0] + s * d1


class ArucoBackend:
    """Marker-centre keypoints; a keypoint whose marker is not found is reported not visible."""

    def __init__(self, n_keypoints: int, dictionary: int = cv2.aruco.DICT_4X4_50) -> None:
        if not 1 <= n_keypoints <= 50:
            raise ValueError(f"n_keypoints {n_keypoints} must be 1..50 for DICT_4X4_50")
        self.n_keypoints = n_keypoints
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # refined below with cornerSubPix
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dictionary), params)

    def detect_corners(self, image_bgr: np.ndarray) -> dict[int, np.ndarray]:
        """Marker id → refined (4, 2) corners, for ids below ``n_keypoints``."""
        gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self._detector.detectMarkers(gray)
        out: dict[int, np.ndarray] = {}
        if ids is None or len(ids) == 0:  # OpenCV 5 returns an empty array, 4.x None
            return out
        for quad, mid in zip(corners, np.asarray(ids).ravel()):
            mid = int(mid)
            if mid >= self.n_keypoints or mid in out:
                continue
            pts = np.ascontiguousarray(quad.reshape(4, 1, 2), np.float32)
            cv2.cornerSubPix(gray, pts, _SUBPIX_WIN, (-1, -1), _SUBPIX_CRITERIA)
            out[mid] = pts.reshape(4, 2).astype(np.float64)
        return out

    def detect(self, image_bgr: np.ndarray) -> Detection:
        k = self.n_keypoints
        xy = np.full((k, 2), np.nan)
        visible = np.zeros(k, bool)
        for mid, quad in self.detect_corners(image_bgr).items():
            xy[mid] = diagonal_intersection(quad)
            visible[mid] = True
        return Detection(xy=xy, visible=visible, confidence=visible.astype(np.float32))
