"""Image metrics inside a mask: MSE, PSNR and SSIM.


* ``PSNR = 10 log10(255² / MSE)``, MSE over the masked pixels and the three channels
  (``inf`` for identical images);
* SSIM (Wang et al. 2004) with an 11x11 Gaussian window, σ = 1.5, ``C1 = (0.01·255)²``,
  ``C2 = (0.03·255)²``, computed per channel over the whole frame; the map is averaged over the
  channels and then over the masked pixels.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

_SSIM_SIGMA = 1.5
_SSIM_WIN = 11


class ImageMetricError(ValueError):
    """Images or mask of mismatched shapes."""



def _region(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    if a.shape != b.shape:
        raise ImageMetricError(f"images differ in shape: {a.shape} vs {b.shape}")
    if mask is not None and mask.shape != a.shape[:2]:
        raise ImageMetricError(f"mask must be {a.shape[:2]}, got {mask.shape}")
    return np.ones(a.shape[:2], bool) if mask is None else np.asarray(mask) > 0


def mse(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean squared difference over the masked pixels (all channels); nan for an empty mask."""
    sel = _region(a, b, mask)
    if not sel.any():
        return float("nan")
    d = a[sel].astype(np.float64) - b[sel].astype(np.float64)
    return float(np.mean(d * d))


def psnr_from_mse(value: float, peak: float = 255.0) -> float:
    if math.isnan(value):
        return float("nan")
    return float("inf") if value == 0 else 10.0 * math.log10(peak * peak / value)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """``10 log10(255² / MSE)`` over the masked pixels; inf when they are identical."""
    return psnr_from_mse(mse(a, b, mask))


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) SSIM map: Gaussian window (11x11, σ = 1.5), per channel, averaged over channels."""
    if a.shape != b.shape:
        raise ImageMetricError(f"images differ in shape: {a.shape} vs {b.shape}")
    x = a.astype(np.float64)
    y = b.astype(np.float64)
    if x.ndim == 2:
        x, y = x[:, :, None], y[:, :, None]
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2

    def blur(z: np.ndarray) -> np.ndarray:
        out = cv2.GaussianBlur(z, (_SSIM_WIN, _SSIM_WIN), _SSIM_SIGMA, borderType=cv2.BORDER_REFLECT)
        return out.reshape(z.shape)

    mx, my = blur(x), blur(y)
    vx = blur(x * x) - mx * mx
    vy = blur(y * y) - my * my
    cxy = blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s.mean(axis=2)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean of :func:`ssim_map` over the masked pixels (the whole image without a mask)."""
    sel = _region(a, b, mask)
    if not sel.any():
        return float("nan")
    # Only pixels within the window radius of the mask matter: crop to its padded bounding box
    # (exact: a masked pixel's window never reaches the crop's cut edges, and frame edges are kept).
    ys, xs = np.nonzero(sel)
    r = _SSIM_WIN // 2 + 1
    y0, y1 = max(int(ys.min()) - r, 0), min(int(ys.max()) + r + 1, sel.shape[0])
    x0, x1 = max(int(xs.min()) - r, 0), min(int(xs.max()) + r + 1, sel.shape[1])
    return float(ssim_map(a[y0:y1, x0:x1], b[y0:y1, x0:x1])[sel[y0:y1, x0:x1]].mean())
