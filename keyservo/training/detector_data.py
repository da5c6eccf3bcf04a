"""The detector trainer's data: frames and labels read once, removal decoys, refills, and the per-step augmentation.

Data: a ``keyservo datagen`` folder (layout in docs/scenes-datasets.md) or a KPDataGenerator folder, read with
:func:`common.dataset.load_dataset`; the images of ``--variant`` (``images``: markers removed or
marker-free renders; ``clean``: the clean twins; ``removed_<method>``: other marker removals), labels
from ``--labels`` (``aruco``: the ``keypoints`` [x, y, v] entries, v = 0 entries ignored; ``truth``:
the sim truth). Every image is resized once to the model's S x S input (``cv2.INTER_AREA``, as at run
time) and kept in memory as uint8.

Removal decoys. A marker-removed image carries a removal trace (a smeared patch that bends the arm's
outline) at every keypoint, and run-time frames have none, so a detector trained on such images
learns "trace = keypoint" and misses on clean frames. Before resizing, each frame therefore gets
n ~ U{0..round(decoys·K)} copies of its own marker masks moved to other places on the arm (never
on a mask or a keypoint) and repainted by the same removal (``--decoy-removal``, default: the one
that made the variant), so a trace marks no keypoint and the network has to use the arm's shape.
During training each marker's removal region is also refilled, with chance ``refill_p``, by a blur,
a flat grey, black or OpenCV's Telea (:func:`refill_masks`): what lies inside a region then carries
no information, and the keypoint has to be placed from the arm around it, the part that looks the
same at run time.

Per step, a batch is augmented with labels kept consistent (:func:`augment`):

* translation by a whole number of input pixels (|d| ≤ ``shift_px``, zero fill: the backdrop is black),
  the labels moved by d·W/S frame px; a keypoint moved off the frame becomes "absent" (no peak);
* the 3D-occluded twin, with probability ``occluded_p`` (a dataset made with ``datagen --occlusion on``): the
  frame is read from ``occluded/``, the same view rendered with occluders over the arm, every label kept;
* otherwise occlusion, with probability ``occlude_p``: 1-3 2D occluders of one kind
  (:func:`keyservo.data.occlusion.occlude`) centred near the known keypoints, every label kept, so the
  network learns where a hidden keypoint is from the links it can see;
* light: I ← clip(g·c·(I − m) + g·m + b), gain g, contrast c about the image mean m, bias b, plus a
  per-channel gain (the white balance); Gaussian blur (σ drawn per image, with probability ``blur_p``);
  Gaussian sensor noise; and, with probability ``jpeg_p``, a JPEG round trip at a quality drawn from
  ``jpeg_quality`` (block and ringing artefacts of a compressed camera stream). A step that is off
  (probability 0) draws no random numbers, so older recipes keep their exact random streams.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from keyservo.data.occlusion import occlude
from keyservo.data.removal import NET_TARGET, load_remover, telea
from keyservo.training.skeleton import TrainError
from services.detect.learned import resize_input

if TYPE_CHECKING:
    from keyservo.training.detector import Recipe

# --------------------------------------------------------------------------------------------- data


@dataclass
class TrainingSet:
    """Images resized to S x S (N, S, S, 3) uint8 BGR; labels ``xy`` (N, K, 2) frame px (NaN where unknown)."""

    images: np.ndarray
    xy: np.ndarray
    known: np.ndarray
    image_wh: tuple[int, int]
    profile: str
    meta: dict[str, Any]
    decoy_removal: str = "none"   # the removal that painted decoys ("none": no decoys)
    masks: np.ndarray | None = None  # (N, S, S) uint8 marker-mask labels at the model's input size, or None
    occluded: np.ndarray | None = None  # (N, S, S, 3) the frames' 3D-occluded twins (``occluded/``), or None


def load_samples(data: str | Path, variant: str, labels: str
                 ) -> tuple[list[Path], np.ndarray, np.ndarray, dict[str, Any]]:
    """(image paths, label xy (N, K, 2), known (N, K), meta.json or {}) of a dataset folder.

    Read with :func:`common.dataset.load_dataset` (keyservo or KPDataGenerator layout).

    ``known`` is False where a label is missing: ``aruco`` labels with v = 0, or (``truth``) no truth entry.
    """
    from common.dataset import load_dataset

    ds = load_dataset(data, variant=variant)
    paths, xys, knowns = [], [], []
    for s in ds:
        if labels == "truth":
            if s.truth is None:
                raise TrainError(f"{s.label_path or s.image_path} has no sim 'truth'; use --labels aruco for "
                                 "datasets without it (real images)")
            xy = np.asarray(s.truth, np.float64)
            known = np.isfinite(xy).all(-1)
        else:
            xy = np.asarray(s.keypoints, np.float64)
            known = np.asarray(s.visible, bool)
        paths.append(Path(s.image_path))
        xys.append(xy)
        knowns.append(known)
    return paths, np.array(xys), np.array(knowns), dict(ds.meta or {})


KNOWN_REMOVALS = {"telea": "telea", "net": NET_TARGET}  # the removals of datagen's removed_<name> variants


def is_marker_removed(meta: dict[str, Any], variant: str) -> bool:
    """Whether ``variant`` of a dataset with this meta.json holds marker-removed images (``images``, ``removed_*``)."""
    return meta.get("markers") == "on" and (variant == "images" or variant.startswith("removed_"))


def decoy_remover_spec(meta: dict[str, Any], variant: str, spec: str) -> str:
    """The marker removal to paint decoys with: ``spec`` unless it is ``auto``.

    ``auto``: none for a dataset without markers or a variant that is not marker-removed (``clean``,
    ``raw``); the dataset's own ``removal`` for ``images``; for ``removed_<name>`` the removal that
    ``keyservo datagen --also-removed`` names so (:data:`KNOWN_REMOVALS`: telea, net). Other names
    need ``--decoy-removal MODULE:FUNC`` (meta.json records only the name).
    """
    if spec != "auto":
        return spec
    if not is_marker_removed(meta, variant):
        return "none"
    if variant == "images":
        return str(meta.get("removal", "none")).rpartition("=")[2]
    name = variant.removeprefix("removed_")
    if name in KNOWN_REMOVALS:
        return KNOWN_REMOVALS[name]
    raise TrainError(f"--variant {variant}: say which removal made it, --decoy-removal MODULE:FUNC "
                     f"(e.g. {NET_TARGET}), or turn decoys off with --decoy-removal none")


def decoy_mask(markers: np.ndarray, image: np.ndarray, xy: np.ndarray, count: int, rng: np.random.Generator,
               *, tries: int = 40, arm_level: int = 30, cover: float = 0.5) -> np.ndarray:
    """A 0/255 mask of up to ``count`` decoys: copies of this frame's marker masks moved elsewhere on the arm.

    ``markers`` is the frame's mask label image (0 none, i+1 marker i). A copy of marker i's mask is
    moved so its centroid lands on a random arm pixel (grey > ``arm_level``: the backdrop is black),
    and kept when at least ``cover`` of it lies on the arm, it touches no marker mask or other decoy,
    and its centroid is at least the mask's radius from every keypoint in ``xy``.
    """
    h, w = markers.shape
    out = np.zeros((h, w), np.uint8)
    ids = [int(i) for i in np.unique(markers) if i > 0]
    arm = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) > arm_level
    ay, ax = np.nonzero(arm)
    if not ids or count < 1 or len(ax) == 0:
        return out
    taken = cv2.dilate((markers > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    pts = xy[np.isfinite(xy).all(-1)]
    for _ in range(count):
        ys, xs = np.nonzero(markers == ids[int(rng.integers(len(ids)))])
        cy, cx = ys.mean(), xs.mean()
        radius = max(np.ptp(xs), np.ptp(ys)) / 2 + 1
        for _ in range(tries):
            j = int(rng.integers(len(ax)))
            dx, dy = int(round(ax[j] - cx)), int(round(ay[j] - cy))
            ny, nx = ys + dy, xs + dx
            if ny.min() < 0 or nx.min() < 0 or ny.max() >= h or nx.max() >= w:
                continue
            if taken[ny, nx].any() or arm[ny, nx].mean() < cover:
                continue
            if len(pts) and np.hypot(pts[:, 0] - ax[j], pts[:, 1] - ay[j]).min() < radius:
                continue
            out[ny, nx] = 255
            taken[ny, nx] = True
            taken |= cv2.dilate(out, np.ones((5, 5), np.uint8)) > 0
            break
    return out


def load_training_set(data: str | Path, variant: str, labels: str, input_size: int, *, decoys: float = 0.0,
                      decoy_removal: str = "auto", keep_masks: bool = False, occluded: bool = False,
                      seed: int = 0, progress: bool = False) -> TrainingSet:
    """Read every image once and resize it to the model's input (``cv2.INTER_AREA``, as at run time).

    With ``decoys`` > 0 on a marker-removed variant, each frame first gets n ~ U{0..round(decoys·K)}
    decoys (:func:`decoy_mask`) painted by the same removal as the real markers, so that removal
    traces mark no keypoint: run-time frames have none (``default_rng(seed)``, fixed per dataset).
    With ``keep_masks`` on a marker-removed variant the marker masks are kept too, resized to S x S
    (nearest) and grown by one pixel, for :func:`refill_masks`. With ``occluded`` each frame's twin in
    ``occluded/`` (``datagen --occlusion on``: the same view with occluders over the arm) is read too.
    """
    data = Path(data)
    paths, xy, known, meta = load_samples(data, variant, labels)
    images = np.empty((len(paths), input_size, input_size, 3), np.uint8)
    remover = None
    target = decoy_remover_spec(meta, variant, decoy_removal) if decoys > 0 else "none"
    if target != "none":
        remover = load_remover(target)
    rng = np.random.default_rng([seed, 7])
    n_max = int(round(decoys * xy.shape[1]))
    masks = (np.zeros((len(paths), input_size, input_size), np.uint8)
             if keep_masks and is_marker_removed(meta, variant) else None)
    twins = np.empty_like(images) if occluded else None
    if occluded and not (data / "occluded").is_dir():
        raise TrainError(f"the recipe reads 3D-occluded twins and {data} has no occluded/ folder: make the data "
                         "with keyservo datagen --occlusion on, or pick a recipe without occluded_p")
    wh: tuple[int, int] | None = None
    it: Any = paths
    if progress:
        from tqdm import tqdm
        it = tqdm(paths, desc="load", unit="img", leave=False)
    for i, p in enumerate(it):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise TrainError(f"cannot read image {p}; re-run datagen for this frame or delete its label")
        if wh is None:
            wh = (img.shape[1], img.shape[0])
        elif (img.shape[1], img.shape[0]) != wh:
            raise TrainError(f"{p} is {img.shape[1]}x{img.shape[0]}, the others {wh[0]}x{wh[1]}; one size per dataset")
        markers = None
        if remover is not None or masks is not None:
            mpath = data / "masks" / p.name
            markers = cv2.imread(str(mpath), cv2.IMREAD_UNCHANGED)
            if markers is None:
                raise TrainError(f"decoys and refills need the marker masks: {mpath} is missing; pass "
                                 "--decoy-removal none --no-refill")
        if masks is not None and markers is not None:
            small = cv2.resize(markers, (input_size, input_size), interpolation=cv2.INTER_NEAREST)
            masks[i] = cv2.dilate(small, np.ones((3, 3), np.uint8))
        if remover is not None and markers is not None:
            mask = decoy_mask(markers, img, np.where(known[i][:, None], xy[i], np.nan),
                              int(rng.integers(0, n_max + 1)), rng)
            if mask.any():
                img = np.ascontiguousarray(remover(img, mask))
        images[i] = resize_input(img, input_size)
        if twins is not None:
            twin = cv2.imread(str(data / "occluded" / p.name), cv2.IMREAD_COLOR)
            if twin is None or twin.shape[:2] != img.shape[:2]:
                raise TrainError(f"{data / 'occluded' / p.name} is missing or not {wh[0]}x{wh[1]}; re-run datagen "
                                 "for this frame or delete its label")
            twins[i] = resize_input(twin, input_size)
    assert wh is not None
    xy = np.where(known[..., None], xy, np.nan)
    return TrainingSet(images, xy, known, wh, str(meta.get("profile", "")), meta, target, masks, twins)


# --------------------------------------------------------------------------------------------- augmentation


REFILLS = ("blur", "flat", "black", "telea")


def refill_masks(image: np.ndarray, markers: np.ndarray, p: float, rng: np.random.Generator) -> np.ndarray:
    """Repaint each marker's removal region (label i+1 of ``markers``) with chance ``p``, in one of four ways.

    ``blur`` (Gaussian, σ 2-4 px), ``flat`` (a grey in 150..255), ``black``, or ``telea`` (OpenCV's
    inpainting at this size). What lies inside a removal region then says nothing about the keypoint,
    so the network learns to place it from the arm around the region, the only part that looks the
    same at run time (where the region shows the arm itself).
    """
    ids = [int(i) for i in np.unique(markers) if i > 0]
    out = image
    for i in ids:
        if rng.random() >= p:
            continue
        region = markers == i
        how = REFILLS[int(rng.integers(len(REFILLS)))]
        if out is image:
            out = image.copy()
        if how == "blur":
            fill = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(2.0, 4.0)))
            out[region] = fill[region]
        elif how == "flat":
            out[region] = int(rng.integers(150, 256))
        elif how == "black":
            out[region] = 0
        else:
            out = telea(out, region.astype(np.uint8) * 255)
    return out


def jpeg_round_trip(f: np.ndarray, quality: int) -> np.ndarray:
    """``f`` (H, W, 3) float in [0, 1] encoded as JPEG at ``quality`` (1-100) and decoded again."""
    ok, buf = cv2.imencode(".jpg", np.round(f * 255.0).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise TrainError(f"JPEG encoding failed at quality {quality}")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR).astype(np.float32) * (1.0 / 255.0)


def shift_image(a: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """``a`` (H, W, ...) moved by (dx, dy) px, zero (False) where it moved in from outside."""
    h, w = a.shape[:2]
    out = np.zeros_like(a)
    out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = a[max(-dy, 0):h + min(-dy, 0),
                                                                  max(-dx, 0):w + min(-dx, 0)]
    return out


def augment(images: np.ndarray, xy: np.ndarray, known: np.ndarray, recipe: Recipe, image_wh: tuple[int, int],
            rng: np.random.Generator, masks: np.ndarray | None = None,
            occluded: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A float32 (B, S, S, 3) batch in [0, 1] and its labels (B, K, 2) frame px after the augmentations above.

    Labels that are not ``known`` stay NaN. With ``masks`` (B, S, S) marker-mask labels, the removal
    regions are first refilled (:func:`refill_masks`, chance ``recipe.refill_p`` each). With ``occluded``
    (B, S, S, 3) twins, a frame is read from its twin with chance ``recipe.occluded_p`` (and then gets no
    2D overlay).
    """
    b, s = images.shape[0], images.shape[1]
    out = np.zeros(images.shape, np.float32)
    labels = xy.copy()
    px = np.array([image_wh[0] / s, image_wh[1] / s])
    for i in range(b):
        img = images[i]
        twin = occluded is not None and recipe.occluded_p > 0 and rng.random() < recipe.occluded_p
        if twin:
            img = occluded[i]
        if masks is not None and recipe.refill_p > 0:
            img = refill_masks(img, masks[i], recipe.refill_p, rng)
        if recipe.shift_px > 0 and rng.random() < recipe.shift_p:
            dx, dy = (int(v) for v in rng.integers(-recipe.shift_px, recipe.shift_px + 1, size=2))
            img = shift_image(img, dx, dy)
            labels[i] += np.array([dx, dy]) * px
        if recipe.occlude_p > 0 and not twin and rng.random() < recipe.occlude_p:
            img = occlude(img, rng, labels[i][known[i]] / px)[0]   # hidden keypoints keep their labels
        f = img.astype(np.float32) * (1.0 / 255.0)
        if rng.random() < recipe.blur_p:
            f = cv2.GaussianBlur(f, (0, 0), float(rng.uniform(0.3, recipe.blur_sigma)))
        g = rng.uniform(1 - recipe.gain, 1 + recipe.gain)
        c = rng.uniform(1 - recipe.contrast, 1 + recipe.contrast)
        m = float(f.mean())
        ch = rng.uniform(1 - recipe.channel_gain, 1 + recipe.channel_gain, size=3).astype(np.float32)
        f = (g * c * (f - m) + g * m) * ch + rng.uniform(-recipe.bias, recipe.bias)
        if recipe.noise > 0:
            f += rng.normal(0.0, rng.uniform(0, recipe.noise), size=f.shape).astype(np.float32)
        f = np.clip(f, 0.0, 1.0)
        if recipe.jpeg_p > 0 and rng.random() < recipe.jpeg_p:
            f = jpeg_round_trip(f, int(rng.integers(recipe.jpeg_quality[0], recipe.jpeg_quality[1] + 1)))
        out[i] = f
    return out, labels
