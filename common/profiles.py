"""Rig profiles: a rig is data. One loader and one check for rig files; the built-in rigs are rig files too.

A profile names one robot-and-camera setup: the arm's MJCF, the joints it reports and the joints the
servo drives, the keypoints, the camera, the home pose, the goal box and the velocity limit. It is read
from a rig file (TOML, :func:`load_rig`); ``--profile`` takes a built-in name (the files in this
package's ``rigs/`` folder, :data:`PROFILES`) or a rig file's path (:func:`get_profile`). This module
does not need MuJoCo: the perception services read rigs too. The scene (:mod:`sim.scene`) checks a
rig against its MJCF with :func:`check_model`.

A rig file::

    name = "planar3"                 # names the run directories and the models folder (<name>/detector.pt)
    control = ["link1_mid", ...]     # the servo's features by keypoint name; the last is the end effector

    [arm]
    mjcf = "planar3.xml"             # relative to the rig file; pkg:PACKAGE/PATH is PATH in an installed package
    base = "world"                   # the body the arm is mounted on
    rename = {}                      # MJCF joint and body name prefix -> the name on the wire and in this file
                                     # (the first prefix that matches applies)
    decimate = []                    # binary-STL or OBJ mesh files, as the MJCF names them (globs), that the
                                     # renderer may thin (SceneSettings.mesh_reduction)

    [joints]
    reported = [...]                 # what robot/state carries, chain order
    active = [...]                   # what the servo drives (chain order); the others hold their home value
    home = [...]                     # rad, one per reported joint
    qdot_max = 0.5                   # rad/s, each joint
    out_of_plane = []                # joints that move keypoints out of the image plane (datagen's Phase II)

    [goal]                           # the random-goal box: [low, high] per active joint, absolute rad
    planar_joint1 = [0.0, 0.7]

    [camera]                         # MuJoCo camera, world frame: looks along -z, xyaxes = image right and up
    pos = [...]
    xyaxes = [...]
    fovy = 42.0                      # vertical field of view, degrees
    width = 480                      # image size, px (480 x 480 when left out)
    height = 480

    [[keypoints]]                    # keypoint i (== ArUco DICT_4X4_50 id i), in file order
    name = "link1_mid"
    body = "planar_link1"            # the body its plate is fixed to
    pos = [...]                      # the plate's front-face centre (the keypoint), body frame, m
    quat = [...]                     # plate frame in the body frame (w, x, y, z); +z faces the camera at home
    size = 0.08                      # side of the plate, white ring included, m

Every error is one :class:`ProfileError` line naming the file, the field and what to change.

Conventions: a plate is a 6x6-cell ArUco marker inside a one-cell white ring (8x8 cells in all);
``control`` holds keypoint indices and the feature vector is ``p = [x_c0, y_c0, x_c1, y_c1, ...]``;
``goal_low``/``goal_high`` are absolute joint angles, one per **active** joint.
"""

from __future__ import annotations

import importlib.resources
import importlib.util
import math
import os
import re
import tomllib
import types
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field, fields
from functools import lru_cache
from pathlib import Path
from typing import Any

from common.rig_toml import RigTable, TomlError, dumps
from common.settings import SettingsError

PKG = "pkg:"                         # pkg:PACKAGE/PATH names PATH inside the installed package PACKAGE
MAX_KEYPOINTS = 50                   # DICT_4X4_50
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


class ProfileError(SettingsError):
    """An unknown profile, an unreadable rig file, or a rig whose fields disagree (with its MJCF, too)."""


@dataclass(frozen=True)
class MarkerSpec:
    """One ArUco plate: ``id`` (== keypoint index), the body it is fixed to, its pose there, its side, its name."""

    id: int
    body: str
    pos: tuple[float, float, float]                      # front-face centre in the body frame (m)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # plate frame in the body frame
    size: float = 0.08                                   # side of the whole plate, white ring included (m)
    name: str = ""                                       # the link it sits on and where, e.g. "link4_elbow"


@dataclass(frozen=True)
class CameraSpec:
    """A fixed eye-to-hand pinhole camera (world frame) and its image size."""

    pos: tuple[float, float, float]
    xyaxes: tuple[float, float, float, float, float, float]
    fovy: float                                          # vertical field of view, degrees
    width: int = 480
    height: int = 480


@dataclass(frozen=True)
class ArmSpec:
    """Where the arm's model is and how the scene reads it (:func:`sim.scene.build_spec`)."""

    mjcf: str                                            # an absolute path, or pkg:PACKAGE/PATH
    base: str                                            # the body the arm is mounted on
    rename: tuple[tuple[str, str], ...] = ()             # (MJCF name prefix, name prefix on the wire)
    decimate: tuple[str, ...] = ()                       # mesh-file globs the renderer may thin


@dataclass(frozen=True)
class Profile:
    """One rig, as its file describes it (the field names of the file are in the module docstring)."""

    name: str
    arm: ArmSpec
    joints: tuple[str, ...]                              # reported, chain order
    active: tuple[str, ...]                              # driven, chain order
    markers: tuple[MarkerSpec, ...]
    control: tuple[int, ...]
    home: tuple[float, ...]
    goal_low: tuple[float, ...]                          # absolute, one per active joint (rad)
    goal_high: tuple[float, ...]
    qdot_max: float                                      # rad/s, per joint
    camera: CameraSpec
    out_of_plane: tuple[str, ...] = ()                   # datagen sweeps these in its Phase II only
    source: str = field(default="", compare=False)       # the rig file it was read from

    def __post_init__(self) -> None:
        problems = _problems(self)
        if problems:
            raise ProfileError(f"{self.where}: {problems[0]}")

    @property
    def where(self) -> str:
        """How errors name this rig: its file, else its name."""
        return f"rig file {self.source}" if self.source else f"profile {self.name!r}"

    @property
    def ref(self) -> str:
        """What ``--profile`` takes to mean this rig from any folder: its built-in name, or its file's absolute path."""
        return self.name if PROFILES.get(self.name) is self else self.source

    @property
    def marker_names(self) -> tuple[str, ...]:
        """Each keypoint's name (``kp<id>`` for a marker without one), by keypoint index."""
        return tuple(m.name or f"kp{m.id}" for m in self.markers)

    @property
    def control_names(self) -> tuple[str, ...]:
        """The names of the control keypoints, in feature order."""
        return tuple(self.marker_names[c] for c in self.control)

    def marker_index(self, name: str) -> int:
        """The keypoint index (== ArUco id) of the marker called ``name``."""
        if name not in self.marker_names:
            raise ProfileError(f"{self.where}: no marker called {name!r}; the markers are "
                               f"{', '.join(self.marker_names)}")
        return self.marker_names.index(name)

    @property
    def active_index(self) -> tuple[int, ...]:
        """Positions of the active joints within ``joints``."""
        return tuple(self.joints.index(j) for j in self.active)

    @property
    def home_active(self) -> tuple[float, ...]:
        return tuple(self.home[i] for i in self.active_index)


# --------------------------------------------------------------------------------------------- the one check


def _problems(p: Profile) -> list[str]:
    """What is wrong with ``p``, each as 'FIELD ...; what to change' in rig-file terms (first one raised)."""
    out = []
    if not _NAME.fullmatch(p.name):
        out.append(f"name {p.name!r} names folders: use letters, digits, '.', '_' and '-' only")
    if not p.arm.mjcf or not p.arm.base:
        out.append("arm.mjcf and arm.base must name the arm's MJCF file and the body it is mounted on")
    if not p.joints or len(set(p.joints)) != len(p.joints):
        out.append(f"joints.reported {list(p.joints)} must name each joint once; remove the repeats")
    order = [p.joints.index(j) for j in p.active if j in p.joints]
    if not p.active or len(order) != len(p.active):
        out.append(f"joints.active {list(p.active)} must be a non-empty subset of joints.reported {list(p.joints)}")
    elif order != sorted(set(order)):
        out.append(f"joints.active {list(p.active)}: list active joints once each, in chain order")
    if len(p.home) != len(p.joints):
        out.append(f"joints.home has {len(p.home)} values for {len(p.joints)} joints; give one per reported joint")
    if not (math.isfinite(p.qdot_max) and p.qdot_max > 0):
        out.append(f"joints.qdot_max {p.qdot_max} must be a positive number of rad/s")
    if any(j not in p.joints for j in p.out_of_plane):
        out.append(f"joints.out_of_plane {list(p.out_of_plane)} must name reported joints")
    if len(p.goal_low) != len(p.active) or len(p.goal_high) != len(p.active):
        out.append(f"goal needs one [low, high] per active joint ({', '.join(p.active)}); "
                   f"it has {len(p.goal_low)} lows and {len(p.goal_high)} highs")
    for j, lo, hi in zip(p.active, p.goal_low, p.goal_high):
        if not lo < hi:
            out.append(f"goal.{j} [{lo}, {hi}]: every goal low must be below its high")
    ids = [m.id for m in p.markers]
    if not ids or ids != list(range(len(ids))):
        out.append(f"keypoints: marker ids must be 0..K-1 in order, got {ids}")
    if len(ids) > MAX_KEYPOINTS:
        out.append(f"keypoints: {len(ids)} plates, but DICT_4X4_50 has only {MAX_KEYPOINTS} ids")
    for m in p.markers:
        if abs(sum(c * c for c in m.quat) - 1.0) > 1e-6:
            out.append(f"keypoints[{m.id}].quat {list(m.quat)} must be a unit quaternion (w, x, y, z)")
        if not m.size > 0:
            out.append(f"keypoints[{m.id}].size {m.size} must be a positive side in metres")
    named = [m.name for m in p.markers if m.name]
    if len(set(named)) != len(named):
        out.append(f"keypoints: names {named} repeat; name each keypoint once")
    if not p.control or len(set(p.control)) != len(p.control) or any(not 0 <= c < len(ids) for c in p.control):
        out.append(f"control {list(p.control)} must be distinct keypoints (ids 0..{len(ids) - 1})")
    c = p.camera
    if not (0 < c.fovy < 180):
        out.append(f"camera.fovy {c.fovy} must be a vertical field of view in (0, 180) degrees")
    if not all(isinstance(n, int) and 16 <= n <= 4096 for n in (c.width, c.height)):
        out.append(f"camera.width and camera.height ({c.width}x{c.height}) must be integers in 16..4096 px")
    x, y = c.xyaxes[:3], c.xyaxes[3:]
    cross = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
    if not all(map(math.isfinite, (*c.pos, *c.xyaxes))) or max(map(abs, cross)) < 1e-9:
        out.append(f"camera.xyaxes {list(c.xyaxes)} must be two non-parallel axes (image right, image up)")
    return out


def check_model(p: Profile, model: str, joints: Mapping[str, tuple[float, float] | None],
                bodies: Collection[str]) -> None:
    """The rig against its MJCF (:mod:`sim.scene` calls this; names as renamed by ``arm.rename``).

    ``joints`` maps each hinge or slide joint of the model to its range, or None when it is not limited;
    ``bodies`` names every body. Raises :class:`ProfileError` for a joint, base or keypoint body the model
    lacks, and for a goal box that leaves a joint's range.
    """
    def names(items: Collection[str]) -> str:
        return ", ".join(sorted(items)) or "none"

    for j in p.joints:
        if j not in joints:
            raise ProfileError(f"{p.where}: joints.reported {j!r} is not a hinge or slide joint of {model}; "
                               f"its joints are {names(joints)} (after arm.rename)")
    if p.arm.base not in bodies:
        raise ProfileError(f"{p.where}: arm.base {p.arm.base!r} is not a body of {model}; "
                           f"its bodies are {names(bodies)}")
    for m in p.markers:
        if m.body not in bodies:
            raise ProfileError(f"{p.where}: keypoints[{m.id}].body {m.body!r} is not a body of {model}; "
                               f"its bodies are {names(bodies)}")
    for j, lo, hi in zip(p.active, p.goal_low, p.goal_high):
        rng = joints[j]
        if rng is not None and (lo < rng[0] or hi > rng[1]):
            raise ProfileError(f"{p.where}: goal.{j} [{lo}, {hi}] leaves the joint's range [{rng[0]}, {rng[1]}]; "
                               "narrow it")


# --------------------------------------------------------------------------------------------- rig files


def package_file(ref: str, where: str = "") -> Path:
    """The path of ``pkg:PACKAGE/PATH`` (PATH inside the installed PACKAGE, which is not imported)."""
    top, _, rel = ref.removeprefix(PKG).partition("/")
    spec = importlib.util.find_spec(top) if top.isidentifier() else None
    if spec is None or not spec.submodule_search_locations:
        raise ProfileError(f"{where or ref}: {ref} names the package {top!r}, which is not installed; "
                           "install it (pip install ...) or give a file path")
    return Path(next(iter(spec.submodule_search_locations))) / rel


def load_rig(path: str | os.PathLike[str]) -> Profile:
    """The profile a rig file describes; :class:`ProfileError` (one line: file, field, fix) otherwise."""
    source = os.path.abspath(path)
    where = f"rig file {source}"
    try:
        data = tomllib.loads(Path(source).read_text())
    except OSError as exc:
        raise ProfileError(f"{where}: cannot read it ({exc.strerror}); give the path of a rig file (.toml)") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ProfileError(f"{where}: not a TOML file ({exc}); fix its syntax") from None
    try:
        return _profile(RigTable(data), source)
    except TomlError as exc:
        raise ProfileError(f"{where}: {exc}") from None


def _profile(top: RigTable, source: str) -> Profile:
    arm, joints, camera = top.table("arm"), top.table("joints"), top.table("camera")
    goal = top.table("goal")
    mjcf = arm.string("mjcf")
    if not mjcf.startswith(PKG):
        mjcf = os.path.normpath(os.path.join(os.path.dirname(source), mjcf))
    markers = []
    for i, kp in enumerate(top.tables("keypoints")):
        markers.append(MarkerSpec(i, kp.string("body"), kp.numbers("pos", 3), kp.numbers("quat", 4, (1.0, 0, 0, 0)),
                                  kp.number("size", 0.08), kp.string("name")))
    names = [m.name for m in markers]
    control = top.strings("control")
    unknown = [c for c in control if c not in names]
    if unknown:
        raise TomlError(f"control {unknown[0]!r} is not a keypoint; the keypoints are {', '.join(names)}")
    active = joints.strings("active")
    box = {j: goal.numbers(j, 2) for j in goal.keys()}
    values = dict(
        name=top.string("name"),
        arm=ArmSpec(mjcf, arm.string("base"), tuple(arm.string_map("rename", {}).items()),
                    arm.strings("decimate", ())),
        joints=joints.strings("reported"), active=active, markers=tuple(markers),
        control=tuple(names.index(c) for c in control), home=joints.numbers("home", None),
        goal_low=tuple(box[j][0] for j in active if j in box), goal_high=tuple(box[j][1] for j in active if j in box),
        qdot_max=joints.number("qdot_max"), out_of_plane=joints.strings("out_of_plane", ()),
        camera=CameraSpec(camera.numbers("pos", 3), camera.numbers("xyaxes", 6), camera.number("fovy"),
                          camera.integer("width", 480), camera.integer("height", 480)))
    top.finish()
    profile = Profile(**values, source=source)       # the one check of how the fields agree
    extra = [j for j in box if j not in active]
    if extra:
        raise TomlError(f"goal.{extra[0]} is not an active joint; remove it, or add it to joints.active")
    return profile


def dump_rig(p: Profile) -> str:
    """``p`` as a rig file's text (:func:`load_rig` reads it back equal; ``arm.mjcf`` as stored)."""
    doc: dict[str, Any] = {
        "name": p.name, "control": list(p.control_names),
        "arm": {"mjcf": p.arm.mjcf, "base": p.arm.base, "rename": dict(p.arm.rename), "decimate": list(p.arm.decimate)},
        "joints": {"reported": list(p.joints), "active": list(p.active), "home": list(p.home),
                   "qdot_max": p.qdot_max, "out_of_plane": list(p.out_of_plane)},
        "goal": {j: [lo, hi] for j, lo, hi in zip(p.active, p.goal_low, p.goal_high)},
        "camera": {f.name: _plain(getattr(p.camera, f.name)) for f in fields(CameraSpec)},
        "keypoints": [{"name": n, "body": m.body, "pos": list(m.pos), "quat": list(m.quat), "size": m.size}
                      for n, m in zip(p.marker_names, p.markers)],
    }
    return dumps(doc)


def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


# --------------------------------------------------------------------------------------------- lookup


def builtin_dir() -> Path:
    """The folder of the built-in rig files (package data of :mod:`common`)."""
    return Path(str(importlib.resources.files("common") / "rigs"))


PROFILES: Mapping[str, Profile] = types.MappingProxyType(
    {p.name: p for p in (load_rig(f) for f in sorted(builtin_dir().glob("*.toml")))})


@lru_cache(maxsize=64)
def _load_cached(path: str, mtime_ns: int, size: int) -> Profile:
    return load_rig(path)


def get_profile(ref: str) -> Profile:
    """The built-in profile called ``ref``, or the rig file at path ``ref`` (read again when it changes)."""
    if not isinstance(ref, str) or not ref:
        raise ProfileError(f"profile {ref!r}: give a built-in name ({', '.join(PROFILES)}) or a rig file's path")
    if ref in PROFILES:
        return PROFILES[ref]
    path = os.path.abspath(os.path.expanduser(ref))
    try:
        st = os.stat(path)
    except OSError:
        if ref.endswith(".toml") or os.sep in ref:
            raise ProfileError(f"rig file {path}: no such file; give a rig file's path or a built-in name "
                               f"({', '.join(PROFILES)})") from None
        raise ProfileError(f"unknown profile {ref!r}; choose one of {', '.join(PROFILES)}, "
                           "or give a rig file's path (.toml)") from None
    return _load_cached(path, st.st_mtime_ns, st.st_size)
