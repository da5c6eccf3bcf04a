"""keyservo.data.masks: the LaMa-style hole generator for marker-inpainter training."""

from __future__ import annotations

import numpy as np
import pytest

from keyservo.data.masks import MaskError, MaskSettings, draw_boxes, draw_quads, draw_strokes, quad_corners, random_mask


def test_shape_dtype_values_and_coverage() -> None:
    rng = np.random.default_rng(0)
    settings = MaskSettings()
    for shape in ((128, 128), (96, 160)):
        for _ in range(50):
            m = random_mask(rng, shape, settings)
            assert m.shape == shape and m.dtype == np.uint8
            assert set(np.unique(m)) <= {0, 1}
            assert 0 < m.mean() <= settings.max_coverage


def test_same_seed_same_mask_and_different_seed_different_mask() -> None:
    a = [random_mask(np.random.default_rng(7), (128, 128)) for _ in range(2)]
    b = random_mask(np.random.default_rng(8), (128, 128))
    np.testing.assert_array_equal(a[0], a[1])
    assert not np.array_equal(a[0], b)


def test_quad_centres_sit_on_the_foreground() -> None:
    fg = np.zeros((128, 128), bool)
    fg[60:68, 40:48] = True                       # a small patch of "arm" inside the central half
    settings = MaskSettings(p_quads=1.0, p_strokes=0.0, p_boxes=0.0, max_quads=1, quad_min=10, quad_max=12)
    rng = np.random.default_rng(1)
    for _ in range(30):
        m = random_mask(rng, (128, 128), settings, foreground=fg)
        ys, xs = np.nonzero(m)
        assert 56 <= ys.mean() <= 72 and 36 <= xs.mean() <= 52


def test_quad_area_follows_the_side_range() -> None:
    settings = MaskSettings(quad_min=30, quad_max=30, aspect_max=1.0, shear=0.0)
    rng = np.random.default_rng(2)
    for _ in range(20):
        pts = quad_corners(rng, (64.0, 64.0), settings)
        area = 0.5 * abs(np.dot(pts[:, 0], np.roll(pts[:, 1], 1)) - np.dot(pts[:, 1], np.roll(pts[:, 0], 1)))
        assert area == pytest.approx(900.0, rel=1e-9)
        np.testing.assert_allclose(pts.mean(axis=0), [64.0, 64.0], atol=1e-9)
    m = np.zeros((128, 128), np.uint8)
    draw_quads(m, np.random.default_rng(3), MaskSettings(max_quads=1, quad_min=30, quad_max=30, aspect_max=1.0,
                                                        shear=0.0))
    assert 800 <= m.sum() <= 1000


def test_each_family_draws_holes_and_boxes_respect_the_margin() -> None:
    settings = MaskSettings(box_margin=10)
    for draw in (draw_strokes, draw_boxes):
        m = np.zeros((100, 100), np.uint8)
        draw(m, np.random.default_rng(4), settings)
        assert m.any()
    for seed in range(20):
        m = np.zeros((100, 100), np.uint8)
        draw_boxes(m, np.random.default_rng(seed), settings)
        assert not m[:10].any() and not m[-10:].any() and not m[:, :10].any() and not m[:, -10:].any()


def test_impossible_coverage_falls_back_to_one_quad() -> None:
    m = random_mask(np.random.default_rng(5), (64, 64), MaskSettings(max_coverage=0.001, tries=3))
    assert m.any()


@pytest.mark.parametrize("kwargs", [{"p_quads": 1.5}, {"p_quads": 0.0, "p_strokes": 0.0, "p_boxes": 0.0},
                                    {"quad_min": 40, "quad_max": 20}, {"min_width": 0}, {"max_quads": 0},
                                    {"aspect_max": 0.5}])
def test_bad_settings_raise(kwargs: dict) -> None:
    with pytest.raises(MaskError):
        MaskSettings(**kwargs)


def test_bad_shapes_raise() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(MaskError):
        random_mask(rng, (4, 64))
    with pytest.raises(MaskError):
        random_mask(rng, (64, 64), foreground=np.zeros((32, 32), bool))
