"""Message types and their msgpack codecs.

Every message is a msgpack map with three header fields:

* ``schema``: ``"keyservo.<Type>/<version>"``;
* ``seq``: the camera frame the message derives from (non-negative int);
* ``stamps``: ``{stage: wall-clock ns}``, each stage adding its own.

Arrays travel as ``{"dtype": str, "shape": [..], "data": bytes}``. Decoding checks every field
and raises :class:`MessageError` (one typed error) on anything malformed, including NaN/inf
where a finite value is required.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np


class MessageError(ValueError):
    """A payload that does not decode to a valid message."""


_ALLOWED_DTYPES = {"uint8", "bool", "int32", "int64", "float32", "float64"}
_MAX_KEYPOINTS = 64
_MAX_JOINTS = 32
_MAX_IMAGE_SIDE = 4096
_MAX_REASON = 500


def now_ns() -> int:
    return time.time_ns()


SEQ_RESTART_GAP = 100


def camera_restarted(seq: int, last_seq: int, capture_ns: int | None = None,
                     last_capture_ns: int | None = None) -> bool:
    """Whether a frame ``seq`` (captured at ``capture_ns``) starts a new stream after ``last_seq``.

    A restarted camera counts from 0 again. A step back in ``seq`` is a restart when it is ``SEQ_RESTART_GAP``
    or more frames, or when the frame was captured after the last one: a late or repeated frame of the same
    stream was captured before it (one camera, one clock). A replayed recording's stamps start over with its
    seq, so a replay that loops is told by the gap alone.
    """
    if seq > last_seq:
        return False
    if seq <= last_seq - SEQ_RESTART_GAP:
        return True
    return capture_ns is not None and last_capture_ns is not None and capture_ns > last_capture_ns


def source_time_ns(m: Message, log_ns: int) -> int:
    """A message's capture stamp, else its earliest stamp, else ``log_ns`` (its recording time)."""
    if "capture" in m.stamps:
        return int(m.stamps["capture"])
    return int(min(m.stamps.values())) if m.stamps else int(log_ns)


def encode_array(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    if a.dtype.name not in _ALLOWED_DTYPES:
        raise MessageError(f"dtype {a.dtype.name} not allowed; use one of {sorted(_ALLOWED_DTYPES)}")
    # the bytes as a view, packed straight into the message: ``a.tobytes()`` would make a fresh copy that packb
    # then copies again; the view gives the same bytes with one copy
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": memoryview(a.reshape(-1).view(np.uint8))}


def decode_array(obj: Any, name: str, *, dtype: str | None = None, shape: tuple[int | None, ...] | None = None,
                 finite: bool = False) -> np.ndarray:
    """Decode and validate one array field. ``None`` in ``shape`` matches any length."""
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise MessageError(f"{name}: expected an array map with dtype, shape, data")
    dt, shp, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dt, str) or dt not in _ALLOWED_DTYPES:
        raise MessageError(f"{name}: bad dtype {dt!r}")
    if dtype is not None and dt != dtype:
        raise MessageError(f"{name}: dtype {dt} but {dtype} required")
    if not isinstance(shp, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shp):
        raise MessageError(f"{name}: bad shape {shp!r}")
    if shape is not None:
        if len(shp) != len(shape) or any(w is not None and w != s for w, s in zip(shape, shp)):
            raise MessageError(f"{name}: shape {tuple(shp)} does not match {shape}")
    if not isinstance(data, bytes):
        raise MessageError(f"{name}: data must be bytes")
    itemsize = np.dtype(dt).itemsize
    if len(data) != itemsize * math.prod(shp):
        raise MessageError(f"{name}: {len(data)} bytes for shape {tuple(shp)} of {dt}")
    a = np.frombuffer(data, dtype=dt).reshape(shp)
    if finite and a.dtype.kind == "f" and not np.isfinite(a).all():
        raise MessageError(f"{name}: contains NaN or inf")
    return a


def _str_list(obj: Any, name: str, n: int | None = None) -> list[str]:
    if not isinstance(obj, list) or not all(isinstance(s, str) for s in obj):
        raise MessageError(f"{name}: expected a list of strings")
    if n is not None and len(obj) != n:
        raise MessageError(f"{name}: {len(obj)} names for {n} values")
    return list(obj)


def _finite_float(obj: Any, name: str) -> float:
    if isinstance(obj, bool) or not isinstance(obj, (int, float)) or not math.isfinite(obj):
        raise MessageError(f"{name}: expected a finite number, got {obj!r}")
    return float(obj)


@dataclass
class Message:
    """Base: header fields shared by every message."""

    SCHEMA: ClassVar[str] = ""
    seq: int = 0
    stamps: dict[str, int] = field(default_factory=dict)

    def stamp(self, stage: str, t_ns: int | None = None) -> None:
        self.stamps[stage] = now_ns() if t_ns is None else int(t_ns)

    def encode(self) -> bytes:
        body = {"schema": self.SCHEMA, "seq": int(self.seq), "stamps": dict(self.stamps)}
        body.update(self._body())
        return msgpack.packb(body, use_bin_type=True)

    def _body(self) -> dict[str, Any]:
        raise NotImplementedError

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Any:
        obj = unpack(payload)
        if obj.get("schema") != cls.SCHEMA:
            raise MessageError(f"schema {obj.get('schema')!r} but {cls.SCHEMA} expected")
        return cls._from(obj, *_header(obj))

    @classmethod
    def _from(cls, obj: dict[str, Any], seq: int, stamps: dict[str, int]) -> Any:
        raise NotImplementedError


def unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    try:
        obj = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(obj, dict):
        raise MessageError("payload is not a map")
    return obj


def _header(obj: dict[str, Any]) -> tuple[int, dict[str, int]]:
    seq, stamps = obj.get("seq"), obj.get("stamps")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise MessageError(f"seq: expected a non-negative int, got {seq!r}")
    if not isinstance(stamps, dict) or not all(
            isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) for k, v in stamps.items()):
        raise MessageError("stamps: expected a map of stage to int ns")
    return seq, dict(stamps)


@dataclass
class Frame(Message):
    """An image, ``bgr8`` (H, W, 3) uint8."""

    SCHEMA: ClassVar[str] = "keyservo.Frame/1"
    image: np.ndarray = field(default_factory=lambda: np.zeros((1, 1, 3), np.uint8))
    source: str = ""

    def _body(self) -> dict[str, Any]:
        return {"encoding": "bgr8", "image": encode_array(self.image), "source": self.source}

    @classmethod
    def _from(cls, obj, seq, stamps):
        if obj.get("encoding") != "bgr8":
            raise MessageError(f"encoding {obj.get('encoding')!r}; only bgr8 is supported")
        img = decode_array(obj.get("image"), "image", dtype="uint8", shape=(None, None, 3))
        if not (0 < img.shape[0] <= _MAX_IMAGE_SIDE and 0 < img.shape[1] <= _MAX_IMAGE_SIDE):
            raise MessageError(f"image: size {img.shape[:2]} outside 1..{_MAX_IMAGE_SIDE}")
        src = obj.get("source", "")
        if not isinstance(src, str):
            raise MessageError("source: expected a string")
        return cls(seq=seq, stamps=stamps, image=img, source=src)


KP_MEASURED, KP_PREDICTED, KP_GATED, KP_MISSING = 0, 1, 2, 3
KP_STATUS_NAMES = ("measured", "predicted", "gated", "missing")


@dataclass
class Keypoints(Message):
    """K image points in OpenCV pixel convention.

    ``xy`` (K, 2) float64 px (a keypoint not visible is NaN, or on detect's inpainted frames may carry the
    detector's weak peak); ``visible`` (K,) bool; ``confidence`` (K,) float32 in [0, 1];
    ``status`` (K,) uint8, one of measured/predicted/gated/missing (track sets it; detect uses
    measured or missing). ``kind`` says what the points are: detect, track, truth or goal.
    ``jacobian`` (2K, N), optional: in sim the camera's truth carries the true composite image
    Jacobian ∂p/∂q of the active joints, so Ĵ can be scored offline. ``image_size`` (W, H) px,
    optional: the size of the image the points were found in (detect sets it; track bounds its
    estimates to it).
    """

    SCHEMA: ClassVar[str] = "keyservo.Keypoints/1"
    KINDS: ClassVar[tuple[str, ...]] = ("detect", "track", "truth", "goal")
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    visible: np.ndarray | None = None
    confidence: np.ndarray | None = None
    status: np.ndarray | None = None
    kind: str = "detect"
    jacobian: np.ndarray | None = None
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        self.xy = np.asarray(self.xy, dtype=np.float64).reshape(-1, 2)
        if self.image_size is not None:
            self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        k = len(self.xy)
        self.visible = np.ones(k, bool) if self.visible is None else np.asarray(self.visible, bool)
        self.confidence = (self.visible.astype(np.float32) if self.confidence is None
                           else np.asarray(self.confidence, np.float32))
        self.status = (np.where(self.visible, KP_MEASURED, KP_MISSING).astype(np.uint8) if self.status is None
                       else np.asarray(self.status, np.uint8))

    def _body(self) -> dict[str, Any]:
        body = {"kind": self.kind, "xy": encode_array(self.xy), "visible": encode_array(self.visible),
                "confidence": encode_array(self.confidence), "status": encode_array(self.status)}
        if self.jacobian is not None:
            body["jacobian"] = encode_array(np.asarray(self.jacobian, np.float64))
        if self.image_size is not None:
            body["image_size"] = list(self.image_size)
        return body

    @classmethod
    def _from(cls, obj, seq, stamps):
        kind = obj.get("kind")
        if kind not in cls.KINDS:
            raise MessageError(f"kind {kind!r} not in {cls.KINDS}")
        xy = decode_array(obj.get("xy"), "xy", dtype="float64", shape=(None, 2))
        k = len(xy)
        if k > _MAX_KEYPOINTS:
            raise MessageError(f"xy: {k} keypoints, at most {_MAX_KEYPOINTS}")
        vis = decode_array(obj.get("visible"), "visible", dtype="bool", shape=(k,))
        if not np.isfinite(xy[vis]).all():
            raise MessageError("xy: visible keypoint is NaN or inf")
        conf = decode_array(obj.get("confidence"), "confidence", dtype="float32", shape=(k,), finite=True)
        status = decode_array(obj.get("status"), "status", dtype="uint8", shape=(k,))
        if (status > KP_MISSING).any():
            raise MessageError("status: value out of range")
        jac = None
        if "jacobian" in obj:
            jac = decode_array(obj["jacobian"], "jacobian", dtype="float64", shape=(2 * k, None), finite=True)
        size = obj.get("image_size")
        if size is not None and not (isinstance(size, list) and len(size) == 2 and all(
                isinstance(v, int) and not isinstance(v, bool) and 0 < v <= _MAX_IMAGE_SIDE for v in size)):
            raise MessageError(f"image_size: expected [W, H], positive ints up to {_MAX_IMAGE_SIDE}, got {size!r}")
        return cls(seq=seq, stamps=stamps, xy=xy, visible=vis, confidence=conf, status=status, kind=kind,
                   jacobian=jac, image_size=None if size is None else (size[0], size[1]))


@dataclass
class JointState(Message):
    """Joint positions q (rad) and velocities q̇ (rad/s), by name; ``arm_time_ns``: the arm's own clock when it
    measured them (ns, the arm's epoch: good for intervals only), or None when the arm reports no clock."""

    SCHEMA: ClassVar[str] = "keyservo.JointState/1"
    names: list[str] = field(default_factory=list)
    q: np.ndarray = field(default_factory=lambda: np.zeros(0))
    qdot: np.ndarray = field(default_factory=lambda: np.zeros(0))
    arm_time_ns: int | None = None

    def _body(self) -> dict[str, Any]:
        body = {"names": list(self.names), "q": encode_array(np.asarray(self.q, np.float64)),
                "qdot": encode_array(np.asarray(self.qdot, np.float64))}
        if self.arm_time_ns is not None:
            body["arm_time_ns"] = int(self.arm_time_ns)
        return body

    @classmethod
    def _from(cls, obj, seq, stamps):
        q = decode_array(obj.get("q"), "q", dtype="float64", shape=(None,), finite=True)
        if len(q) > _MAX_JOINTS:
            raise MessageError(f"q: {len(q)} joints, at most {_MAX_JOINTS}")
        qd = decode_array(obj.get("qdot"), "qdot", dtype="float64", shape=(len(q),), finite=True)
        names = _str_list(obj.get("names"), "names", len(q))
        arm_t = obj.get("arm_time_ns")
        if arm_t is not None and (isinstance(arm_t, bool) or not isinstance(arm_t, int)):
            raise MessageError(f"arm_time_ns: expected int ns, got {arm_t!r}")
        return cls(seq=seq, stamps=stamps, names=names, q=q, qdot=qd, arm_time_ns=arm_t)


@dataclass
class JointCommand(Message):
    """Joint velocity command q̇ (rad/s) for the named joints."""

    SCHEMA: ClassVar[str] = "keyservo.JointCommand/1"
    names: list[str] = field(default_factory=list)
    qdot: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def _body(self) -> dict[str, Any]:
        return {"names": list(self.names), "qdot": encode_array(np.asarray(self.qdot, np.float64))}

    @classmethod
    def _from(cls, obj, seq, stamps, finite: bool = True):
        qd = decode_array(obj.get("qdot"), "qdot", dtype="float64", shape=(None,), finite=finite)
        if len(qd) > _MAX_JOINTS:
            raise MessageError(f"qdot: {len(qd)} joints, at most {_MAX_JOINTS}")
        names = _str_list(obj.get("names"), "names", len(qd))
        return cls(seq=seq, stamps=stamps, names=names, qdot=qd)


class AnyValueJointCommand:
    """A :class:`JointCommand` decoder that lets NaN and inf velocities through, for a driver that refuses and
    counts them itself (every other field is checked as :meth:`JointCommand.decode` checks it)."""

    @staticmethod
    def decode(payload: bytes | bytearray | memoryview) -> JointCommand:
        obj = unpack(payload)
        if obj.get("schema") != JointCommand.SCHEMA:
            raise MessageError(f"schema {obj.get('schema')!r} but {JointCommand.SCHEMA} expected")
        return JointCommand._from(obj, *_header(obj), finite=False)


SERVO_PHASES = ("idle", "excite", "servo", "converged", "hold")


@dataclass
class ServoStatus(Message):
    """The servo's state after one step.

    ``error_px`` = ‖e‖ over all features; ``cond`` = κ(Ĵ); ``jhat`` (2K, N) the current
    estimate; ``dq`` the commanded velocity; ``feature_error`` (2K,) e = p − p*; ``reason`` why
    the servo holds (empty unless phase is ``hold``).
    """

    SCHEMA: ClassVar[str] = "keyservo.ServoStatus/1"
    phase: str = "idle"
    error_px: float = 0.0
    cond: float = 0.0
    jhat: np.ndarray | None = None
    dq: np.ndarray | None = None
    feature_error: np.ndarray | None = None
    reason: str = ""

    def _body(self) -> dict[str, Any]:
        body: dict[str, Any] = {"phase": self.phase, "error_px": float(self.error_px), "cond": float(self.cond)}
        if self.reason:
            body["reason"] = self.reason
        for name in ("jhat", "dq", "feature_error"):
            val = getattr(self, name)
            if val is not None:
                body[name] = encode_array(np.asarray(val, np.float64))
        return body

    @classmethod
    def _from(cls, obj, seq, stamps):
        phase = obj.get("phase")
        if phase not in SERVO_PHASES:
            raise MessageError(f"phase {phase!r} not in {SERVO_PHASES}")
        err = _finite_float(obj.get("error_px"), "error_px")
        cond_raw = obj.get("cond")
        if isinstance(cond_raw, bool) or not isinstance(cond_raw, (int, float)) or math.isnan(cond_raw):
            raise MessageError("cond: expected a number")
        arrays = {}
        for name, shape in (("jhat", (None, None)), ("dq", (None,)), ("feature_error", (None,))):
            if name in obj:
                arrays[name] = decode_array(obj[name], name, dtype="float64", shape=shape, finite=True)
        reason = obj.get("reason", "")
        if not isinstance(reason, str) or len(reason) > _MAX_REASON:
            raise MessageError(f"reason: expected a string of at most {_MAX_REASON} characters")
        return cls(seq=seq, stamps=stamps, phase=phase, error_px=err, cond=float(cond_raw), reason=reason,
                   **arrays)


ROBOT_STATES = ("ready", "moving", "hold", "fault")


@dataclass
class RobotStatus(Message):
    """The arm driver's state, and why: ``ready`` (at its start pose, taking commands), ``moving`` (a command in
    force), ``hold`` (stopped; it moves again on the next valid command, or once it has reconnected or reached its
    start pose, as ``reason`` says) or ``fault`` (stopped, and it cannot recover by itself)."""

    SCHEMA: ClassVar[str] = "keyservo.RobotStatus/1"
    state: str = "ready"
    reason: str = ""

    def _body(self) -> dict[str, Any]:
        return {"state": self.state, "reason": self.reason}

    @classmethod
    def _from(cls, obj, seq, stamps):
        state = obj.get("state")
        if state not in ROBOT_STATES:
            raise MessageError(f"state {state!r} not in {ROBOT_STATES}")
        reason = obj.get("reason", "")
        if not isinstance(reason, str) or len(reason) > _MAX_REASON:
            raise MessageError(f"reason: expected a string of at most {_MAX_REASON} characters")
        return cls(seq=seq, stamps=stamps, state=state, reason=reason)


MESSAGE_TYPES: dict[str, type[Message]] = {
    t.SCHEMA: t for t in (Frame, Keypoints, JointState, JointCommand, ServoStatus, RobotStatus)}


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any known schema."""
    obj = unpack(payload)
    cls = MESSAGE_TYPES.get(obj.get("schema"))  # type: ignore[arg-type]
    if cls is None:
        raise MessageError(f"unknown schema {obj.get('schema')!r}")
    return cls._from(obj, *_header(obj))
