"""``keyservo datagen``: the paper's data-collection traversal in simulation, written as a keypoint dataset.

The arm follows the paper's traversal (velocity law, boustrophedon sweeps, Phase I and II, jitter
and re-draws: :mod:`keyservo.data.traversal`); frame ``i``'s state is a function of (profile,
settings, seed, i, N) only, which is what makes the run resumable.

Per frame, with markers on: render with markers (``raw/``), detect ArUco corners, label each
keypoint with the diagonal intersection of its quad, mask each detected quad scaled
``×mask_scale`` about that centre (``masks/``: 0 none, i+1 marker i), render the clean twin
(``clean/``), remove the markers from the raw render for ``images/`` (Telea, none, or a
``MODULE:FUNC`` inpainter: :mod:`keyservo.data.removal`) and record the truth and ``q`` in the
label (written last). Labelling: :mod:`keyservo.data.labels`. A marker that is not detected gets
``v = 0`` and is counted. With markers off the scene has no plates; ``images/`` is the plain render
and labels come from the truth (``v = 1`` inside the image and not hidden by the scene).
Folder layout and label format: :mod:`common.dataset` and docs/scenes-datasets.md.

**Randomised scenes.** ``--background room`` and ``--camera-jitter``, ``--light-jitter`` and
``--material-jitter on`` draw a new random scene (:mod:`sim.room`) for every group of
``--scene-every`` frames: frame ``i`` is rendered in the draw of ``default_rng([seed, i // scene_every,
SCENE_SEED_SALT])``, applied in place before its state is found, so a resumed run writes the same frames.
A draw whose camera admits no valid state for the frame (every plate inside the image, no contact) is
redrawn from ``[seed, i // scene_every, SCENE_SEED_SALT, r]``, r = 1..SCENE_REDRAWS - 1, and the group
keeps the redraw (the label's ``"scene"`` records ``"redraw": r``).
The raw render, its clean twin and the occluded render of a frame share that scene and camera; the
label records the draw (``"scene"``: camera pose and fov, lights, textures, distractors) and the truth
is the projection through that frame's camera. ArUco detections farther than ``ARUCO_GATE_PX`` from the
truth are dropped on any background but black (a texture can hold a marker-like pattern).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.dataset import (
    FRAME_ID_DIGITS,
    LABELS_DIR,
    META_FILE,
    DatasetError,
    atomic_write_bytes,
    frame_id,
    remove_stale_temps,
    write_image,
    write_label,
)
from common.profiles import PROFILES, get_profile
from common.settings import parse_settings
from keyservo.data.errors import DatagenError
from keyservo.data.labels import (
    ARUCO_QUAD_SHARE,
    aruco_labels,
    label_error_stats,
    marker_masks,
    plate_quads,
    read_labels,
    scale_quad,
    square_boxes,
    tight_box,
    undetected_counts,
)
from keyservo.data.removal import NET_TARGET, Remover, apply_remover, load_remover, parse_removal
from keyservo.data.traversal import Traversal, find_state

BBOX_MODES = ("auto", "square", "tight")
MASK_UNDETECTED = ("projected", "none")
MAX_FRAMES = 10**FRAME_ID_DIGITS - 1      # frame ids have FRAME_ID_DIGITS digits
MASK_SCALE_RANGE = (1.0, 4.0)             # marker mask / detected quad (the paper uses 1.45..1.6)
JITTER_RANGE = (0.0, 2.0)                 # jitter amplitude, in joint steps
IMAGE_SIDE_RANGE = (16, 4096)             # width and height, px
DEFAULT_REMOVAL_NAME = "net"              # the folder name of an unnamed MODULE:FUNC removal: removed_net/
OCCLUDER_POOL = 4                         # hidden 3D occluders the scene builds for --occlusion on
OCCLUSION_SEED_SALT = 99                  # third seed word of a frame's occlusion draws: default_rng([seed, i, 99])
ARM_PIXEL_LEVEL = 10                      # on black, a pixel of the clean render brighter than this is arm
SCENE_SEED_SALT = 23                      # third seed word of a frame group's scene draw: [seed, i // every, 23]
SCENE_REDRAWS = 5                         # scene draws tried for a frame before its state search gives up
ARUCO_GATE_PX = 6.0                       # off black, an ArUco centre this far from the truth is a false detection
ON_OFF = ("on", "off")
ARM_ANCHORS = 8                           # arm pixels drawn as occluder anchors besides the visible keypoints
_NAME_RE = re.compile(r"^[a-z0-9_]+$")


def _parse_removal(spec: str) -> tuple[str, str]:
    return parse_removal(spec, default_name=DEFAULT_REMOVAL_NAME)


@dataclass
class DatagenSettings:
    """Settings of one ``keyservo datagen`` run (the traversal math: :mod:`keyservo.data.traversal`)."""

    profile: str = field(default="panda-3j5kp", metadata={"help": "rig profile"})
    frames: int = field(default=1000, metadata={"help": "number of frames N"})
    out: str = field(default="", metadata={"help": "dataset folder DIR (required)"})
    seed: int = field(default=0, metadata={"help": "jitter seed (>= 0)"})
    markers: str = field(default="on", metadata={"help": "on: ArUco plates, masks, clean twins; off: markerless"})
    removal: str = field(default="telea", metadata={"help": "marker removal for images/: telea, none, MODULE:FUNC"})
    also_removed: str = field(default="", metadata={"help": "comma list of extra removals into "
                                                            "removed_<name>/, e.g. "
                                                            f"telea,net={NET_TARGET}"})
    mask_scale: float = field(default=1.5, metadata={"help": "marker mask = detected quad scaled about its centre"})
    mask_undetected: str = field(default="projected", metadata={
        "help": "projected: mask an undetected plate where the sim projects it (scaled alike); none: leave it"})
    res: int = field(default=10, metadata={"help": "traversal steps per joint range (paper's res)"})
    dt: float = field(default=0.2, metadata={"help": "seconds per traversal step (paper's dt)"})
    v_max: float = field(default=0.5, metadata={"help": "max joint speed, rad/s (paper's v_max)"})
    jitter: float = field(default=0.5, metadata={"help": "jitter amplitude as a share of one joint step"})
    phase1_share: float = field(default=0.5, metadata={"help": "share of frames in Phase I when there is a Phase II"})
    margin_px: float = field(default=2.0, metadata={"help": "plate corners must stay this far inside the image"})
    bbox: str = field(default="auto", metadata={"help": "auto (square when planar, tight when 3D), square, tight"})
    bb_size: float = field(default=20.0, metadata={"help": "side of the fixed square box, px"})
    occlusion: str = field(default="off", metadata={
        "help": "on: also write occluded/ (2D overlays or 3D occluder renders) and occluder_masks/ (markers off)"})
    render3d_share: float = field(default=0.4, metadata={"help": "share of occluded frames made with 3D occluders"})
    background: str = field(default="black", metadata={
        "help": "black|clutter|room|skimage:NAME|PATH (room: a new random room every --scene-every frames)"})
    camera_offset: str = field(default="", metadata={"help": "DX,DY,DZ,ROLL,PITCH,YAW (m, deg): the camera moved"})
    camera_jitter: str = field(default="off", metadata={"help": "on: a random camera pose and fov per scene draw"})
    light_jitter: str = field(default="off", metadata={
        "help": "on: 1..4 random lights and shadows per scene draw (always so with --background room)"})
    material_jitter: str = field(default="off", metadata={"help": "on: a random arm tint and specularity per draw"})
    scene_every: int = field(default=1, metadata={"help": "frames per random scene draw (room, jitters)"})
    occluder: str = field(default="none", metadata={"help": "none|small|large|moving (static scene occluders)"})
    width: int | None = field(default=None, metadata={"help": "image width, px (default: the rig camera's)"})
    height: int | None = field(default=None, metadata={"help": "image height, px (default: the rig camera's)"})
    quiet: bool = field(default=False, metadata={"help": "no progress bar"})

    def __post_init__(self) -> None:
        camera = get_profile(self.profile).camera   # ProfileError names the valid ones
        self.width = camera.width if self.width is None else self.width
        self.height = camera.height if self.height is None else self.height
        if not self.out:
            raise DatagenError("--out DIR is required (the dataset folder to write or resume)")
        if not 1 <= self.frames <= MAX_FRAMES:
            raise DatagenError(f"--frames must be in 1..{MAX_FRAMES}, got {self.frames}")
        if self.seed < 0:
            raise DatagenError(f"--seed must be >= 0, got {self.seed}")
        self._check_markers()
        self._check_traversal()
        self._check_scene()

    def _check_markers(self) -> None:
        if self.markers not in ("on", "off"):
            raise DatagenError(f"--markers {self.markers!r}: choose on or off")
        _parse_removal(self.removal)
        names = [n for n, _ in self.extra_removals()]
        if len(set(names)) != len(names):
            raise DatagenError(f"--also-removed names {names} repeat; name them NAME=MODULE:FUNC")
        for n in names:
            if not _NAME_RE.match(n):
                raise DatagenError(f"--also-removed name {n!r}: use lower-case letters, digits and _")
        if self.markers == "off" and self.also_removed:
            raise DatagenError("--also-removed needs --markers on (there is nothing to remove)")
        lo, hi = MASK_SCALE_RANGE
        if not (math.isfinite(self.mask_scale) and lo <= self.mask_scale <= hi):
            raise DatagenError(f"--mask-scale must be in [{lo:g}, {hi:g}], got {self.mask_scale} "
                               "(the paper uses 1.45..1.6)")
        if self.mask_undetected not in MASK_UNDETECTED:
            raise DatagenError(f"--mask-undetected: choose one of {', '.join(MASK_UNDETECTED)}")

    def _check_traversal(self) -> None:
        if self.res < 1:
            raise DatagenError(f"--res must be >= 1, got {self.res}")
        for name in ("dt", "v_max", "bb_size"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise DatagenError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
        lo, hi = JITTER_RANGE
        if not (math.isfinite(self.jitter) and lo <= self.jitter <= hi):
            raise DatagenError(f"--jitter must be in [{lo:g}, {hi:g}] joint steps, got {self.jitter}")
        if not 0 < self.phase1_share < 1:
            raise DatagenError(f"--phase1-share must be in (0, 1), got {self.phase1_share}")
        if not (math.isfinite(self.margin_px) and self.margin_px >= 0):
            raise DatagenError(f"--margin-px must be >= 0, got {self.margin_px}")
        if self.bbox not in BBOX_MODES:
            raise DatagenError(f"--bbox: choose one of {', '.join(BBOX_MODES)}")

    def _check_scene(self) -> None:
        lo, hi = IMAGE_SIDE_RANGE
        if not (lo <= self.width <= hi and lo <= self.height <= hi):
            raise DatagenError(f"--width/--height must be in {lo}..{hi}, got {self.width}x{self.height}")
        if self.occlusion not in ("on", "off"):
            raise DatagenError(f"--occlusion {self.occlusion!r}: choose on or off")
        if self.occlusion == "on" and self.occluder != "none":
            raise DatagenError("--occlusion on occludes each frame's twin with its own occluders: "
                               "use it with --occluder none")
        if not 0 <= self.render3d_share <= 1:
            raise DatagenError(f"--render3d-share must be in [0, 1], got {self.render3d_share}")
        from sim.scene import OCCLUDERS, check_background, parse_camera_offset
        check_background(self.background)
        parse_camera_offset(self.camera_offset)
        if self.occluder not in OCCLUDERS:
            raise DatagenError(f"--occluder {self.occluder!r}: choose one of {', '.join(OCCLUDERS)}")
        for name in ("camera_jitter", "light_jitter", "material_jitter"):
            if getattr(self, name) not in ON_OFF:
                raise DatagenError(f"--{name.replace('_', '-')} {getattr(self, name)!r}: choose on or off")
        if self.scene_every < 1:
            raise DatagenError(f"--scene-every must be >= 1 frame, got {self.scene_every}")

    def scene_settings(self, occluder_pool: int = 0) -> Any:
        """The :class:`sim.scene.SceneSettings` this run renders with."""
        from sim.scene import SceneSettings, parse_camera_offset
        return SceneSettings(profile=self.profile, width=self.width, height=self.height, markers=self.markers == "on",
                             background=self.background, occluder=self.occluder, occluder_pool=occluder_pool,
                             seed=self.seed, camera_offset=parse_camera_offset(self.camera_offset),
                             camera_jitter=self.camera_jitter == "on", light_jitter=self.light_jitter == "on",
                             material_jitter=self.material_jitter == "on")

    @property
    def randomized(self) -> bool:
        return self.background == "room" or "on" in (self.camera_jitter, self.light_jitter, self.material_jitter)

    def extra_removals(self) -> list[tuple[str, str]]:
        return [_parse_removal(s.strip()) for s in self.also_removed.split(",") if s.strip()]

    @property
    def tight_boxes(self) -> bool:
        if self.bbox == "auto":
            profile = get_profile(self.profile)
            return any(j in profile.active for j in profile.out_of_plane)
        return self.bbox == "tight"


# --------------------------------------------------------------------------------------------- frames


@dataclass
class FrameOutput:
    """Everything written for one frame: images by folder, and the label arrays."""

    images: dict[str, np.ndarray]
    xy: np.ndarray
    visible: np.ndarray
    bboxes: np.ndarray
    truth: np.ndarray
    q: np.ndarray
    phase: int
    attempt: int
    extra: dict[str, Any] = field(default_factory=dict)


def render_frame(scene: Any, detector: Any, s: DatagenSettings, removers: dict[str, Remover],
                 q: np.ndarray, phase: int, attempt: int) -> FrameOutput:
    """Render, detect, mask and remove markers for the scene's current state ``q``.

    ``removers`` maps an output folder (``images`` or ``removed_<name>``) to its marker remover.
    """
    truth = scene.truth()
    if s.markers == "off":
        return _markerless_frame(scene, s, truth, q, phase, attempt)
    hide = s.occlusion == "on"               # the occluders are for the occluded twin only (occlude_frame)
    raw = scene.render(markers=True, occluders=not hide)
    corners = detector.detect_corners(raw)
    if s.background != "black":
        from services.detect.aruco import diagonal_intersection
        corners = {k: c for k, c in corners.items()
                   if np.linalg.norm(diagonal_intersection(c) - truth[k]) <= ARUCO_GATE_PX}
    lab = aruco_labels(corners, len(truth), tight=s.tight_boxes, bb_size=s.bb_size, mask_scale=s.mask_scale)
    scaled = lab.mask_quads
    if s.mask_undetected == "projected" and not lab.visible.all():
        plates = plate_quads(scene, ARUCO_QUAD_SHARE)
        facing = scene.marker_facing()
        for mid in np.flatnonzero(~lab.visible):
            if facing[mid] > 0:
                scaled[int(mid)] = scale_quad(plates[mid], truth[mid], s.mask_scale)
    mask = marker_masks((s.height, s.width), scaled)
    images = {"raw": raw, "masks": mask, "clean": scene.render(markers=False, occluders=not hide)}
    for folder, fn in removers.items():
        images[folder] = apply_remover(fn, folder, raw, mask)
    return FrameOutput(images, lab.xy, lab.visible, lab.boxes, truth, q, phase, attempt)


def _markerless_frame(scene: Any, s: DatagenSettings, truth: np.ndarray, q: np.ndarray, phase: int,
                      attempt: int) -> FrameOutput:
    """The plain render, labelled with the truth (visible inside the image)."""
    images = {"images": scene.render(occluders=s.occlusion == "off")}
    w, h = s.width, s.height
    visible = (truth[:, 0] >= 0) & (truth[:, 0] <= w - 1) & (truth[:, 1] >= 0) & (truth[:, 1] <= h - 1)
    if s.background != "black":      # a room never hides a marker (sim.room); this says so if one did
        visible &= ~scene.marker_occluded(background=True)
    xy = truth.copy()
    quads = plate_quads(scene, ARUCO_QUAD_SHARE)
    boxes = np.array([tight_box(qd) for qd in quads]) if s.tight_boxes else square_boxes(xy, s.bb_size)
    return FrameOutput(images, xy, visible, boxes, truth, q, phase, attempt)


def occlude_frame(scene: Any, s: DatagenSettings, f: FrameOutput, i: int) -> None:
    """Add ``occluded/`` and ``occluder_masks/`` (255 where the occluder changed the image) to frame ``i``.

    The occluded twin is of the marker-free image (``clean/`` with markers on, else ``images/``), and the
    frame's labels hold for it. With probability ``render3d_share`` the scene's pool of 3D occluders is
    placed over the keypoints and rendered; otherwise 1..3 2D overlays of one kind
    (:mod:`keyservo.data.occlusion`) are pasted on the clean image, centred on keypoints or arm pixels. The
    choice and every draw come from ``default_rng([seed, i, OCCLUSION_SEED_SALT])``, so a resumed run writes
    the same frame.
    """
    from keyservo.data.occlusion import occlude

    rng = np.random.default_rng([s.seed, i, OCCLUSION_SEED_SALT])
    clean = f.images["clean" if s.markers == "on" else "images"]
    if s.background == "black":
        ys, xs = np.nonzero(clean.max(axis=2) > ARM_PIXEL_LEVEL)
        arm = np.column_stack([xs, ys])[rng.integers(len(xs), size=ARM_ANCHORS)] if len(xs) else np.empty((0, 2))
    else:
        arm = arm_anchors(scene, rng, ARM_ANCHORS)
    anchors = np.vstack([f.truth[f.visible], arm])
    if rng.random() < s.render3d_share:
        scene.randomize_occluders(rng, anchors)
        occluded, kind = scene.render(markers=False), "render3d"
        mask = np.abs(occluded.astype(np.int16) - clean).max(axis=2) > 0
    else:
        occluded, mask, kind = occlude(clean, rng, anchors)
    f.images["occluded"] = occluded
    f.images["occluder_masks"] = mask.astype(np.uint8) * 255
    f.extra["occlusion"] = kind
    f.extra["occluded_share"] = round(float(mask.mean()), 5)


def arm_anchors(scene: Any, rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2) px on the arm's centre line: projections of random points between consecutive origins of the
    bodies that carry the arm's visible geoms (on a non-black backdrop bright pixels are not the arm)."""
    from sim.model import ARM_VISUAL_GROUP

    m = scene.model
    bodies = sorted({int(b) for b in m.geom_bodyid[m.geom_group == ARM_VISUAL_GROUP] if b > 0})
    pts = scene.data.xpos[bodies]
    if len(pts) < 2:
        return np.empty((0, 2))
    k = rng.integers(len(pts) - 1, size=n)
    t = rng.random(n)[:, None]
    return scene.project(pts[k] * (1 - t) + pts[k + 1] * t)


def write_frame(out: Path, i: int, f: FrameOutput) -> None:
    """Write the frame's images, then its label (last, atomically: a label means a whole frame)."""
    fid = frame_id(i)
    for folder, img in f.images.items():
        write_image(out / folder / f"{fid}.png", img)
    write_label(out / LABELS_DIR / f"{fid}.json", frame_id=fid, image_rgb=f"images/{fid}.png",
                keypoints=f.xy, visible=f.visible, bboxes=f.bboxes, truth=f.truth, q=f.q,
                extra={"phase": f.phase, "attempt": f.attempt, **f.extra})


# --------------------------------------------------------------------------------------------- run


def output_folders(s: DatagenSettings) -> list[str]:
    occluded = ["occluded", "occluder_masks"] if s.occlusion == "on" else []
    if s.markers == "off":
        return ["images", *occluded]
    return ["images", "raw", "clean", "masks", *occluded] + [f"removed_{n}" for n, _ in s.extra_removals()]


def recipe(s: DatagenSettings, traversal: Traversal) -> dict[str, Any]:
    """The meta.json fields that fix every frame's content; a resumed run must match them."""
    rig = {} if s.profile in PROFILES else {"rig": traversal.profile.source}    # a rig file: where it was
    return {"profile": traversal.profile.name, **rig, "frames": s.frames, "seed": s.seed, "markers": s.markers,
            "mask_scale": s.mask_scale, "mask_undetected": s.mask_undetected if s.markers == "on" else None,
            "removal": s.removal if s.markers == "on" else "none",
            "traversal": {"res": s.res, "dt": s.dt, "v_max": s.v_max, "jitter": s.jitter,
                          "phase1_share": s.phase1_share, "margin_px": s.margin_px,
                          "phases": traversal.describe()},
            "bbox": "tight" if s.tight_boxes else "square", "bb_size": s.bb_size,
            "image_size": [s.width, s.height], "occlusion": s.occlusion,
            "render3d_share": s.render3d_share if s.occlusion == "on" else None,
            "background": s.background, "occluder": s.occluder, **scene_recipe(s)}


def scene_recipe(s: DatagenSettings) -> dict[str, Any]:
    """The scene options beyond today's (only those in use, so older datasets still resume): the camera
    offset, the randomisation (parts, group size, ranges, photograph pools) and an image backdrop's hash."""
    from sim.scene import NO_OFFSET, SKIMAGE_PREFIX, background_kind, parse_camera_offset

    out: dict[str, Any] = {}
    offset = parse_camera_offset(s.camera_offset)
    if offset != NO_OFFSET:
        out["camera_offset"] = list(offset)
    if s.randomized:
        from sim.room import DEFAULT_RANGES
        from sim.textures import HELD_OUT_PHOTOS
        out["randomize"] = {"room": s.background == "room", "camera": s.camera_jitter == "on",
                            "lights": s.background == "room" or s.light_jitter == "on",
                            "material": s.material_jitter == "on", "scene_every": s.scene_every,
                            "seed_salt": SCENE_SEED_SALT, "ranges": asdict(DEFAULT_RANGES),
                            "held_out_photos": list(HELD_OUT_PHOTOS)}
    if background_kind(s.background) == "image" and not s.background.startswith(SKIMAGE_PREFIX):
        out["background_sha256"] = hashlib.sha256(Path(s.background).read_bytes()).hexdigest()
    return json.loads(json.dumps(out))      # tuples as lists, as meta.json holds them


def _check_resume(out: Path, rec: dict[str, Any]) -> dict[str, Any]:
    path = out / META_FILE
    if not path.is_file():
        return {}
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError:
        raise DatagenError(f"{path} is malformed; delete it (the frames stay) or use a new --out") from None
    diff = [k for k, v in rec.items() if old.get(k) != v]
    if diff:
        k = diff[0]
        raise DatagenError(f"{out} was made with other settings ({k}: {old.get(k)!r}, now {rec[k]!r}); "
                           "use the same settings to resume, or a new --out")
    return old


def _frame_done(out: Path, fid: str, folders: list[str]) -> bool:
    return (out / LABELS_DIR / f"{fid}.json").is_file() and all((out / d / f"{fid}.png").is_file() for d in folders)


def load_removers(s: DatagenSettings) -> dict[str, Remover]:
    """Output folder → remover, for this run only: each distinct target is loaded once and owned by the run."""
    if s.markers != "on":
        return {}
    targets = {"images": _parse_removal(s.removal)[1]}
    targets.update({f"removed_{name}": target for name, target in s.extra_removals()})
    loaded: dict[str, Remover] = {}
    for target in targets.values():
        if target not in loaded:
            loaded[target] = load_remover(target)
    return {folder: loaded[target] for folder, target in targets.items()}


def _write_meta(out: Path, meta: dict[str, Any]) -> None:
    atomic_write_bytes(out / META_FILE, (json.dumps(meta, indent=1) + "\n").encode())


def draw_scene(scene: Any, seed: int, group: int, redraw: int) -> dict[str, Any]:
    """Apply the random scene of frame group ``group`` (try ``redraw``) to ``scene``; returns its summary."""
    words = [seed, group, SCENE_SEED_SALT] + ([redraw] if redraw else [])
    summary = scene.randomize(np.random.default_rng(words))
    return {**summary, "redraw": redraw} if redraw else summary


def place_arm(scene: Any, traversal: Traversal, s: DatagenSettings, i: int,
              drawn: tuple[int, dict[str, Any]] | None
              ) -> tuple[np.ndarray, int, int, tuple[int, dict[str, Any]] | None]:
    """(q, phase, attempt, drawn) of frame ``i``: its first valid state, redrawing the scene where none is.

    A randomised camera can leave no valid state (a plate outside the image in every candidate); the
    group's scene is then redrawn up to ``SCENE_REDRAWS - 1`` times before the frame fails.
    """
    redraws = SCENE_REDRAWS if drawn is not None else 1
    for r in range(redraws):
        try:
            return (*find_state(scene, traversal, i, s.margin_px), drawn)
        except DatagenError:
            if r == redraws - 1:
                raise
            drawn = drawn[0], draw_scene(scene, s.seed, drawn[0], r + 1)
    raise AssertionError("unreachable")  # pragma: no cover


def _generate(s: DatagenSettings, traversal: Traversal, removers: dict[str, Remover], out: Path,
              folders: list[str]) -> tuple[int, int, float]:
    """Write every frame not yet on disk; returns (written, skipped, seconds spent on the written ones)."""
    from tqdm import tqdm

    from services.detect.aruco import ArucoBackend
    from sim.scene import Scene

    written = skipped = 0
    t_work = 0.0
    scene = Scene(s.scene_settings(OCCLUDER_POOL if s.occlusion == "on" else 0))
    detector = ArucoBackend(len(traversal.profile.markers))
    drawn: tuple[int, dict[str, Any]] | None = None      # (group, summary) of the draw applied last
    bar = tqdm(total=s.frames, desc=f"datagen {traversal.profile.name}", unit="frame", disable=s.quiet, file=sys.stderr)
    try:
        for i in range(s.frames):
            if _frame_done(out, frame_id(i), folders):
                skipped += 1
            else:
                t0 = time.perf_counter()
                g = i // s.scene_every
                if s.randomized and (drawn is None or drawn[0] != g):
                    drawn = g, draw_scene(scene, s.seed, g, 0)
                q, phase, attempt, drawn = place_arm(scene, traversal, s, i, drawn)
                frame = render_frame(scene, detector, s, removers, q, phase, attempt)
                if drawn is not None:
                    frame.extra["scene"] = {"draw": drawn[0], **drawn[1]}
                if s.occlusion == "on":
                    occlude_frame(scene, s, frame, i)
                write_frame(out, i, frame)
                t_work += time.perf_counter() - t0
                written += 1
            bar.update(1)
            if written:
                bar.set_postfix(written=written, skipped=skipped, refresh=False)
    finally:
        bar.close()
        scene.close()
    return written, skipped, t_work


def run_datagen(s: DatagenSettings) -> dict[str, Any]:
    """Generate (or resume) the dataset ``s.out``; returns the summary (also in meta.json)."""
    traversal = Traversal.build(get_profile(s.profile), s)
    out = Path(s.out)
    rec = recipe(s, traversal)
    old = _check_resume(out, rec)
    removers = load_removers(s)
    folders = output_folders(s)
    variants = sorted(set(old.get("also_removed", [])) | {n for n, _ in s.extra_removals()})
    for d in [LABELS_DIR, *folders]:
        (out / d).mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out / d)
    meta = {**rec, "also_removed": variants, "complete": False}
    _write_meta(out, {**old, **meta})

    written, skipped, t_work = _generate(s, traversal, removers, out, folders)

    xy, visible, truth = read_labels(out, s.frames)
    summary: dict[str, Any] = {
        "frames_total": int(len(visible)), "written": written, "skipped": skipped,
        "s_per_frame": round(t_work / written, 4) if written else None,
        "undetected": undetected_counts(visible) if len(visible) else {},
        "label_error_px": (label_error_stats(xy, visible, truth)
                           if s.markers == "on" and truth is not None and len(visible) else None),
    }
    meta.update({"complete": int(len(visible)) == s.frames, "undetected": summary["undetected"],
                 "label_error_px": summary["label_error_px"],
                 "last_run": {k: summary[k] for k in ("written", "skipped", "s_per_frame")}})
    _write_meta(out, meta)
    return summary


def format_summary(s: DatagenSettings, summary: dict[str, Any]) -> str:
    lines = [f"keyservo datagen: {get_profile(s.profile).name} markers={s.markers} -> {s.out}",
             f"frames: {summary['written']} written, {summary['skipped']} skipped "
             f"({summary['frames_total']}/{s.frames} on disk)"
             + (f", {summary['s_per_frame']:.3f} s/frame" if summary["s_per_frame"] else "")]
    und = summary["undetected"]
    label = "undetected" if s.markers == "on" else "outside the image"
    lines.append(f"{label} per keypoint: " + (", ".join(f"kp{k}={v}" for k, v in und.items()) or "-")
                 + f" (total {sum(und.values())})")
    e = summary["label_error_px"]
    if e and e["n"]:
        lines.append(f"ArUco label error vs truth over {e['n']} keypoints: mean {e['mean']:.3f} px, "
                     f"median {e['median']:.3f}, p95 {e['p95']:.3f}, max {e['max']:.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    settings = parse_settings("keyservo datagen", __doc__.splitlines()[0], DatagenSettings, argv)
    from sim.scene import SceneError

    try:
        summary = run_datagen(settings)
    except (DatagenError, DatasetError, SceneError) as exc:
        print(f"keyservo datagen: error: {exc}", file=sys.stderr)
        return 2
    print(format_summary(settings, summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
