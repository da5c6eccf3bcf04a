"""Procedural clutter: the ``clutter`` scene backdrop and the scene fragments of the 2D occluders.

Shared by the scene (:mod:`sim.scene`, the backdrop texture) and the occlusion data
(:mod:`keyservo.data.occlusion`). Every draw comes from the caller's Generator.
"""

from __future__ import annotations

import cv2
import numpy as np

_AA = cv2.LINE_AA
_GLYPHS = "ABCDEFGHKMNPRSTUVWXYZ0123456789"


def random_bgr(rng: np.random.Generator) -> tuple[int, int, int]:
    """A BGR colour: about a third arm-like greys (light 200..240 or dark 25..80), the rest saturated."""
    if rng.random() < 0.35:
        v = rng.uniform(200, 240) if rng.random() < 0.6 else rng.uniform(25, 80)
        return tuple(int(np.clip(v + rng.uniform(-6, 6), 0, 255)) for _ in range(3))
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(140, 256), rng.integers(110, 256)]]])
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0])



def to_u8(a: np.ndarray) -> np.ndarray:
    return np.clip(a + 0.5, 0, 255).astype(np.uint8)



def clutter_texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """(size, size, 3) uint8 BGR 'cluttered scene': a colour gradient, many random rectangles, circles,
    polylines and text strokes, and fine plus coarse noise."""
    u = np.linspace(0.0, 1.0, size, dtype=np.float32)
    c = rng.uniform(30, 230, (4, 3)).astype(np.float32)
    uu, vv = u[None, :, None], u[:, None, None]
    img = (1 - uu) * (1 - vv) * c[0] + uu * (1 - vv) * c[1] + (1 - uu) * vv * c[2] + uu * vv * c[3]
    img = np.ascontiguousarray(img.astype(np.uint8))
    for _ in range(int(rng.integers(40, 90))):
        col, kind = random_bgr(rng), rng.integers(4)
        p = rng.integers(0, size, 2)
        s = int(rng.integers(size // 40 + 2, size // 6 + 3))
        thick = int(rng.integers(1, max(2, s // 6)))
        if kind == 0:
            q = p + rng.integers(-s, s + 1, 2)
            cv2.rectangle(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), col, -1)
        elif kind == 1:
            cv2.circle(img, (int(p[0]), int(p[1])), max(1, s // 2), col, -1, _AA)
        elif kind == 2:
            pts = p + rng.integers(-s, s + 1, (int(rng.integers(2, 6)), 2))
            cv2.polylines(img, [pts.astype(np.int32).reshape(-1, 1, 2)], bool(rng.random() < 0.3), col, thick, _AA)
        else:
            text = "".join(_GLYPHS[i] for i in rng.integers(0, len(_GLYPHS), int(rng.integers(2, 8))))
            cv2.putText(img, text, (int(p[0]), int(p[1])), int(rng.integers(0, 8)), s / 30, col, thick, _AA)
    fine = rng.normal(0, rng.uniform(3, 12), (size, size, 3))
    k = size // 16 + 2
    coarse = cv2.resize(rng.normal(0, 20, (k, k)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    return to_u8(img + fine + coarse[..., None])
