"""``keyservo inspect``: a ROS 2 bag's topics, types, counts and a --map that works (the line it prints runs);
a keyservo recording's profile, streams and duration; an MCAP of another encoding's channels."""

from __future__ import annotations

import shlex

import numpy as np
from mcap.writer import Writer as McapWriter
from rosbags.rosbag2 import StoragePlugin

from common.mcap_io import McapRecorder, read_messages
from common.messages import Frame, JointState
from tests.test_ros2_import import N, run_cli, write_user_bag


def test_a_bag_is_described_with_a_map_that_works(tmp_path, capsys):
    bag = write_user_bag(tmp_path / "bag", StoragePlugin.SQLITE3)
    rc, out, err = run_cli(["inspect", str(bag)], capsys)
    assert rc == 0, err
    assert f"{bag}: a ROS 2 bag (sqlite3 storage, 4 topics, {4 * N} messages)" in out
    lines = out.splitlines()
    rgb = next(line for line in lines if line.strip().startswith("/cam/rgb "))
    assert "sensor_msgs/msg/Image" in rgb and f" {N} " in rgb and "(rgb8 80x60)" in rgb
    depth = next(line for line in lines if line.strip().startswith("/cam/depth "))
    assert "not usable" in depth and "depth" in depth
    suggested = next(line for line in lines if "a --map that fits:" in line).split("a --map that fits:")[1]
    argv = shlex.split(suggested.replace("OUT.mcap", str(tmp_path / "run.mcap")))
    assert argv[:2] == ["keyservo", "import"]
    assert "--map /cam/rgb=camera/image" in suggested and "--map /arm/joint_states=robot/state" in suggested
    rc, out, err = run_cli(argv[1:], capsys)                      # the line it printed, as a user pastes it
    assert rc == 0, err
    assert sum(1 for _ in read_messages(tmp_path / "run.mcap")) == 2 * N


def test_a_recording_is_described_with_its_profile_streams_and_duration(tmp_path, capsys):
    path = tmp_path / "rec.mcap"
    with McapRecorder(path, metadata={"rig": "lab", "profile": "planar3", "detector": "learned"}) as rec:
        for i in range(20):
            t = 10**18 + i * 100_000_000
            rec.write("keyservo/lab/camera/image", Frame(seq=i, image=np.zeros((48, 64, 3), np.uint8)).encode(), t)
            rec.write("keyservo/lab/robot/state", JointState(seq=i, names=["a"], q=np.zeros(1),
                                                             qdot=np.zeros(1)).encode(), t + 1)
    rc, out, err = run_cli(["inspect", str(path)], capsys)
    assert rc == 0, err
    assert out.splitlines()[0] == f"{path}: a keyservo recording"
    assert "profile planar3, rig lab, detector learned" in out
    assert "duration 1.9 s, 40 messages, 20 camera frames (64x48)" in out
    assert "keyservo/lab/camera/image  20" in out and "keyservo/lab/robot/state   20" in out


def test_an_mcap_of_another_encoding_lists_its_channels(tmp_path, capsys):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start(profile="", library="elsewhere")
        cid = w.register_channel("/pose", "protobuf", w.register_schema("Pose", "protobuf", b""))
        w.add_message(cid, 1, b"", 1)
        w.finish()
    rc, out, err = run_cli(["inspect", str(path)], capsys)
    assert rc == 0 and "an MCAP file of protobuf messages written by elsewhere" in out and "/pose  protobuf" in out
