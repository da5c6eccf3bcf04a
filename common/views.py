"""How a W x H camera frame becomes the S x S inputs of the detector's and the inpainter's networks.

A square frame is resized to S x S (one plain view). A non-square frame is either covered by overlapping
tiles at the scale a square frame gets (``tiles``, the default: the arm as large as in training) or
scaled whole and padded (``letterbox``). :class:`InputView` holds one input's geometry and its exact
coordinate maps (the half-pixel convention: pixel centres at integer + 0.5 scale with the image).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from math import gcd

import cv2
import numpy as np

FITS = ("tiles", "letterbox")
FIT = "tiles"        # how a non-square frame becomes S x S inputs; see :func:`plan_views`
PAD_VALUE = "mean"   # a letterbox's pad: 255·mean per channel (normalised 0); see :func:`pad_colour`


@dataclass(frozen=True)
class InputView:
    """One S x S network input cut from a W x H frame (see the module docstring for the coordinate maps).

    The frame, resized to ``scaled_wh`` = (w', h'), sits at ``offset_xy`` = (o_x, o_y) px of the input:
    o ≥ 0 is a letterbox's pad, o ≤ 0 a tile's start (−o) in the resized frame. Per axis, with s_x = w'/W::

        x_in = (x + 0.5)·s_x − 0.5 + o_x,   x = (x_in − o_x + 0.5)/s_x − 0.5,   c = (x_in + 0.5)/r − 0.5

    ``owned`` = (u0, u1, v0, v1): the part [u0, u1) x [v0, v1) of the resized frame this view answers for
    (tiles split their overlaps at the middle; a single view owns it all).
    """

    frame_wh: tuple[int, int]
    size: int
    scaled_wh: tuple[int, int]
    offset_xy: tuple[int, int]
    owned: tuple[int, int, int, int]

    @property
    def plain(self) -> bool:
        """A plain resize to S x S (a square frame): today's path, bit for bit."""
        return self.offset_xy == (0, 0) and self.scaled_wh == (self.size, self.size)

    def to_input(self, xy: np.ndarray) -> np.ndarray:
        """Frame px (..., 2) → input px: x_in = (x + 0.5)·w'/W − 0.5 + o_x."""
        s = np.array(self.scaled_wh, np.float64) / np.array(self.frame_wh, np.float64)
        return (np.asarray(xy, np.float64) + 0.5) * s - 0.5 + np.array(self.offset_xy, np.float64)

    def to_frame(self, xy_in: np.ndarray) -> np.ndarray:
        """Input px (..., 2) → frame px: x = (x_in − o_x + 0.5)·W/w' − 0.5."""
        s = np.array(self.frame_wh, np.float64) / np.array(self.scaled_wh, np.float64)
        return (np.asarray(xy_in, np.float64) - np.array(self.offset_xy, np.float64) + 0.5) * s - 0.5

    def frame_to_cells(self, xy: np.ndarray, stride: int) -> np.ndarray:
        """Frame px → output cells: c = (x + 0.5)·w'/(W·r) − 0.5 + o_x/r."""
        (w, h), (sw, sh) = self.frame_wh, self.scaled_wh
        scale = np.array([sw / (w * stride), sh / (h * stride)])
        return (np.asarray(xy, np.float64) + 0.5) * scale - 0.5 + np.array(self.offset_xy, np.float64) / stride

    def cells_to_frame(self, c: np.ndarray, stride: int) -> np.ndarray:
        """Output cells → frame px: x = (c + 0.5 − o_x/r)·r·W/w' − 0.5 (o = 0, w' = S: (c + 0.5)·r·W/S − 0.5)."""
        (w, h), (sw, sh) = self.frame_wh, self.scaled_wh
        scale = np.array([w * stride / sw, h * stride / sh])
        return (np.asarray(c, np.float64) + 0.5 - np.array(self.offset_xy, np.float64) / stride) * scale - 0.5

    def take(self, scaled: np.ndarray, pad: tuple[int, int, int] | int = 0) -> np.ndarray:
        """The (S, S, 3) input from the resized frame (h', w', 3): its window, padded with ``pad`` where it has none."""
        s, (ox, oy), (sw, sh) = self.size, self.offset_xy, self.scaled_wh
        if self.plain:
            return scaled
        u0, v0 = max(0, -ox), max(0, -oy)
        part = scaled[v0:min(sh, s - oy), u0:min(sw, s - ox)]
        top, left = max(0, oy), max(0, ox)
        if part.shape[:2] == (s, s):
            return np.ascontiguousarray(part)
        value = (pad,) * 3 if isinstance(pad, int) else tuple(pad)
        return cv2.copyMakeBorder(part, top, s - top - part.shape[0], left, s - left - part.shape[1],
                                  cv2.BORDER_CONSTANT, value=value)

    def frame_in_input(self) -> tuple[int, int, int, int]:
        """The input px (x0, x1, y0, y1) that hold the frame (the rest is a letterbox's pad)."""
        s, (ox, oy), (sw, sh) = self.size, self.offset_xy, self.scaled_wh
        return max(0, ox), min(s, ox + sw), max(0, oy), min(s, oy + sh)

    def owned_in_input(self) -> tuple[int, int, int, int]:
        """``owned`` in input px: (x0, x1, y0, y1)."""
        u0, u1, v0, v1 = self.owned
        ox, oy = self.offset_xy
        return u0 + ox, u1 + ox, v0 + oy, v1 + oy


def plan_views(frame_wh: tuple[int, int], size: int, fit: str = FIT, *, centred: bool = False) -> tuple[InputView, ...]:
    """The S x S inputs that cover a W x H frame (L = max(W, H), l = min(W, H)).

    * ``letterbox``: one view, resized by S/L (the whole frame; the arm shrinks by l/L against a square
      frame's), centred, offset ((S − w')//2, (S − h')//2), padded;
    * ``tiles``: resized by S/l (the scale a square frame of side l gets: the arm as large as in training),
      covered along the long side by n = ⌈L'/S⌉ tiles starting at round(i·(L' − S)/(n − 1)) (L' the resized
      long side), each owning the resized frame up to the middle of its overlaps with its neighbours.
      ``centred`` adds the tile at round((L' − S)/2) where n is even (an odd n has it already): a camera is
      aimed at its workspace, so the arm is most often whole in the middle tile, while the cover's tiles cut
      it at 4:3 and 16:9 (two tiles, neither holding the middle).

    Sizes: w' = max(1, round(W·k)), h' = max(1, round(H·k)), k the scale. A square frame gives one plain view
    under either fit.
    """
    w, h = int(frame_wh[0]), int(frame_wh[1])
    if w < 1 or h < 1:
        raise ValueError(f"a frame needs a positive size, got {w}x{h}")
    if fit not in FITS:
        raise ValueError(f"fit {fit!r}: choose one of {', '.join(FITS)}")
    k = size / (max(w, h) if fit == "letterbox" else min(w, h))
    sw, sh = max(1, round(w * k)), max(1, round(h * k))
    if fit == "letterbox" or (sw <= size and sh <= size):
        return (InputView((w, h), size, (sw, sh), ((size - sw) // 2, (size - sh) // 2), (0, sw, 0, sh)),)
    along_x = sw > size
    long = sw if along_x else sh
    n = -(-long // size)
    starts = sorted({round(i * (long - size) / (n - 1)) for i in range(n)}
                    | ({round((long - size) / 2)} if centred else set()))
    cuts = [0] + [(a + size + b) // 2 for a, b in zip(starts, starts[1:])] + [long]
    views = []
    for i, t0 in enumerate(starts):
        if along_x:
            views.append(InputView((w, h), size, (sw, sh), (-t0, 0), (cuts[i], cuts[i + 1], 0, sh)))
        else:
            views.append(InputView((w, h), size, (sw, sh), (0, -t0), (0, sw, cuts[i], cuts[i + 1])))
    return tuple(views)


def pad_colour(mean: tuple[float, float, float]) -> tuple[int, int, int]:
    """A letterbox's pad colour: 255·mean per channel, rounded: normalised ≈ 0, which is what the convolutions'
    own zero padding shows the network beyond the input's border."""
    return tuple(int(round(255.0 * m)) for m in mean)  # type: ignore[return-value]


class AreaResize:
    """``cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)``, a downscale split over ``workers`` threads.

    INTER_AREA gives output row y the input rows [y·s, (y + 1)·s), s = H/h = p/q in lowest terms (g = H/p
    blocks of p input rows to q output rows). A band of whole blocks, output rows [b·q, e·q), is the resize of
    its own input rows [b·p, e·p) to the same width at the same scale, so the bands resized apart are the
    whole resize, bit for bit. The bands run at once (OpenCV releases the GIL; its own pool does not speed
    INTER_AREA up here), and a band whose worker has not started it when this thread is done with its own is
    done here, so a busy second core costs no wait; an upscale, or a height with fewer blocks than workers, is
    one call.
    """

    def __init__(self, workers: int = 1) -> None:
        if workers < 1:
            raise ValueError(f"AreaResize needs at least one worker, got {workers}")
        self.workers = workers
        self._pool = ThreadPoolExecutor(workers - 1, thread_name_prefix="area-resize") if workers > 1 else None

    def bands(self, in_h: int, out_h: int) -> list[tuple[int, int, int, int]]:
        """(in0, in1, out0, out1) row bands whose resizes tile the whole one (one band when it cannot split)."""
        g = gcd(in_h, out_h)
        n = min(self.workers, g) if in_h >= out_h else 1
        p, q = in_h // g, out_h // g
        cuts = [round(i * g / n) for i in range(n + 1)]
        return [(b * p, e * p, b * q, e * q) for b, e in zip(cuts, cuts[1:])]

    def __call__(self, image: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
        w, h = size_wh
        bands = self.bands(image.shape[0], h) if image.shape[1] >= w else [(0, image.shape[0], 0, h)]
        if len(bands) == 1 or self._pool is None:
            return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        out = np.empty((h, w) + image.shape[2:], image.dtype)
        parts = [(image[i0:i1], out[o0:o1]) for i0, i1, o0, o1 in bands]
        jobs = [self._pool.submit(_resize_into, *part) for part in parts[1:]]
        _resize_into(*parts[0])
        for job, part in zip(jobs, parts[1:]):
            if job.cancel():          # its worker has not started it (the other core is busy): do it here
                _resize_into(*part)
            else:
                job.result()
        return out


def _resize_into(src: np.ndarray, dst: np.ndarray) -> None:
    """INTER_AREA of ``src`` into the (contiguous) array ``dst``, in place."""
    if cv2.resize(src, (dst.shape[1], dst.shape[0]), dst, interpolation=cv2.INTER_AREA) is not dst:
        raise RuntimeError("cv2.resize did not write into the band it was given")


def resize_frame(image_bgr: np.ndarray, view: InputView, resize: AreaResize | None = None) -> np.ndarray:
    """The frame resized to the views' (w', h') with ``cv2.INTER_AREA`` (the training images' resize), by
    ``resize`` when given (its bands run in parallel; the same pixels)."""
    if image_bgr.shape[1::-1] == view.scaled_wh:
        return image_bgr
    if resize is not None:
        return resize(image_bgr, view.scaled_wh)
    return cv2.resize(image_bgr, view.scaled_wh, interpolation=cv2.INTER_AREA)
