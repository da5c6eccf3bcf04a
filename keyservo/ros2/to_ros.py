"""keyservo messages → ROS 2 messages (``rosbags`` dataclasses of :func:`keyservo.ros2.msgs.typestore`).

Each message's header is stamped with its capture time (:func:`common.messages.source_time_ns`: the
``capture`` stamp, else its earliest stamp, else the time it was recorded).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common import messages as msg
from keyservo.ros2 import msgs

_EMPTY_F64 = np.zeros(0, np.float64)


class Builders:
    """The message classes of one typestore, and a builder per keyservo message type."""

    def __init__(self) -> None:
        t = msgs.typestore().types
        self._time = t["builtin_interfaces/msg/Time"]
        self._header = t["std_msgs/msg/Header"]
        self._image = t[msgs.IMAGE]
        self._joint_state = t[msgs.JOINT_STATE]
        self._array = t[msgs.FLOAT64_ARRAY]
        self._layout = t["std_msgs/msg/MultiArrayLayout"]
        self._dim = t["std_msgs/msg/MultiArrayDimension"]
        self._keypoints = t[msgs.KEYPOINTS]
        self._status = t[msgs.SERVO_STATUS]
        self._stamps = t[msgs.STAMPS]

    def header(self, ns: int, frame_id: str = ""):
        return self._header(stamp=self._time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
                            frame_id=frame_id)

    def image(self, f: msg.Frame, ns: int, frame_id: str):
        """``sensor_msgs/msg/Image``, bgr8, rows unpadded: the frame's bytes as they are."""
        h, w = f.image.shape[:2]
        return self._image(header=self.header(ns, frame_id), height=h, width=w, encoding="bgr8", is_bigendian=0,
                           step=w * 3, data=np.ascontiguousarray(f.image).reshape(-1))

    def joint_state(self, s: msg.JointState, ns: int):
        return self._joint_state(header=self.header(ns), name=list(s.names),
                                 position=np.asarray(s.q, np.float64), velocity=np.asarray(s.qdot, np.float64),
                                 effort=_EMPTY_F64)

    def command(self, c: msg.JointCommand):
        """``std_msgs/msg/Float64MultiArray``: one dimension labelled ``joints``, q̇ in the command's joint order."""
        n = len(c.qdot)
        layout = self._layout(dim=[self._dim(label="joints", size=n, stride=n)], data_offset=0)
        return self._array(layout=layout, data=np.asarray(c.qdot, np.float64))

    def keypoints(self, kp: msg.Keypoints, ns: int, frame_id: str, names: Sequence[str]):
        k = len(kp.xy)
        jac = np.zeros(0) if kp.jacobian is None else np.asarray(kp.jacobian, np.float64)
        w, h = kp.image_size or (0, 0)
        return self._keypoints(
            header=self.header(ns, frame_id), seq=kp.seq, kind=kp.kind, names=list(names),
            x=np.ascontiguousarray(kp.xy[:, 0]), y=np.ascontiguousarray(kp.xy[:, 1]),
            visible=np.asarray(kp.visible, bool), confidence=np.asarray(kp.confidence, np.float32),
            status=np.asarray(kp.status, np.uint8), image_width=w, image_height=h,
            jacobian=jac.reshape(-1), jacobian_cols=0 if kp.jacobian is None or k == 0 else jac.shape[1],
            stamp_stages=list(kp.stamps), stamp_ns=np.array(list(kp.stamps.values()), np.int64))

    def status(self, s: msg.ServoStatus, ns: int):
        jhat = None if s.jhat is None else np.asarray(s.jhat, np.float64)
        return self._status(
            header=self.header(ns), seq=s.seq, phase=s.phase, error_px=float(s.error_px), cond=float(s.cond),
            reason=s.reason, jhat=_EMPTY_F64 if jhat is None else jhat.reshape(-1),
            jhat_cols=0 if jhat is None or jhat.ndim != 2 else jhat.shape[1],
            dq=_EMPTY_F64 if s.dq is None else np.asarray(s.dq, np.float64),
            feature_error=_EMPTY_F64 if s.feature_error is None else np.asarray(s.feature_error, np.float64),
            stamp_stages=list(s.stamps), stamp_ns=np.array(list(s.stamps.values()), np.int64))

    def stamps(self, m: msg.Message, ns: int, names: Sequence[str] = ()):
        """``keyservo_msgs/msg/Stamps``: the seq, stamps (and a command's joint names) of a standard-typed message."""
        return self._stamps(header=self.header(ns), seq=m.seq, stamp_stages=list(m.stamps),
                            stamp_ns=np.array(list(m.stamps.values()), np.int64), names=list(names))
