"""Zenoh key expressions: every key is ``keyservo/<rig>/<stream>``."""

from __future__ import annotations

import re

from common.settings import SettingsError

PREFIX = "keyservo"
DEFAULT_RIG = "sim0"

ROBOT_STATE = "robot/state"
ROBOT_STATUS = "robot/status"
CAMERA_IMAGE = "camera/image"
CAMERA_TRUTH = "camera/truth"
INPAINT_IMAGE = "inpaint/image"
DETECT_KEYPOINTS = "detect/keypoints"
TRACK_KEYPOINTS = "track/keypoints"
SERVO_GOAL = "servo/goal"
GOAL_IMAGE = "goal/image"
SERVO_COMMAND = "servo/command"
SERVO_STATUS = "servo/status"

# Internal legs of a goal/image on its way to servo/goal (see services.detect.stage): the inpainter's
# version of the goal frame, and, for the inpainter's auto policy, detect's reading of the goal frame itself.
INPAINT_GOAL = "inpaint/goal"
DETECT_GOAL = "detect/goal"

STREAMS = (ROBOT_STATE, ROBOT_STATUS, CAMERA_IMAGE, CAMERA_TRUTH, INPAINT_IMAGE, DETECT_KEYPOINTS, TRACK_KEYPOINTS,
           SERVO_GOAL, GOAL_IMAGE, SERVO_COMMAND, SERVO_STATUS)
INTERNAL_STREAMS = (INPAINT_GOAL, DETECT_GOAL)

_RIG_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_rig(rig: str) -> str:
    if not _RIG_RE.match(rig):
        raise SettingsError(f"rig name {rig!r} must be letters, digits, '-' or '_' (for example 'sim0')")
    return rig


def key(rig: str, stream: str) -> str:
    """``key("sim0", "camera/image") == "keyservo/sim0/camera/image"``."""
    return f"{PREFIX}/{check_rig(rig)}/{stream}"


def alive(rig: str, service: str) -> str:
    return f"{PREFIX}/{check_rig(rig)}/alive/{service}"


def stats(rig: str, service: str) -> str:
    """Queryable that answers a service's message counters as JSON."""
    return f"{PREFIX}/{check_rig(rig)}/stats/{service}"


def all_streams(rig: str) -> str:
    return f"{PREFIX}/{check_rig(rig)}/**"


def split_key(full_key: str) -> tuple[str, str] | None:
    """``(rig, stream)`` of a full key ``keyservo/<rig>/<stream>``; None for a key outside keyservo/."""
    parts = full_key.split("/", 2)
    return (parts[1], parts[2]) if len(parts) == 3 and parts[0] == PREFIX else None


def stream_of(rig: str, full_key: str) -> str:
    """Inverse of :func:`key`: the ``<stream>`` part of a full key."""
    head = f"{PREFIX}/{rig}/"
    if not full_key.startswith(head):
        raise ValueError(f"{full_key!r} is not under {head}")
    return full_key[len(head):]
