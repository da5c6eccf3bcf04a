"""ROS 2 messages → keyservo messages, one message at a time: every image encoding a camera driver publishes
(row padding, other sizes, alpha, grey), compressed images, joint states matched to a profile by name, and the
one-line refusals (16-bit depth, an unknown encoding, a missing joint). The messages are rosbags' own classes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from keyservo.ros2 import from_ros

ROS = get_typestore(Stores.ROS2_HUMBLE)
T = ROS.types
RNG = np.random.default_rng(7)
BGR = RNG.integers(0, 256, (37, 53, 3), dtype=np.uint8)     # an odd size: no 480x480 assumption


def header():
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=12, nanosec=34), frame_id="cam")


def image(encoding: str, pixels: np.ndarray, pad: int = 0):
    """A sensor_msgs/Image of ``pixels`` (H, W[, C]) with ``pad`` bytes at the end of each row, through CDR."""
    h, w = pixels.shape[:2]
    rows = pixels.reshape(h, -1)
    step = rows.shape[1] + pad
    data = np.zeros((h, step), np.uint8)
    data[:, :rows.shape[1]] = rows.view(np.uint8)
    m = T["sensor_msgs/msg/Image"](header=header(), height=h, width=w, encoding=encoding, is_bigendian=0,
                                   step=step, data=data.reshape(-1))
    return ROS.deserialize_cdr(ROS.serialize_cdr(m, "sensor_msgs/msg/Image"), "sensor_msgs/msg/Image")


@pytest.mark.parametrize("encoding,pixels", [
    ("bgr8", BGR), ("8UC3", BGR), ("rgb8", BGR[..., ::-1]),
    ("bgra8", np.dstack([BGR, np.full(BGR.shape[:2], 9, np.uint8)])),
    ("rgba8", np.dstack([BGR[..., ::-1], np.full(BGR.shape[:2], 9, np.uint8)])),
])
@pytest.mark.parametrize("pad", [0, 5])
def test_colour_images_become_the_same_bgr_pixels(encoding, pixels, pad):
    out = from_ros.bgr_from_image(image(encoding, np.ascontiguousarray(pixels), pad))
    assert out.dtype == np.uint8 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, BGR)


def test_a_grey_image_is_spread_over_three_channels():
    grey = BGR[..., 1].copy()
    out = from_ros.bgr_from_image(image("mono8", grey, pad=3))
    assert out.shape == (*grey.shape, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], grey)


@pytest.mark.parametrize("encoding", ["16UC1", "mono16", "32FC1"])
def test_depth_images_are_refused_in_one_line(encoding):
    depth = RNG.integers(0, 5000, (20, 30), dtype=np.uint16)
    with pytest.raises(from_ros.Unsupported, match="depth image") as err:
        from_ros.bgr_from_image(image(encoding, depth.view(np.uint8).reshape(20, 60)))
    assert "\n" not in str(err.value) and "map the colour topic" in str(err.value)


def test_an_unknown_encoding_is_refused_and_a_short_buffer_is_one_bad_message():
    with pytest.raises(from_ros.Unsupported, match="yuv422"):
        from_ros.bgr_from_image(image("yuv422", BGR[..., :2].copy()))
    m = image("bgr8", BGR)
    m.data = m.data[:-10]
    with pytest.raises(from_ros.ConvertError, match="bytes") as err:
        from_ros.bgr_from_image(m)
    assert not isinstance(err.value, from_ros.Unsupported)


def compressed(fmt: str, buf: np.ndarray):
    return T["sensor_msgs/msg/CompressedImage"](header=header(), format=fmt, data=buf.reshape(-1))


def test_compressed_images_decode_png_exactly_and_jpeg_closely():
    ok, png = cv2.imencode(".png", BGR)
    np.testing.assert_array_equal(from_ros.bgr_from_compressed(compressed("png", png)), BGR)
    smooth = cv2.GaussianBlur(cv2.resize(BGR, (160, 120)), (9, 9), 3)
    ok, jpg = cv2.imencode(".jpg", smooth, [cv2.IMWRITE_JPEG_QUALITY, 95])
    for fmt in ("jpeg", "bgr8; jpeg compressed bgr8", "rgb8; jpeg compressed bgr8"):
        out = from_ros.bgr_from_compressed(compressed(fmt, jpg))
        assert out.shape == smooth.shape and np.abs(out.astype(int) - smooth).mean() < 3.0, fmt
    ok, png_rgb = cv2.imencode(".png", BGR[..., ::-1].copy())   # pixels compressed in RGB order, as it says
    np.testing.assert_array_equal(from_ros.bgr_from_compressed(compressed("rgb8; png compressed rgb8", png_rgb)),
                                  BGR)


def test_compressed_depth_and_16_bit_png_are_refused_and_garbage_is_one_bad_message():
    ok, png16 = cv2.imencode(".png", RNG.integers(0, 5000, (20, 30), dtype=np.uint16))
    for fmt, buf in (("16UC1; compressedDepth png", png16), ("png", png16)):
        with pytest.raises(from_ros.Unsupported, match="depth"):
            from_ros.bgr_from_compressed(compressed(fmt, buf))
    with pytest.raises(from_ros.ConvertError, match="do not decode") as err:
        from_ros.bgr_from_compressed(compressed("jpeg", np.arange(50, dtype=np.uint8)))
    assert not isinstance(err.value, from_ros.Unsupported)


def joint_state(names, position, velocity=()):
    return T["sensor_msgs/msg/JointState"](header=header(), name=list(names), position=np.asarray(position, float),
                                           velocity=np.asarray(velocity, float), effort=np.zeros(0))


def test_joint_states_are_picked_by_name_in_the_profiles_order():
    m = joint_state(["gripper", "j3", "j1", "j2"], [9.0, 3.0, 1.0, 2.0], [0.9, 0.3, 0.1, 0.2])
    names, q, qd = from_ros.state_from_joint_state(m, ["j1", "j2", "j3"], "/joint_states")
    assert names == ["j1", "j2", "j3"]
    np.testing.assert_array_equal(q, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(qd, [0.1, 0.2, 0.3])
    names, q, qd = from_ros.state_from_joint_state(joint_state(["a", "b"], [1.0, 2.0]), None, "/js")
    assert names == ["a", "b"] and list(qd) == [0.0, 0.0]          # no velocity: zeros


def test_a_missing_joint_is_one_line_naming_what_the_topic_has():
    with pytest.raises(from_ros.Unsupported) as err:
        from_ros.state_from_joint_state(joint_state(["j1", "j3"], [1.0, 3.0]), ["j1", "j2", "j3"], "/joint_states")
    text = str(err.value)
    assert "\n" not in text and "/joint_states has no joint j2" in text and "it has j1, j3" in text


def test_bad_joint_states_are_bad_messages():
    for m in (joint_state(["a", "b"], [1.0]), joint_state(["a"], [1.0], [1.0, 2.0]),
              joint_state(["a"], [float("nan")])):
        with pytest.raises(from_ros.ConvertError) as err:
            from_ros.state_from_joint_state(m, None, "/js")
        assert not isinstance(err.value, from_ros.Unsupported)
