"""The randomised scene: a floor or table, walls, distractors, lights, camera and arm-material jitter.

**Slots, not rebuilds.** :func:`add_room_slots` (and :func:`add_light_slots`, :func:`add_arm_materials`)
put a fixed set of named elements into the :class:`mujoco.MjSpec` once: textures and materials
``room_floor``, ``room_table``, ``room_wall_{back,left,right}``, ``room_object{0,1}``, geoms of the same
surface names plus ``room_distractor<i>``, and lights ``room_light<i>``. A draw
(:meth:`SceneRandomizer.draw`) is a pure function of a :class:`numpy.random.Generator`; applying it
(:meth:`SceneRandomizer.apply`) edits the compiled model in place (``tex_data`` plus
``mjr_uploadTexture``; geom, material, light and camera fields) and never recompiles: recompiling the
spec with a new renderer costs several times a whole in-place draw (bench/render.py measures both). The
render context copies the materials' texture ids and tiling and each plane's size when it is made, so
plane sizes are fixed at build and :meth:`sim.scene.Scene.upload_textures` re-copies the materials.
Elements are found by name. A hidden element is moved to geom group :data:`HIDDEN_GEOM_GROUP`, which no
render shows. Each part of a draw (camera, lights, material, surfaces, distractors) has its own child
generator, so switching one part on or off leaves the others as they were.

**Surfaces.** A floor at z = 0, or (``table_p``) a table top at z = 0 on a floor 0.55 to 0.9 m lower;
a back wall square to the camera's horizontal view direction, ``wall_gap_m`` behind the arm's envelope;
each side wall with probability ``side_wall_p``, its normal turned ``wall_angle_deg`` from the side axis
toward the camera. Each surface gets a texture of :func:`sim.textures.random_texture` (photographs
from ``photos``, never the held-out ones) tiled every ``tile_m`` metres, and a grey shade.

**Distractors.** ``U{distractors}`` boxes, spheres, capsules, cylinders or ellipsoids, half-sizes
``U_log(distractor_m)``, coloured by :func:`sim.scene_objects.random_colour` with a random
specularity and (``textured_share``) a procedural texture; 60 % stand on the floor or table turned about
the vertical, the rest float turned at random; each is drawn in image terms (u, v ~ U(−0.1, 1.1), depth
from 0.4 Z₀ to the back wall) until a place is clear (16 tries, else it stays hidden).

**Nothing hides the arm.** Walls are vertical planes with the camera and every point of the arm's
envelope (:class:`sim.envelope.ArmEnvelope`: every configuration the rig reaches) on their front
side, by at least ``MARGIN_M``, so no ray from the camera to the arm crosses one. The floor (or table
top) lies at z ≤ 0 while the camera and every marker are above it. A distractor is placed only where
the envelope's depth grid (:meth:`sim.envelope.DepthGrid.clear`) says no arm point can be behind it.

**Camera.** The pose is the profile's composed with ``SceneSettings.camera_offset`` and, when jittered,
with a draw ``(t, r)``: ``t ~ U(±camera_pos_m)³`` in the camera's own axes, roll, pitch and yaw
``~ U(±camera_rot_deg)`` (:func:`sim.scene_options.offset_camera` states the convention), and
``fovy · U(1 ± fov_share)``. The truth and the Jacobian read the live camera.

**Lights.** ``n ~ U{lights}`` directional lights replace the key and fill lights. Their summed diffuse
is today's key + fill (0.85) times ``s ~ U(light_scale)`` (times ``SceneSettings.light_scale``), split by
a Dirichlet(2) draw; the headlight is today's times ``s · U(0.5, 1)``. Each light comes from azimuth
``U(±110°)`` about the camera's side and elevation ``U(15°, 75°)``, coloured by a black body at
``T ~ U(kelvin)``. With probability ``shadow_share`` the strongest light casts shadows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import mujoco
import numpy as np

from sim.envelope import MARGIN_M, ArmEnvelope, DepthGrid
from sim.model import ARM_VISUAL_GROUP, BACKGROUND_GROUP, HEADLIGHT, MARKER_GROUP, SceneView
from sim.scene_objects import CameraFrame, random_colour
from sim.scene_options import offset_camera
from sim.textures import TRAIN_PHOTOS, fit_image, random_texture

HIDDEN_GEOM_GROUP = 5         # a geom group no Scene render draws: where hidden room elements go
TEX_SIZE = 512                # the back wall's texture, px a side (it fills most of the frame)
SIDE_TEX_SIZE = 256           # the floor's and the side walls' (seen at a slant: half the texels do)
TABLE_TEX_SIZE = 256
OBJECT_TEX_SIZE = 128
BACKDROP_TEX_SIZE = 1024      # the PATH backdrop's wall (its floor: TEX_SIZE)
WALLS = ("back", "left", "right")
N_DISTRACTORS = 10
N_LIGHTS = 4
N_OBJECT_TEXTURES = 2
SHADOW_SIZE = 1024            # shadow map side, px (the shadow pass costs the same at 512..2048 on a CPU renderer)
PLANE_HALF_M = 6.0            # half side of the floor and wall planes
WALL_HALF_H = 2.0             # half height of a wall
FLOOR_SIZE = (PLANE_HALF_M, PLANE_HALF_M, 0.5)   # MuJoCo plane sizes (half x, half y, grid spacing)
WALL_SIZE = (PLANE_HALF_M, WALL_HALF_H, 0.5)
KEY_FILL_DIFFUSE = 0.85       # today's key + fill diffuse (sim.model KEY_LIGHT, FILL_LIGHT)
SHAPES = ("box", "sphere", "capsule", "cylinder", "ellipsoid")
_GEOM = {"box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
         "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
         "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID}


class RoomError(ValueError):
    """Bad randomisation ranges."""


def _pair(name: str, v: tuple[float, float], lo: float = 0.0, hi: float = math.inf) -> None:
    if len(v) != 2 or not (lo <= v[0] <= v[1] <= hi) or not all(math.isfinite(x) for x in v):
        raise RoomError(f"{name} must be (low, high) with {lo:g} <= low <= high <= {hi:g}, got {v}")


@dataclass(frozen=True)
class RoomRanges:
    """The distributions a draw uses (``U`` uniform, ``U_log`` log-uniform, ``U{a..b}`` integers)."""

    side_wall_p: float = 0.4                     # each side wall appears with this probability
    wall_angle_deg: tuple[float, float] = (20.0, 70.0)   # side wall's normal, off the side axis toward the camera
    wall_gap_m: tuple[float, float] = (0.05, 1.2)  # extra gap between the arm's envelope and a wall
    table_p: float = 0.5                         # a table top at z = 0 on a floor U(0.55, 0.9) m lower
    tile_m: tuple[float, float] = (0.3, 2.5)     # side of one texture tile on a wall or floor (photos: ≥ 1 m)
    photo_share: float = 0.4                     # share of surface textures that are photographs
    photos: tuple[str, ...] = TRAIN_PHOTOS       # the photograph pool (never the held-out ones)
    distractors: tuple[int, int] = (2, N_DISTRACTORS)
    distractor_m: tuple[float, float] = (0.03, 0.18)   # half-size, U_log
    textured_share: float = 0.35                 # distractors that carry a procedural texture
    lights: tuple[int, int] = (1, N_LIGHTS)
    light_scale: tuple[float, float] = (0.4, 1.6)  # total light relative to today's
    kelvin: tuple[float, float] = (2700.0, 6500.0)
    shadow_share: float = 0.3
    camera_pos_m: float = 0.06                   # camera jitter: per axis, in its own axes
    camera_rot_deg: float = 4.0                  # roll, pitch, yaw each
    fov_share: float = 0.10                      # fovy x U(1 ± fov_share)
    tint: float = 0.08                           # arm colour: each channel x U(1 ± tint)
    specular: tuple[float, float] = (0.1, 0.7)   # arm material
    shininess: tuple[float, float] = (0.2, 0.8)

    def __post_init__(self) -> None:
        for name in ("side_wall_p", "table_p", "photo_share", "textured_share", "shadow_share", "fov_share", "tint"):
            v = getattr(self, name)
            if not 0 <= v <= (0.5 if name in ("fov_share", "tint") else 1):
                raise RoomError(f"{name} must be a share in [0, 1] (fov_share, tint: [0, 0.5]), got {v}")
        _pair("wall_angle_deg", self.wall_angle_deg, 0.0, 89.0)
        _pair("wall_gap_m", self.wall_gap_m)
        _pair("tile_m", self.tile_m, 0.01)
        _pair("distractor_m", self.distractor_m, 0.005, 1.0)
        _pair("light_scale", self.light_scale)
        _pair("kelvin", self.kelvin, 1000.0, 40000.0)
        _pair("specular", self.specular, 0.0, 1.0)
        _pair("shininess", self.shininess, 0.0, 1.0)
        if not (0 <= self.distractors[0] <= self.distractors[1] <= N_DISTRACTORS):
            raise RoomError(f"distractors must be (low, high) in 0..{N_DISTRACTORS}, got {self.distractors}")
        if not (1 <= self.lights[0] <= self.lights[1] <= N_LIGHTS):
            raise RoomError(f"lights must be (low, high) in 1..{N_LIGHTS}, got {self.lights}")
        if not (0 <= self.camera_pos_m <= 0.5 and 0 <= self.camera_rot_deg <= 20):
            raise RoomError("camera_pos_m must be in [0, 0.5] m and camera_rot_deg in [0, 20] degrees")
        from sim.textures import HELD_OUT_PHOTOS
        held = sorted(set(self.photos) & set(HELD_OUT_PHOTOS))
        if held:
            raise RoomError(f"photos {held} are held out of every room (the shift evaluation's unseen backdrop)")
        unknown = sorted(set(self.photos) - set(TRAIN_PHOTOS))
        if unknown:
            raise RoomError(f"photos {unknown}: choose from {', '.join(TRAIN_PHOTOS)}")


DEFAULT_RANGES = RoomRanges()


# --------------------------------------------------------------------------------------------- spec slots


def _plane_axes(normal: np.ndarray) -> np.ndarray:
    """Columns x, y, z of a plane facing ``normal``: z = normal, x = up × normal (horizontal), y = z × x.

    With this frame a texture's first row is at the plane's +y edge and its first column at −x, so an
    image on a vertical wall reads upright and unmirrored from the side the normal points to.
    """
    n = normal / np.linalg.norm(normal)
    up = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(up, n)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(n, x), n])


def _quat(mat: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(mat, float).ravel())
    return q


def _add_surface(spec: mujoco.MjSpec, name: str, size: int, geom_type: mujoco.mjtGeom, group: int,
                 geom_size: tuple[float, float, float] = (1.0, 1.0, 0.5)) -> None:
    """A texture, a material and a geom of one name. A plane keeps ``geom_size``: the render context
    builds each plane's mesh from its size when it is made, so a plane's size is fixed at build."""
    tex = spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, width=size, height=size, nchannel=3)
    tex.data = bytes(size * size * 3)
    mat = spec.add_material(name=name, specular=0.0, shininess=0.0, reflectance=0.0, texrepeat=[1, 1])
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    spec.worldbody.add_geom(name=name, type=geom_type, size=list(geom_size), pos=[0, 0, 0], material=name,
                            contype=0, conaffinity=0, mass=0.0, group=group)


def add_room_slots(spec: mujoco.MjSpec) -> None:
    """The room's named elements, all hidden (geom group :data:`HIDDEN_GEOM_GROUP`) until a draw places them."""
    plane, box = mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX
    _add_surface(spec, "room_floor", SIDE_TEX_SIZE, plane, HIDDEN_GEOM_GROUP, FLOOR_SIZE)
    _add_surface(spec, "room_table", TABLE_TEX_SIZE, box, HIDDEN_GEOM_GROUP)
    for w in WALLS:
        _add_surface(spec, f"room_wall_{w}", TEX_SIZE if w == "back" else SIDE_TEX_SIZE, plane, HIDDEN_GEOM_GROUP,
                     WALL_SIZE)
    for k in range(N_OBJECT_TEXTURES):
        tex = spec.add_texture(name=f"room_object{k}", type=mujoco.mjtTexture.mjTEXTURE_2D, width=OBJECT_TEX_SIZE,
                               height=OBJECT_TEX_SIZE, nchannel=3)
        tex.data = bytes(OBJECT_TEX_SIZE * OBJECT_TEX_SIZE * 3)
    for i in range(N_DISTRACTORS):
        spec.add_material(name=f"room_distractor{i}")
        spec.worldbody.add_geom(name=f"room_distractor{i}", type=box, size=[0.05, 0.05, 0.05], pos=[0, 0, 0],
                                material=f"room_distractor{i}", contype=0, conaffinity=0, mass=0.0,
                                group=HIDDEN_GEOM_GROUP)
    spec.stat.extent = 2.0        # hidden slots must not stretch the model's extent (near plane, shadow box)


def add_light_slots(spec: mujoco.MjSpec) -> None:
    """``room_light<i>``: directional lights, off until a draw turns them on; smaller shadow maps."""
    for i in range(N_LIGHTS):
        spec.worldbody.add_light(name=f"room_light{i}", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                                 pos=[0, 0, 3], dir=[0, 0, -1], diffuse=[0, 0, 0], specular=[0, 0, 0],
                                 ambient=[0, 0, 0], castshadow=False, active=False)
    spec.visual.quality.shadowsize = SHADOW_SIZE


def add_arm_materials(spec: mujoco.MjSpec, group: int) -> None:
    """One material per visible arm geom (``arm_material<k>``, MuJoCo's default specular 0.5 and shininess
    0.5, as without one), so a draw can set its specularity; the geom's own rgba keeps its colour."""
    k = 0
    for g in spec.geoms:
        if g.group == group and not g.material:
            spec.add_material(name=f"arm_material{k}")
            g.material = f"arm_material{k}"
            k += 1


def add_backdrop_slots(spec: mujoco.MjSpec, group: int) -> None:
    """``backdrop_wall`` and ``backdrop_floor``: the two planes a PATH backdrop is textured onto."""
    plane = mujoco.mjtGeom.mjGEOM_PLANE
    _add_surface(spec, "backdrop_wall", BACKDROP_TEX_SIZE, plane, group)
    _add_surface(spec, "backdrop_floor", TEX_SIZE, plane, group)


# --------------------------------------------------------------------------------------------- a draw


def kelvin_rgb(t: float) -> np.ndarray:
    """(3,) RGB of a black body at ``t`` K (Tanner Helland's fit to the CIE data), scaled to mean 1."""
    x = t / 100.0
    r = 255.0 if x <= 66 else 329.698727446 * (x - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(x) - 161.1195681661 if x <= 66 else 288.1221695283 * (x - 60) ** -0.0755148492
    b = 255.0 if x >= 66 else (0.0 if x <= 19 else 138.5177312231 * math.log(x - 10) - 305.0447927307)
    rgb = np.clip([r, g, b], 1.0, 255.0)
    return rgb / rgb.mean()


@dataclass
class Surface:
    """One placed floor, table or wall: pose, size, texture and its tiling."""

    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray
    texture: np.ndarray            # RGB
    texture_name: str
    texrepeat: tuple[float, float]
    rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    normal: np.ndarray | None = None     # walls: the front side's normal (for the distractors' clearance)
    offset: float = 0.0                  # walls: normal · p = offset on the plane


@dataclass
class Distractor:
    shape: str
    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray
    radius: float                  # bounding sphere
    rgba: np.ndarray
    specular: float
    shininess: float
    texture: int                   # room_object<k>, or −1
    texrepeat: float


@dataclass
class Light:
    dir: np.ndarray
    pos: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    kelvin: float
    castshadow: bool


@dataclass
class SceneDraw:
    """One random scene. ``None`` parts leave the scene's own (nominal) values."""

    camera: tuple[np.ndarray, np.ndarray, float] | None = None   # pos, quat (w, x, y, z), fovy
    lights: list[Light] | None = None
    headlight: tuple[np.ndarray, np.ndarray] | None = None        # ambient, diffuse
    light_scale: float | None = None
    shadows: bool = False
    arm_rgba: np.ndarray | None = None                            # (n_arm_geoms, 4)
    arm_specular: tuple[float, float] | None = None               # specular, shininess
    surfaces: dict[str, Surface | None] = field(default_factory=dict)   # slot name → placement or hidden
    distractors: list[Distractor] | None = None
    object_textures: list[np.ndarray] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """The draw in a few JSON numbers and names (for a dataset's labels)."""
        out: dict[str, Any] = {}
        if self.camera is not None:
            pos, quat, fovy = self.camera
            out["camera"] = {"pos": np.round(pos, 5).tolist(), "quat": np.round(quat, 6).tolist(),
                             "fovy": round(float(fovy), 4)}
        if self.lights is not None:
            out["lights"] = {"n": len(self.lights), "scale": round(float(self.light_scale or 0), 4),
                             "kelvin": [round(li.kelvin) for li in self.lights]}
            out["shadows"] = bool(self.shadows)
        if self.arm_rgba is not None and self.arm_specular is not None:
            out["arm"] = {"rgba": np.round(self.arm_rgba[0], 4).tolist(),
                          "specular": round(self.arm_specular[0], 4), "shininess": round(self.arm_specular[1], 4)}
        if self.surfaces:
            out["surfaces"] = {k.removeprefix("room_"): (v.texture_name if v is not None else None)
                               for k, v in self.surfaces.items()}
        if self.distractors is not None:
            out["distractors"] = [d.shape for d in self.distractors]
        return out


def _child(rng: np.random.Generator, n: int) -> list[np.random.Generator]:
    return [np.random.default_rng(int(s)) for s in rng.integers(0, 2**63 - 1, size=n)]


def _uniform_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _yaw_quat(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


class RoomScene(SceneView, Protocol):
    """What the room uses of a :class:`sim.scene.Scene`: a :class:`~sim.model.SceneView` and the arm's envelope."""

    def arm_envelope(self) -> ArmEnvelope: ...


class _Layout:
    """The nominal camera (the scene's camera as compiled: the profile's pose with ``camera_offset``), its
    horizontal view direction and side axis, and the arm's envelope."""

    def __init__(self, scene: RoomScene) -> None:
        self.scene = scene
        m, self._cam = scene.model, scene.camera_id
        self.cam_pos0 = m.cam_pos[self._cam].copy()
        self.cam_quat0 = m.cam_quat[self._cam].copy()
        self.fovy0 = float(m.cam_fovy[self._cam])
        self.nominal = self._frame(self.cam_pos0, self.cam_quat0, self.fovy0)
        self.envelope = scene.arm_envelope()
        self.centre = self.envelope.points.mean(axis=0)
        fwd = -self.nominal.rot[:, 2]
        self.forward_h = np.array([fwd[0], fwd[1], 0.0]) / max(float(np.hypot(fwd[0], fwd[1])), 1e-9)
        self.right_h = np.cross(self.forward_h, [0.0, 0.0, 1.0])
        for g in range(m.ngeom):     # compiled at the origin, MuJoCo would keep them on the world frame
            if m.geom(g).name.startswith(("room_", "backdrop_")):
                m.geom_sameframe[g] = 0

    def _frame(self, pos: np.ndarray, quat: np.ndarray, fovy: float) -> CameraFrame:
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, np.asarray(quat, float))
        s = self.scene.settings
        return CameraFrame(np.asarray(pos, float), rot.reshape(3, 3),
                           0.5 * s.height / math.tan(math.radians(fovy) / 2), s.width, s.height)


MUJOCO_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)


def drawn_rgba(m: mujoco.MjModel, geoms: np.ndarray) -> np.ndarray:
    """(len(geoms), 4) the colour each geom is drawn in: its material's where it has one and its own rgba is
    MuJoCo's default (MuJoCo then draws the material's), else its own. A tint applied to ``geom_rgba``
    starts from this, so an arm coloured by its materials keeps its colours (the tint's ``geom_rgba``
    would otherwise override them with the default grey)."""
    rgba = m.geom_rgba[geoms].copy()
    mat = m.geom_matid[geoms]
    use = (mat >= 0) & np.all(np.isclose(rgba, MUJOCO_DEFAULT_RGBA), axis=1)
    rgba[use] = m.mat_rgba[mat[use]]
    return rgba


class SceneRandomizer(_Layout):
    """Draws random scenes for one :class:`sim.scene.Scene` and applies them in place.

    Parts: ``room`` (floor, table, walls, distractors: the ``room`` background), ``lights``, ``camera``
    and ``material``; a part that is off keeps the scene's own values.
    """

    def __init__(self, scene: RoomScene, *, room: bool, lights: bool, camera: bool, material: bool) -> None:
        super().__init__(scene)
        self.parts = {"room": room, "lights": lights, "camera": camera, "material": material}
        m = scene.model
        self.arm_geoms = np.array([g for g in range(m.ngeom) if m.geom_group[g] == ARM_VISUAL_GROUP], np.intp)
        self.arm_rgba0 = drawn_rgba(m, self.arm_geoms)
        m.geom_castshadow[m.geom_group == MARKER_GROUP] = 0   # a plate's shadow would outlive it in the clean twin

    # ---- drawing
    def draw(self, rng: np.random.Generator, ranges: RoomRanges = DEFAULT_RANGES) -> SceneDraw:
        """A random scene from ``rng`` (five child generators: camera, lights, material, surfaces, distractors)."""
        g_cam, g_light, g_mat, g_surf, g_dist = _child(rng, 5)
        out = SceneDraw()
        cam = self.nominal
        if self.parts["camera"]:
            out.camera = self._draw_camera(g_cam, ranges)
            cam = self._frame(*out.camera)
        if self.parts["lights"]:
            self._draw_lights(g_light, ranges, out)
        if self.parts["material"]:
            tint = 1.0 + g_mat.uniform(-ranges.tint, ranges.tint, 3)
            rgba = self.arm_rgba0.copy()
            rgba[:, :3] = np.clip(rgba[:, :3] * tint, 0.0, 1.0)
            out.arm_rgba = rgba
            out.arm_specular = (float(g_mat.uniform(*ranges.specular)), float(g_mat.uniform(*ranges.shininess)))
        if self.parts["room"]:
            floor_z = self._draw_surfaces(g_surf, ranges, cam, out)
            self._draw_distractors(g_dist, ranges, cam, floor_z, out)
        return out

    def _draw_camera(self, rng: np.random.Generator, r: RoomRanges) -> tuple[np.ndarray, np.ndarray, float]:
        jitter = (*rng.uniform(-r.camera_pos_m, r.camera_pos_m, 3), *rng.uniform(-r.camera_rot_deg,
                                                                                  r.camera_rot_deg, 3))
        pos, rot = offset_camera(self.cam_pos0, self.nominal.rot, tuple(float(x) for x in jitter))
        return pos, _quat(rot), self.fovy0 * float(rng.uniform(1 - r.fov_share, 1 + r.fov_share))

    def _draw_lights(self, rng: np.random.Generator, r: RoomRanges, out: SceneDraw) -> None:
        n = int(rng.integers(r.lights[0], r.lights[1] + 1))
        s = float(rng.uniform(*r.light_scale)) * self.scene.settings.light_scale
        w = rng.dirichlet(np.full(n, 2.0))
        lights = []
        for k in range(n):
            az = math.radians(float(rng.uniform(-110, 110)))
            el = math.radians(float(rng.uniform(15, 75)))
            toward = math.cos(el) * (math.sin(az) * self.right_h - math.cos(az) * self.forward_h) + \
                math.sin(el) * np.array([0.0, 0.0, 1.0])
            t = float(rng.uniform(*r.kelvin))
            colour = kelvin_rgb(t)
            lights.append(Light(dir=-toward, pos=self.centre + 3.0 * toward,
                                diffuse=KEY_FILL_DIFFUSE * s * w[k] * colour,
                                specular=0.1 * s * w[k] * colour * float(rng.uniform(0, 2)), kelvin=t,
                                castshadow=False))
        out.shadows = bool(rng.random() < r.shadow_share)
        if out.shadows:
            lights[int(np.argmax(w))].castshadow = True
        h = s * float(rng.uniform(0.5, 1.0))
        head = kelvin_rgb(float(rng.uniform(*r.kelvin)))
        out.headlight = (HEADLIGHT[0] * h * head, HEADLIGHT[1] * h * head)
        out.lights, out.light_scale = lights, s

    def _texture(self, rng: np.random.Generator, r: RoomRanges, size: int) -> tuple[str, np.ndarray, float]:
        name, img = random_texture(rng, size, r.photo_share, r.photos)
        lo = max(r.tile_m[0], 1.0) if name.startswith("photo:") else r.tile_m[0]
        return name, img, float(rng.uniform(min(lo, r.tile_m[1]), r.tile_m[1]))

    def _wall(self, rng: np.random.Generator, r: RoomRanges, normal: np.ndarray, cam: CameraFrame,
              floor_z: float, back: bool) -> Surface:
        """A vertical plane facing ``normal`` with the arm's envelope and both cameras in front of it."""
        pts = np.vstack([self.envelope.points, cam.pos, self.nominal.pos])
        offset = float((pts @ normal).min()) - MARGIN_M - float(rng.uniform(*r.wall_gap_m))
        centre = self.centre - (self.centre @ normal - offset) * normal
        centre[2] = floor_z + WALL_HALF_H
        name, img, tile = self._texture(rng, r, TEX_SIZE if back else SIDE_TEX_SIZE)
        shade = float(rng.uniform(0.7, 1.0))
        return Surface(centre, _quat(_plane_axes(normal)), np.array(WALL_SIZE), img, name,
                       (2 * PLANE_HALF_M / tile, 2 * WALL_HALF_H / tile), (shade, shade, shade, 1.0), normal, offset)

    def _draw_surfaces(self, rng: np.random.Generator, r: RoomRanges, cam: CameraFrame, out: SceneDraw) -> float:
        g_floor, g_table, g_back, g_left, g_right = _child(rng, 5)
        table = bool(g_table.random() < r.table_p)
        floor_z = -float(g_table.uniform(0.55, 0.9)) if table else -0.001
        name, img, tile = self._texture(g_floor, r, SIDE_TEX_SIZE)
        shade = float(g_floor.uniform(0.6, 1.0))
        base = np.array([self.centre[0], self.centre[1], floor_z])
        out.surfaces["room_floor"] = Surface(base, np.array([1.0, 0, 0, 0]), np.array(FLOOR_SIZE), img, name,
                                             (2 * PLANE_HALF_M / tile,) * 2, (shade, shade, shade, 1.0))
        out.surfaces["room_table"] = None
        if table:
            half = np.array([g_table.uniform(0.5, 1.4), g_table.uniform(0.35, 0.9), g_table.uniform(0.015, 0.04)])
            centre = np.array([g_table.uniform(-0.3, 0.5), g_table.uniform(-0.2, 0.2), -half[2]])
            yaw = math.atan2(self.forward_h[0], self.forward_h[1])
            name, img, _ = self._texture(g_table, r, TABLE_TEX_SIZE)
            out.surfaces["room_table"] = Surface(centre, _yaw_quat(-yaw), half, img, name, (1.0, 1.0))
        out.surfaces["room_wall_back"] = self._wall(g_back, r, -self.forward_h, cam, floor_z, True)
        for side, g, sign in (("left", g_left, 1.0), ("right", g_right, -1.0)):
            if g.random() < r.side_wall_p:
                a = math.radians(float(g.uniform(*r.wall_angle_deg)))
                normal = sign * math.cos(a) * self.right_h - math.sin(a) * self.forward_h
                out.surfaces[f"room_wall_{side}"] = self._wall(g, r, normal, cam, floor_z, False)
            else:
                out.surfaces[f"room_wall_{side}"] = None
        return floor_z

    def _draw_distractors(self, rng: np.random.Generator, r: RoomRanges, cam: CameraFrame, floor_z: float,
                          out: SceneDraw) -> None:
        from sim.textures import PROCEDURAL, procedural_texture

        grid = self.envelope.depth_grid(cam)
        walls = [s for k, s in out.surfaces.items() if k.startswith("room_wall") and s is not None]
        table = out.surfaces.get("room_table")
        n = int(rng.integers(r.distractors[0], r.distractors[1] + 1))
        kids = _child(rng, N_DISTRACTORS + 1)
        out.object_textures = [procedural_texture(PROCEDURAL[int(kids[-1].integers(len(PROCEDURAL)))], kids[-1],
                                                  OBJECT_TEX_SIZE) for _ in range(N_OBJECT_TEXTURES)]
        out.distractors = []
        back = out.surfaces["room_wall_back"]
        assert back is not None and back.normal is not None
        far = float(cam.pos @ back.normal - back.offset)          # the camera's distance to the back wall
        for k in range(n):
            d = self._one_distractor(kids[k], r, cam, grid, walls, table, floor_z, far)
            if d is not None:
                out.distractors.append(d)

    def _one_distractor(self, rng: np.random.Generator, r: RoomRanges, cam: CameraFrame, grid: DepthGrid,
                        walls: list[Surface], table: Surface | None, floor_z: float, far: float) -> Distractor | None:
        shape = SHAPES[int(rng.integers(len(SHAPES)))]
        lo, hi = math.log(r.distractor_m[0]), math.log(r.distractor_m[1])
        a, b, c = np.exp(rng.uniform(lo, hi, 3))
        size, radius, half_h = {
            "box": ([a, b, c], math.sqrt(a * a + b * b + c * c), c),
            "sphere": ([a, 0, 0], a, a),
            "capsule": ([a, c, 0], a + c, a + c),
            "cylinder": ([a, c, 0], math.hypot(a, c), c),
            "ellipsoid": ([a, b, c], max(a, b, c), c),
        }[shape]
        on_surface = bool(rng.random() < 0.6)
        rgba = np.array([*random_colour(rng), 1.0])
        spec, shin = float(rng.uniform(0, 0.8)), float(rng.uniform(0, 1))
        tex = int(rng.integers(N_OBJECT_TEXTURES)) if rng.random() < r.textured_share else -1
        rep = float(rng.uniform(1, 4))
        for _ in range(16):
            u, v = rng.uniform(-0.1, 1.1, 2)
            depth = float(rng.uniform(0.4 * cam.base_depth, max(0.4 * cam.base_depth, far - radius)))
            pos = cam.point(float(u), float(v), depth / cam.base_depth)
            quat = _uniform_quat(rng)
            if on_surface:
                top = floor_z
                if table is not None:
                    local = np.abs(_rotate_inv(table.quat, pos - table.pos))
                    if local[0] <= table.size[0] and local[1] <= table.size[1]:
                        top = 0.0
                pos[2] = top + half_h
                quat = _yaw_quat(float(rng.uniform(0, 2 * math.pi)))
            elif pos[2] - radius < floor_z:
                continue
            if any(pos @ w.normal - w.offset < radius for w in walls):
                continue
            if table is not None and not on_surface and _sphere_hits_box(pos, radius, table):
                continue
            if grid.clear(pos, radius):
                return Distractor(shape, pos, quat, np.asarray(size, float), radius, rgba, spec, shin, tex, rep)
        return None

    # ---- applying
    def apply(self, draw: SceneDraw) -> None:
        """Write ``draw`` into the scene's model (uploading changed textures) and run ``mj_forward``."""
        s, m = self.scene, self.scene.model
        if self.parts["camera"]:
            pos, quat, fovy = draw.camera if draw.camera is not None else (self.cam_pos0, self.cam_quat0, self.fovy0)
            m.cam_pos[self._cam], m.cam_quat[self._cam], m.cam_fovy[self._cam] = pos, quat, fovy
        if self.parts["lights"] and draw.lights is not None:
            self._apply_lights(draw)
        if self.parts["material"] and draw.arm_rgba is not None and draw.arm_specular is not None:
            m.geom_rgba[self.arm_geoms] = draw.arm_rgba
            mats = m.geom_matid[self.arm_geoms]
            m.mat_specular[mats[mats >= 0]], m.mat_shininess[mats[mats >= 0]] = draw.arm_specular
        upload: list[int] = []
        if self.parts["room"]:
            upload += self._apply_room(draw)
        s.upload_textures(upload)
        mujoco.mj_forward(m, s.data)

    def _apply_lights(self, draw: SceneDraw) -> None:
        m = self.scene.model
        for name in ("key", "fill"):
            m.light_active[m.light(name).id] = 0
        assert draw.lights is not None and draw.headlight is not None
        for k in range(N_LIGHTS):
            lid = m.light(f"room_light{k}").id
            if k >= len(draw.lights):
                m.light_active[lid] = 0
                continue
            li = draw.lights[k]
            m.light_active[lid] = 1
            m.light_dir[lid], m.light_pos[lid] = li.dir, li.pos
            m.light_diffuse[lid], m.light_specular[lid], m.light_ambient[lid] = li.diffuse, li.specular, 0.0
            m.light_castshadow[lid] = int(li.castshadow)
        m.vis.headlight.ambient[:], m.vis.headlight.diffuse[:] = draw.headlight
        self.scene.shadows = draw.shadows

    def _apply_room(self, draw: SceneDraw) -> list[int]:
        m = self.scene.model
        upload = []
        for name, surf in draw.surfaces.items():
            gid = m.geom(name).id
            if surf is None:
                m.geom_group[gid] = HIDDEN_GEOM_GROUP
                continue
            m.geom_group[gid] = BACKGROUND_GROUP
            m.geom_pos[gid], m.geom_quat[gid], m.geom_size[gid] = surf.pos, surf.quat, surf.size
            if m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_BOX:       # the table; planes keep rbound 0
                m.geom_rbound[gid], m.geom_aabb[gid] = float(np.linalg.norm(surf.size)), [0, 0, 0, *surf.size]
            mat = m.material(name).id
            m.mat_texrepeat[mat] = surf.texrepeat
            m.mat_rgba[mat] = surf.rgba
            upload.append(write_texture(m, name, surf.texture))
        for k, img in enumerate(draw.object_textures):
            upload.append(write_texture(m, f"room_object{k}", img))
        placed = draw.distractors or []
        for i in range(N_DISTRACTORS):
            gid = m.geom(f"room_distractor{i}").id
            if i >= len(placed):
                m.geom_group[gid] = HIDDEN_GEOM_GROUP
                continue
            d = placed[i]
            mat = m.material(f"room_distractor{i}").id
            m.geom_group[gid] = BACKGROUND_GROUP
            m.geom_type[gid] = _GEOM[d.shape]
            m.geom_pos[gid], m.geom_quat[gid], m.geom_size[gid] = d.pos, d.quat, d.size
            m.geom_rbound[gid], m.geom_aabb[gid] = d.radius, [0.0, 0.0, 0.0, *_half_extents(d.shape, d.size)]
            m.mat_rgba[mat], m.mat_specular[mat], m.mat_shininess[mat] = d.rgba, d.specular, d.shininess
            m.mat_texid[mat, mujoco.mjtTextureRole.mjTEXROLE_RGB] = \
                m.texture(f"room_object{d.texture}").id if d.texture >= 0 else -1
            m.mat_texrepeat[mat] = (d.texrepeat, d.texrepeat)
        return upload


def _half_extents(shape: str, size: np.ndarray) -> list[float]:
    """The local bounding box half-sizes of a primitive (MuJoCo's size conventions)."""
    a, b, c = (float(x) for x in size)
    return {"box": [a, b, c], "sphere": [a, a, a], "capsule": [a, a, a + b], "cylinder": [a, a, b],
            "ellipsoid": [a, b, c]}[shape]


def _rotate_inv(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    out, inv = np.zeros(3), np.zeros(4)
    mujoco.mju_negQuat(inv, np.asarray(quat, float))
    mujoco.mju_rotVecQuat(out, np.asarray(v, float), inv)
    return out


def _sphere_hits_box(c: np.ndarray, r: float, box: Surface) -> bool:
    local = np.abs(_rotate_inv(box.quat, c - box.pos))
    return bool(np.linalg.norm(np.maximum(local - box.size, 0.0)) < r)


def write_texture(model: mujoco.MjModel, name: str, rgb: np.ndarray) -> int:
    """Copy an (H, W, 3) uint8 RGB image into texture ``name``'s slice of ``model.tex_data``; returns its id."""
    tid = model.texture(name).id
    h, w, c = int(model.tex_height[tid]), int(model.tex_width[tid]), int(model.tex_nchannel[tid])
    if rgb.shape != (h, w, c):
        raise RoomError(f"texture {name} is {w}x{h}x{c}, got an image of shape {rgb.shape}")
    adr = int(model.tex_adr[tid])
    model.tex_data[adr:adr + h * w * c] = rgb.reshape(-1)
    return tid


# --------------------------------------------------------------------------------------------- an image backdrop


def place_backdrop(scene: RoomScene, image_rgb: np.ndarray, floor_shade: float = 0.45) -> None:
    """Texture ``image_rgb`` onto ``backdrop_wall`` and, ``floor_shade`` times darker and mirrored so that the
    picture's bottom edge meets the wall's, onto ``backdrop_floor``.

    The wall is vertical, faces the camera along its horizontal view direction at ``D = max(1.6 Z₀,
    farthest arm envelope point + 0.15 m)`` and covers the view 1.35 times over, from the floor (z = 0) up;
    the picture is centre-cropped to the wall's aspect ratio. The floor runs from under the camera to the wall.
    """
    m = scene.model
    rnd = _Layout(scene)
    d_wall = max(1.6 * rnd.nominal.base_depth,
                 float(((rnd.envelope.points - rnd.nominal.pos) @ rnd.forward_h).max()) + 0.15)
    f = rnd.nominal.focal_px
    half_w = 1.35 * d_wall * (rnd.nominal.width / 2) / f
    top = float(rnd.nominal.pos[2]) + 1.35 * d_wall * (rnd.nominal.height / 2) / f
    floor_z = -0.001
    cam_h = np.array([rnd.nominal.pos[0], rnd.nominal.pos[1], floor_z])
    wall_c = cam_h + rnd.forward_h * d_wall
    wall_c[2] = floor_z + (top - floor_z) / 2
    geoms = {
        "backdrop_wall": (wall_c, _plane_axes(-rnd.forward_h), [half_w, (top - floor_z) / 2, 0.5],
                          fit_image(image_rgb, BACKDROP_TEX_SIZE, BACKDROP_TEX_SIZE, half_w / ((top - floor_z) / 2))),
        "backdrop_floor": (cam_h + rnd.forward_h * d_wall / 2, np.column_stack([rnd.right_h, rnd.forward_h,
                                                                                 [0.0, 0.0, 1.0]]),
                           [half_w, d_wall / 2, 0.5],
                           (fit_image(image_rgb, TEX_SIZE, TEX_SIZE, half_w / (d_wall / 2))[::-1].astype(np.float32)
                            * floor_shade).astype(np.uint8)),
    }
    for name, (pos, axes, size, tex) in geoms.items():
        gid = m.geom(name).id
        m.geom_pos[gid], m.geom_quat[gid], m.geom_size[gid] = pos, _quat(axes), size
        write_texture(m, name, np.ascontiguousarray(tex))
    scene.upload_textures([m.texture(n).id for n in geoms])
    mujoco.mj_forward(m, scene.data)

