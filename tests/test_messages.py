"""Codec round trips and strict validation of every message type."""

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.messages import (
    KP_GATED,
    SEQ_RESTART_GAP,
    AnyValueJointCommand,
    Frame,
    JointCommand,
    JointState,
    Keypoints,
    MessageError,
    RobotStatus,
    ServoStatus,
    camera_restarted,
    decode_any,
    encode_array,
)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1e6, max_value=1e6)


@settings(max_examples=50, deadline=None)
@given(k=st.integers(0, 12), seed=st.integers(0, 2**31 - 1), seq=st.integers(0, 2**40))
def test_keypoints_round_trip(k, seed, seq):
    rng = np.random.default_rng(seed)
    vis = rng.random(k) > 0.3
    xy = rng.uniform(0, 480, (k, 2))
    xy[~vis] = np.nan
    msg = Keypoints(seq=seq, stamps={"capture": 1, "detect": 2}, kind="track", xy=xy, visible=vis,
                    confidence=rng.random(k).astype(np.float32), status=np.full(k, KP_GATED, np.uint8),
                    jacobian=rng.normal(size=(2 * k, 3)))
    back = Keypoints.decode(msg.encode())
    assert back.seq == seq and back.stamps == msg.stamps and back.kind == "track"
    np.testing.assert_array_equal(back.xy[vis], xy[vis])
    np.testing.assert_array_equal(back.visible, vis)
    np.testing.assert_array_equal(back.status, msg.status)
    np.testing.assert_array_equal(back.jacobian, msg.jacobian)
    assert back.confidence.dtype == np.float32
    np.testing.assert_array_equal(back.confidence, msg.confidence)


def test_keypoint_confidence_round_trip_and_nan_handling():
    """confidence is float32 (K,), carried bit for bit; a float64 input is stored as float32; left out it
    defaults to 1 where visible and 0 where not; NaN or inf never decodes (on the wire or from the sender)."""
    conf = np.array([0.0, 0.25, 1.0, 0.123456789], np.float64)
    vis = np.array([True, True, True, False])
    xy = np.c_[np.arange(4.0), np.arange(4.0)]
    back = Keypoints.decode(Keypoints(kind="detect", xy=xy, visible=vis, confidence=conf).encode())
    assert back.confidence.dtype == np.float32 and back.confidence.shape == (4,)
    np.testing.assert_array_equal(back.confidence, conf.astype(np.float32))
    assert back.confidence[3] != conf[3] and back.confidence[3] == pytest.approx(conf[3], rel=1e-7)
    default = Keypoints.decode(Keypoints(kind="detect", xy=xy, visible=vis).encode())
    np.testing.assert_array_equal(default.confidence, np.array([1, 1, 1, 0], np.float32))
    assert default.confidence.dtype == np.float32
    good = Keypoints(kind="detect", xy=xy, visible=vis, confidence=conf)
    for bad in (np.nan, np.inf, -np.inf):
        wrong = conf.astype(np.float32)
        wrong[3] = bad                                   # even on a hidden keypoint
        with pytest.raises(MessageError, match="confidence"):
            Keypoints.decode(_tamper(good, confidence=encode_array(wrong)))
        with pytest.raises(MessageError, match="confidence"):
            Keypoints.decode(Keypoints(kind="detect", xy=xy, visible=vis, confidence=wrong).encode())
    with pytest.raises(MessageError, match="confidence"):
        Keypoints.decode(_tamper(good, confidence=encode_array(conf)))              # float64 on the wire
    with pytest.raises(MessageError, match="confidence"):
        Keypoints.decode(_tamper(good, confidence=encode_array(np.ones(3, np.float32))))  # length mismatch


@settings(max_examples=30, deadline=None)
@given(q=st.lists(finite, min_size=0, max_size=7))
def test_joint_state_and_command_round_trip(q):
    names = [f"j{i}" for i in range(len(q))]
    js = JointState(seq=3, names=names, q=np.array(q, float), qdot=np.array(q, float) * 0.5)
    back = JointState.decode(js.encode())
    assert back.names == names
    np.testing.assert_array_equal(back.q, js.q)
    cmd = JointCommand(seq=4, names=names, qdot=np.array(q, float))
    np.testing.assert_array_equal(JointCommand.decode(cmd.encode()).qdot, cmd.qdot)


def test_frame_and_status_round_trip():
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    f = Frame(seq=9, stamps={"capture": 5}, image=img, source="sim")
    back = decode_any(f.encode())
    assert isinstance(back, Frame) and back.source == "sim"
    np.testing.assert_array_equal(back.image, img)
    s = ServoStatus(seq=1, phase="servo", error_px=3.5, cond=12.0, jhat=np.eye(4, 2), dq=np.zeros(2),
                    feature_error=np.ones(4))
    sb = ServoStatus.decode(s.encode())
    assert sb.phase == "servo" and sb.error_px == 3.5
    np.testing.assert_array_equal(sb.jhat, s.jhat)


def _tamper(msg, **changes):
    obj = msgpack.unpackb(msg.encode(), raw=False)
    obj.update(changes)
    return msgpack.packb(obj, use_bin_type=True)


GOOD_KP = Keypoints(seq=1, kind="detect", xy=np.ones((3, 2)))


@pytest.mark.parametrize("payload", [
    b"", b"\x00\x01garbage", msgpack.packb([1, 2, 3]), msgpack.packb({"schema": "keyservo.Frame/1"}),
    _tamper(GOOD_KP, schema="keyservo.Keypoints/99"),
    _tamper(GOOD_KP, seq=-1), _tamper(GOOD_KP, seq=True), _tamper(GOOD_KP, stamps={"a": "x"}),
    _tamper(GOOD_KP, kind="nonsense"),
    _tamper(GOOD_KP, xy=encode_array(np.ones((3, 3)))),                      # wrong shape
    _tamper(GOOD_KP, xy=encode_array(np.ones((3, 2), np.float32))),          # wrong dtype
    _tamper(GOOD_KP, xy=encode_array(np.full((3, 2), np.nan))),              # NaN where visible
    _tamper(GOOD_KP, xy=encode_array(np.full((3, 2), np.inf))),
    _tamper(GOOD_KP, visible=encode_array(np.ones(4, bool))),                # length mismatch
    _tamper(GOOD_KP, xy={"dtype": "float64", "shape": [3, 2], "data": b"short"}),
    _tamper(GOOD_KP, xy={"dtype": "object", "shape": [1], "data": b"x"}),
])
def test_bad_keypoints_raise_message_error(payload):
    with pytest.raises(MessageError):
        Keypoints.decode(payload)


@pytest.mark.parametrize("bad", [np.array([np.nan]), np.array([np.inf]), np.array([-math.inf])])
def test_non_finite_commands_rejected(bad):
    cmd = JointCommand(names=["a"], qdot=np.zeros(1))
    with pytest.raises(MessageError):
        JointCommand.decode(_tamper(cmd, qdot=encode_array(bad)))


def test_a_driver_s_decoder_lets_non_finite_velocities_through_and_checks_the_rest():
    cmd = JointCommand(names=["a", "b"], qdot=np.array([np.nan, np.inf]))
    back = AnyValueJointCommand.decode(cmd.encode())
    assert back.names == ["a", "b"] and np.isnan(back.qdot[0]) and np.isinf(back.qdot[1])
    with pytest.raises(MessageError, match="names"):
        AnyValueJointCommand.decode(JointCommand(names=["a"], qdot=np.zeros(2)).encode())
    with pytest.raises(MessageError, match="schema"):
        AnyValueJointCommand.decode(RobotStatus().encode())


def test_robot_status_round_trips_and_is_checked():
    st_hold = RobotStatus(seq=2, state="hold", reason="lost the link to the arm; reconnecting in 0.5 s")
    back = decode_any(st_hold.encode())
    assert isinstance(back, RobotStatus) and (back.state, back.reason) == (st_hold.state, st_hold.reason)
    obj = msgpack.unpackb(st_hold.encode())
    for field, bad in (("state", "stopped"), ("state", None), ("reason", 3), ("reason", "x" * 501)):
        with pytest.raises(MessageError, match=field):
            RobotStatus.decode(msgpack.packb({**obj, field: bad}))


def test_names_must_match_values():
    cmd = JointCommand(names=["a", "b"], qdot=np.zeros(1))
    with pytest.raises(MessageError):
        JointCommand.decode(cmd.encode())


def test_frame_rejects_wrong_channels_and_encoding():
    f = Frame(image=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(MessageError):
        Frame.decode(_tamper(f, image=encode_array(np.zeros((4, 4), np.uint8))))
    with pytest.raises(MessageError):
        Frame.decode(_tamper(f, encoding="rgb16"))


def test_decode_any_unknown_schema():
    with pytest.raises(MessageError):
        decode_any(msgpack.packb({"schema": "other/1", "seq": 0, "stamps": {}}))


def test_keypoints_image_size_round_trips_and_is_checked():
    kp = Keypoints(seq=3, xy=np.ones((2, 2)), image_size=(640, 480))
    assert Keypoints.decode(kp.encode()).image_size == (640, 480)
    assert Keypoints.decode(Keypoints(xy=np.ones((2, 2))).encode()).image_size is None   # optional
    obj = msgpack.unpackb(kp.encode())
    for bad in ([640], [0, 480], [640.0, 480], [True, 480], "640x480", [640, 10**6]):
        obj["image_size"] = bad
        with pytest.raises(MessageError, match="image_size"):
            Keypoints.decode(msgpack.packb(obj))


def test_servo_status_reason_round_trips_and_is_checked():
    st_hold = ServoStatus(seq=4, phase="hold", reason="0 of 5 control keypoints measured")
    assert ServoStatus.decode(st_hold.encode()).reason == "0 of 5 control keypoints measured"
    assert ServoStatus.decode(ServoStatus(phase="servo").encode()).reason == ""
    obj = msgpack.unpackb(st_hold.encode())
    for bad in (3, ["x"], "x" * 501):
        obj["reason"] = bad
        with pytest.raises(MessageError, match="reason"):
            ServoStatus.decode(msgpack.packb(obj))


def test_a_restart_is_a_step_back_in_seq_of_the_gap_or_one_captured_after_the_last_frame():
    assert not camera_restarted(11, 10) and not camera_restarted(11, 10, 1, 2)     # forward is never a restart
    assert camera_restarted(0, SEQ_RESTART_GAP) and camera_restarted(0, SEQ_RESTART_GAP, 1, 2)   # the gap alone
    assert not camera_restarted(5, 60)                                             # no stamps: late, within the gap
    assert camera_restarted(5, 60, capture_ns=2_000, last_capture_ns=1_000)        # captured later: restarted
    assert not camera_restarted(5, 60, capture_ns=500, last_capture_ns=1_000)      # captured earlier: late
    assert not camera_restarted(60, 60, capture_ns=1_000, last_capture_ns=1_000)   # repeated
    assert not camera_restarted(5, 60, capture_ns=2_000, last_capture_ns=None)     # one stamp missing


def test_joint_state_carries_the_arms_clock_when_given_and_refuses_a_bad_one():
    js = JointState(seq=1, names=["a"], q=np.zeros(1), qdot=np.zeros(1), arm_time_ns=123_000_000)
    assert JointState.decode(js.encode()).arm_time_ns == 123_000_000
    assert JointState.decode(JointState(seq=1, names=["a"], q=np.zeros(1), qdot=np.zeros(1)).encode()).arm_time_ns \
        is None
    body = msgpack.unpackb(js.encode(), raw=False)
    for bad in (1.5, "7", True):
        with pytest.raises(MessageError, match="arm_time_ns"):
            JointState.decode(msgpack.packb({**body, "arm_time_ns": bad}, use_bin_type=True))
