"""keyservo.data.occlusion: procedural occluders for the mask-free inpainter's training pairs."""

from __future__ import annotations

import numpy as np
import pytest

from keyservo.data.occlusion import (
    OVERLAY_KINDS,
    OverlaySettings,
    clutter_texture,
    cut_fragment,
    draw_object,
    draw_shapes,
    occlude,
    paste,
)


def _arm(size: int) -> tuple[np.ndarray, np.ndarray]:
    """A black image with a light-grey diagonal bar (the 'arm') and anchors along it."""
    img = np.zeros((size, size, 3), np.uint8)
    t = np.linspace(0.2, 0.8, 20)
    anchors = np.stack([t, 1 - t], 1) * size
    for x, y in anchors.astype(int):
        img[max(0, y - size // 20) : y + size // 20, max(0, x - size // 20) : x + size // 20] = 215
    return img, anchors


def test_determinism_for_a_seed() -> None:
    img, anchors = _arm(256)
    a = occlude(img, np.random.default_rng(5), anchors)
    b = occlude(img, np.random.default_rng(5), anchors)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2]
    for fn in (draw_object, draw_shapes, cut_fragment):
        pa, pb = fn(np.random.default_rng(1), 50), fn(np.random.default_rng(1), 50)
        np.testing.assert_array_equal(pa[0], pb[0])
        np.testing.assert_array_equal(pa[1], pb[1])
    rngs = np.random.default_rng(1), np.random.default_rng(1)
    np.testing.assert_array_equal(clutter_texture(rngs[0], 64), clutter_texture(rngs[1], 64))
    c = occlude(img, np.random.default_rng(6), anchors)
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("size", [256, 480])
def test_occlude_changes_pixels_only_inside_mask(size: int) -> None:
    img, anchors = _arm(size)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(12):
        out, mask, kind = occlude(img, rng, anchors)
        seen.add(kind)
        assert out.shape == img.shape and out.dtype == np.uint8
        assert mask.shape == (size, size) and mask.dtype == bool and mask.any()
        np.testing.assert_array_equal(out[~mask], img[~mask])
        assert (out[mask] != img[mask]).any(axis=1).all()
    assert seen <= set(OVERLAY_KINDS) and len(seen) >= 2
    img[:] = 0  # the input is not modified in place
    out, _, _ = occlude(img, rng, anchors)
    assert not img.any() and out.any()


def test_coverage_grows_with_size_settings() -> None:
    img, anchors = _arm(256)

    def coverage(lo: float, hi: float) -> float:
        rng = np.random.default_rng(2)
        s = OverlaySettings(min_size=lo, max_size=hi, max_count=2, kinds=("shapes", "fragment"))
        return float(np.mean([occlude(img, rng, anchors, s)[1].mean() for _ in range(50)]))

    small, large = coverage(0.05, 0.1), coverage(0.3, 0.5)
    assert 0 < small < 0.02 and large > 4 * small


def test_occluders_land_near_anchors() -> None:
    img = np.zeros((256, 256, 3), np.uint8)
    anchors = np.array([[40.0, 200.0]])
    rng = np.random.default_rng(3)
    s = OverlaySettings(min_size=0.1, max_size=0.1, max_count=1)
    for _ in range(10):
        ys, xs = np.nonzero(occlude(img, rng, anchors, s)[1])
        assert np.hypot(xs.mean() - 40, ys.mean() - 200) < 0.1 * 256


@pytest.mark.parametrize("draw", [draw_object, draw_shapes, cut_fragment])
def test_each_kind_gives_a_nonempty_alpha(draw) -> None:
    rng = np.random.default_rng(4)
    for size in (6.0, 20.0, 90.0, 190.0):
        for _ in range(5):
            patch, alpha = draw(rng, size)
            assert patch.dtype == alpha.dtype == np.uint8
            assert patch.ndim == 3 and patch.shape[2] == 3 and patch.shape[:2] == alpha.shape
            assert (alpha == 255).any() and (size < 20 or (alpha == 0).any())
            assert 0.5 * size <= max(alpha.shape) <= 1.3 * size + 8


def test_objects_are_about_size_px_tall() -> None:
    rng = np.random.default_rng(8)
    for _ in range(20):
        _, alpha = draw_object(rng, 100)
        rows = np.nonzero(alpha.any(axis=1))[0]
        assert 80 <= rows[-1] - rows[0] + 1 <= 104


def test_cut_fragment_uses_the_source() -> None:
    source = np.full((50, 60, 3), (10, 200, 30), np.uint8)
    patch, alpha = cut_fragment(np.random.default_rng(0), 120, source)
    assert patch.shape[:2] == alpha.shape and (patch == (10, 200, 30)).all()


def test_paste_clips_at_borders() -> None:
    img = np.zeros((40, 50, 3), np.uint8)
    patch, alpha = np.full((20, 30, 3), 255, np.uint8), np.full((20, 30), 255, np.uint8)
    for centre in ((0, 0), (50, 40), (-14, 20), (25, -9), (1e4, 1e4), (-1e4, 5)):
        out = paste(img, patch, alpha, centre)
        assert out.shape == img.shape and not img.any()
    out = paste(img, patch, alpha, (0.0, 0.0))
    assert out[:10, :15].all() and not out[10:].any() and not out[:, 15:].any()
    assert not paste(img, patch, alpha, (-100.0, 20.0)).any()
    half = paste(img, patch, (alpha // 2).astype(np.uint8), (25.0, 20.0))
    assert set(np.unique(half)) == {0, 127}


def test_settings_are_validated() -> None:
    OverlaySettings(min_size=0.2, max_size=0.2, max_count=1, kinds=("object",))
    for bad in (
        dict(min_size=0.5, max_size=0.2),
        dict(min_size=0.0),
        dict(max_count=0),
        dict(max_count=1.5),
        dict(kinds=("object", "ycb")),
        dict(kinds=()),
        dict(kinds="shapes"),
    ):
        with pytest.raises(ValueError):
            OverlaySettings(**bad)


def test_bad_image_and_no_anchors() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError):
        occlude(np.zeros((32, 32), np.uint8), rng, np.zeros((1, 2)))
    img = np.zeros((64, 96, 3), np.uint8)
    out, mask, _ = occlude(img, rng, np.full((3, 2), np.nan))  # no finite anchor: uniform centres
    assert out.shape == img.shape and mask.shape == (64, 96)
