"""Random hole masks for training the marker inpainter, in the style of LaMa's mask generator.

LaMa (Suvorov et al., WACV 2022) trains on a mix of *irregular* masks (random walks of thick
line segments) and *rectangles*. Each family here follows its recipe, with the lengths scaled
to the small crops the marker inpainter trains on, and a third family is added for the
run-time masks: ArUco quads scaled about their centre, i.e. convex quadrilaterals of side
``s`` rotated by a random angle and mildly foreshortened.

Irregular strokes (LaMa's ``make_random_irregular_mask``): ``n ~ U{1..max_times}`` walks; each
starts at a uniform pixel and takes ``1 + U{0..max_vertices-1}`` steps of length
``l ~ U[min_len, max_len]`` in direction ``θ ~ U[0, 2π)`` drawn with a brush of width
``w ~ U[min_width, max_width]``.

Boxes (LaMa's ``make_random_rectangle_mask``): ``n ~ U{1..max_boxes}`` axis-aligned boxes with
sides ``~ U[box_min, box_max]`` kept ``box_margin`` px inside the crop.

Marker quads: ``n ~ U{1..max_quads}``; the corners of a square of side ``s ~ U[quad_min,
quad_max]`` are scaled by ``(a, 1/a)`` with ``a ~ U[1/√aspect_max, √aspect_max]`` (a plate seen
at an angle), sheared by ``U[-shear, shear]``, rotated by ``φ ~ U[0, 2π)`` and moved to a centre
drawn from the ``foreground`` pixels (the arm) inside the central ``quad_centre_frac`` of the
crop, or uniformly there when no foreground is given.

Each family is drawn with its own probability; a mask with no hole, or one covering more than
``max_coverage`` of the crop, is drawn again. Every draw uses the caller's
:class:`numpy.random.Generator`, so a mask is a pure function of the generator state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


class MaskError(ValueError):
    """Bad mask-generator settings or arguments."""


@dataclass(frozen=True)
class MaskSettings:
    p_quads: float = 0.85          # probability of drawing the marker-quad family
    p_strokes: float = 0.35        # ... LaMa's irregular strokes
    p_boxes: float = 0.2           # ... LaMa's rectangles
    max_quads: int = 3
    quad_min: float = 20.0         # px, side of the (already scaled) quad
    quad_max: float = 56.0
    aspect_max: float = 1.6        # largest side ratio of a foreshortened quad
    shear: float = 0.15
    quad_centre_frac: float = 0.5  # quad centres lie in the central share of the crop (both axes)
    max_times: int = 3             # stroke walks
    max_vertices: int = 4
    min_len: float = 8.0
    max_len: float = 40.0
    min_width: int = 4
    max_width: int = 20
    max_boxes: int = 2
    box_min: int = 10
    box_max: int = 40
    box_margin: int = 4
    max_coverage: float = 0.5
    tries: int = 20

    def __post_init__(self) -> None:
        for name in ("p_quads", "p_strokes", "p_boxes", "quad_centre_frac", "max_coverage"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise MaskError(f"{name} must be in [0, 1], got {value}")
        if self.p_quads + self.p_strokes + self.p_boxes <= 0:
            raise MaskError("at least one of p_quads, p_strokes, p_boxes must be > 0")
        if not 0 < self.quad_min <= self.quad_max:
            raise MaskError(f"need 0 < quad_min <= quad_max, got {self.quad_min}, {self.quad_max}")
        if self.aspect_max < 1.0 or self.shear < 0:
            raise MaskError("aspect_max must be >= 1 and shear >= 0")
        if not 0 < self.min_len <= self.max_len or not 1 <= self.min_width <= self.max_width:
            raise MaskError("need 0 < min_len <= max_len and 1 <= min_width <= max_width")
        if not 1 <= self.box_min <= self.box_max or self.box_margin < 0:
            raise MaskError("need 1 <= box_min <= box_max and box_margin >= 0")
        if min(self.max_quads, self.max_times, self.max_vertices, self.max_boxes, self.tries) < 1:
            raise MaskError("max_quads, max_times, max_vertices, max_boxes and tries must be >= 1")


def _check_shape(shape: tuple[int, int]) -> tuple[int, int]:
    if len(shape) != 2 or min(shape) < 8:
        raise MaskError(f"shape must be (height, width) with both >= 8, got {shape}")
    return int(shape[0]), int(shape[1])


def quad_corners(rng: np.random.Generator, centre: tuple[float, float], settings: MaskSettings) -> np.ndarray:
    """(4, 2) float corners (x, y) of one random marker-like quad around ``centre``."""
    s = rng.uniform(settings.quad_min, settings.quad_max)
    a = math.sqrt(rng.uniform(1.0 / settings.aspect_max, settings.aspect_max))
    k = rng.uniform(-settings.shear, settings.shear)
    phi = rng.uniform(0.0, 2.0 * math.pi)
    square = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * s
    square = square * np.array([a, 1.0 / a])
    square = square @ np.array([[1.0, 0.0], [k, 1.0]])
    c, s_ = math.cos(phi), math.sin(phi)
    return square @ np.array([[c, s_], [-s_, c]]) + np.asarray(centre, float)


def draw_quads(mask: np.ndarray, rng: np.random.Generator, settings: MaskSettings,
               foreground: np.ndarray | None = None) -> None:
    """Fill 1..max_quads marker-like quads into ``mask`` (in place, value 1)."""
    h, w = mask.shape
    f = settings.quad_centre_frac
    y0, y1 = int(h * (1 - f) / 2), max(int(h * (1 + f) / 2), int(h * (1 - f) / 2) + 1)
    x0, x1 = int(w * (1 - f) / 2), max(int(w * (1 + f) / 2), int(w * (1 - f) / 2) + 1)
    candidates = None
    if foreground is not None:
        ys, xs = np.nonzero(foreground[y0:y1, x0:x1])
        if len(ys):
            candidates = np.column_stack([xs + x0, ys + y0])
    for _ in range(int(rng.integers(1, settings.max_quads + 1))):
        if candidates is not None:
            centre = candidates[int(rng.integers(len(candidates)))] + rng.uniform(-0.5, 0.5, 2)
        else:
            centre = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        pts = quad_corners(rng, (float(centre[0]), float(centre[1])), settings)
        cv2.fillConvexPoly(mask, np.round(pts).astype(np.int32), 1)


def draw_strokes(mask: np.ndarray, rng: np.random.Generator, settings: MaskSettings) -> None:
    """LaMa-style irregular strokes: random walks of thick line segments (in place, value 1)."""
    h, w = mask.shape
    for _ in range(int(rng.integers(1, settings.max_times + 1))):
        x, y = int(rng.integers(w)), int(rng.integers(h))
        for _ in range(1 + int(rng.integers(settings.max_vertices))):
            theta = rng.uniform(0.0, 2.0 * math.pi)
            length = rng.uniform(settings.min_len, settings.max_len)
            width = int(rng.integers(settings.min_width, settings.max_width + 1))
            nx = int(np.clip(x + length * math.cos(theta), 0, w - 1))
            ny = int(np.clip(y + length * math.sin(theta), 0, h - 1))
            cv2.line(mask, (x, y), (nx, ny), 1, width)
            x, y = nx, ny


def draw_boxes(mask: np.ndarray, rng: np.random.Generator, settings: MaskSettings) -> None:
    """LaMa-style rectangles kept ``box_margin`` px inside the crop (in place, value 1)."""
    h, w = mask.shape
    m = settings.box_margin
    for _ in range(int(rng.integers(1, settings.max_boxes + 1))):
        bw = int(rng.integers(settings.box_min, min(settings.box_max, max(w - 2 * m, settings.box_min)) + 1))
        bh = int(rng.integers(settings.box_min, min(settings.box_max, max(h - 2 * m, settings.box_min)) + 1))
        x = int(rng.integers(m, max(w - m - bw, m) + 1))
        y = int(rng.integers(m, max(h - m - bh, m) + 1))
        mask[y:y + bh, x:x + bw] = 1


def random_mask(rng: np.random.Generator, shape: tuple[int, int], settings: MaskSettings | None = None, *,
                foreground: np.ndarray | None = None) -> np.ndarray:
    """(H, W) uint8 hole mask in {0, 1}: a random mix of marker quads, strokes and boxes.

    ``foreground`` (H, W) bool, optional: pixels where quad centres may go (the arm).
    The result has at least one hole pixel and covers at most ``max_coverage`` of the crop
    (after ``tries`` draws it falls back to a single quad).
    """
    settings = settings or MaskSettings()
    h, w = _check_shape(shape)
    if foreground is not None and foreground.shape != (h, w):
        raise MaskError(f"foreground must have shape {(h, w)}, got {foreground.shape}")
    mask = np.zeros((h, w), np.uint8)
    for _ in range(settings.tries):
        mask[:] = 0
        draws = rng.random(3) < (settings.p_quads, settings.p_strokes, settings.p_boxes)
        if draws[0]:
            draw_quads(mask, rng, settings, foreground)
        if draws[1]:
            draw_strokes(mask, rng, settings)
        if draws[2]:
            draw_boxes(mask, rng, settings)
        coverage = float(mask.mean())
        if 0.0 < coverage <= settings.max_coverage:
            return mask
    mask[:] = 0
    side = 0.5 * min(h, w)
    one = MaskSettings(max_quads=1, quad_min=min(settings.quad_min, side), quad_max=min(settings.quad_max, side))
    while not mask.any():
        draw_quads(mask, rng, one, foreground)
    return mask
