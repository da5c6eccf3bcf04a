"""``keyservo export ros2`` of a real run, read back with rosbags' own AnyReader (the definitions the bag stores,
none of this project's code): every stream's type and count, capture stamps in the headers, recorder times as
the bag's timestamps, images bit-identical, joint names and values exact, the keypoints as recorded, a
metadata.yaml that ``ros2 bag info`` reads; then ``import rosbag`` of the export scores the same as the run."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from ruamel.yaml import YAML

from common import keys
from common import messages as msg
from common.mcap_io import read_messages
from common.profiles import get_profile
from keyservo.cli import main as cli
from keyservo.evaluate.score import summarize
from tests.recorded_runs import inpainted_run

TYPES = {
    keys.CAMERA_IMAGE: "sensor_msgs/msg/Image", keys.INPAINT_IMAGE: "sensor_msgs/msg/Image",
    keys.ROBOT_STATE: "sensor_msgs/msg/JointState", keys.SERVO_COMMAND: "std_msgs/msg/Float64MultiArray",
    keys.CAMERA_TRUTH: "keyservo_msgs/msg/Keypoints", keys.DETECT_KEYPOINTS: "keyservo_msgs/msg/Keypoints",
    keys.TRACK_KEYPOINTS: "keyservo_msgs/msg/Keypoints", keys.SERVO_GOAL: "keyservo_msgs/msg/Keypoints",
    keys.SERVO_STATUS: "keyservo_msgs/msg/ServoStatus",
}


def ns(t) -> int:
    return t.sec * 1_000_000_000 + t.nanosec


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, dict[str, list]]:
    """The shared run's session.mcap and its decoded streams: stream → [(log ns, message)]."""
    session = inpainted_run(tmp_path_factory) / "session.mcap"
    src: dict[str, list] = defaultdict(list)
    for rec in read_messages(session):
        src[rec.topic.split("/", 2)[2]].append((rec.log_time_ns, msg.decode_any(rec.payload)))
    return session, src


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def exported(run, tmp_path_factory, request) -> tuple[Path, dict[str, list], dict[str, str]]:
    """The export (in each storage) read back: topic → [(bag ns, message)], topic → type."""
    session, _ = run
    out = tmp_path_factory.mktemp(f"ros2_{request.param}") / "run_bag"
    assert cli(["export", "ros2", str(session), str(out), "--storage", request.param]) == 0
    back: dict[str, list] = defaultdict(list)
    types: dict[str, str] = {}
    with AnyReader([out]) as reader:
        for conn, t, raw in reader.messages():
            types[conn.topic] = conn.msgtype
            back[conn.topic].append((t, reader.deserialize(raw, conn.msgtype)))
    return out, back, types


def T(stream: str) -> str:
    return f"/{keys.key(keys.DEFAULT_RIG, stream)}"


def test_each_stream_has_its_ros2_type_and_every_message(run, exported):
    _, src = run
    _, back, types = exported
    for stream, typ in TYPES.items():
        assert types[T(stream)] == typ
        assert len(back[T(stream)]) == len(src[stream]) > 0, stream
    for stream in (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE, keys.ROBOT_STATE, keys.SERVO_COMMAND):
        assert types[T(stream) + "/stamps"] == "keyservo_msgs/msg/Stamps"
        assert len(back[T(stream) + "/stamps"]) == len(src[stream])


def test_headers_carry_capture_stamps_and_the_bag_the_recorder_times(run, exported):
    _, src = run
    _, back, _ = exported
    for stream in TYPES:
        if stream == keys.SERVO_COMMAND:        # Float64MultiArray has no header: its sidecar has the stamps
            continue
        got = back[T(stream)]
        assert [t for t, _ in got] == [t for t, _ in src[stream]], stream
        assert [ns(m.header.stamp) for _, m in got] == [msg.source_time_ns(m, t) for t, m in src[stream]], stream
    cmd_stamps = back[T(keys.SERVO_COMMAND) + "/stamps"]
    assert [dict(zip(s.stamp_stages, map(int, s.stamp_ns))) for _, s in cmd_stamps] == \
        [m.stamps for _, m in src[keys.SERVO_COMMAND]]
    assert [int(s.seq) for _, s in back[T(keys.CAMERA_IMAGE) + "/stamps"]] == [m.seq for _, m in src[keys.CAMERA_IMAGE]]


def test_images_are_bit_identical(run, exported):
    _, src = run
    _, back, _ = exported
    for stream in (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE):
        for (_, f), (_, m) in zip(src[stream], back[T(stream)]):
            assert (m.encoding, m.height, m.width, m.step) == ("bgr8", *f.image.shape[:2], f.image.shape[1] * 3)
            assert np.array_equal(np.asarray(m.data).reshape(f.image.shape), f.image)


def test_joint_states_and_commands_are_exact(run, exported):
    _, src = run
    _, back, _ = exported
    for (_, s), (_, m) in zip(src[keys.ROBOT_STATE], back[T(keys.ROBOT_STATE)]):
        assert list(m.name) == s.names
        assert np.array_equal(m.position, s.q) and np.array_equal(m.velocity, s.qdot)
    sides = back[T(keys.SERVO_COMMAND) + "/stamps"]
    for (_, c), (_, m), (_, side) in zip(src[keys.SERVO_COMMAND], back[T(keys.SERVO_COMMAND)], sides):
        assert np.array_equal(m.data, c.qdot) and m.layout.data_offset == 0
        assert list(side.names) == c.names


def test_keypoints_and_status_are_as_recorded(run, exported):
    _, src = run
    _, back, _ = exported
    names = list(get_profile("panda-3j5kp").marker_names)
    for stream in (keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS, keys.CAMERA_TRUTH, keys.SERVO_GOAL):
        for (_, kp), (_, m) in zip(src[stream], back[T(stream)]):
            assert m.kind == kp.kind and int(m.seq) == kp.seq and list(m.names) == names
            assert np.array_equal(np.stack([m.x, m.y], 1), kp.xy, equal_nan=True)
            assert np.array_equal(m.visible, kp.visible) and np.array_equal(m.status, kp.status)
            assert np.array_equal(m.confidence, kp.confidence)
    truth = back[T(keys.CAMERA_TRUTH)][0][1]
    assert truth.jacobian_cols == 3 and len(truth.jacobian) == 2 * len(names) * 3
    for (_, s), (_, m) in zip(src[keys.SERVO_STATUS], back[T(keys.SERVO_STATUS)]):
        assert (m.phase, m.error_px, m.cond) == (s.phase, s.error_px, s.cond)


def test_metadata_yaml_has_what_ros2_bag_info_reads(run, exported):
    _, src = run
    out, _, _ = exported
    info = YAML(typ="safe").load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] >= 5 and info["storage_identifier"] in ("mcap", "sqlite3")
    files = info["relative_file_paths"]
    assert len(files) == 1 and (out / files[0]).is_file()
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert counts[T(keys.CAMERA_IMAGE)] == len(src[keys.CAMERA_IMAGE])
    assert all(t["topic_metadata"]["serialization_format"] == "cdr" for t in info["topics_with_message_count"])
    assert info["message_count"] == sum(counts.values())
    assert info["duration"]["nanoseconds"] > 0 and info["starting_time"]["nanoseconds_since_epoch"] > 0


def test_import_of_the_export_scores_the_same_as_the_run(run, exported, tmp_path, capsys):
    session, _ = run
    out, _, _ = exported
    back = tmp_path / "back.mcap"
    assert cli(["import", "rosbag", str(out), str(back)]) == 0       # an export maps itself: no --map
    capsys.readouterr()
    assert summarize(back) == summarize(session)
