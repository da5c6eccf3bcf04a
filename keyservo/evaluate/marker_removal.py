"""Marker-removal scores against the clean twin: Telea and the network, inside the masks.

PSNR and SSIM as in :mod:`keyservo.evaluate.image_metrics`.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from keyservo.data.marker_net import MarkerInpaintError
from keyservo.data.marker_removal import MarkerRemover
from keyservo.evaluate.image_metrics import mse, psnr_from_mse, ssim


@dataclass
class MethodScore:
    name: str
    psnr_mean: float = 0.0        # mean of per-frame PSNR (dB)
    psnr_pooled: float = 0.0      # PSNR of the MSE pooled over every masked pixel of every frame
    ssim_mean: float = 0.0        # mean of per-frame masked SSIM
    ms_p50: float = 0.0           # time per frame (ms)
    frames_won: int = 0           # frames where this method has the best PSNR
    per_frame_psnr: list[float] = field(default_factory=list, repr=False)


def _frame_ids(root: Path) -> list[str]:
    for sub in ("raw", "masks", "clean"):
        if not (root / sub).is_dir():
            raise MarkerInpaintError(f"{root} has no {sub}/ folder; evaluate a `keyservo datagen --markers on` "
                                     "folder (raw/, masks/, clean/)")
    ids = sorted(p.stem for p in (root / "masks").glob("*.png"))
    missing = [i for i in ids if not all((root / sub / f"{i}.png").is_file() for sub in ("raw", "clean"))]
    if missing:
        raise MarkerInpaintError(f"{root}: frames {missing[:5]} have a mask but no raw/ or clean/ image")
    if not ids:
        raise MarkerInpaintError(f"{root}/masks has no PNG frames")
    return ids


def evaluate(dataset_dir: Path | str, *, weights: Path | str | None = None, frames: int | None = None,
             remover: MarkerRemover | None = None, progress: bool = False) -> dict[str, Any]:
    """PSNR and SSIM inside the masks against the clean twin, for Telea and the network.

    Returns ``{"dataset", "frames", "masked_px", "weights", "methods": {"none"|"telea"|"net":
    {psnr_mean, psnr_pooled, ssim_mean, ms_p50, frames_won}}}``; "none" scores the raw render
    (markers still there). Frames without a mask are skipped; ``frames`` caps the count.
    """
    root = Path(dataset_dir)
    ids = _frame_ids(root)
    remover = remover or MarkerRemover(weights=weights)
    names = ("none", "telea", "net")
    sq = {k: 0.0 for k in names}
    per_psnr: dict[str, list[float]] = {k: [] for k in names}
    per_ssim: dict[str, list[float]] = {k: [] for k in names}
    times: dict[str, list[float]] = {k: [] for k in names}
    count, used = 0, 0
    iterator: Any = ids
    if progress:
        from tqdm import tqdm
        iterator = tqdm(ids, desc="evaluate", unit="frame")
    for fid in iterator:
        if frames is not None and used >= frames:
            break
        mask = cv2.imread(str(root / "masks" / f"{fid}.png"), cv2.IMREAD_UNCHANGED)
        if mask is None or mask.ndim != 2:
            raise MarkerInpaintError(f"{root}/masks/{fid}.png is not a single-channel label image")
        union = mask > 0
        if not union.any():
            continue
        raw = cv2.imread(str(root / "raw" / f"{fid}.png"), cv2.IMREAD_COLOR)
        clean = cv2.imread(str(root / "clean" / f"{fid}.png"), cv2.IMREAD_COLOR)
        outs = {"none": raw}
        times["none"].append(0.0)
        t = time.perf_counter()
        outs["telea"] = cv2.inpaint(raw, union.astype(np.uint8), 3, cv2.INPAINT_TELEA)
        times["telea"].append(1e3 * (time.perf_counter() - t))
        t = time.perf_counter()
        outs["net"] = remover(raw, mask)
        times["net"].append(1e3 * (time.perf_counter() - t))
        n_px = int(union.sum()) * 3
        for k in names:
            e = mse(outs[k], clean, union)
            sq[k] += e * n_px
            per_psnr[k].append(psnr_from_mse(e))
            per_ssim[k].append(ssim(outs[k], clean, union))
        count += n_px
        used += 1
    if used == 0:
        raise MarkerInpaintError(f"{root}: no frame has a marker mask")
    best = [max(("telea", "net"), key=lambda k: per_psnr[k][i]) for i in range(used)]
    methods = {}
    for k in names:
        finite = [v for v in per_psnr[k] if math.isfinite(v)]
        methods[k] = MethodScore(
            name=k, psnr_mean=statistics.fmean(finite) if finite else float("inf"),
            psnr_pooled=psnr_from_mse(sq[k] / count), ssim_mean=statistics.fmean(per_ssim[k]),
            ms_p50=statistics.median(times[k]), frames_won=sum(b == k for b in best) if k != "none" else 0)
    return {"dataset": str(root), "frames": used, "masked_px": count // 3,
            "weights": str(weights) if weights is not None else None,
            "methods": {k: {f: _finite(getattr(v, f)) for f in ("psnr_mean", "psnr_pooled", "ssim_mean", "ms_p50",
                                                               "frames_won")}
                        for k, v in methods.items()}}


def _finite(v: float | int) -> float | int | None:
    """JSON-safe number: inf/nan become None."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return round(v, 4) if isinstance(v, float) else v


def format_table(result: dict[str, Any]) -> str:
    """A Markdown table of :func:`evaluate`'s result."""
    lines = [f"frames: {result['frames']}, masked pixels: {result['masked_px']} ({result['dataset']})", "",
             "| method | PSNR mean (dB) | PSNR pooled (dB) | SSIM mean | ms/frame p50 | frames won |",
             "|---|---|---|---|---|---|"]
    labels = {"none": "no removal (raw)", "telea": "Telea (cv2.inpaint r=3)", "net": "marker inpainter (net)"}
    for k, v in result["methods"].items():
        def fmt(x: Any, nd: int) -> str:
            return "inf" if x is None else f"{x:.{nd}f}"
        won = "-" if k == "none" else str(v["frames_won"])
        lines.append(f"| {labels.get(k, k)} | {fmt(v['psnr_mean'], 2)} | {fmt(v['psnr_pooled'], 2)} | "
                     f"{fmt(v['ssim_mean'], 4)} | {fmt(v['ms_p50'], 1)} | {won} |")
    return "\n".join(lines)
