"""Procedural 2D occluders for paired (occluded, clean) training images of the mask-free inpainter.

The paper occludes robot images with YCB objects, random geometric shapes and real-scene fragments; here
they are procedural: ``object`` (shaded cans, boxes, bottles), ``shapes`` (polygons, ellipses, rotated
rectangles, thick strokes) and ``fragment`` (an irregular cut of a :func:`clutter_texture`). Colours mix
saturated hues with the arm's own light and dark greys (the hard case). All draws use the caller's
Generator, so output is a pure function of its state. Patches are BGR uint8 with a uint8 alpha.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sim.clutter import clutter_texture, random_bgr, to_u8

OVERLAY_KINDS = ("object", "shapes", "fragment")
_AA = cv2.LINE_AA


def _pts(p: np.ndarray) -> np.ndarray:
    """Float px points -> int32 points for cv2 drawing with shift=4 (sub-pixel)."""
    return np.round(np.asarray(p, np.float64) * 16).astype(np.int32).reshape(-1, 1, 2)


_pt = lambda p: tuple(int(v) for v in _pts(p).ravel())  # one point (or ellipse axes), shift=4


def _pattern(rng: np.random.Generator, h: int, w: int, a, b) -> np.ndarray:
    """(h, w, 3) float32 stripes or checks of colours a and b at a random angle and period."""
    y, x = np.mgrid[:h, :w].astype(np.float32)
    th, period = rng.uniform(0, np.pi), rng.uniform(3, max(4.0, min(h, w) / 3))
    u = np.floor((x * math.cos(th) + y * math.sin(th)) / period)
    if rng.random() < 0.4:
        u = u + np.floor((y * math.cos(th) - x * math.sin(th)) / period)
    return np.where((u % 2 > 0)[..., None], np.float32(b), np.float32(a))


def _revolve(rng, r: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shade a solid of revolution with half-width profile r (h,) px and per-row colours rows (h, 3)."""
    w = 2 * int(math.ceil(r.max())) + 3  # odd, so a pixel sits on the axis
    x = np.arange(w, dtype=np.float32) - w // 2
    t = np.clip(x[None, :] / np.maximum(r[:, None], 1e-3), -1, 1)
    hl = rng.uniform(-0.55, 0.2)  # specular highlight position
    shade = 0.3 + 0.6 * np.sqrt(1 - t**2) + rng.uniform(0.2, 0.5) * np.exp(-(((t - hl) / 0.15) ** 2))
    return rows[:, None, :] * shade[..., None], np.clip(r[:, None] - np.abs(x[None, :]) + 0.5, 0, 1)


def _can(rng, h: int) -> tuple[np.ndarray, np.ndarray]:
    w2 = h * rng.uniform(0.22, 0.4)
    b = max(1.5, 2 * w2 * rng.uniform(0.06, 0.14))
    y = np.arange(h, dtype=np.float32) + 0.5
    r = w2 * np.sqrt(1 - np.clip(np.maximum(b - y, y - (h - b)) / b, 0, 1) ** 2)  # elliptical top and bottom
    rows = np.tile(np.float32(random_bgr(rng)), (h, 1))
    y0, y1 = int(h * rng.uniform(0.15, 0.35)), int(h * rng.uniform(0.6, 0.88))
    rows[y0:y1] = random_bgr(rng)
    for _ in range(int(rng.integers(0, 4))):
        ys = int(rng.integers(y0, max(y0 + 1, y1)))
        rows[ys : ys + max(1, int(h * rng.uniform(0.02, 0.08)))] = random_bgr(rng)
    patch, alpha = _revolve(rng, r, rows)
    patch[y0:y1] += rng.normal(0, rng.uniform(0, 14), patch[y0:y1].shape)
    lid, cx = np.zeros(alpha.shape, np.uint8), alpha.shape[1] // 2
    cv2.ellipse(lid, _pt((cx, b - 0.5)), _pt((w2 - 0.5, b)), 0, 0, 360, 255, -1, _AA, 4)
    metal, lm = np.float32(rng.uniform(150, 220) + rng.uniform(-10, 10, 3)), (lid.astype(np.float32) / 255)[..., None]
    return patch * (1 - lm) + metal * lm, alpha


def _bottle(rng, h: int) -> tuple[np.ndarray, np.ndarray]:
    bw = h * rng.uniform(0.12, 0.2)
    nw, cap = bw * rng.uniform(0.3, 0.45), h * rng.uniform(0.05, 0.1)
    neck = cap + h * rng.uniform(0.08, 0.16)
    shoulder = neck + h * rng.uniform(0.1, 0.2)  # cap, neck, shoulder (cosine taper), body
    y = np.arange(h, dtype=np.float32) + 0.5
    s = 0.5 - 0.5 * np.cos(np.pi * np.clip((y - neck) / (shoulder - neck), 0, 1))
    r = np.where(y < cap, nw * rng.uniform(1.05, 1.3), nw + (bw - nw) * s)
    r = r * np.clip((h - y) / (0.03 * h + 1) + 0.85, 0, 1)
    rows = np.tile(np.float32(random_bgr(rng)), (h, 1))
    rows[: int(math.ceil(cap))] = random_bgr(rng)
    if rng.random() < 0.7:
        y0 = int(shoulder + h * rng.uniform(0.03, 0.15))
        rows[y0 : y0 + int(h * rng.uniform(0.15, 0.35))] = random_bgr(rng)
    return _revolve(rng, r.astype(np.float32), rows)


def _box(rng, h: int) -> tuple[np.ndarray, np.ndarray]:
    fh = h * rng.uniform(0.55, 0.8)
    dy, fw = h - fh, h * rng.uniform(0.4, 0.9)
    dx = dy * rng.uniform(0.3, 1.5) if rng.random() < 0.75 else 0.0
    p0 = np.array([1.0, 1.0 + dy])
    front = p0 + np.array([[0, 0], [fw, 0], [fw, fh], [0, fh]])
    top = p0 + np.array([[0, 0], [dx, -dy], [fw + dx, -dy], [fw, 0]])
    side = p0 + np.array([[fw, 0], [fw + dx, -dy], [fw + dx, fh - dy], [fw, fh]])
    shape = (h + 3, int(math.ceil(fw + dx)) + 3)
    base = np.float32(random_bgr(rng))
    patch, alpha = np.zeros((*shape, 3), np.float32), np.zeros(shape, np.uint8)
    for poly, gain in ((top, rng.uniform(1.1, 1.35)), (side, rng.uniform(0.5, 0.75)), (front, 1.0)):
        m = np.zeros(shape, np.uint8)
        cv2.fillPoly(m, [_pts(poly)], 255, _AA, 4)
        a = (m.astype(np.float32) / 255)[..., None]
        fill = base * gain
        if poly is front and rng.random() < 0.7:  # printed pattern and/or logo
            if rng.random() < 0.5:
                fill = _pattern(rng, *shape, base, np.float32(random_bgr(rng)))
            art = np.zeros((*shape, 3), np.uint8)
            c = front.mean(0) + rng.uniform(-0.2, 0.2, 2) * (fw, fh)
            cv2.circle(art, _pt(c), int(16 * fw * rng.uniform(0.1, 0.3)), (255, 255, 255), -1, _AA, 4)
            fill = np.where(art > 0, np.float32(random_bgr(rng)), fill)
        patch, alpha = patch * (1 - a) + fill * a, np.maximum(alpha, m)
    patch = patch / np.maximum(alpha.astype(np.float32) / 255, 1e-3)[..., None]
    patch += rng.normal(0, rng.uniform(1, 8), patch.shape)
    if rng.random() < 0.5:
        patch, alpha = patch[:, ::-1], alpha[:, ::-1]
    return patch, alpha.astype(np.float32) / 255


def draw_object(rng: np.random.Generator, size_px: float) -> tuple[np.ndarray, np.ndarray]:
    """A shaded, textured can, box or bottle about size_px tall: (patch BGR uint8, alpha uint8)."""
    h = max(int(round(size_px)), 8)
    patch, alpha = (_can, _box, _bottle)[int(rng.integers(3))](rng, h)
    return np.ascontiguousarray(to_u8(patch)), np.ascontiguousarray(to_u8(alpha * 255))


def draw_shapes(rng: np.random.Generator, size_px: float) -> tuple[np.ndarray, np.ndarray]:
    """1-4 polygons, ellipses, rotated rectangles or thick strokes, solid or two-colour patterned."""
    s = max(int(round(size_px)), 6)
    patch, alpha = np.zeros((s, s, 3), np.float32), np.zeros((s, s), np.float32)
    n = int(rng.integers(1, 5))
    while n > 0 or alpha.max() < 1:  # one more if only a sliver was drawn
        n -= 1
        m = np.zeros((s, s), np.uint8)
        c, r, kind = rng.uniform(0.3, 0.7, 2) * s, rng.uniform(0.12, 0.35) * s, rng.integers(4)
        if kind == 0:
            n = int(rng.integers(3, 9))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            pts = c + np.stack([np.cos(ang), np.sin(ang)], 1) * (r * rng.uniform(0.5, 1, n))[:, None]
            cv2.fillPoly(m, [_pts(pts)], 255, _AA, 4)
        elif kind == 1:
            axes = (r, r * rng.uniform(0.3, 1))
            cv2.ellipse(m, _pt(c), _pt(axes), rng.uniform(0, 180), 0, 360, 255, -1, _AA, 4)
        elif kind == 2:
            box = cv2.boxPoints(((c[0], c[1]), (2 * r, 2 * r * rng.uniform(0.2, 1)), rng.uniform(0, 180)))
            cv2.fillPoly(m, [_pts(box)], 255, _AA, 4)
        else:
            pts = c + np.cumsum(rng.normal(0, r * 0.6, (int(rng.integers(2, 6)), 2)), 0)
            cv2.polylines(m, [_pts(pts)], False, 255, max(2, int(s * rng.uniform(0.04, 0.12))), _AA, 4)
        a = (m.astype(np.float32) / 255)[..., None]
        col = np.float32(random_bgr(rng))
        fill = _pattern(rng, s, s, col, np.float32(random_bgr(rng))) if rng.random() < 0.3 else col
        patch, alpha = patch * (1 - a) + fill * a, np.maximum(alpha, a[..., 0])
    patch = patch / np.maximum(alpha, 1e-3)[..., None]
    return to_u8(patch), to_u8(alpha * 255)


def cut_fragment(
    rng: np.random.Generator, size_px: float, source: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """An irregular (random polygon or smooth blob) cut of about size_px from a cluttered scene."""
    s = max(int(round(size_px)), 6)
    if source is None:
        source = clutter_texture(rng, max(512, s))
    if min(source.shape[:2]) < s:
        k = s / min(source.shape[:2])
        source = cv2.resize(source, (math.ceil(source.shape[1] * k), math.ceil(source.shape[0] * k)))
    y0, x0 = (int(rng.integers(0, n - s + 1)) for n in source.shape[:2])
    patch = np.ascontiguousarray(source[y0 : y0 + s, x0 : x0 + s, :3])
    if rng.random() < 0.5:  # smooth blob: a few low harmonics of the radius
        ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        rad = 1 + sum(rng.uniform(0, 0.2) * np.cos(k * ang + rng.uniform(0, 2 * np.pi)) for k in range(1, 5))
    else:
        ang = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(5, 11))))
        rad = rng.uniform(0.5, 1, len(ang))
    pts = s / 2 + 0.48 * s * (rad / rad.max())[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    alpha = np.zeros((s, s), np.uint8)
    cv2.fillPoly(alpha, [_pts(pts)], 255, _AA, 4)
    return patch.copy(), alpha


def paste(image: np.ndarray, patch: np.ndarray, alpha: np.ndarray, centre_xy: tuple[float, float]) -> np.ndarray:
    """A copy of image with patch alpha-composited centred at centre_xy, clipped at the image borders."""
    out = image.copy()
    (h, w), (H, W) = alpha.shape[:2], image.shape[:2]
    x0, y0 = int(round(centre_xy[0] - w / 2)), int(round(centre_xy[1] - h / 2))
    ix0, iy0, ix1, iy1 = max(0, x0), max(0, y0), min(W, x0 + w), min(H, y0 + h)
    if ix1 <= ix0 or iy1 <= iy0:
        return out
    a = alpha[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0, None].astype(np.float32) / 255
    p = patch[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0].astype(np.float32)
    out[iy0:iy1, ix0:ix1] = to_u8(out[iy0:iy1, ix0:ix1].astype(np.float32) * (1 - a) + p * a)
    return out


@dataclass(frozen=True)
class OverlaySettings:
    min_size: float = 0.08  # occluder size as a share of the image side
    max_size: float = 0.40
    max_count: int = 3  # 1..max_count occluders per image
    kinds: tuple[str, ...] = OVERLAY_KINDS

    def __post_init__(self) -> None:
        if not 0 < self.min_size <= self.max_size <= 1.5:
            raise ValueError(f"need 0 < min_size <= max_size <= 1.5, got {self.min_size}, {self.max_size}")
        if int(self.max_count) != self.max_count or self.max_count < 1:
            raise ValueError(f"max_count must be an integer >= 1, got {self.max_count}")
        bad = [k for k in self.kinds if k not in OVERLAY_KINDS]
        if not self.kinds or bad or isinstance(self.kinds, str):
            raise ValueError(f"kinds must be a non-empty subset of {OVERLAY_KINDS}, got {self.kinds!r}")


_DEFAULT = OverlaySettings()  # frozen, so a safe shared default


def occlude(
    image: np.ndarray, rng: np.random.Generator, anchors: np.ndarray, settings: OverlaySettings = _DEFAULT
) -> tuple[np.ndarray, np.ndarray, str]:
    """Occlude a (H, W, 3) uint8 image with 1..max_count overlays of one kind, each log-uniformly sized in
    [min_size, max_size]·min(H, W) and centred on a random anchor (N, 2) px plus up to half its size.
    With no finite anchor, centres are uniform over the image. Returns (image, changed-pixel mask, kind)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    H, W = image.shape[:2]
    anchors = np.asarray(anchors, np.float64).reshape(-1, 2)
    anchors = anchors[np.isfinite(anchors).all(1)]
    kind = settings.kinds[int(rng.integers(len(settings.kinds)))]
    n = int(rng.integers(1, settings.max_count + 1))
    sizes = min(H, W) * np.exp(rng.uniform(math.log(settings.min_size), math.log(settings.max_size), n))
    source = clutter_texture(rng, max(256, int(sizes.max()) + 1)) if kind == "fragment" else None
    out = image
    for size in sizes:
        centre = anchors[rng.integers(len(anchors))] if len(anchors) else rng.uniform(0, (W, H))
        centre = centre + rng.uniform(-0.5, 0.5, 2) * size
        if kind == "fragment":
            patch, alpha = cut_fragment(rng, size, source)
        else:
            patch, alpha = (draw_object if kind == "object" else draw_shapes)(rng, size)
        out = paste(out, patch, alpha, (float(centre[0]), float(centre[1])))
    return out, np.any(out != image, axis=2), kind
