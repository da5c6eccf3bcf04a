"""Names and helpers of the assembled MuJoCo model that the scene, the room and the envelope share.

The scene (:mod:`sim.scene`) builds the model with these names: the camera, the render groups its geoms
go in, the lights' colours. The room (:mod:`sim.room`) and the envelope (:mod:`sim.envelope`) read and
edit the compiled model through the same names, and see a :class:`sim.scene.Scene` as a :class:`SceneView`
(what they use of one), so that neither imports the scene. This module imports none of the three.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import mujoco
import numpy as np

from sim.scene_options import SceneError

if TYPE_CHECKING:
    from common.profiles import Profile

CAMERA_NAME = "cam"
ARM_VISUAL_GROUP = 0        # geoms drawn in every render
OCCLUDER_GROUP = 1          # visual-only occluders between the camera and the arm
MARKER_GROUP = 2            # the plates; hidden when rendering with markers off
BACKGROUND_GROUP = 4        # the clutter backdrop and its distractors
COLLISION_GROUP = 3         # collision-only geoms, never drawn
SITE_GROUP = 5              # marker-centre sites, never drawn

# Light colours at light_scale = 1 (grey levels): (ambient, diffuse, specular).
KEY_LIGHT = (0.0, 0.55, 0.1)        # directional, from the camera side, above
FILL_LIGHT = (0.0, 0.30, 0.0)       # directional, from the camera side, low
HEADLIGHT = (0.25, 0.45, 0.0)       # MuJoCo's camera headlight


def joint_addresses(model: mujoco.MjModel, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(qpos addresses, dof addresses) of the named hinge joints."""
    qadr, dadr = [], []
    for name in names:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise SceneError(f"joint {name!r} is not in the model")
        qadr.append(model.jnt_qposadr[jid])
        dadr.append(model.jnt_dofadr[jid])
    return np.asarray(qadr, np.intp), np.asarray(dadr, np.intp)


class ImageSettings(Protocol):
    """What the room reads of a scene's settings (:class:`sim.scene.SceneSettings`)."""

    @property
    def width(self) -> int: ...

    @property
    def height(self) -> int: ...

    @property
    def light_scale(self) -> float: ...


class SceneView(Protocol):
    """What the room and the envelope use of a :class:`sim.scene.Scene`: its compiled model and data, its rig,
    its settings, its camera, its shadow flag and its texture upload."""

    shadows: bool

    @property
    def model(self) -> mujoco.MjModel: ...

    @property
    def data(self) -> mujoco.MjData: ...

    @property
    def profile(self) -> Profile: ...

    @property
    def settings(self) -> ImageSettings: ...

    @property
    def camera_id(self) -> int: ...

    def upload_textures(self, texture_ids: list[int]) -> None: ...
