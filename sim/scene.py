"""The simulated rig: arm model, ArUco plates, a fixed side camera, an offscreen renderer, truth.

The model is assembled with :class:`mujoco.MjSpec` from a rig (:mod:`common.profiles`): the MJCF file
the rig names (:func:`arm_spec`: ``pkg:`` includes and asset folders resolved, joints and bodies
renamed by ``arm.rename``, every joint the rig does not report removed, so a gripper is rigid), plus an
invisible collision floor at z = 0, a camera ``"cam"``, two lights plus the headlight, and one site
``kp<i>`` per keypoint at its plate's front-face centre. With ``markers=True`` each site carries a thin,
visual-only box (contype = conaffinity = 0, mass 0) textured with the DICT_4X4_50 marker ``i`` inside a
one-cell white ring. The camera's name, the render groups and the light colours are
:mod:`sim.model`'s, which the room and the envelope share.

Camera model (pinhole, square pixels, principal point at the image centre). A world point
``p`` has OpenCV camera coordinates ``(X, Y, Z) = F Rᵀ (p − o)`` (right, down, forward), with
``R`` = ``cam_xmat`` (columns: MuJoCo's camera right, up and backward axes), ``o`` = ``cam_xpos``
and ``F = diag(1, −1, −1)``. With ``f = (H/2) / tan(fovy/2)``::

    u = f X / Z + (W − 1)/2,      v = f Y / Z + (H − 1)/2

MuJoCo's own projection puts the image centre at ``W/2`` (pixel *corners* at integers); OpenCV
puts pixel *centres* at integers, hence the −0.5 px. The truth Jacobian chains the projection's
derivative with the translational site Jacobian (``mj_jacSite``) on the active joints::

    ∂(u, v)/∂q = [[f/Z, 0, −f X/Z²], [0, f/Z, −f Y/Z²]] · F Rᵀ · J_site(q)

Rendering: :class:`OffscreenRGB`, MuJoCo's offscreen path through its public API (``MUJOCO_GL=egl`` for
headless), with its own GL and render contexts so that edited textures can be uploaded; no reflections,
skybox, fog or MSAA, and no shadows unless a random draw turns them on; the image comes back BGR like OpenCV's.
Backgrounds (:func:`check_background`): ``black`` (nothing but the arm and its plates is drawn),
``clutter`` (a textured backdrop and shapes, all behind the arm's envelope: :func:`clutter_depth_scale`),
``room`` (the randomised scene of :mod:`sim.room`, drawn from ``default_rng([seed, ROOM_SALT])``), or an
image (a file ``PATH``, or ``skimage:NAME``) on a wall behind the arm and, darker, on the floor. Visual-only occluders
(:mod:`sim.scene_objects`) can stand between the camera and the arm.

Camera offset (:func:`offset_camera`): ``(DX, DY, DZ, ROLL, PITCH, YAW)`` in metres and degrees, in
the camera's own OpenCV axes (x right, y down, z forward). With ``C = R F`` those axes as columns::

    o' = o + C (DX, DY, DZ),      C' = C · R_y(YAW) · R_x(PITCH) · R_z(ROLL)

so +YAW pans right, +PITCH tilts up and +ROLL turns the camera's right edge down, each about the
camera's own (moved) axes. The world (arm, occluders, backdrop) stays where it is; the truth, the
Jacobian and the intrinsics read the live camera (``data.cam_xpos``, ``cam_xmat``, ``model.cam_fovy``).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from fnmatch import fnmatch
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import cv2
import mujoco
import numpy as np

from common.profiles import PKG, CameraSpec, MarkerSpec, Profile, ProfileError, check_model, get_profile, package_file
from sim.model import (
    ARM_VISUAL_GROUP,
    BACKGROUND_GROUP,
    CAMERA_NAME,
    COLLISION_GROUP,
    FILL_LIGHT,
    HEADLIGHT,
    KEY_LIGHT,
    MARKER_GROUP,
    OCCLUDER_GROUP,
    SITE_GROUP,
    joint_addresses,
)
from sim.scene_objects import (
    GEOM_TYPES,
    HIDDEN_POS,
    OCCLUDER_SETS,
    POOL_SHAPES,
    CameraFrame,
    geom_size,
    occluder_pose,
    random_colour,
)
from sim.scene_options import (  # noqa: F401  (re-exported: every command checks its options here)
    BACKGROUNDS,
    NO_OFFSET,
    SKIMAGE_PREFIX,
    BackgroundError,
    CameraOffsetError,
    SceneError,
    SceneSettingsError,
    background_image,
    background_kind,
    check_background,
    offset_camera,
    parse_camera_offset,
)

if TYPE_CHECKING:
    from sim.envelope import ArmEnvelope
    from sim.room import RoomRanges, SceneRandomizer

ROOM_SALT = 17                                # the room of seed s is drawn from default_rng([s, ROOM_SALT])
OCCLUDERS = ("none", "small", "large", "moving")

PLATE_THICKNESS = 0.002     # m
ARUCO_CELL_PX = 16          # texture pixels per marker cell (plate texture is 8 x 8 cells)
ARUCO_DICT = cv2.aruco.DICT_4X4_50


@dataclass(frozen=True)
class SceneSettings:
    profile: str = "panda-3j5kp"
    width: int | None = None    # px; None: the rig camera's
    height: int | None = None
    markers: bool = True        # ArUco plates on (data collection) or off (run time); sites stay
    background: str = "black"   # black | clutter | room | skimage:NAME | PATH (check_background)
    light_scale: float = 1.0    # multiplies every light's ambient, diffuse and specular colour
    occluder: str = "none"      # "none", or a set of visual-only occluders: "small", "large", "moving"
    occluder_pool: int = 0      # extra hidden occluders that :meth:`Scene.randomize_occluders` places (datagen)
    seed: int = 0               # the clutter layout and the room (ROOM_SALT)
    mesh_reduction: float = 0.8  # share of the triangles removed from the rig's arm.decimate meshes (0 = none)
    camera_offset: tuple[float, ...] = NO_OFFSET   # DX, DY, DZ (m), ROLL, PITCH, YAW (deg): offset_camera
    camera_jitter: bool = False   # Scene.randomize draws the camera's pose and fov (sim.room)
    light_jitter: bool = False    # Scene.randomize draws 1..4 lights and shadows (always so for "room")
    material_jitter: bool = False  # Scene.randomize draws the arm's tint and specularity

    def __post_init__(self) -> None:
        camera = get_profile(self.profile).camera   # ProfileError (a ValueError) names the valid ones
        object.__setattr__(self, "width", camera.width if self.width is None else self.width)
        object.__setattr__(self, "height", camera.height if self.height is None else self.height)
        if not (isinstance(self.width, int) and isinstance(self.height, int)) or \
                not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise SceneSettingsError(f"width and height must be integers in 16..4096, got {self.width}x{self.height}")
        check_background(self.background)
        object.__setattr__(self, "camera_offset", parse_camera_offset(self.camera_offset))
        if self.occluder not in OCCLUDERS:
            raise SceneSettingsError(f"occluder {self.occluder!r}: choose one of {', '.join(OCCLUDERS)}")
        if not (isinstance(self.occluder_pool, int) and 0 <= self.occluder_pool <= 16):
            raise SceneSettingsError(f"occluder_pool must be an integer in 0..16, got {self.occluder_pool!r}")
        if not 0.0 <= self.mesh_reduction < 1.0:
            raise SceneSettingsError(f"mesh_reduction must be in [0, 1), got {self.mesh_reduction}")
        if not (math.isfinite(self.light_scale) and self.light_scale >= 0):
            raise SceneSettingsError(f"light_scale must be a finite number >= 0, got {self.light_scale}")

    @property
    def randomized(self) -> bool:
        """Whether :meth:`Scene.randomize` has anything to draw."""
        return background_kind(self.background) == "room" or self.camera_jitter or self.light_jitter or \
            self.material_jitter


# --------------------------------------------------------------------------------------------- model


def arm_spec(profile: Profile) -> mujoco.MjSpec:
    """The rig's arm as an editable spec, checked against the rig (:func:`common.profiles.check_model`): its
    MJCF (:func:`read_mjcf`), the joints and bodies renamed by the rig's ``arm.rename`` prefixes, and the
    joints the rig does not report removed."""
    spec = read_mjcf(profile.arm.mjcf, profile.where)
    for element in (*spec.joints, *spec.bodies):
        for old, new in profile.arm.rename:
            if element.name.startswith(old):
                element.name = new + element.name.removeprefix(old)
                break
    one_dof = (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
    joints = {j.name: joint_range(spec, j) for j in spec.joints if j.type in one_dof}
    check_model(profile, Path(profile.arm.mjcf).name, joints, {b.name for b in spec.bodies})
    removed = {j.name for j in spec.joints if j.name not in profile.joints}
    for joint in list(spec.joints):
        if joint.name in removed:
            spec.delete(joint)
    _drop_model_drives(spec, removed)
    _draw_visual_geoms(spec)
    return spec


def _drop_model_drives(spec: mujoco.MjSpec, removed: set[str]) -> None:
    """Remove what the arm's own MJCF adds around its joints that the scene does not use: every actuator and
    sensor (robot_sim drives the joints itself), keyframe (their qpos no longer fits) and tendon, and the joint
    and tendon equalities (a joint equality is kept when both its joints are)."""
    for element in (*spec.actuators, *spec.sensors, *spec.keys, *spec.tendons):
        spec.delete(element)
    for eq in list(spec.equalities):
        if eq.type == mujoco.mjtEq.mjEQ_TENDON or (eq.type == mujoco.mjtEq.mjEQ_JOINT and
                                                    {eq.name1, eq.name2} & removed):
            spec.delete(eq)


def _draw_visual_geoms(spec: mujoco.MjSpec) -> None:
    """Put the arm's geoms in the scene's groups, whichever groups its MJCF used: on a body that has visual-only
    geoms (contype = conaffinity = 0) those are drawn (``ARM_VISUAL_GROUP``) and its colliding geoms are
    collision-only (``COLLISION_GROUP``, never drawn); a body without visual-only geoms keeps its groups (its
    colliding geoms are what it looks like)."""
    for body in spec.bodies:
        geoms = list(body.geoms)
        visual = [g for g in geoms if g.contype == 0 and g.conaffinity == 0]
        if not visual:
            continue
        for g in geoms:
            g.group = ARM_VISUAL_GROUP if (g.contype == 0 and g.conaffinity == 0) else COLLISION_GROUP


def read_mjcf(ref: str, where: str) -> mujoco.MjSpec:
    """The MJCF file ``ref`` (a path, or ``pkg:PACKAGE/PATH``) as a spec; :class:`ProfileError` names ``where``.

    ``pkg:PACKAGE/PATH`` may also name an ``<include>`` file and the mesh or texture folder. Such an
    include is handed to MuJoCo under a name without folders: MuJoCo reads an included file's asset
    paths relative to the include's folder, and a flat name keeps them relative to ``meshdir``
    instead (which is how the gymnasium-robotics Panda files are written).
    """
    path = package_file(ref, where) if ref.startswith(PKG) else Path(ref)
    try:
        root = ET.parse(path).getroot()
        includes = {}
        for element in root.iter("include"):
            if (name := element.get("file", "")).startswith(PKG):
                flat = name.replace("/", "_")
                includes[flat] = package_file(name, where).read_bytes()
                element.set("file", flat)
        if includes:
            spec = mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"), include=includes)
            spec.modelfiledir = str(path.parent) + os.sep      # as from_file sets it
        else:
            spec = mujoco.MjSpec.from_file(str(path))
    except ProfileError:
        raise
    except (OSError, ET.ParseError, ValueError) as exc:   # MuJoCo's parse errors are ValueErrors
        raise ProfileError(f"{where}: arm.mjcf {path} does not load ({' '.join(str(exc).split())}); "
                           "fix the path or the file") from None
    for attr in ("meshdir", "texturedir"):
        if getattr(spec, attr).startswith(PKG):
            setattr(spec, attr, str(package_file(getattr(spec, attr), where)))
    return spec


def joint_range(spec: mujoco.MjSpec, joint: mujoco.MjsJoint) -> tuple[float, float] | None:
    """The joint's range when it is limited (``limited="auto"``: when it has one, under ``autolimits``)."""
    lo, hi = float(joint.range[0]), float(joint.range[1])
    auto = joint.limited == mujoco.mjtLimited.mjLIMITED_AUTO and spec.compiler.autolimits and lo < hi
    return (lo, hi) if auto or joint.limited == mujoco.mjtLimited.mjLIMITED_TRUE else None


def _mesh_dir(spec: mujoco.MjSpec) -> Path:
    return Path(spec.modelfiledir, spec.meshdir)       # an absolute meshdir stands alone


def read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float32 and faces (F, 3) int32 of a binary STL, shared vertices merged."""
    raw = path.read_bytes()
    n = int(np.frombuffer(raw, np.uint32, count=1, offset=80)[0])
    rec = np.frombuffer(raw, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")]), count=n, offset=84)
    verts, faces = np.unique(rec["v"].reshape(-1, 3), axis=0, return_inverse=True)
    return verts, faces.reshape(-1, 3).astype(np.int32)


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float32 and faces (F, 3) int32 of a Wavefront OBJ (every object in it; polygons as fans of
    triangles, as MuJoCo reads them), shared vertices merged."""
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = [int(t.split("/")[0]) for t in line.split()[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    v = np.asarray(verts, np.float32).reshape(-1, 3)
    fc = np.asarray(faces, np.int64).reshape(-1, 3)
    merged, inverse = np.unique(v, axis=0, return_inverse=True)
    return merged, inverse.ravel()[fc].astype(np.int32)


def is_binary_stl(path: Path) -> bool:
    """Whether ``path`` is a binary STL (its size is 84 bytes plus 50 a triangle)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(84)
    except OSError:
        return False
    return len(head) == 84 and size == 84 + 50 * int(np.frombuffer(head, np.uint32, count=1, offset=80)[0])


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a binary STL (:func:`read_stl`) or an OBJ (:func:`read_obj`) mesh file."""
    if path.suffix.lower() == ".obj":
        return read_obj(path)
    if is_binary_stl(path):
        return read_stl(path)
    raise SceneError(f"mesh {path}: only binary STL and OBJ meshes can be decimated; "
                     "leave it out of the rig's arm.decimate")


def decimate_visual_meshes(spec: mujoco.MjSpec, reduction: float, patterns: tuple[str, ...]) -> None:
    """Quadric-error decimation of the meshes whose file matches one of ``patterns`` (binary STL or OBJ;
    the rig's ``arm.decimate``), which only the renderer sees.

    The Panda's visual STLs have 136k triangles; software rasterisation (EGL on a CPU) spends
    ~19 ms a 480x480 frame on them. Removing 80 % of the triangles renders in ~6 ms with a mean
    absolute pixel difference under 0.5 grey levels. Physics uses the separate collision meshes.
    """
    import fast_simplification

    root = _mesh_dir(spec)
    for mesh in spec.meshes:
        if not any(fnmatch(mesh.file, p) for p in patterns):
            continue
        verts, faces = read_mesh(root / mesh.file)
        verts, faces = fast_simplification.simplify(verts, faces, target_reduction=reduction)
        mesh.file = ""
        mesh.uservert = verts.astype(np.float64).ravel().tolist()
        mesh.userface = faces.astype(np.int32).ravel().tolist()


def _camera_axes(cam: CameraSpec) -> np.ndarray:
    """3x3: columns the camera's right, up and back axes in the world."""
    x = np.asarray(cam.xyaxes[:3], float)
    y = np.asarray(cam.xyaxes[3:], float)
    x /= np.linalg.norm(x)
    y -= x * (x @ y)
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def _camera_quat(cam: CameraSpec) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, _camera_axes(cam).ravel())
    return quat


def camera_frame(settings: SceneSettings) -> CameraFrame:
    cam = get_profile(settings.profile).camera
    focal = 0.5 * settings.height / math.tan(math.radians(cam.fovy) / 2)
    return CameraFrame(np.asarray(cam.pos, float), _camera_axes(cam), focal, settings.width, settings.height)


def _add_occluders(spec: mujoco.MjSpec, settings: SceneSettings, cam: CameraFrame) -> None:
    """The ``settings.occluder`` set (geoms ``occluder<i>``) and the hidden pool (``pool<i>``)."""
    for i, o in enumerate(OCCLUDER_SETS[settings.occluder]):
        pos, quat, size = occluder_pose(cam, o, 0.0)
        spec.worldbody.add_geom(name=f"occluder{i}", type=GEOM_TYPES[o.shape], size=size, pos=pos.tolist(),
                                quat=quat.tolist(), rgba=[*o.rgb, 1.0], contype=0, conaffinity=0, mass=0.0,
                                group=OCCLUDER_GROUP)
    for i in range(settings.occluder_pool):
        spec.worldbody.add_geom(name=f"pool{i}", type=GEOM_TYPES[POOL_SHAPES[i % len(POOL_SHAPES)]],
                                size=[0.05, 0.05, 0.05],
                                pos=list(HIDDEN_POS), rgba=[0.5, 0.5, 0.5, 1.0], contype=0, conaffinity=0, mass=0.0,
                                group=OCCLUDER_GROUP)


CLUTTER_NEAR = 1.15            # the clutter's nearest shapes at this depth (× Z₀) unless the arm reaches further


def clutter_depth_scale(spec: mujoco.MjSpec, profile: Profile, cam: CameraFrame) -> float:
    """The factor ``k ≥ 1`` that pushes the clutter layout back along the camera's rays (sizes with it, so
    the image is the same) until its nearest shapes stand ``MARGIN_M`` behind the farthest point of the
    arm's envelope (:class:`sim.envelope.ArmEnvelope`): the clutter distracts, it never hides the arm."""
    from sim.envelope import MARGIN_M, ArmEnvelope, camera_coords

    env = ArmEnvelope.of_model(spec.copy().compile(), profile)
    far = float(camera_coords(cam, env.points)[:, 2].max())
    return max(1.0, (far + MARGIN_M) / (CLUTTER_NEAR * cam.base_depth))


def _add_clutter(spec: mujoco.MjSpec, settings: SceneSettings, cam: CameraFrame, scale: float) -> None:
    """A textured backdrop plane facing the camera at 1.6 Z₀ and eight distractor shapes at 1.15 to 1.5 Z₀
    between it and the arm, every depth times ``scale`` (:func:`clutter_depth_scale`)."""
    from sim.clutter import clutter_texture

    rng = np.random.default_rng([settings.seed, 7])
    img = clutter_texture(rng, 512)
    tex = spec.add_texture(name="clutter", type=mujoco.mjtTexture.mjTEXTURE_2D, width=img.shape[1],
                           height=img.shape[0], nchannel=3)
    tex.data = np.ascontiguousarray(img[::-1, ::-1, ::-1]).tobytes()   # as MuJoCo maps it onto the plane, RGB
    mat = spec.add_material(name="clutter", specular=0.0, shininess=0.0, reflectance=0.0, texrepeat=[1, 1])
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "clutter"
    depth = 1.6 * scale
    half = cam.metres(0.5, depth) * 1.2
    spec.worldbody.add_geom(name="backdrop", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[half, half, 0.1],
                            pos=cam.point(0.5, 0.5, depth).tolist(), quat=cam.quat("box").tolist(),
                            material="clutter", contype=0, conaffinity=0, group=BACKGROUND_GROUP)
    shapes = ("box", "cylinder", "sphere", "capsule")
    for i in range(8):
        shape = shapes[i % len(shapes)]
        d = float(rng.uniform(CLUTTER_NEAR, 1.5)) * scale
        share = float(rng.uniform(0.05, 0.16))
        w = cam.metres(share, d)
        h = cam.metres(share * float(rng.uniform(0.7, 1.8)), d)
        pos = cam.point(float(rng.uniform(0.05, 0.95)), float(rng.uniform(0.05, 0.95)), d)
        spec.worldbody.add_geom(name=f"distractor{i}", type=GEOM_TYPES[shape], size=geom_size(shape, w, h, w),
                                pos=pos.tolist(), quat=cam.quat(shape, float(rng.uniform(-40, 40))).tolist(),
                                rgba=[*random_colour(rng), 1.0], contype=0, conaffinity=0, mass=0.0,
                                group=BACKGROUND_GROUP)


def marker_texture(marker_id: int, cell_px: int = ARUCO_CELL_PX) -> np.ndarray:
    """(8c, 8c) uint8: DICT_4X4_50 marker ``marker_id`` (6x6 cells with its black border) in a white ring."""
    dictionary = cv2.aruco.getPredefinedDictionary(ARUCO_DICT)
    inner = cv2.aruco.generateImageMarker(dictionary, marker_id, 6 * cell_px)
    img = np.full((8 * cell_px, 8 * cell_px), 255, np.uint8)
    img[cell_px:7 * cell_px, cell_px:7 * cell_px] = inner
    return img


def _quat_rotate(quat: tuple[float, ...], v: tuple[float, float, float]) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, float), np.asarray(quat, float))
    return out


def _add_marker(spec: mujoco.MjSpec, m: MarkerSpec, plate: bool) -> None:
    body = spec.body(m.body)              # there: arm_spec checked the rig against the model
    body.add_site(name=f"kp{m.id}", pos=list(m.pos), quat=list(m.quat), size=[0.005, 0, 0], group=SITE_GROUP)
    if not plate:
        return
    img = marker_texture(m.id)
    tex = spec.add_texture(name=f"aruco{m.id}", type=mujoco.mjtTexture.mjTEXTURE_2D,
                           width=img.shape[1], height=img.shape[0], nchannel=3)
    tex.data = np.repeat(img[:, :, None], 3, axis=2).tobytes()
    mat = spec.add_material(name=f"aruco{m.id}", specular=0.0, shininess=0.0, reflectance=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"aruco{m.id}"
    centre = np.asarray(m.pos) - _quat_rotate(m.quat, (0.0, 0.0, PLATE_THICKNESS / 2))
    body.add_geom(name=f"plate{m.id}", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=[m.size / 2, m.size / 2, PLATE_THICKNESS / 2], pos=centre.tolist(), quat=list(m.quat),
                  material=f"aruco{m.id}", contype=0, conaffinity=0, mass=0.0, group=MARKER_GROUP)


def build_spec(settings: SceneSettings) -> mujoco.MjSpec:
    """The full scene as an editable :class:`mujoco.MjSpec` (the physics service adds actuators to it)."""
    profile = get_profile(settings.profile)
    spec = arm_spec(profile)
    if settings.mesh_reduction > 0 and profile.arm.decimate:
        decimate_visual_meshes(spec, settings.mesh_reduction, profile.arm.decimate)
    spec.option.timestep = 0.002
    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1], rgba=[0, 0, 0, 0],
                   contype=1, conaffinity=1, group=COLLISION_GROUP)
    cam = profile.camera
    if settings.camera_offset == NO_OFFSET:
        world.add_camera(name=CAMERA_NAME, pos=list(cam.pos), quat=_camera_quat(cam).tolist(), fovy=cam.fovy)
    else:
        pos, rot = offset_camera(np.asarray(cam.pos, float), _camera_axes(cam), settings.camera_offset)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.ravel())
        world.add_camera(name=CAMERA_NAME, pos=pos.tolist(), quat=quat.tolist(), fovy=cam.fovy)
    s = settings.light_scale
    for name, pos, direction, (amb, dif, spe) in (("key", [1.0, -2.0, 3.0], [-0.35, 0.6, -0.7], KEY_LIGHT),
                                                   ("fill", [-1.0, -2.0, 0.5], [0.5, 0.8, 0.2], FILL_LIGHT)):
        world.add_light(name=name, type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=pos, dir=direction,
                        ambient=[amb * s] * 3, diffuse=[dif * s] * 3, specular=[spe * s] * 3, castshadow=False)
    head = spec.visual.headlight
    head.ambient, head.diffuse, head.specular = ([c * s] * 3 for c in HEADLIGHT)
    glob = spec.visual.global_
    glob.offwidth, glob.offheight = settings.width, settings.height
    spec.visual.quality.offsamples = 0          # no MSAA
    for m in profile.markers:
        _add_marker(spec, m, plate=settings.markers)
    frame = camera_frame(settings)
    _add_occluders(spec, settings, frame)
    if settings.background == "clutter":
        _add_clutter(spec, settings, frame, clutter_depth_scale(spec, profile, frame))
    _add_random_slots(spec, settings)
    return spec


def _add_random_slots(spec: mujoco.MjSpec, settings: SceneSettings) -> None:
    """The elements a randomised or image background edits in place after compiling (:mod:`sim.room`)."""
    kind = background_kind(settings.background)
    if not (settings.randomized or kind == "image"):
        return
    from sim import room

    if kind == "room":
        room.add_room_slots(spec)
    if kind == "image":
        room.add_backdrop_slots(spec, BACKGROUND_GROUP)
    if kind == "room" or settings.light_jitter:
        room.add_light_slots(spec)
    if settings.material_jitter:
        room.add_arm_materials(spec, ARM_VISUAL_GROUP)


# --------------------------------------------------------------------------------------------- rendering


class OffscreenRGB:
    """An offscreen RGB renderer of one model that owns its GL context and render context.

    It draws as ``mujoco.Renderer`` does (``mjv_updateScene``, ``mjr_render``, ``mjr_readPixels`` into the
    offscreen buffer), through MuJoCo's public API only: ``mujoco.Renderer`` keeps its contexts private, and
    :meth:`upload_textures` needs them, to push textures and materials edited in place in the model to the GPU
    that draws them. ``mujoco.GLContext`` is the ``MUJOCO_GL`` backend's (``egl`` headless, ``osmesa``, ``glfw``).
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, max_geom: int = 10000) -> None:
        self._gl: Any = None
        self._ctx: mujoco.MjrContext | None = None   # both first, so that close() is safe if a step below fails
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise SceneError(f"{width}x{height} exceeds the model's offscreen buffer "
                             f"({model.vis.global_.offwidth}x{model.vis.global_.offheight}: <visual><global "
                             "offwidth offheight>)")
        self.model, self.height, self.width = model, height, width
        self.scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._raw = np.empty((height, width, 3), np.uint8)   # bottom row first, as OpenGL reads it
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)

    def update_scene(self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption) -> None:
        """The geometry that ``data`` puts in view of the model's camera ``camera_id``, as ``option`` shows it."""
        self._camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(self.model, data, option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL.value,
                               self.scene)

    def render(self, out: np.ndarray) -> np.ndarray:
        """Draw the scene into ``out``, a C-contiguous ``(height, width, 3)`` uint8 RGB array, top row first."""
        if self._ctx is None:
            raise SceneError("render after close()")
        self._gl.make_current()
        mujoco.mjr_render(self._rect, self.scene, self._ctx)
        mujoco.mjr_readPixels(self._raw, None, self._rect, self._ctx)
        return cv2.flip(self._raw, 0, dst=out)

    def upload_textures(self, texture_ids: list[int]) -> None:
        """Push the model's textures ``texture_ids`` to the GPU, and the materials' texture ids and tiling, which
        the render context copies from the model when it is made."""
        if self._ctx is None:
            return
        ctx, m = self._ctx, self.model
        ctx.mat_texid[:m.mat_texid.size] = m.mat_texid.ravel()
        ctx.mat_texrepeat[:m.mat_texrepeat.size] = m.mat_texrepeat.ravel()
        ctx.mat_texuniform[:m.nmat] = m.mat_texuniform
        if texture_ids:
            self._gl.make_current()
        for tid in texture_ids:
            mujoco.mjr_uploadTexture(m, ctx, int(tid))

    def close(self) -> None:
        """Free the render context (with its GL context current, as it must be) and then the GL context."""
        if self._ctx is not None:
            if self._gl is not None:
                with self._gl.as_current():
                    self._ctx.free()
            else:
                self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:
        self.close()


# --------------------------------------------------------------------------------------------- scene


class Scene:
    """One compiled model, its data and (created on first use) one offscreen renderer.

    Use as a context manager, or call :meth:`close`. Not thread-safe: the GL context belongs to the
    thread that first renders.
    """

    def __init__(self, settings: SceneSettings | None = None) -> None:
        self.settings = settings = settings or SceneSettings()
        self.profile: Profile = get_profile(settings.profile)
        self.spec = build_spec(settings)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        p = self.profile
        self._qadr, _ = joint_addresses(self.model, p.joints)
        _, self._active_dof = joint_addresses(self.model, p.active)
        self._site = np.array([mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, f"kp{m.id}")
                               for m in p.markers], np.intp)
        self._cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        self._plate_corners = np.array([[[sx * m.size / 2, sy * m.size / 2, 0.0] for sx, sy in
                                         ((0, 0), (-1, -1), (1, -1), (1, 1), (-1, 1))] for m in p.markers])
        self._renderer: OffscreenRGB | None = None
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0
        self._option.geomgroup[:] = 0
        self._option.geomgroup[ARM_VISUAL_GROUP] = 1
        self._option.geomgroup[OCCLUDER_GROUP] = 1
        self._option.geomgroup[BACKGROUND_GROUP] = 1
        self.camera_frame = camera_frame(settings)
        self._moving = [(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f"occluder{i}"), o)
                        for i, o in enumerate(OCCLUDER_SETS[settings.occluder]) if o.period_s > 0]
        self._pool = np.array([mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f"pool{i}")
                               for i in range(settings.occluder_pool)], np.intp)
        self._rgb = np.zeros((settings.height, settings.width, 3), np.uint8)
        self._jacp = np.zeros((3, self.model.nv))
        self.shadows = False                    # the renderer's shadow flag (a random draw may set it)
        self._camera_moved = settings.camera_offset != NO_OFFSET
        self._envelope: ArmEnvelope | None = None
        self._randomizer: SceneRandomizer | None = None
        self.set_q(p.home)
        kind = background_kind(settings.background)
        if kind == "image":
            from sim.room import place_backdrop
            place_backdrop(self, background_image(settings.background))
        if settings.randomized:
            from sim.room import SceneRandomizer
            self._randomizer = SceneRandomizer(self, room=kind == "room",
                                               lights=kind == "room" or settings.light_jitter,
                                               camera=settings.camera_jitter, material=settings.material_jitter)
            self.randomize(np.random.default_rng([settings.seed, ROOM_SALT]))

    # ---- lifecycle
    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ---- state
    @property
    def q(self) -> np.ndarray:
        """The current configuration of ``profile.joints`` (a copy)."""
        return self.data.qpos[self._qadr].copy()

    def set_q(self, q: np.ndarray | list[float] | tuple[float, ...]) -> None:
        """Set every joint of ``profile.joints`` (in that order) and run ``mj_forward``."""
        q = np.asarray(q, float)
        if q.shape != (len(self.profile.joints),) or not np.isfinite(q).all():
            raise SceneError(f"set_q needs {len(self.profile.joints)} finite values "
                             f"({', '.join(self.profile.joints)}), got shape {q.shape}")
        self.data.qpos[self._qadr] = q
        self.data.qvel[:] = 0
        mujoco.mj_forward(self.model, self.data)

    # ---- occluders
    def set_time(self, t: float) -> None:
        """Move the moving occluders to where they are ``t`` s into the run (no-op without them)."""
        for gid, o in self._moving:
            pos, _, _ = occluder_pose(self.camera_frame, o, t)
            self.model.geom_pos[gid] = pos
        if self._moving:
            mujoco.mj_kinematics(self.model, self.data)

    def randomize_occluders(self, rng: np.random.Generator, anchors_px: np.ndarray, *,
                            min_size: float = 0.06, max_size: float = 0.3) -> int:
        """Place 1..pool occluders of the pool at random (datagen's 3D occlusion pairs); returns how many.

        Each visible one is centred on a random anchor (image px, e.g. the keypoints) plus up to half its
        size, is ``U_log(min_size, max_size)`` image heights wide and ``x U(0.6, 2)`` as tall, sits at
        depth ``U(0.3, 0.8) Z₀``, turned at random, in :func:`random_colour`. The rest are hidden.
        """
        if not len(self._pool):
            raise SceneError("this scene has no occluder pool; build it with SceneSettings(occluder_pool=N)")
        cam, (w_img, h_img) = self.live_camera_frame(), (self.settings.width, self.settings.height)
        n = int(rng.integers(1, len(self._pool) + 1))
        anchors = np.atleast_2d(np.asarray(anchors_px, float))
        for k, gid in enumerate(self._pool):
            if k >= n:
                self.model.geom_pos[gid] = HIDDEN_POS
                continue
            shape = POOL_SHAPES[k % len(POOL_SHAPES)]
            share = float(np.exp(rng.uniform(np.log(min_size), np.log(max_size))))
            tall = share * float(rng.uniform(0.6, 2.0))
            a = anchors[rng.integers(len(anchors))] + rng.uniform(-0.5, 0.5, 2) * share * h_img
            depth = float(rng.uniform(0.3, 0.8))
            w, h = cam.metres(share, depth), cam.metres(tall, depth)
            self.model.geom_pos[gid] = cam.point(a[0] / w_img, a[1] / h_img, depth)
            self.model.geom_quat[gid] = cam.quat(shape, float(rng.uniform(-45, 45)), float(rng.uniform(-30, 30)))
            self.model.geom_size[gid] = geom_size(shape, w, h, w * float(rng.uniform(0.5, 1.5)))
            self.model.geom_rgba[gid] = [*random_colour(rng), 1.0]
        mujoco.mj_kinematics(self.model, self.data)
        return n

    # ---- randomised scene
    def randomize(self, rng: np.random.Generator, ranges: RoomRanges | None = None) -> dict[str, Any]:
        """Draw a new random scene from ``rng`` and apply it in place (:mod:`sim.room`); returns its summary.

        What is drawn follows the settings: the room (background ``room``), lights (``room`` or
        ``light_jitter``), the camera (``camera_jitter``), the arm's material (``material_jitter``).
        ``ranges``: a :class:`sim.room.RoomRanges` (default: its defaults).
        """
        if self._randomizer is None:
            raise SceneError("nothing to randomise: build the scene with background='room' or camera_jitter, "
                             "light_jitter or material_jitter")
        from sim.room import DEFAULT_RANGES
        draw = self._randomizer.draw(rng, ranges or DEFAULT_RANGES)
        self._randomizer.apply(draw)
        self._camera_moved = self._camera_moved or draw.camera is not None
        return draw.summary()

    def arm_envelope(self) -> ArmEnvelope:
        """The arm's envelope (:class:`sim.envelope.ArmEnvelope`), computed once per scene."""
        if self._envelope is None:
            from sim.envelope import ArmEnvelope
            self._envelope = ArmEnvelope.of(self)
        return self._envelope

    def upload_textures(self, texture_ids: list[int]) -> None:
        """Push edited ``model.tex_data`` to the GPU, and the materials' texture ids and tiling, which the
        render context copies when it is made (a renderer not made yet reads the model when it is)."""
        if self._renderer is not None:
            self._renderer.upload_textures(texture_ids)

    # ---- camera
    @property
    def camera_id(self) -> int:
        return int(self._cam)

    def live_camera_frame(self) -> CameraFrame:
        """The camera as it is now (offset or jittered): its pose, focal length and image size."""
        if not self._camera_moved:
            return self.camera_frame
        return CameraFrame(self.data.cam_xpos[self._cam].copy(), self.data.cam_xmat[self._cam].reshape(3, 3).copy(),
                           self.focal_px, self.settings.width, self.settings.height)

    @property
    def focal_px(self) -> float:
        return 0.5 * self.settings.height / math.tan(math.radians(self.model.cam_fovy[self._cam]) / 2)

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 OpenCV camera matrix K (pixel centres at integers)."""
        f, w, h = self.focal_px, self.settings.width, self.settings.height
        return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])

    def _camera_frame(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> OpenCV camera coordinates (N, 3): right, down, forward."""
        rot = self.data.cam_xmat[self._cam].reshape(3, 3)
        c = (points - self.data.cam_xpos[self._cam]) @ rot
        return c * np.array([1.0, -1.0, -1.0])

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pinhole projection of world points (N, 3) to OpenCV pixels (N, 2)."""
        c = self._camera_frame(np.atleast_2d(np.asarray(points, float)))
        k = self.intrinsics
        return c[:, :2] / c[:, 2:3] * k[0, 0] + k[:2, 2]

    def truth(self) -> np.ndarray:
        """(K, 2) float64: the projection of every marker-centre site, OpenCV pixel convention."""
        return self.project(self.data.site_xpos[self._site])

    def jacobian(self) -> np.ndarray:
        """(2K, n_active): d truth / d q_active, rows ordered [x0, y0, x1, y1, ...]."""
        f = self.focal_px
        rot = self.data.cam_xmat[self._cam].reshape(3, 3)
        flip = np.diag([1.0, -1.0, -1.0])
        cam_rows = flip @ rot.T                        # d(X, Y, Z) / d p_world
        pts = self._camera_frame(self.data.site_xpos[self._site])
        out = np.zeros((2 * len(self._site), len(self._active_dof)))
        for k, sid in enumerate(self._site):
            mujoco.mj_jacSite(self.model, self.data, self._jacp, None, int(sid))
            x, y, z = pts[k]
            dproj = np.array([[f / z, 0.0, -f * x / z**2], [0.0, f / z, -f * y / z**2]])
            out[2 * k:2 * k + 2] = dproj @ cam_rows @ self._jacp[:, self._active_dof]
        return out

    def marker_facing(self) -> np.ndarray:
        """(K,) cosine of the angle between each plate's outward normal and the direction to the camera."""
        normals = self.data.site_xmat[self._site].reshape(-1, 3, 3)[:, :, 2]
        to_cam = self.data.cam_xpos[self._cam] - self.data.site_xpos[self._site]
        return np.einsum("ij,ij->i", normals, to_cam) / np.linalg.norm(to_cam, axis=1)

    def marker_occluded(self, *, background: bool = False) -> np.ndarray:
        """(K,) bool: the arm's visual geometry (with ``background``, also the backdrop, room and
        clutter geoms) hides a plate's centre or a corner from the camera."""
        origin = self.data.cam_xpos[self._cam].copy()
        rots = self.data.site_xmat[self._site].reshape(-1, 3, 3)
        pts = self.data.site_xpos[self._site][:, None, :] + np.einsum("kij,kcj->kci", rots, self._plate_corners)
        vec = (pts.reshape(-1, 3) - origin)
        dist = np.linalg.norm(vec, axis=1)
        vec /= dist[:, None]
        hit = np.full(len(vec), -1.0)
        geom = np.full(len(vec), -1, np.int32)
        group = np.zeros(6, np.uint8)
        group[ARM_VISUAL_GROUP] = 1
        group[BACKGROUND_GROUP] = int(background)
        mujoco.mj_multiRay(self.model, self.data, origin, vec.ravel(), group, 1, -1, geom, hit, None,
                           len(vec), float(dist.max() + 1.0))
        blocked = (hit >= 0) & (hit < dist - 1e-4)
        return blocked.reshape(len(self._site), -1).any(axis=1)

    def in_collision(self) -> bool:
        """True when the arm touches itself or the floor in the current configuration."""
        return bool(self.data.ncon > 0)

    # ---- rendering
    def render(self, out: np.ndarray | None = None, *, markers: bool | None = None,
               occluders: bool = True) -> np.ndarray:
        """(H, W, 3) uint8 BGR image from the fixed camera.

        ``markers`` overrides ``settings.markers`` for this frame (False hides the plates, so a
        marker scene can render its clean twin); ``occluders=False`` hides the occluders (the
        unoccluded twin); ``out`` is an optional preallocated buffer.
        """
        h, w = self.settings.height, self.settings.width
        if out is not None and (out.shape != (h, w, 3) or out.dtype != np.uint8 or not out.flags.c_contiguous):
            raise SceneError(f"out must be a C-contiguous uint8 array of shape {(h, w, 3)}, "
                             f"got {out.dtype} {out.shape}")
        show = self.settings.markers if markers is None else markers
        if show and not self.settings.markers:
            raise SceneError("this scene was built with markers=False; build it with SceneSettings(markers=True)")
        if self._renderer is None:
            try:
                self._renderer = OffscreenRGB(self.model, h, w)
            except SceneError:
                raise
            except Exception as exc:  # the GL backend's own error types vary
                raise SceneError(f"no offscreen GL context ({exc}); start Python with MUJOCO_GL=egl "
                                 "(headless) or MUJOCO_GL=osmesa") from exc
            flags = self._renderer.scene.flags
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_FOG, mujoco.mjtRndFlag.mjRND_HAZE):
                flags[flag] = 0
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.shadows)
        self._option.geomgroup[MARKER_GROUP] = int(show)
        self._option.geomgroup[OCCLUDER_GROUP] = int(occluders)
        self._renderer.update_scene(self.data, self._cam, self._option)
        rgb = self._renderer.render(self._rgb)
        if out is None:
            out = np.empty((h, w, 3), np.uint8)
        cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR, dst=out)
        return out


# --------------------------------------------------------------------------------------------- rig authoring


def place_plate(scene: Scene, anchor: np.ndarray | tuple[float, float, float], size: float, *,
                normal: tuple[float, float, float] = (0.0, -1.0, 0.0), gap: float = 0.003,
                grid: int = 9) -> tuple[str, tuple[float, float, float], tuple[float, float, float, float]]:
    """Where a plate of side ``size`` facing ``normal`` sits in front of the arm at ``anchor``.

    Casts a ``grid x grid`` bundle of rays along ``-normal`` over the plate's footprint around
    ``anchor`` (world frame, current configuration) against the arm's visual meshes, and puts
    the plate's front face ``gap + PLATE_THICKNESS`` in front of the highest surface point hit.
    Returns (body, front-face centre in the body frame, plate quaternion in the body frame) for
    a :class:`MarkerSpec`; the body is the one whose geometry the centre ray hits. This is how
    the profiles' marker numbers were made, at the home pose.
    """
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    ex = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    ex -= n * (n @ ex)
    ex /= np.linalg.norm(ex)
    ey = np.cross(n, ex)
    a = np.asarray(anchor, float)
    group = np.zeros(6, np.uint8)
    group[ARM_VISUAL_GROUP] = 1
    geom = np.zeros(1, np.int32)
    heights, centre_body = [], -1
    offsets = np.linspace(-size / 2, size / 2, grid)
    for du in offsets:
        for dv in offsets:
            origin = a + n * 1.0 + du * ex + dv * ey
            t = mujoco.mj_ray(scene.model, scene.data, origin, -n, group, 1, -1, geom)
            if t >= 0:
                heights.append(1.0 - t)
                if du == offsets[grid // 2] and dv == offsets[grid // 2]:
                    centre_body = int(scene.model.geom_bodyid[geom[0]])
    if centre_body <= 0:
        raise SceneError(f"no arm surface under the plate centre at {a.round(3).tolist()}")
    front = a + n * (max(heights) + gap + PLATE_THICKNESS)
    rot = np.column_stack([ex, ey, n])
    qw = np.zeros(4)
    mujoco.mju_mat2Quat(qw, rot.ravel())
    bpos, bquat = scene.data.xpos[centre_body], scene.data.xquat[centre_body]
    rb = scene.data.xmat[centre_body].reshape(3, 3)
    inv = np.zeros(4)
    mujoco.mju_negQuat(inv, bquat)
    qb = np.zeros(4)
    mujoco.mju_mulQuat(qb, inv, qw)
    pos = rb.T @ (front - bpos)
    name = scene.model.body(centre_body).name
    return name, (float(pos[0]), float(pos[1]), float(pos[2])), (float(qb[0]), float(qb[1]), float(qb[2]), float(qb[3]))


# --------------------------------------------------------------------------------------------- goals


def sample_goal(scene: Scene, rng: np.random.Generator, *, margin_px: float = 40.0, min_cos: float = 0.6,
                min_step_px: float = 40.0, max_step_px: float = 200.0, tries: int = 2000) -> np.ndarray:
    """A random goal configuration (all of ``profile.joints``; inactive joints at home).

    Draws the active joints uniformly from the profile's box until a configuration has every
    marker centre at least ``margin_px`` inside the image, every plate facing the camera
    (``marker_facing >= min_cos``) and unoccluded, no contact (self or floor), and a control
    feature change from home ``‖p(q) − p(home)‖`` in ``[min_step_px, max_step_px]``.
    Deterministic for a given ``rng`` state. The scene's configuration is restored.
    """
    p = scene.profile
    if tries < 1 or margin_px < 0 or not -1 <= min_cos <= 1 or not 0 <= min_step_px <= max_step_px:
        raise SceneError("sample_goal needs tries >= 1, margin_px >= 0, -1 <= min_cos <= 1, "
                         "0 <= min_step_px <= max_step_px")
    w, h = scene.settings.width, scene.settings.height
    saved = scene.q
    home = np.asarray(p.home, float)
    ctrl = list(p.control)
    idx = list(p.active_index)
    lo, hi = np.asarray(p.goal_low), np.asarray(p.goal_high)
    try:
        scene.set_q(home)
        p_home = scene.truth()[ctrl].ravel()
        for _ in range(tries):
            q = home.copy()
            q[idx] = rng.uniform(lo, hi)
            scene.set_q(q)
            uv = scene.truth()
            if not ((uv[:, 0] >= margin_px) & (uv[:, 0] <= w - 1 - margin_px) &
                    (uv[:, 1] >= margin_px) & (uv[:, 1] <= h - 1 - margin_px)).all():
                continue
            step = float(np.linalg.norm(uv[ctrl].ravel() - p_home))
            if not min_step_px <= step <= max_step_px:
                continue
            if (scene.marker_facing() < min_cos).any() or scene.in_collision() or scene.marker_occluded().any():
                continue
            return q
    finally:
        scene.set_q(saved)
    raise SceneError(f"no goal for profile {p.name} in {tries} tries; widen the profile's goal box, "
                     f"lower margin_px/min_step_px or raise max_step_px")
