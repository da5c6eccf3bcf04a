"""ROS 2 messages (as ``rosbags`` deserialises them) → keyservo messages.

Two kinds of failure: :class:`Unsupported` is a topic this project cannot use at all (a 16-bit depth image, an
encoding it does not read, a joint the profile needs that the topic does not have); the reader refuses the
topic in one line before it plays or writes anything. :class:`ConvertError` is one bad message (a short data
buffer, a NaN position); the reader counts and skips it.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import cv2
import numpy as np

from common import messages as msg

COLOUR_ENCODINGS = ("bgr8", "rgb8", "mono8", "bgra8", "rgba8", "8uc1", "8uc3", "8uc4")
DEPTH_ENCODINGS = ("16uc1", "mono16", "16sc1", "32fc1", "bgr16", "rgb16", "bgra16", "rgba16")
MAX_SIDE = 4096           # common.messages' limit on an image side
MAX_JOINTS = 32           # and on a joint state's or command's joints


class ConvertError(msg.MessageError):
    """One ROS message that does not convert (counted and skipped)."""


class Unsupported(ConvertError):
    """A topic whose messages this project cannot use (refused in one line)."""


def stamp_ns(t) -> int:
    """``builtin_interfaces/Time`` → ns."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def _check_size(h: int, w: int) -> None:
    if not (0 < h <= MAX_SIDE and 0 < w <= MAX_SIDE):
        raise ConvertError(f"image size {w}x{h} outside 1..{MAX_SIDE}")


def bgr_from_image(m) -> np.ndarray:
    """A ``sensor_msgs/msg/Image`` as an (H, W, 3) uint8 BGR array (rows unpadded, alpha dropped, grey spread)."""
    enc = str(m.encoding).strip().lower()
    h, w, step = int(m.height), int(m.width), int(m.step)
    if enc in DEPTH_ENCODINGS or enc.startswith(("16", "32", "64")):
        raise Unsupported(f"encoding {m.encoding} is a 16-bit or float depth image; keyservo's perception takes "
                          f"colour or grey 8-bit frames ({', '.join(COLOUR_ENCODINGS[:5])}): map the colour topic")
    if enc not in COLOUR_ENCODINGS:
        raise Unsupported(f"encoding {m.encoding!r} is not one keyservo reads; it takes "
                          f"{', '.join(COLOUR_ENCODINGS[:5])} (or a CompressedImage topic)")
    _check_size(h, w)
    ch = 1 if enc in ("mono8", "8uc1") else 4 if enc in ("bgra8", "rgba8", "8uc4") else 3
    data = np.asarray(m.data, np.uint8).reshape(-1)
    if step < w * ch or data.size < step * (h - 1) + w * ch:
        raise ConvertError(f"{data.size} bytes with step {step} for a {w}x{h} {m.encoding} image")
    rows = np.lib.stride_tricks.as_strided(data, (h, w * ch), (step, 1)) if step != w * ch else \
        data[:h * step].reshape(h, w * ch)
    img = rows.reshape(h, w, ch)
    if ch == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if enc.startswith("rgb"):
        img = img[..., 2::-1] if ch == 4 else img[..., ::-1]
    elif ch == 4:
        img = img[..., :3]
    return np.ascontiguousarray(img)


_COMPRESSED_AS = re.compile(r"compressed\s+(\w+)")


def bgr_from_compressed(m) -> np.ndarray:
    """A ``sensor_msgs/msg/CompressedImage`` (jpeg, png; image_transport's ``"rgb8; jpeg compressed bgr8"`` too)."""
    fmt = str(m.format).strip().lower()
    if "compresseddepth" in fmt:
        raise Unsupported(f"format {m.format!r} is a compressed depth image; keyservo's perception takes colour "
                          "frames: map the colour topic")
    buf = np.asarray(m.data, np.uint8).reshape(-1)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise ConvertError(f"{buf.size} bytes that do not decode as an image (format {m.format!r})")
    if img.dtype != np.uint8:
        raise Unsupported(f"format {m.format!r} holds {img.dtype} pixels (a 16-bit depth image?); keyservo's "
                          "perception takes 8-bit colour frames: map the colour topic")
    _check_size(img.shape[0], img.shape[1])
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        img = img[..., :3]
    as_ = _COMPRESSED_AS.search(fmt)
    if as_ is not None and as_.group(1).startswith("rgb"):     # the pixels were compressed in RGB order
        img = img[..., ::-1]
    return np.ascontiguousarray(img)


def state_from_joint_state(m, joints: Sequence[str] | None, topic: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, q, q̇) of a ``sensor_msgs/msg/JointState``; ``joints``: the profile's joints, picked by name.

    An empty velocity is zeros (many drivers leave it out); a velocity of another length, or a non-finite value,
    is a bad message.
    """
    names = [str(n) for n in m.name]
    q = np.asarray(m.position, np.float64)
    qd = np.asarray(m.velocity, np.float64)
    if len(q) != len(names):
        raise ConvertError(f"{len(names)} joint names and {len(q)} positions")
    if qd.size == 0:
        qd = np.zeros(len(q))
    elif len(qd) != len(q):
        raise ConvertError(f"{len(q)} positions and {len(qd)} velocities")
    if joints is not None:
        index = {n: i for i, n in enumerate(names)}
        missing = [j for j in joints if j not in index]
        if missing:
            raise Unsupported(f"{topic} has no joint {', '.join(missing)} of the profile (it has "
                              f"{', '.join(names) or 'none'}); pick the profile whose joints it reports with "
                              "--profile")
        pick = [index[j] for j in joints]
        names, q, qd = list(joints), q[pick], qd[pick]
    if not (np.isfinite(q).all() and np.isfinite(qd).all()):
        raise ConvertError("a position or velocity is NaN or inf")
    return names, q, qd


def command_from_array(m, names: Sequence[str] | None, topic: str) -> tuple[list[str], np.ndarray]:
    """(names, q̇) of a ``std_msgs/msg/Float64MultiArray`` velocity command, its values taken from data_offset."""
    data = np.asarray(m.data, np.float64)[int(m.layout.data_offset):]
    if not np.isfinite(data).all():
        raise ConvertError("a velocity is NaN or inf")
    if names is None:
        raise Unsupported(f"{topic}: a Float64MultiArray does not name its joints; pass --profile so that its "
                          "values are read as the profile's active joints")
    if len(data) != len(names):
        raise ConvertError(f"{len(data)} values for the {len(names)} joints {', '.join(names)}")
    return list(names), data


def stamps_of(stages: Sequence[str], ns: Sequence[int]) -> dict[str, int]:
    if len(stages) != len(ns):
        raise ConvertError(f"{len(stages)} stamp stages and {len(ns)} stamps")
    return {str(s): int(t) for s, t in zip(stages, ns)}


def keypoints_from_msg(m) -> msg.Keypoints:
    """A ``keyservo_msgs/msg/Keypoints`` → :class:`common.messages.Keypoints` (check it with :func:`payload`)."""
    x, y = np.asarray(m.x, np.float64), np.asarray(m.y, np.float64)
    k = len(x)
    fields = {"y": len(y), "visible": len(m.visible), "confidence": len(m.confidence), "status": len(m.status)}
    bad = [f"{name} has {n}" for name, n in fields.items() if n != k]
    if bad:
        raise ConvertError(f"{k} x values but {', '.join(bad)}")
    jac = None
    if int(m.jacobian_cols) > 0:
        j = np.asarray(m.jacobian, np.float64)
        if j.size != 2 * k * int(m.jacobian_cols):
            raise ConvertError(f"jacobian: {j.size} values for {2 * k} rows of {m.jacobian_cols}")
        jac = j.reshape(2 * k, int(m.jacobian_cols))
    size = (int(m.image_width), int(m.image_height)) if m.image_width and m.image_height else None
    out = msg.Keypoints(seq=int(m.seq), stamps=stamps_of(m.stamp_stages, m.stamp_ns), kind=str(m.kind),
                        xy=np.stack([x, y], axis=1) if k else np.zeros((0, 2)),
                        visible=np.asarray(m.visible, bool), confidence=np.asarray(m.confidence, np.float32),
                        status=np.asarray(m.status, np.uint8), jacobian=jac, image_size=size)
    return out


def status_from_msg(m) -> msg.ServoStatus:
    """A ``keyservo_msgs/msg/ServoStatus`` → :class:`common.messages.ServoStatus` (an empty array: not sent)."""
    jhat = None
    j = np.asarray(m.jhat, np.float64)
    if j.size:
        cols = int(m.jhat_cols)
        if cols <= 0 or j.size % cols:
            raise ConvertError(f"jhat: {j.size} values do not make rows of {cols}")
        jhat = j.reshape(-1, cols)
    dq = np.asarray(m.dq, np.float64)
    fe = np.asarray(m.feature_error, np.float64)
    out = msg.ServoStatus(seq=int(m.seq), stamps=stamps_of(m.stamp_stages, m.stamp_ns), phase=str(m.phase),
                          error_px=float(m.error_px), cond=float(m.cond), reason=str(m.reason), jhat=jhat,
                          dq=dq if dq.size else None, feature_error=fe if fe.size else None)
    return out


def payload(m: msg.Message) -> bytes:
    """``m`` encoded, and checked by its own decoder so that a bad value is a :class:`ConvertError`.

    Frames, joint states and commands are built here from values already checked (pixels, finite values,
    matching lengths), so only their joint count is looked at; keypoints and status take the full decode.
    """
    data = m.encode()
    if isinstance(m, (msg.JointState, msg.JointCommand)):
        if len(m.qdot) > MAX_JOINTS:
            raise ConvertError(f"{len(m.qdot)} joints, at most {MAX_JOINTS}")
    elif not isinstance(m, msg.Frame):
        try:
            type(m).decode(data)
        except msg.MessageError as exc:
            raise ConvertError(str(exc)) from None
    return data
