"""Textures for the randomised scene: procedural patterns, and the photographs that ship in scikit-image.

Every texture is an (S, S, 3) uint8 **RGB** array (MuJoCo's channel order; OpenCV images are BGR), drawn
from the caller's :class:`numpy.random.Generator` only, so a seed fixes it.

* Procedural kinds (:data:`PROCEDURAL`): ``noise`` (multi-octave value noise between two to three
  colours), ``stripes`` (a square or sine wave at a random angle and period, sometimes crossed: plaid),
  ``checkers`` (a turned checkerboard), ``gradient`` (linear or radial, two to three colours), ``shapes``
  (rectangles, discs, polygons and glyphs on a gradient). Colours come from
  :func:`sim.clutter.random_bgr`, a third of them arm-like greys (the hard case). Patterns are
  computed at half the side and coloured through a lookup table, so a room draw stays cheap.
* Photographs: :data:`TRAIN_PHOTOS` are the ``skimage.data`` images the randomised room trains on; they
  ship inside the scikit-image wheel, so nothing is downloaded at run time. :data:`HELD_OUT_PHOTOS`
  (``rocket``) are never drawn for a room: the shift evaluation shows them as a backdrop the detector has
  never seen (``background="skimage:rocket"``). ``cat`` is the same picture as ``chelsea`` and is in
  neither list. A user's own image file (``background=PATH``) is never in the pool either.
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path

import cv2
import numpy as np

PROCEDURAL = ("noise", "stripes", "checkers", "gradient", "shapes")
TRAIN_PHOTOS = ("astronaut", "brick", "camera", "cell", "chelsea", "clock", "coffee", "coins", "grass", "gravel",
                "hubble_deep_field", "immunohistochemistry", "moon", "page", "retina", "text")
HELD_OUT_PHOTOS = ("rocket",)
PHOTO_SIDE = 512          # a photograph is kept in memory with its shorter side at most this many pixels


class TextureError(ValueError):
    """An unknown photograph, a photograph the installed scikit-image lacks, or an unreadable image file."""


# --------------------------------------------------------------------------------------------- colours


def random_rgb(rng: np.random.Generator) -> np.ndarray:
    """(3,) float32 RGB in 0..255 (:func:`sim.clutter.random_bgr`, reversed)."""
    from sim.clutter import random_bgr

    return np.asarray(random_bgr(rng)[::-1], np.float32)


def colour_map(t: np.ndarray, colours: np.ndarray, size: int) -> np.ndarray:
    """(size, size, 3) uint8: ``t`` (h, w) float in [0, 1], resized to ``size`` (bilinear), through the
    piecewise-linear map over ``colours`` (n, 3) RGB (a 256-entry lookup table)."""
    x = np.linspace(0.0, 1.0, 256) * (len(colours) - 1)
    i = np.minimum(x.astype(int), len(colours) - 2)
    f = (x - i)[:, None]
    lut = np.clip(colours[i] * (1 - f) + colours[i + 1] * f + 0.5, 0, 255).astype(np.uint8)
    idx = np.clip(t * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if idx.shape[0] != size:
        idx = cv2.resize(idx, (size, size), interpolation=cv2.INTER_LINEAR)
    return cv2.LUT(cv2.merge([idx, idx, idx]), lut.reshape(1, 256, 3))


def _grain(rng: np.random.Generator, img: np.ndarray, sigma: float) -> np.ndarray:
    """Add grey grain of std ``sigma`` (drawn at a quarter of the resolution, so it costs little)."""
    if sigma <= 0:
        return img
    h = max(8, img.shape[0] // 4)
    g = (rng.standard_normal((h, h), dtype=np.float32) * sigma).astype(np.int16)
    g = cv2.resize(g, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
    return np.clip(img.astype(np.int16) + g[..., None], 0, 255).astype(np.uint8)


def _work(size: int) -> tuple[int, np.ndarray, np.ndarray]:
    """Patterns are computed at half the texture side (at least 64 px) and upsampled bilinearly."""
    n = max(64, size // 2)
    u = (np.arange(n, dtype=np.float32) + 0.5) / n
    return n, u[None, :], u[:, None]


# --------------------------------------------------------------------------------------------- procedural


def value_noise(rng: np.random.Generator, size: int, octaves: int = 5, base: int = 4) -> np.ndarray:
    """(size, size) float32 in [0, 1]: the sum of ``octaves`` bicubically upsampled random grids
    (``base·2^k`` cells, amplitude ``p^k``, persistence p ~ U(0.35, 0.7)), normalised."""
    out = np.zeros((size, size), np.float32)
    p = float(rng.uniform(0.35, 0.7))
    for k in range(octaves):
        cells = min(size, base * 2 ** k)
        g = rng.random((cells, cells), dtype=np.float32)
        out += p ** k * cv2.resize(g, (size, size), interpolation=cv2.INTER_CUBIC)
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def noise_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    colours = np.stack([random_rgb(rng) for _ in range(int(rng.integers(2, 4)))])
    n, _, _ = _work(size)
    return colour_map(value_noise(rng, n, base=int(rng.integers(2, 9))), colours, size)


def stripes_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Stripes at angle θ ~ U(0, π), period ~ U_log(1/40, 1/3) of the side; square (60 %) or sine;
    crossed by a second set (plaid) 30 % of the time."""
    n, u, v = _work(size)
    colours = np.stack([random_rgb(rng), random_rgb(rng)])
    t = np.zeros((n, n), np.float32)
    sets = 2 if rng.random() < 0.3 else 1
    for _ in range(sets):
        a = float(rng.uniform(0, math.pi))
        period = float(np.exp(rng.uniform(math.log(1 / 40), math.log(1 / 3))))
        w = np.sin((2 * math.pi / period) * (u * math.cos(a) + v * math.sin(a)) + float(rng.uniform(0, 2 * math.pi)))
        t += ((w > float(rng.uniform(-0.5, 0.5))).astype(np.float32) if rng.random() < 0.6 else 0.5 + 0.5 * w) / sets
    return _grain(rng, colour_map(t, colours, size), float(rng.uniform(0, 6)))


def checkers_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A checkerboard of ``U{2..24}`` cells a side, turned by ``U(−45°, 45°)``."""
    n, u, v = _work(size)
    cells = int(rng.integers(2, 25))
    a = float(rng.uniform(-math.pi / 4, math.pi / 4))
    x = (u - 0.5) * math.cos(a) - (v - 0.5) * math.sin(a)
    y = (u - 0.5) * math.sin(a) + (v - 0.5) * math.cos(a)
    t = ((np.floor(x * cells) + np.floor(y * cells)) % 2).astype(np.float32)
    return _grain(rng, colour_map(t, np.stack([random_rgb(rng), random_rgb(rng)]), size), float(rng.uniform(0, 6)))


def gradient_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A linear (random direction) or radial (random centre) ramp through 2..3 colours."""
    n, u, v = _work(size)
    if rng.random() < 0.5:
        a = float(rng.uniform(0, 2 * math.pi))
        t = (u - 0.5) * math.cos(a) + (v - 0.5) * math.sin(a) + 0.5
    else:
        cu, cv = rng.uniform(0, 1, 2)
        t = np.sqrt((u - cu) ** 2 + (v - cv) ** 2) / float(rng.uniform(0.4, 1.2))
    colours = np.stack([random_rgb(rng) for _ in range(int(rng.integers(2, 4)))])
    return colour_map(t.astype(np.float32), colours, size)


def shapes_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Filled rectangles, discs and polygons and some glyph strokes (``U{15..50}`` in all, colours of
    :func:`random_rgb`) on a gradient, drawn at half the side and upsampled."""
    from sim.clutter import random_bgr

    n, _, _ = _work(size)
    img = np.ascontiguousarray(gradient_texture(rng, n)[:, :, ::-1])      # BGR while OpenCV draws
    for _ in range(int(rng.integers(15, 51))):
        col, kind = random_bgr(rng), int(rng.integers(4))
        p = rng.integers(0, n, 2)
        s = int(rng.integers(n // 30 + 2, n // 5 + 3))
        if kind == 0:
            q = p + rng.integers(-s, s + 1, 2)
            cv2.rectangle(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), col, -1)
        elif kind == 1:
            cv2.circle(img, (int(p[0]), int(p[1])), max(1, s // 2), col, -1, cv2.LINE_AA)
        elif kind == 2:
            pts = (p + rng.integers(-s, s + 1, (int(rng.integers(3, 7)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts.reshape(-1, 1, 2)], col, cv2.LINE_AA)
        else:
            text = "".join(chr(int(c)) for c in rng.integers(65, 91, int(rng.integers(2, 7))))
            cv2.putText(img, text, (int(p[0]), int(p[1])), int(rng.integers(0, 8)), s / 30, col,
                        max(1, s // 10), cv2.LINE_AA)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR) if n != size else img
    return _grain(rng, np.ascontiguousarray(img[:, :, ::-1]), float(rng.uniform(0, 6)))


_KINDS = {"noise": noise_texture, "stripes": stripes_texture, "checkers": checkers_texture,
          "gradient": gradient_texture, "shapes": shapes_texture}


def procedural_texture(kind: str, rng: np.random.Generator, size: int) -> np.ndarray:
    if kind not in _KINDS:
        raise TextureError(f"texture kind {kind!r}: choose one of {', '.join(PROCEDURAL)}")
    return _KINDS[kind](rng, size)


# --------------------------------------------------------------------------------------------- photographs


@functools.cache
def photo(name: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the ``skimage.data`` photograph ``name``, shorter side at most PHOTO_SIDE px.

    Read-only and cached. Greyscale pictures come back as three equal channels.
    """
    if name not in TRAIN_PHOTOS + HELD_OUT_PHOTOS:
        raise TextureError(f"photograph {name!r}: choose one of {', '.join(TRAIN_PHOTOS + HELD_OUT_PHOTOS)}")
    try:
        import skimage.data
        img = np.asarray(getattr(skimage.data, name)())
    except (ImportError, ModuleNotFoundError, OSError, AttributeError) as exc:
        raise TextureError(f"photograph {name!r} is not in the installed scikit-image ({exc}); "
                           "pip install scikit-image (the photographs ship in its wheel)") from None
    if img.dtype != np.uint8:
        img = (img.astype(np.float32) / max(float(img.max()), 1e-6) * 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[:, :, :3]
    scale = PHOTO_SIDE / min(img.shape[:2])
    if scale < 1:
        img = cv2.resize(img, (round(img.shape[1] * scale), round(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    img = np.ascontiguousarray(img)
    img.setflags(write=False)
    return img


@functools.cache
def _is_grey(name: str) -> bool:
    img = photo(name)
    return bool((img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all())


def photo_texture(rng: np.random.Generator, size: int, pool: tuple[str, ...] = TRAIN_PHOTOS) -> tuple[str, np.ndarray]:
    """(name, texture): a random square crop (side U(0.35, 1) of the shorter side) of a photograph of
    ``pool``, mirrored half the time, with channel gains U(0.8, 1.2) times a brightness U(0.6, 1.15);
    a greyscale picture is also tinted by a random colour half the time."""
    name = pool[int(rng.integers(len(pool)))]
    img = photo(name)
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(0.35, 1.0))
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = img[y0:y0 + side, x0:x0 + side]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    out = cv2.resize(np.ascontiguousarray(crop), (size, size),
                     interpolation=cv2.INTER_AREA if side > size else cv2.INTER_LINEAR)
    gain = rng.uniform(0.8, 1.2, 3) * float(rng.uniform(0.6, 1.15))
    if _is_grey(name) and rng.random() < 0.5:
        gain = gain * random_rgb(rng) / 200.0
    return name, cv2.multiply(out, (float(gain[0]), float(gain[1]), float(gain[2]), 0.0))


def random_texture(rng: np.random.Generator, size: int, photo_share: float,
                   pool: tuple[str, ...] = TRAIN_PHOTOS) -> tuple[str, np.ndarray]:
    """(name, texture): a photograph of ``pool`` with probability ``photo_share`` (name ``photo:<name>``),
    else one of the procedural kinds, uniformly."""
    if pool and rng.random() < photo_share:
        name, img = photo_texture(rng, size, pool)
        return f"photo:{name}", img
    kind = PROCEDURAL[int(rng.integers(len(PROCEDURAL)))]
    return kind, procedural_texture(kind, rng, size)


# --------------------------------------------------------------------------------------------- image files


def fit_image(img: np.ndarray, width: int, height: int, aspect: float) -> np.ndarray:
    """Centre-crop ``img`` to ``aspect`` (width / height), then resize it to (height, width)."""
    h, w = img.shape[:2]
    if w / h > aspect:
        cw = max(1, round(h * aspect))
        img = img[:, (w - cw) // 2:(w - cw) // 2 + cw]
    else:
        ch = max(1, round(w / aspect))
        img = img[(h - ch) // 2:(h - ch) // 2 + ch]
    interp = cv2.INTER_AREA if img.shape[0] > height else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(img), (width, height), interpolation=interp)


@functools.lru_cache(maxsize=8)
def _read_cached(path: str, mtime_ns: int, size: int) -> np.ndarray:
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise TextureError(f"{path}: cannot read it as an image (PNG, JPEG, BMP, TIFF, WebP, ...)")
    img = np.ascontiguousarray(img[:, :, ::-1])
    img.setflags(write=False)
    return img


def read_image_rgb(path: str | os.PathLike[str]) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file (cached by path, modification time and size; read-only)."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        raise TextureError(f"{p}: no such file") from None
    if not p.is_file():
        raise TextureError(f"{p}: not a file")
    return _read_cached(str(p.resolve()), st.st_mtime_ns, st.st_size)
