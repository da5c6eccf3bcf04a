"""``keyservo datagen``: the paper's data-collection traversal in simulation, written as a keypoint dataset.

Traversal (the paper's velocity law). Each swept joint ``j`` with range ``M_j = high_j − low_j``
(the profile's goal box) moves at ``v_j = min(M_j / (res·dt), v_max)``, i.e. by
``δ_j = v_j·dt`` per step, so it needs ``n_j = ⌈M_j / δ_j⌉`` steps (``= res`` unless ``v_max``
binds). The steps of all swept joints form a grid that a boustrophedon (lawnmower) path walks one
joint step at a time: the last joint in the chain sweeps fastest, and each digit reverses
direction whenever the prefix of slower digits has an odd index, so consecutive nodes always
differ by one step of one joint. Phase I sweeps the planar active joints (the others held at
home); Phase II (profiles whose active joints include ``panda_joint1``) sweeps joint 1 too. The
N frames are spread evenly along each phase's path (capture at a fixed rate) and interpolated
between nodes, then jittered by ``U(−jitter, jitter)·δ_j`` from ``default_rng([seed, i, attempt])``.
A state that collides (self or floor) or puts any plate corner within ``margin_px`` of the
image border is rejected and re-drawn at a path position moved by up to ``attempt`` strides.
Frame ``i``'s state is therefore a function of (profile, settings, seed, i, N) only, which is what
makes the run resumable.

Per frame, with markers on: render with markers (``raw/``), detect ArUco corners, label each
keypoint with the diagonal intersection of its quad, mask each detected quad scaled
``×mask_scale`` about that centre (``masks/``: 0 none, i+1 marker i), render the clean twin
(``clean/``), remove the markers from the raw render for ``images/`` (Telea, none, or a
``MODULE:FUNC`` inpainter) and record the truth and ``q`` in the label (written last). A marker
that is not detected gets ``v = 0`` and is counted. With markers off the scene has no plates;
``images/`` is the plain render and labels come from the truth (``v = 1`` inside the image).
Folder layout and label format: :mod:`common.dataset` and the README.
"""

from __future__ import annotations

import importlib
import json
import math
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np

from common.dataset import (
    LABELS_DIR,
    META_FILE,
    DatasetError,
    atomic_write_bytes,
    frame_id,
    parse_label,
    remove_stale_temps,
    write_image,
    write_label,
)
from common.profiles import Profile, get_profile
from common.settings import ArgumentParser, add_settings_args, settings_from_namespace

OUT_OF_PLANE_JOINTS = ("panda_joint1",)   # swept in Phase II only
BBOX_MODES = ("auto", "square", "tight")
MASK_UNDETECTED = ("projected", "none")
BUILTIN_REMOVALS = ("telea", "none")
ARUCO_QUAD_SHARE = 6 / 8                  # detected quad (black border) / whole plate (white ring included)
MAX_ATTEMPTS = 200
_NAME_RE = re.compile(r"^[a-z0-9_]+$")
_CALLABLE_RE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")

Remover = Callable[[np.ndarray, np.ndarray], np.ndarray]


class DatagenError(ValueError):
    """Bad datagen settings, an output folder made with other settings, or no valid state for a frame."""


def _parse_removal(spec: str, *, default_name: str) -> tuple[str, str]:
    """``telea`` | ``none`` | ``MODULE:FUNC`` | ``NAME=MODULE:FUNC`` → (name, target)."""
    name, _, target = spec.rpartition("=")
    if target in BUILTIN_REMOVALS:
        return name or target, target
    if not _CALLABLE_RE.match(target):
        raise DatagenError(f"marker removal {spec!r}: use telea, none, MODULE:FUNC or NAME=MODULE:FUNC "
                           "(e.g. net=keyservo.data.marker_removal:remove_markers)")
    return name or default_name, target


@dataclass
class DatagenSettings:
    """Settings of one ``keyservo datagen`` run (see the module docstring for the math)."""

    profile: str = field(default="panda-3j5kp", metadata={"help": "rig profile"})
    frames: int = field(default=1000, metadata={"help": "number of frames N"})
    out: str = field(default="", metadata={"help": "dataset folder DIR (required)"})
    seed: int = field(default=0, metadata={"help": "jitter seed (>= 0)"})
    markers: str = field(default="on", metadata={"help": "on: ArUco plates, masks, clean twins; off: markerless"})
    removal: str = field(default="telea", metadata={"help": "marker removal for images/: telea, none, MODULE:FUNC"})
    also_removed: str = field(default="", metadata={"help": "comma list of extra removals into "
                                                            "removed_<name>/, e.g. "
                                                            "telea,net=keyservo.data.marker_removal:remove_markers"})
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
    background: str = field(default="black", metadata={"help": "black|clutter"})
    occluder: str = field(default="none", metadata={"help": "none|small|large|moving (static scene occluders)"})
    width: int = 480
    height: int = 480
    quiet: bool = field(default=False, metadata={"help": "no progress bar"})

    def __post_init__(self) -> None:
        get_profile(self.profile)   # ProfileError names the valid ones
        if not self.out:
            raise DatagenError("--out DIR is required (the dataset folder to write or resume)")
        if not 1 <= self.frames < 10**6:
            raise DatagenError(f"--frames must be in 1..999999, got {self.frames}")
        if self.seed < 0:
            raise DatagenError(f"--seed must be >= 0, got {self.seed}")
        if self.markers not in ("on", "off"):
            raise DatagenError(f"--markers {self.markers!r}: choose on or off")
        _parse_removal(self.removal, default_name="net")
        names = [n for n, _ in self.extra_removals()]
        if len(set(names)) != len(names):
            raise DatagenError(f"--also-removed names {names} repeat; name them NAME=MODULE:FUNC")
        for n in names:
            if not _NAME_RE.match(n):
                raise DatagenError(f"--also-removed name {n!r}: use lower-case letters, digits and _")
        if self.markers == "off" and self.also_removed:
            raise DatagenError("--also-removed needs --markers on (there is nothing to remove)")
        if not (math.isfinite(self.mask_scale) and 1.0 <= self.mask_scale <= 4.0):
            raise DatagenError(f"--mask-scale must be in [1, 4], got {self.mask_scale} (the paper uses 1.45..1.6)")
        if self.mask_undetected not in MASK_UNDETECTED:
            raise DatagenError(f"--mask-undetected: choose one of {', '.join(MASK_UNDETECTED)}")
        if self.res < 1:
            raise DatagenError(f"--res must be >= 1, got {self.res}")
        for name in ("dt", "v_max", "bb_size"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise DatagenError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
        if not (math.isfinite(self.jitter) and 0 <= self.jitter <= 2):
            raise DatagenError(f"--jitter must be in [0, 2] joint steps, got {self.jitter}")
        if not 0 < self.phase1_share < 1:
            raise DatagenError(f"--phase1-share must be in (0, 1), got {self.phase1_share}")
        if not (math.isfinite(self.margin_px) and self.margin_px >= 0):
            raise DatagenError(f"--margin-px must be >= 0, got {self.margin_px}")
        if self.bbox not in BBOX_MODES:
            raise DatagenError(f"--bbox: choose one of {', '.join(BBOX_MODES)}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise DatagenError(f"--width/--height must be in 16..4096, got {self.width}x{self.height}")
        if self.occlusion not in ("on", "off"):
            raise DatagenError(f"--occlusion {self.occlusion!r}: choose on or off")
        if self.occlusion == "on" and (self.markers != "off" or self.occluder != "none"):
            raise DatagenError("--occlusion on occludes marker-free frames with its own occluders: "
                               "use it with --markers off and --occluder none")
        if not 0 <= self.render3d_share <= 1:
            raise DatagenError(f"--render3d-share must be in [0, 1], got {self.render3d_share}")
        from common.scene import BACKGROUNDS, OCCLUDERS
        if self.background not in BACKGROUNDS:
            raise DatagenError(f"--background {self.background!r}: choose one of {', '.join(BACKGROUNDS)}")
        if self.occluder not in OCCLUDERS:
            raise DatagenError(f"--occluder {self.occluder!r}: choose one of {', '.join(OCCLUDERS)}")

    def extra_removals(self) -> list[tuple[str, str]]:
        return [_parse_removal(s.strip(), default_name="net") for s in self.also_removed.split(",") if s.strip()]

    @property
    def tight_boxes(self) -> bool:
        if self.bbox == "auto":
            return any(j in get_profile(self.profile).active for j in OUT_OF_PLANE_JOINTS)
        return self.bbox == "tight"


# --------------------------------------------------------------------------------------------- traversal


def joint_speeds(ranges: np.ndarray, res: int, dt: float, v_max: float) -> np.ndarray:
    """The paper's velocity law ``v_j = min(M_j / (res·dt), v_max)`` (rad/s)."""
    return np.minimum(np.asarray(ranges, float) / (res * dt), v_max)


@dataclass(frozen=True)
class Sweep:
    """A boustrophedon over the box ``low..high`` of the joints at ``index`` (outer → inner)."""

    index: tuple[int, ...]       # positions in profile.joints, chain order (the last sweeps fastest)
    low: tuple[float, ...]
    high: tuple[float, ...]
    steps: tuple[int, ...]       # n_j intervals per joint

    @classmethod
    def build(cls, profile: Profile, joints: tuple[str, ...], res: int, dt: float, v_max: float) -> Sweep:
        pos = [profile.active.index(j) for j in joints]
        low = np.array([profile.goal_low[p] for p in pos])
        high = np.array([profile.goal_high[p] for p in pos])
        delta = joint_speeds(high - low, res, dt, v_max) * dt
        steps = np.ceil((high - low) / delta - 1e-9).astype(int)
        return cls(tuple(profile.joints.index(j) for j in joints), tuple(map(float, low)), tuple(map(float, high)),
                   tuple(int(n) for n in steps))

    @property
    def step(self) -> np.ndarray:
        """Joint increment of one grid step (rad), ``M_j / n_j <= v_j·dt``."""
        return (np.asarray(self.high) - np.asarray(self.low)) / np.asarray(self.steps)

    @property
    def nodes(self) -> int:
        return int(np.prod(np.asarray(self.steps) + 1))

    def node(self, k: int) -> np.ndarray:
        """Grid digits of path node ``k``: digit j counts up when the prefix index before it is even."""
        radix = np.asarray(self.steps) + 1
        digits = np.zeros(len(radix), int)
        for j in range(len(radix)):
            block = int(np.prod(radix[j + 1:]))
            prefix = k // (block * radix[j])         # index along the path of the slower digits
            a = (k // block) % radix[j]
            digits[j] = radix[j] - 1 - a if prefix % 2 else a
        return digits

    def point(self, s: float) -> np.ndarray:
        """Joint values at path parameter ``s`` in ``[0, nodes − 1]`` (linear between nodes)."""
        s = min(max(float(s), 0.0), self.nodes - 1.0)
        k = int(math.floor(s))
        a = self.node(k).astype(float)
        if k + 1 < self.nodes and s > k:
            a += (s - k) * (self.node(k + 1) - a)
        return np.asarray(self.low) + a * self.step


@dataclass(frozen=True)
class Traversal:
    """Phase I (and Phase II) sweeps, and where frame ``i`` of ``n_frames`` sits on them."""

    profile: Profile
    phases: tuple[Sweep, ...]
    n_frames: int
    seed: int
    jitter: float
    phase1_share: float

    @classmethod
    def build(cls, profile: Profile, s: DatagenSettings) -> Traversal:
        planar = tuple(j for j in profile.active if j not in OUT_OF_PLANE_JOINTS)
        if not planar:
            raise DatagenError(f"profile {profile.name} has no planar active joint to sweep in Phase I")
        phases = [Sweep.build(profile, planar, s.res, s.dt, s.v_max)]
        if len(planar) < len(profile.active):
            phases.append(Sweep.build(profile, profile.active, s.res, s.dt, s.v_max))
        return cls(profile, tuple(phases), s.frames, s.seed, s.jitter, s.phase1_share)

    @property
    def phase_frames(self) -> tuple[int, ...]:
        n = self.n_frames
        if len(self.phases) == 1 or n < 2:
            return (n,) + (0,) * (len(self.phases) - 1)
        n1 = min(max(round(n * self.phase1_share), 1), n - 1)
        return (n1, n - n1)

    def locate(self, i: int) -> tuple[int, float, float]:
        """(phase 0|1, path parameter s, stride between consecutive frames) of frame ``i``."""
        if not 0 <= i < self.n_frames:
            raise DatagenError(f"frame {i} is outside 0..{self.n_frames - 1}")
        start = 0
        for p, (sweep, n) in enumerate(zip(self.phases, self.phase_frames)):
            if i < start + n:
                stride = (sweep.nodes - 1) / max(n - 1, 1)
                return p, (i - start) * stride, stride
            start += n
        raise AssertionError("unreachable")  # pragma: no cover

    def candidate(self, i: int, attempt: int = 0) -> tuple[np.ndarray, int]:
        """(q over profile.joints, phase) of try ``attempt`` for frame ``i``; deterministic."""
        phase, s, stride = self.locate(i)
        sweep = self.phases[phase]
        rng = np.random.default_rng([self.seed, i, attempt])
        if attempt > 0:
            s += rng.uniform(-1.0, 1.0) * attempt * max(stride, 1.0)
        qs = sweep.point(s) + rng.uniform(-1.0, 1.0, len(sweep.index)) * self.jitter * sweep.step
        q = np.asarray(self.profile.home, float).copy()
        q[list(sweep.index)] = np.clip(qs, sweep.low, sweep.high)
        return q, phase + 1

    def describe(self) -> list[dict[str, Any]]:
        out = []
        for p, (sweep, n) in enumerate(zip(self.phases, self.phase_frames)):
            names = [self.profile.joints[k] for k in sweep.index]
            out.append({"phase": p + 1, "frames": n, "joints": names, "steps": list(sweep.steps),
                        "step_rad": np.round(sweep.step, 6).tolist(), "nodes": sweep.nodes})
        return out


# --------------------------------------------------------------------------------------------- geometry


def plate_quads(scene: Any, share: float = 1.0) -> np.ndarray:
    """(K, 4, 2) px: each plate's corners (the whole plate scaled by ``share`` about its centre)."""
    quads = []
    for m in scene.profile.markers:
        sid = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, f"kp{m.id}")
        rot = scene.data.site_xmat[sid].reshape(3, 3)
        h = share * m.size / 2
        local = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        quads.append(scene.project(scene.data.site_xpos[sid] + local @ rot.T))
    return np.asarray(quads)


def state_ok(scene: Any, margin_px: float) -> bool:
    """No contact, and every plate corner at least ``margin_px`` inside the image."""
    if scene.in_collision():
        return False
    uv = plate_quads(scene).reshape(-1, 2)
    w, h = scene.settings.width, scene.settings.height
    return bool(((uv[:, 0] >= margin_px) & (uv[:, 0] <= w - 1 - margin_px) &
                 (uv[:, 1] >= margin_px) & (uv[:, 1] <= h - 1 - margin_px)).all())


def find_state(scene: Any, traversal: Traversal, i: int, margin_px: float) -> tuple[np.ndarray, int, int]:
    """(q, phase, attempt) of the first valid candidate of frame ``i``; the scene is left in that state."""
    for attempt in range(MAX_ATTEMPTS):
        q, phase = traversal.candidate(i, attempt)
        scene.set_q(q)
        if state_ok(scene, margin_px):
            return q, phase, attempt
    raise DatagenError(f"frame {i}: no state without contact and with every plate inside the image in "
                       f"{MAX_ATTEMPTS} tries; lower --margin-px or check the profile's goal box")


def scale_quad(quad: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    """``centre + scale·(corner − centre)`` for each corner of a (4, 2) quad."""
    return centre + scale * (np.asarray(quad, float) - centre)


def marker_masks(shape: tuple[int, int], quads: dict[int, np.ndarray]) -> np.ndarray:
    """(H, W) uint8 label image: 0 = no marker, i + 1 inside the (already scaled) quad of marker i."""
    mask = np.zeros(shape, np.uint8)
    for i in sorted(quads):
        pts = np.round(np.asarray(quads[i], float) * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillConvexPoly(mask, pts, i + 1, lineType=cv2.LINE_8, shift=4)
    return mask


def square_boxes(xy: np.ndarray, size: float) -> np.ndarray:
    """(K, 4): ``[x − size/2, y − size/2, x + size/2, y + size/2]`` (the paper's planar boxes)."""
    xy = np.asarray(xy, float)
    return np.hstack([xy - size / 2, xy + size / 2])


def tight_box(quad: np.ndarray) -> np.ndarray:
    """(4,): the axis-aligned box ``[x_min, y_min, x_max, y_max]`` around a quad (the paper's 3D boxes)."""
    q = np.asarray(quad, float)
    return np.concatenate([q.min(axis=0), q.max(axis=0)])


# --------------------------------------------------------------------------------------------- removal


def telea(image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """OpenCV's Telea inpainting, radius 3, inside ``mask > 0``."""
    return cv2.inpaint(image_bgr, (mask > 0).astype(np.uint8) * 255, 3, cv2.INPAINT_TELEA)


def no_removal(image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return image_bgr


MOVED_MODULES = {"keyservo.marker_inpaint": "keyservo.data.marker_removal"}  # old MODULE:FUNC names in model cards


def load_remover(target: str) -> Remover:
    """``telea``, ``none`` or ``MODULE:FUNC``: a callable ``(image_bgr, mask_uint8) -> image_bgr``."""
    if target == "telea":
        return telea
    if target == "none":
        return no_removal
    module, _, func = target.partition(":")
    module = MOVED_MODULES.get(module, module)
    try:
        fn = getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError) as exc:
        raise DatagenError(f"marker removal {target!r}: cannot load it ({exc}); "
                           "check the module path or use --removal telea") from None
    if not callable(fn):
        raise DatagenError(f"marker removal {target!r} is not callable")
    return fn


def apply_remover(fn: Remover, name: str, raw: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Run ``fn`` on ``raw`` with the binary union mask (0/255) and check what comes back."""
    try:
        out = np.asarray(fn(raw.copy(), (mask > 0).astype(np.uint8) * 255))
    except (ValueError, OSError) as exc:       # e.g. the inpainter's weights are missing
        raise DatagenError(f"marker removal {name!r} failed: {exc}") from exc
    if out.shape != raw.shape or out.dtype != np.uint8:
        raise DatagenError(f"marker removal {name!r} returned {out.dtype} {out.shape}; "
                           f"it must return uint8 BGR {raw.shape}")
    return out


# --------------------------------------------------------------------------------------------- statistics


def undetected_counts(visible: np.ndarray) -> dict[str, int]:
    """Per keypoint id, the number of frames where it is not visible. ``visible`` is (F, K) bool."""
    v = np.asarray(visible, bool)
    if v.ndim != 2:
        raise DatagenError(f"visible must be (frames, keypoints), got shape {v.shape}")
    return {str(k): int((~v[:, k]).sum()) for k in range(v.shape[1])}


def label_error_stats(xy: np.ndarray, visible: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """‖label − truth‖ (px) over visible keypoints: n, mean, median, p95, max, and the mean per keypoint.

    ``xy`` and ``truth`` are (F, K, 2), ``visible`` (F, K).
    """
    xy, truth, v = np.asarray(xy, float), np.asarray(truth, float), np.asarray(visible, bool)
    err = np.linalg.norm(xy - truth, axis=-1)
    e = err[v]
    if e.size == 0:
        return {"n": 0, "mean": None, "median": None, "p95": None, "max": None, "per_keypoint_mean": {}}
    per = {str(k): (round(float(err[v[:, k], k].mean()), 4) if v[:, k].any() else None) for k in range(v.shape[1])}
    return {"n": int(e.size), "mean": round(float(e.mean()), 4), "median": round(float(np.median(e)), 4),
            "p95": round(float(np.percentile(e, 95)), 4), "max": round(float(e.max()), 4),
            "per_keypoint_mean": per}


def read_labels(out: Path, n_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(xy (F, K, 2), visible (F, K), truth (F, K, 2) | None) of the label files of frames 0..n−1 present."""
    xs, vs, ts = [], [], []
    for i in range(n_frames):
        path = out / LABELS_DIR / f"{frame_id(i)}.json"
        if not path.is_file():
            continue
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{path}: malformed JSON ({exc})") from None
        xy, vis, _, truth = parse_label(path, data)
        xs.append(xy)
        vs.append(vis)
        ts.append(truth)
    if not xs:
        return np.zeros((0, 0, 2)), np.zeros((0, 0), bool), None
    truth_arr = None if any(t is None for t in ts) else np.asarray(ts)
    return np.asarray(xs), np.asarray(vs), truth_arr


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
    from services.detect.aruco import diagonal_intersection

    truth = scene.truth()
    k = len(truth)
    images: dict[str, np.ndarray] = {}
    if s.markers == "off":
        images["images"] = scene.render(occluders=s.occlusion == "off")
        w, h = s.width, s.height
        visible = (truth[:, 0] >= 0) & (truth[:, 0] <= w - 1) & (truth[:, 1] >= 0) & (truth[:, 1] <= h - 1)
        xy = truth.copy()
        quads = plate_quads(scene, ARUCO_QUAD_SHARE)
        boxes = np.array([tight_box(qd) for qd in quads]) if s.tight_boxes else square_boxes(xy, s.bb_size)
        return FrameOutput(images, xy, visible, boxes, truth, q, phase, attempt)

    raw = scene.render(markers=True)
    corners = detector.detect_corners(raw)
    xy = np.zeros((k, 2))
    visible = np.zeros(k, bool)
    boxes = np.zeros((k, 4))
    scaled: dict[int, np.ndarray] = {}
    for mid, quad in corners.items():
        c = diagonal_intersection(quad)
        xy[mid], visible[mid] = c, True
        boxes[mid] = tight_box(quad) if s.tight_boxes else square_boxes(c[None], s.bb_size)[0]
        scaled[mid] = scale_quad(quad, c, s.mask_scale)
    if s.mask_undetected == "projected" and not visible.all():
        plates = plate_quads(scene, ARUCO_QUAD_SHARE)
        facing = scene.marker_facing()
        for mid in np.flatnonzero(~visible):
            if facing[mid] > 0:
                scaled[int(mid)] = scale_quad(plates[mid], truth[mid], s.mask_scale)
    mask = marker_masks((s.height, s.width), scaled)
    images["raw"] = raw
    images["masks"] = mask
    images["clean"] = scene.render(markers=False)
    for folder, fn in removers.items():
        images[folder] = apply_remover(fn, folder, raw, mask)
    return FrameOutput(images, xy, visible, boxes, truth, q, phase, attempt)


def occlude_frame(scene: Any, s: DatagenSettings, f: FrameOutput, i: int) -> None:
    """Add ``occluded/`` and ``occluder_masks/`` (255 where the occluder changed the image) to frame ``i``.

    With probability ``render3d_share`` the scene's pool of 3D occluders is placed over the keypoints
    and rendered; otherwise 1..3 2D overlays of one kind (:mod:`keyservo.data.occlusion`) are pasted on
    the clean image, centred on keypoints or arm pixels. The choice and every draw come from
    ``default_rng([seed, i, 99])``, so a resumed run writes the same frame.
    """
    from keyservo.data.occlusion import occlude

    rng = np.random.default_rng([s.seed, i, 99])
    clean = f.images["images"]
    ys, xs = np.nonzero(clean.max(axis=2) > 10)
    arm = np.column_stack([xs, ys])[rng.integers(len(xs), size=8)] if len(xs) else np.empty((0, 2))
    anchors = np.vstack([f.truth[f.visible], arm])
    if rng.random() < s.render3d_share:
        scene.randomize_occluders(rng, anchors)
        occluded, kind = scene.render(), "render3d"
        mask = np.abs(occluded.astype(np.int16) - clean).max(axis=2) > 0
    else:
        occluded, mask, kind = occlude(clean, rng, anchors)
    f.images["occluded"] = occluded
    f.images["occluder_masks"] = mask.astype(np.uint8) * 255
    f.extra["occlusion"] = kind
    f.extra["occluded_share"] = round(float(mask.mean()), 5)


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
    if s.markers == "off":
        return ["images"] + (["occluded", "occluder_masks"] if s.occlusion == "on" else [])
    return ["images", "raw", "clean", "masks"] + [f"removed_{n}" for n, _ in s.extra_removals()]


def recipe(s: DatagenSettings, traversal: Traversal) -> dict[str, Any]:
    """The meta.json fields that fix every frame's content; a resumed run must match them."""
    return {"profile": s.profile, "frames": s.frames, "seed": s.seed, "markers": s.markers,
            "mask_scale": s.mask_scale, "mask_undetected": s.mask_undetected if s.markers == "on" else None,
            "removal": s.removal if s.markers == "on" else "none",
            "traversal": {"res": s.res, "dt": s.dt, "v_max": s.v_max, "jitter": s.jitter,
                          "phase1_share": s.phase1_share, "margin_px": s.margin_px,
                          "phases": traversal.describe()},
            "bbox": "tight" if s.tight_boxes else "square", "bb_size": s.bb_size,
            "image_size": [s.width, s.height], "occlusion": s.occlusion,
            "render3d_share": s.render3d_share if s.occlusion == "on" else None,
            "background": s.background, "occluder": s.occluder}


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


def run_datagen(s: DatagenSettings) -> dict[str, Any]:
    """Generate (or resume) the dataset ``s.out``; returns the summary (also in meta.json)."""
    from tqdm import tqdm

    from common.scene import Scene, SceneSettings
    from services.detect.aruco import ArucoBackend

    profile = get_profile(s.profile)
    traversal = Traversal.build(profile, s)
    out = Path(s.out)
    rec = recipe(s, traversal)
    old = _check_resume(out, rec)
    removers: dict[str, Remover] = {}
    if s.markers == "on":
        removers["images"] = load_remover(_parse_removal(s.removal, default_name="net")[1])
        for name, target in s.extra_removals():
            removers[f"removed_{name}"] = load_remover(target)
    folders = output_folders(s)
    variants = sorted(set(old.get("also_removed", [])) | {n for n, _ in s.extra_removals()})
    for d in [LABELS_DIR, *folders]:
        (out / d).mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out / d)
    meta = {**rec, "also_removed": variants, "complete": False}
    atomic_write_bytes(out / META_FILE, (json.dumps({**old, **meta}, indent=1) + "\n").encode())

    written = skipped = 0
    t_work = 0.0
    scene = Scene(SceneSettings(profile=s.profile, width=s.width, height=s.height, markers=s.markers == "on",
                                background=s.background, occluder=s.occluder,
                                occluder_pool=4 if s.occlusion == "on" else 0, seed=s.seed))
    detector = ArucoBackend(len(profile.markers))
    bar = tqdm(total=s.frames, desc=f"datagen {s.profile}", unit="frame", disable=s.quiet, file=sys.stderr)
    try:
        for i in range(s.frames):
            fid = frame_id(i)
            if _frame_done(out, fid, folders):
                skipped += 1
            else:
                t0 = time.perf_counter()
                q, phase, attempt = find_state(scene, traversal, i, s.margin_px)
                frame = render_frame(scene, detector, s, removers, q, phase, attempt)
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
    atomic_write_bytes(out / META_FILE, (json.dumps(meta, indent=1) + "\n").encode())
    return summary


def format_summary(s: DatagenSettings, summary: dict[str, Any]) -> str:
    lines = [f"keyservo datagen: {s.profile} markers={s.markers} -> {s.out}",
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
    parser = ArgumentParser(prog="keyservo datagen", description=__doc__.splitlines()[0])
    add_settings_args(parser, DatagenSettings)
    args = parser.parse_args(argv)
    try:
        settings = settings_from_namespace(args, DatagenSettings)
    except ValueError as exc:
        parser.exit(2, f"keyservo datagen: error: {exc}\n")
    from common.scene import SceneError

    try:
        summary = run_datagen(settings)
    except (DatagenError, DatasetError, SceneError) as exc:
        parser.exit(2, f"keyservo datagen: error: {exc}\n")
    print(format_summary(settings, summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())

