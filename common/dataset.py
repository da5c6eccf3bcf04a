"""Keypoint datasets on disk: the label format, atomic writes, and a loader for two layouts.

Label format (the paper's KPDataGenerator JSON, one file per image)::

    {"id": "000042", "image_rgb": "images/000042.png",
     "bboxes": [[x1, y1, x2, y2], ...],            # one box per keypoint
     "keypoints": [[[x, y, v]], ...]}              # one [[x, y, v]] per keypoint, v = 1 visible, 0 not

Pixels are in OpenCV convention (pixel centres at integers). This repository's datasets add keys
the paper's loader ignores: ``"truth": [[x, y], ...]`` (the simulator's projection of each
marker centre) and ``"q"`` (every arm joint, rad). A keypoint with ``v = 0`` is stored as
``x = y = 0`` with the box ``[0, 0, 0, 0]``.

Two folder layouts load with :func:`load_dataset`:

* **keyservo** (written by ``keyservo datagen``): ``DIR/meta.json``, ``DIR/labels/NNNNNN.json`` and
  one folder per image variant (``images``, ``clean``, ``raw``, ``removed_<method>``), each holding
  ``NNNNNN.png``. ``variant=`` picks the folder the samples point at.
* **KPDataGenerator** (the paper's public datasets): a folder of JSON files (searched recursively
  when there are none at the top) whose ``image_rgb`` is absolute, relative to the JSON file or
  relative to the dataset root. An absolute path from another machine falls back to the file
  name next to the JSON file or under the root.

Validation is eager: malformed JSON, a keypoint count that differs between files, a bad field
or a missing image raises :class:`DatasetError` naming the file. No torch here; the detector
trainer wraps :class:`KeypointDataset`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

FRAME_ID_DIGITS = 6
LABELS_DIR = "labels"
META_FILE = "meta.json"
DEFAULT_VARIANT = "images"
LAYOUTS = ("keyservo", "kpdatagenerator")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


class DatasetError(ValueError):
    """A dataset folder or label file that cannot be read; the message names the file."""


def frame_id(index: int) -> str:
    """The zero-padded 6-digit id of frame ``index`` (0-based)."""
    if not 0 <= index < 10**FRAME_ID_DIGITS:
        raise DatasetError(f"frame index {index} is outside 0..{10**FRAME_ID_DIGITS - 1}")
    return f"{index:0{FRAME_ID_DIGITS}d}"


# --------------------------------------------------------------------------------------------- writing


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    A reader (or a resumed run) sees either the old file or the whole new one, never a part:
    ``os.replace`` is atomic on POSIX within one file system. The temporary name starts with a
    dot and ends with ``.tmp`` (see :func:`remove_stale_temps`).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def remove_stale_temps(folder: str | Path) -> int:
    """Delete the ``.*.tmp`` files a killed writer left in ``folder``; returns how many."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    n = 0
    for tmp in folder.glob(".*.tmp"):
        tmp.unlink(missing_ok=True)
        n += 1
    return n


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Encode ``image`` (BGR uint8, or a single-channel uint8 label image) by suffix and write atomically."""
    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise DatasetError(f"{path}: OpenCV could not encode a {image.dtype} {image.shape} image")
    atomic_write_bytes(path, buf.tobytes())


def _finite_list(a: np.ndarray, digits: int) -> list:
    return np.round(np.asarray(a, np.float64), digits).tolist()


def write_label(path: str | Path, *, frame_id: str, image_rgb: str, keypoints: np.ndarray,
                visible: np.ndarray, bboxes: np.ndarray, truth: np.ndarray | None = None,
                q: np.ndarray | None = None, extra: dict[str, Any] | None = None) -> None:
    """Write one KPDataGenerator-format label file atomically.

    ``keypoints`` (K, 2) px, ``visible`` (K,) bool, ``bboxes`` (K, 4) ``[x1, y1, x2, y2]`` px;
    a keypoint that is not visible is written as ``[[0, 0, 0]]`` with the box ``[0, 0, 0, 0]``.
    ``truth`` (K, 2) and ``q`` are optional extra keys; ``extra`` adds more (JSON-serialisable).
    """
    xy = np.asarray(keypoints, np.float64)
    vis = np.asarray(visible, bool)
    boxes = np.asarray(bboxes, np.float64)
    k = len(vis)
    if xy.shape != (k, 2) or boxes.shape != (k, 4) or vis.ndim != 1:
        raise DatasetError(f"{path}: keypoints must be (K, 2), visible (K,) and bboxes (K, 4); got "
                           f"{xy.shape}, {vis.shape}, {boxes.shape}")
    if not (np.isfinite(xy[vis]).all() and np.isfinite(boxes[vis]).all()):
        raise DatasetError(f"{path}: a visible keypoint or its box is not finite")
    xy = np.where(vis[:, None], xy, 0.0)
    boxes = np.where(vis[:, None], boxes, 0.0)
    label: dict[str, Any] = {
        "id": frame_id,
        "image_rgb": image_rgb,
        "bboxes": _finite_list(boxes, 3),
        "keypoints": [[[round(float(x), 4), round(float(y), 4), int(v)]] for (x, y), v in zip(xy, vis)],
    }
    if truth is not None:
        t = np.asarray(truth, np.float64)
        if t.shape != (k, 2):
            raise DatasetError(f"{path}: truth must be (K, 2) = {(k, 2)}, got {t.shape}")
        label["truth"] = _finite_list(t, 4)
    if q is not None:
        label["q"] = _finite_list(np.asarray(q, np.float64).ravel(), 6)
    if extra:
        clash = set(extra) & set(label)
        if clash:
            raise DatasetError(f"{path}: extra keys {sorted(clash)} would overwrite label fields")
        label.update(extra)
    atomic_write_bytes(path, (json.dumps(label, separators=(",", ":")) + "\n").encode())


# --------------------------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class KeypointSample:
    """One labelled image.

    ``keypoints`` (K, 2) float px as stored (``0, 0`` where not visible in this repo's datasets),
    ``visible`` (K,) bool (``v > 0``), ``bboxes`` (K, 4) float or None, ``truth`` (K, 2) or None.
    """

    image_path: Path
    keypoints: np.ndarray
    visible: np.ndarray
    bboxes: np.ndarray | None
    truth: np.ndarray | None
    id: str = ""
    label_path: Path | None = None
    q: np.ndarray | None = None

    def load_image(self) -> np.ndarray:
        """The image as BGR uint8 (H, W, 3)."""
        img = cv2.imread(str(self.image_path), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"{self.label_path or self.image_path}: cannot read image {self.image_path}")
        return img


class KeypointDataset(Sequence[KeypointSample]):
    """An indexable list of :class:`KeypointSample`; ``meta`` is ``meta.json`` (keyservo layout) or None."""

    def __init__(self, root: Path, samples: list[KeypointSample], *, layout: str, variant: str,
                 meta: dict[str, Any] | None) -> None:
        self.root = root
        self.samples = samples
        self.layout = layout
        self.variant = variant
        self.meta = meta
        self.n_keypoints = len(samples[0].visible) if samples else 0

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> KeypointSample:  # type: ignore[override]
        return self.samples[i]

    def __iter__(self) -> Iterator[KeypointSample]:
        return iter(self.samples)

    def __repr__(self) -> str:
        return (f"KeypointDataset({str(self.root)!r}, layout={self.layout!r}, variant={self.variant!r}, "
                f"{len(self)} samples, K={self.n_keypoints})")


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: malformed JSON ({exc})") from None


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def parse_label(path: Path, data: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(keypoints (K, 2), visible (K,), bboxes (K, 4) | None, truth (K, 2) | None) of one label dict.

    Accepts each keypoint as ``[[x, y, v]]`` (KPDataGenerator) or ``[x, y, v]``; ``v`` may be
    missing (visible) and follows COCO otherwise (``v > 0`` visible).
    """
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: a label file must hold a JSON object, got {type(data).__name__}")
    kps = data.get("keypoints")
    if not isinstance(kps, list) or not kps:
        raise DatasetError(f"{path}: 'keypoints' must be a non-empty list of [[x, y, v]]")
    xy = np.zeros((len(kps), 2))
    vis = np.zeros(len(kps), bool)
    for i, kp in enumerate(kps):
        if isinstance(kp, list) and len(kp) == 1 and isinstance(kp[0], list):
            kp = kp[0]
        if not (isinstance(kp, list) and len(kp) in (2, 3) and all(_number(c) for c in kp)):
            raise DatasetError(f"{path}: keypoint {i} must be [[x, y, v]] with finite numbers, got {kps[i]!r}")
        xy[i] = kp[:2]
        vis[i] = kp[2] > 0 if len(kp) == 3 else True
    boxes = _optional_rows(data, "bboxes", 4, len(kps), path, "[x1, y1, x2, y2]")
    truth = _optional_rows(data, "truth", 2, len(kps), path, "[x, y]")
    return xy, vis, boxes, truth


def _optional_rows(data: dict[str, Any], key: str, width: int, n: int, path: Path, shape: str) -> np.ndarray | None:
    """``data[key]`` as an (n, width) float array, None when absent; DatasetError when malformed."""
    if key not in data:
        return None
    rows = data[key]
    if not (isinstance(rows, list) and len(rows) == n and
            all(isinstance(r, list) and len(r) == width and all(_number(c) for c in r) for r in rows)):
        raise DatasetError(f"{path}: '{key}' must be one {shape} per keypoint ({n})")
    return np.asarray(rows, np.float64)


def _resolve_image(path: Path, root: Path, image_rgb: Any) -> Path:
    if not isinstance(image_rgb, str) or not image_rgb:
        raise DatasetError(f"{path}: 'image_rgb' must be a non-empty path string")
    p = Path(image_rgb)
    tries = [p] if p.is_absolute() else [path.parent / p, root / p]
    tries += [path.parent / p.name, root / p.name]
    for t in tries:
        if t.is_file():
            return t
    raise DatasetError(f"{path}: image {image_rgb!r} not found (tried {', '.join(map(str, dict.fromkeys(tries)))})")


def _check_k(path: Path, k: int, expected: int | None, first: Path | None) -> None:
    if expected is not None and k != expected:
        raise DatasetError(f"{path}: {k} keypoints, but {first} has {expected}; "
                           "every label file of a dataset needs the same keypoints")


def detect_layout(root: Path) -> str:
    """``"keyservo"`` when ``root`` has ``meta.json`` and ``labels/``, else ``"kpdatagenerator"``."""
    return "keyservo" if (root / META_FILE).is_file() and (root / LABELS_DIR).is_dir() else "kpdatagenerator"


def variants(root: str | Path) -> list[str]:
    """The image-variant folders of a keyservo dataset (``images``, ``clean``, ``removed_telea``, ...)."""
    root = Path(root)
    skip = {LABELS_DIR, "masks"}
    return sorted(d.name for d in root.iterdir()
                  if d.is_dir() and d.name not in skip and not d.name.startswith(".")
                  and any(d.glob("*.png")))


def _load_keyservo(root: Path, variant: str) -> KeypointDataset:
    meta = _read_json(root / META_FILE)
    if not isinstance(meta, dict):
        raise DatasetError(f"{root / META_FILE}: must hold a JSON object")
    folder = root / variant
    if variant in (LABELS_DIR, "masks") or not folder.is_dir():
        raise DatasetError(f"{root}: no image variant {variant!r}; this dataset has {', '.join(variants(root))}")
    files = sorted((root / LABELS_DIR).glob("*.json"))
    samples: list[KeypointSample] = []
    k: int | None = None
    for f in files:
        data = _read_json(f)
        xy, vis, boxes, truth = parse_label(f, data)
        _check_k(f, len(vis), k, files[0])
        k = len(vis)
        image_rgb = data.get("image_rgb")
        if not isinstance(image_rgb, str):
            raise DatasetError(f"{f}: 'image_rgb' must be a path string")
        image = folder / Path(image_rgb).name
        if not image.is_file():
            raise DatasetError(f"{f}: image {image} of variant {variant!r} is missing")
        q = np.asarray(data["q"], np.float64) if isinstance(data.get("q"), list) else None
        samples.append(KeypointSample(image, xy, vis, boxes, truth, id=str(data.get("id", f.stem)),
                                      label_path=f, q=q))
    return KeypointDataset(root, samples, layout="keyservo", variant=variant, meta=meta)


def _load_kpdatagenerator(root: Path, variant: str) -> KeypointDataset:
    if variant != DEFAULT_VARIANT:
        raise DatasetError(f"{root}: a KPDataGenerator folder has one image per label; "
                           f"drop variant={variant!r} (it applies to keyservo datasets)")
    files = sorted(f for f in root.glob("*.json") if f.name != META_FILE)
    if not files:
        files = sorted(f for f in root.rglob("*.json") if f.name != META_FILE)
    samples: list[KeypointSample] = []
    k: int | None = None
    for f in files:
        data = _read_json(f)
        xy, vis, boxes, truth = parse_label(f, data)
        _check_k(f, len(vis), k, files[0])
        k = len(vis)
        image = _resolve_image(f, root, data.get("image_rgb"))
        samples.append(KeypointSample(image, xy, vis, boxes, truth, id=str(data.get("id", f.stem)), label_path=f))
    return KeypointDataset(root, samples, layout="kpdatagenerator", variant=variant, meta=None)


def load_dataset(root: str | Path, *, variant: str = DEFAULT_VARIANT, layout: str = "auto") -> KeypointDataset:
    """Load a keyservo or KPDataGenerator dataset folder (see the module docstring).

    ``variant`` picks the image folder of a keyservo dataset; ``layout`` is ``"auto"`` (from the
    folder's contents), ``"keyservo"`` or ``"kpdatagenerator"``.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset folder")
    if layout == "auto":
        layout = detect_layout(root)
    if layout not in LAYOUTS:
        raise DatasetError(f"layout {layout!r}: choose auto or one of {', '.join(LAYOUTS)}")
    ds = _load_keyservo(root, variant) if layout == "keyservo" else _load_kpdatagenerator(root, variant)
    if not ds.samples:
        raise DatasetError(f"{root}: no label files found (expected "
                           f"{'labels/*.json' if layout == 'keyservo' else '*.json'})")
    return ds
