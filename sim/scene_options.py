"""Scene options that every command checks the same way: the background and the camera offset.

``sim.scene`` re-exports all of these; a command validates ``--background`` with
:func:`check_background` and ``--camera-offset`` with :func:`parse_camera_offset`, and nothing else.

Backgrounds: ``black``, ``clutter``, ``room`` (:data:`BACKGROUNDS`); any other value is an image:
``skimage:NAME`` (a photograph that ships in the scikit-image wheel: :mod:`sim.textures`) or the
path of an image file. A missing or unreadable file is one :class:`BackgroundError` line.

Camera offset: ``(DX, DY, DZ, ROLL, PITCH, YAW)``, metres and degrees, in the camera's own OpenCV axes
(x right, y down, z forward). With ``C = R F`` those axes as columns (``R`` MuJoCo's right, up, back;
``F = diag(1, −1, −1)``)::

    o' = o + C (DX, DY, DZ),      C' = C · R_y(YAW) · R_x(PITCH) · R_z(ROLL)

so +YAW pans right, +PITCH tilts up and +ROLL turns the camera's right edge down, each about the
camera's own axes.
"""

from __future__ import annotations

import math

import numpy as np

from common.settings import SettingsError

BACKGROUNDS = ("black", "clutter", "room")   # named backgrounds; any other value is an image (check_background)
SKIMAGE_PREFIX = "skimage:"                   # background "skimage:NAME": a photograph that ships with scikit-image
NO_OFFSET = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
OFFSET_LIMITS = (1.0, 45.0)                   # |DX|, |DY|, |DZ| <= 1 m; |ROLL|, |PITCH|, |YAW| <= 45 degrees


class SceneError(ValueError):
    """Bad scene settings, a bad argument to a :class:`Scene` method, or no goal found."""


class SceneSettingsError(SceneError, SettingsError):
    """A :class:`~sim.scene.SceneSettings` field out of range (size, occluder, pool, mesh reduction, light)."""


class BackgroundError(SceneError, SettingsError):
    """A background that is neither a named one nor a readable image."""


class CameraOffsetError(SceneError, SettingsError):
    """A camera offset that is not six numbers DX,DY,DZ,ROLL,PITCH,YAW within the limits."""


_BACKGROUND_HELP = "choose one of black, clutter, room, skimage:NAME or the path of an image file"


def background_kind(value: str) -> str:
    """``black``, ``clutter`` or ``room`` for a named background, else ``image``."""
    return value if value in BACKGROUNDS else "image"


def background_image(value: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image background (``skimage:NAME`` or a file); BackgroundError otherwise."""
    from sim.textures import TextureError, photo, read_image_rgb

    try:
        if value.startswith(SKIMAGE_PREFIX):
            return photo(value[len(SKIMAGE_PREFIX):])
        return read_image_rgb(value)
    except TextureError as exc:
        raise BackgroundError(f"--background {value}: {str(exc).split(': ', 1)[-1]}; {_BACKGROUND_HELP}") from None


def check_background(value: object) -> str:
    """``value`` when it names a background or an image that can be read; else :class:`BackgroundError`
    in one line. The one check every command's ``--background`` goes through."""
    if not isinstance(value, str) or not value:
        raise BackgroundError(f"--background {value!r}: {_BACKGROUND_HELP}")
    if background_kind(value) == "image":
        background_image(value)
    return value


def parse_camera_offset(text: str | tuple[float, ...] | list[float] | None) -> tuple[float, ...]:
    """``"DX,DY,DZ,ROLL,PITCH,YAW"`` (metres, degrees; empty = no offset) → a checked 6-tuple."""
    if text is None or (isinstance(text, str) and not text.strip()):
        return NO_OFFSET
    fmt = "give DX,DY,DZ,ROLL,PITCH,YAW in metres and degrees, e.g. 0.05,0,0,0,0,3"
    try:
        values = tuple(float(x) for x in (text.split(",") if isinstance(text, str) else text))
    except (TypeError, ValueError):
        raise CameraOffsetError(f"--camera-offset {text!r}: {fmt}") from None
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise CameraOffsetError(f"--camera-offset {text!r}: {fmt}")
    m, deg = OFFSET_LIMITS
    if any(abs(v) > m for v in values[:3]) or any(abs(v) > deg for v in values[3:]):
        raise CameraOffsetError(f"--camera-offset {text!r}: keep |DX|,|DY|,|DZ| <= {m:g} m and "
                                f"|ROLL|,|PITCH|,|YAW| <= {deg:g} degrees")
    return values


def _rot(axis: int, deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def offset_camera(pos: np.ndarray, rot: np.ndarray, offset: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The camera at ``pos`` with MuJoCo axes ``rot`` (columns right, up, back) moved by ``offset``
    (module docstring: translation in its own OpenCV axes, then yaw, pitch, roll about them);
    returns (position, MuJoCo axes)."""
    flip = np.diag([1.0, -1.0, -1.0])
    dx, dy, dz, roll, pitch, yaw = offset
    cv = np.asarray(rot, float) @ flip
    moved = cv @ _rot(1, yaw) @ _rot(0, pitch) @ _rot(2, roll)
    return np.asarray(pos, float) + cv @ np.array([dx, dy, dz]), moved @ flip
