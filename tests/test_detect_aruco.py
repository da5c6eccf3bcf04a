"""ArUco baseline: marker id → keypoint index, centre at the diagonals' intersection."""

import cv2
import numpy as np
import pytest

from services.detect.aruco import ArucoBackend, diagonal_intersection
from services.detect.backends import make_backend


def _marker_scene(placements, size=480):
    """Warp DICT_4X4_50 markers (with a white border) into a black image by known homographies."""
    img = np.zeros((size, size, 3), np.uint8)
    centres = {}
    dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    for mid, quad in placements.items():
        m = cv2.aruco.generateImageMarker(dic, mid, 60)
        tile = cv2.copyMakeBorder(m, 15, 15, 15, 15, cv2.BORDER_CONSTANT, value=255)
        src = np.float32([[0, 0], [90, 0], [90, 90], [0, 90]])
        h = cv2.getPerspectiveTransform(src, np.float32(quad))
        warped = cv2.warpPerspective(cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR), h, (size, size),
                                     flags=cv2.INTER_LINEAR, borderValue=0)
        mask = cv2.warpPerspective(np.full((90, 90), 255, np.uint8), h, (size, size)) > 0
        img[mask] = warped[mask]
        # pixel-centre convention: the tile's centre is at (44.5, 44.5) in its own pixel grid
        c = h @ np.array([44.5, 44.5, 1.0])
        centres[mid] = c[:2] / c[2]
    return img, centres


def test_diagonal_intersection_of_a_projected_square_is_its_projected_centre():
    h = np.array([[1.2, 0.1, 30], [0.05, 0.9, 40], [1e-3, 5e-4, 1]])
    sq = np.array([[0, 0, 1], [100, 0, 1], [100, 100, 1], [0, 100, 1]], float) @ h.T
    quad = sq[:, :2] / sq[:, 2:]
    c = h @ np.array([50, 50, 1.0])
    np.testing.assert_allclose(diagonal_intersection(quad), c[:2] / c[2], atol=1e-9)
    assert np.linalg.norm(quad.mean(0) - c[:2] / c[2]) > 0.5  # the corner mean is biased


def test_detects_ids_as_keypoint_indices_with_subpixel_centres():
    placements = {0: [[60, 60], [150, 70], [145, 160], [55, 150]],
                  2: [[300, 280], [400, 300], [390, 400], [290, 385]]}
    img, centres = _marker_scene(placements)
    det = ArucoBackend(4).detect(img)
    assert det.visible.tolist() == [True, False, True, False]
    for mid, c in centres.items():
        assert np.linalg.norm(det.xy[mid] - c) < 0.5
    assert np.isnan(det.xy[1]).all() and det.confidence[1] == 0


def test_empty_image_reports_nothing_visible():
    det = ArucoBackend(3).detect(np.zeros((100, 100, 3), np.uint8))
    assert not det.visible.any()


def test_ids_beyond_the_profile_are_ignored():
    img, _ = _marker_scene({7: [[60, 60], [150, 60], [150, 150], [60, 150]]})
    assert not ArucoBackend(5).detect(img).visible.any()


def test_unknown_backend_names_the_choices():
    with pytest.raises(ValueError, match="aruco"):
        make_backend("yolo", 3)
