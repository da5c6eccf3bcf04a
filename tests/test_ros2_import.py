"""``keyservo import rosbag`` (and the bag side of ``replay``) on bags written with rosbags alone: header stamps
become capture stamps, unrelated topics stay out, bad messages are counted and skipped, a topic that cannot be
used is refused in one line, and the recording it writes is one that score, report and export foxglove read."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from common import messages as msg
from common.mcap_io import read_messages, read_metadata
from keyservo.cli import main as cli
from keyservo.ros2.bag_reader import BagSettings, BagSource
from keyservo.ros2.maps import parse_map

ROS = get_typestore(Stores.ROS2_HUMBLE)
T = ROS.types
N = 12
H, W = 60, 80                                        # not the sim's 480x480
T0 = 1_700_000_000 * 10**9
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]


def ser(m, typ: str) -> bytes:
    return bytes(ROS.serialize_cdr(m, typ))


def hdr(ns: int):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id="cam")


def pixels(i: int) -> np.ndarray:
    return (np.arange(H * W * 3, dtype=np.uint32).reshape(H, W, 3) * (i + 1) % 251).astype(np.uint8)


def write_user_bag(path: Path, storage=StoragePlugin.MCAP, *, garbage_every: int = 0, zero_stamp_at: int = -1) -> Path:
    """rgb8 camera, 16-bit depth, joint states (Panda names, shuffled, plus a gripper), and an unrelated topic."""
    img_t, js_t = "sensor_msgs/msg/Image", "sensor_msgs/msg/JointState"
    with Writer(path, version=9, storage_plugin=storage) as w:
        cam = w.add_connection("/cam/rgb", img_t, typestore=ROS)
        depth = w.add_connection("/cam/depth", img_t, typestore=ROS)
        js = w.add_connection("/arm/joint_states", js_t, typestore=ROS)
        other = w.add_connection("/diagnostics_text", "std_msgs/msg/String", typestore=ROS)
        names = [*JOINTS[::-1], "panda_finger_joint1"]
        for i in range(N):
            t = T0 + i * 100_000_000
            stamp = 0 if i == zero_stamp_at else t
            rgb = pixels(i)[..., ::-1]
            if garbage_every and i % garbage_every == garbage_every - 1:
                w.write(cam, t + 5_000_000, b"\x00\x01\x00\x00 not an image")       # fault injection
            else:
                w.write(cam, t + 5_000_000, ser(T[img_t](header=hdr(stamp), height=H, width=W, encoding="rgb8",
                                                         is_bigendian=0, step=W * 3,
                                                         data=np.ascontiguousarray(rgb).reshape(-1)), img_t))
            w.write(depth, t + 6_000_000, ser(T[img_t](header=hdr(t), height=H, width=W, encoding="16UC1",
                                                       is_bigendian=0, step=W * 2, data=np.zeros(H * W * 2, np.uint8)),
                                              img_t))
            q = np.array([*(np.arange(7.0)[::-1] + i / 10), 0.04])
            w.write(js, t + 1_000_000, ser(T[js_t](header=hdr(t), name=names, position=q, velocity=np.zeros(8),
                                                   effort=np.zeros(0)), js_t))
            w.write(other, t, ser(T["std_msgs/msg/String"](data="ok"), "std_msgs/msg/String"))
    return path


def run_cli(argv, capsys) -> tuple[int, str, str]:
    try:
        rc = cli(argv)
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else 1
    out = capsys.readouterr()
    return rc, out.out, out.err


MAPS = ["--map", "/cam/rgb=camera/image", "--map", "/arm/joint_states=robot/state", "--profile", "panda-3j5kp"]


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3], ids=["mcap", "sqlite3"])
def test_import_gives_keyservo_messages_stamped_with_the_header_stamps(tmp_path, capsys, storage):
    bag = write_user_bag(tmp_path / "bag", storage)
    out = tmp_path / "run.mcap"
    rc, stdout, err = run_cli(["import", "rosbag", str(bag), str(out), *MAPS], capsys)
    assert rc == 0, err
    recs = list(read_messages(out))
    assert {r.topic for r in recs} == {"keyservo/sim0/camera/image", "keyservo/sim0/robot/state"}
    frames = [(r.log_time_ns, msg.Frame.decode(r.payload)) for r in recs if r.topic.endswith("camera/image")]
    assert [f.seq for _, f in frames] == list(range(N))
    for i, (log_ns, f) in enumerate(frames):
        assert f.stamps == {"capture": T0 + i * 100_000_000}
        assert log_ns == T0 + i * 100_000_000 + 5_000_000             # when the bag recorded it
        np.testing.assert_array_equal(f.image, pixels(i))             # rgb8 → bgr8, exactly
    states = [msg.JointState.decode(r.payload) for r in recs if r.topic.endswith("robot/state")]
    assert states[3].names == JOINTS                                   # the profile's joints, in its order
    np.testing.assert_array_equal(states[3].q, np.arange(7.0) + 0.3)
    assert read_metadata(out)["profile"] == "panda-3j5kp"
    assert "/cam/rgb (sensor_msgs/msg/Image) -> keyservo/sim0/camera/image: 12 messages" in stdout


def test_messages_that_do_not_deserialise_are_counted_and_skipped(tmp_path, capsys):
    bag = write_user_bag(tmp_path / "bag", garbage_every=4, zero_stamp_at=1)
    out = tmp_path / "run.mcap"
    rc, stdout, err = run_cli(["import", "rosbag", str(bag), str(out), *MAPS], capsys)
    assert rc == 0, err
    assert "camera/image: 9 messages, 3 skipped (does not deserialise as sensor_msgs/msg/Image" in stdout, stdout
    frames = [msg.Frame.decode(r.payload) for r in read_messages(out, topics="keyservo/*/camera/image")]
    assert [f.seq for f in frames] == [i for i in range(N) if i % 4 != 3]   # seq: the index on the topic
    assert frames[1].stamps["capture"] == T0 + 100_000_000 + 5_000_000      # zero header stamp: the bag's time
    assert "zero header stamp" in err


def test_a_topic_whose_definition_does_not_parse_is_skipped_whole(tmp_path, capsys):
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/cam", "sensor_msgs/msg/Image", msgdef="this is ((( not a msg", rihs01="RIHS01_00")
        for i in range(3):
            w.write(c, T0 + i, b"\x00\x01\x00\x00" + bytes(40))
    rc, stdout, err = run_cli(["import", "rosbag", str(bag), str(tmp_path / "o.mcap"), "--map", "/cam=camera/image"],
                              capsys)
    assert rc == 1 and "0 messages, 3 skipped (its stored definition of sensor_msgs/msg/Image does not parse" in stdout
    assert err.strip().splitlines()[-1].startswith("keyservo import rosbag: no message of the mapped topics")
    assert not (tmp_path / "o.mcap").exists()


@pytest.mark.parametrize("maps,phrase", [
    (["--map", "/cam/depth=camera/image"], "16UC1 is a 16-bit or float depth image"),
    (["--map", "/arm/joint_states=robot/state", "--profile", "planar3"], "has no joint planar_joint1"),
    (["--map", "/cam/rgbb=camera/image"], "the bag has no topic /cam/rgbb (its topics: /arm/joint_states, /cam/depth"),
    (["--map", "/arm/joint_states=camera/image"], "map it to robot/state"),
    (["--map", "/cam/rgb"], "write TOPIC=KEY"),
    (["--map", "/cam/rgb=camera/imag"], "is not a stream a bag can feed"),
    (["--map", "/cam/rgb=camera/image", "--map", "/cam/depth=camera/image"], "two topics feed"),
    ([], "and no --map; name the topics to use"),
    (["--map", "/cam/rgb=camera/image", "--profile", "nope"], "unknown profile 'nope'"),
])
@pytest.mark.parametrize("command", ["import", "replay"])
def test_a_map_that_cannot_be_used_is_one_line(tmp_path, capsys, maps, phrase, command):
    bag = write_user_bag(tmp_path / "bag")
    argv = (["import", "rosbag", str(bag), str(tmp_path / "o.mcap")] if command == "import"
            else ["replay", str(bag), "--connect", "tcp/127.0.0.1:1"]) + maps
    rc, stdout, err = run_cli(argv, capsys)
    assert rc == 2 and stdout == "" and len(err.strip().splitlines()) == 1, err
    assert phrase in err, err
    assert not (tmp_path / "o.mcap").exists()


def test_a_replayed_loop_goes_on_where_the_last_pass_ended(tmp_path):
    bag = write_user_bag(tmp_path / "bag")
    settings = BagSettings(maps=(parse_map("/cam/rgb=camera/image"), parse_map("/arm/joint_states=robot/state")))
    with BagSource(bag, settings) as src:
        first = [msg.decode_any(r.payload) for r in src.messages(keys_glob="keyservo/*/camera/image")]
        second = list(src.messages(keys_glob="keyservo/*/camera/image", loop=1))
        assert {r.topic for r in second} == {"keyservo/sim0/camera/image"}
        again = [msg.Frame.decode(r.payload) for r in second]
    assert [f.seq for f in again] == [f.seq + N for f in first]
    span = again[0].stamps["capture"] - first[0].stamps["capture"]
    assert span > first[-1].stamps["capture"] - first[0].stamps["capture"]   # the next pass starts after the last
    assert all(b.stamps["capture"] - a.stamps["capture"] == span for a, b in zip(first, again))


def test_an_imported_bag_is_scored_reported_and_exported_like_a_run(tmp_path, capsys):
    bag = write_user_bag(tmp_path / "bag", StoragePlugin.SQLITE3)
    run = tmp_path / "run.mcap"
    assert run_cli(["import", "rosbag", str(bag), str(run), *MAPS], capsys)[0] == 0
    rc, stdout, err = run_cli(["score", str(run), "--json"], capsys)
    assert rc == 0, err
    summary = json.loads(stdout)
    assert summary["frames"] == N and summary["messages"] == {"camera/image": N, "robot/state": N}
    assert summary["profile"] == "panda-3j5kp"
    rc, stdout, err = run_cli(["report", str(run), "--out", str(tmp_path / "report")], capsys)
    assert rc == 0, err
    assert (tmp_path / "report" / "run.mp4").stat().st_size > 0
    rc, stdout, err = run_cli(["export", "foxglove", str(run), str(tmp_path / "fox.mcap")], capsys)
    assert rc == 0 and "/keyservo/sim0/camera/image 12" in stdout, (stdout, err)
