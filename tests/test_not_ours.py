"""Files that are not keyservo recordings: ``score``, ``report``, ``replay``, ``export foxglove``, ``export ros2``
and ``inspect`` each say in one line what the file is and what to do, and exit non-zero, before any work (no
Zenoh session, no empty table). The bags are real rosbags files; the other files are real MCAP, SQLite or
text files, some cut short."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer as McapWriter
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as BagWriter
from rosbags.typesys import Stores, get_typestore

from common.mcap_io import McapRecorder
from common.messages import Frame
from keyservo.cli import main as cli

ROS = get_typestore(Stores.ROS2_HUMBLE)
IMG = "sensor_msgs/msg/Image"


def write_bag(path: Path, storage: StoragePlugin, n: int = 5) -> Path:
    t = ROS.types
    with BagWriter(path, version=9, storage_plugin=storage) as w:
        c = w.add_connection("/camera/color/image_raw", IMG, typestore=ROS)
        for i in range(n):
            hdr = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=100 + i, nanosec=0),
                                           frame_id="cam")
            m = t[IMG](header=hdr, height=4, width=4, encoding="bgr8", is_bigendian=0, step=12,
                       data=np.full(48, i, np.uint8))
            w.write(c, (100 + i) * 10**9, ROS.serialize_cdr(m, IMG))
    return path


def keyservo_recording(path: Path, n: int = 5) -> Path:
    with McapRecorder(path, metadata={"rig": "sim0"}) as rec:
        for i in range(n):
            rec.write("keyservo/sim0/camera/image", Frame(seq=i, image=np.zeros((4, 4, 3), np.uint8)).encode(),
                      10**18 + i * 10**8)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, tuple[Path, str]]:
    """case → (path, a phrase the one line must contain)."""
    d = tmp_path_factory.mktemp("not_ours")
    bag_mcap = write_bag(d / "bag_mcap", StoragePlugin.MCAP)
    bag_db3 = write_bag(d / "bag_sqlite", StoragePlugin.SQLITE3)
    shutil.copy(bag_mcap / "bag_mcap.mcap", d / "bare_ros2.mcap")
    shutil.copy(bag_db3 / "bag_sqlite.db3", d / "bare_ros2.db3")
    full = (d / "bare_ros2.mcap").read_bytes()
    (d / "cut_ros2.mcap").write_bytes(full[:len(full) // 2])
    cut_bag = d / "cut_bag"
    shutil.copytree(bag_mcap, cut_bag)
    (cut_bag / "bag_mcap.mcap").write_bytes(full[:len(full) // 2])
    with open(d / "json.mcap", "wb") as fh:           # an MCAP of another encoding, by another library
        w = McapWriter(fh)
        w.start(profile="", library="someone-else 1.0")
        cid = w.register_channel("/pose", "json", w.register_schema("Pose", "jsonschema", b"{}"))
        w.add_message(cid, 1, b'{"x": 1}', 1)
        w.finish()
    ours = keyservo_recording(d / "ours.mcap").read_bytes()
    (d / "cut_header.mcap").write_bytes(ours[:20])
    (d / "cut_magic.mcap").write_bytes(ours[:5])
    header_only = McapRecorder(d / "header_only.mcap", metadata={"rig": "sim0"})    # SIGKILLed before a message:
    shutil.copy(d / "header_only.mcap", d / "cut_before_messages.mcap")            # what it left on disk
    header_only.close()
    (d / "notes.txt").write_text("these are not the frames you are looking for\n")
    (d / "empty.mcap").write_bytes(b"")
    (d / "old.bag").write_bytes(b"#ROSBAG V2.0\n" + bytes(64))
    (d / "plain_folder").mkdir()
    return {
        "ros2 bag, mcap storage": (bag_mcap, "a ROS 2 bag (mcap storage"),
        "ros2 bag, sqlite3 storage": (bag_db3, "a ROS 2 bag (sqlite3 storage"),
        "bare ros2 mcap file": (d / "bare_ros2.mcap", "a ROS 2 bag (MCAP storage file"),
        "bare ros2 db3 file": (d / "bare_ros2.db3", "a ROS 2 bag (sqlite3 storage file"),
        "ros2 mcap cut short": (d / "cut_ros2.mcap", "cut off before its end"),
        "ros2 bag folder cut short": (cut_bag, "cut off before its end"),
        "mcap of json": (d / "json.mcap", "an MCAP file of json messages written by someone-else"),
        "mcap cut in its header": (d / "cut_header.mcap", "cut off after 20 bytes, inside its header"),
        "mcap cut in its magic": (d / "cut_magic.mcap", "cut off after 5 bytes"),
        "recording cut before its first message": (d / "cut_before_messages.mcap",
                                                   "a keyservo recording cut off before its first message"),
        "text file": (d / "notes.txt", "not an MCAP file, a ROS 2 bag or a run directory"),
        "empty file": (d / "empty.mcap", "an empty file"),
        "ros1 bag": (d / "old.bag", "a ROS 1 bag"),
        "plain folder": (d / "plain_folder", "neither a run directory"),
        "missing": (d / "nothere.mcap", "no such file or folder"),
    }


ADVICE = {   # what the line tells the user to do instead, by case
    "ros2": "keyservo import rosbag", "cut": "mcap recover", "ros1": "rosbags-convert",
    "other": "keyservo recordings", "none": "record the run again", "missing": "pass the path of a keyservo recording"}


def advice(case: str, command: str) -> str:
    if "cut short" in case:
        return ADVICE["cut"]
    if case.startswith(("ros2", "bare ros2")):
        return "name the topics to use, e.g. --map" if command == "replay" else ADVICE["ros2"]
    if case == "ros1 bag":
        return ADVICE["ros1"]
    if case == "recording cut before its first message":
        return ADVICE["none"]
    if case == "missing":
        return ADVICE["missing"]
    return ADVICE["other"]


COMMANDS = {
    "score": lambda f, out: ["score", str(f)],
    "report": lambda f, out: ["report", str(f), "--out", str(out / "report")],
    "replay": lambda f, out: ["replay", str(f), "--connect", "tcp/127.0.0.1:1"],
    "export foxglove": lambda f, out: ["export", "foxglove", str(f), str(out / "fox.mcap")],
    "export ros2": lambda f, out: ["export", "ros2", str(f), str(out / "bag")],
    "inspect": lambda f, out: ["inspect", str(f)],
}
INSPECTABLE = ("ros2 bag, mcap storage", "ros2 bag, sqlite3 storage", "bare ros2 mcap file", "bare ros2 db3 file",
               "mcap of json")


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        rc = cli(argv)
    except SystemExit as exc:       # argparse-style exits
        rc = exc.code if isinstance(exc.code, int) else 1
    out = capsys.readouterr()
    return rc, out.out, out.err


CASES = ["ros2 bag, mcap storage", "ros2 bag, sqlite3 storage", "bare ros2 mcap file", "bare ros2 db3 file",
         "ros2 mcap cut short", "ros2 bag folder cut short", "mcap of json", "mcap cut in its header",
         "mcap cut in its magic", "recording cut before its first message", "text file", "empty file", "ros1 bag",
         "plain folder", "missing"]


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("case", CASES)
def test_a_file_that_is_not_ours_gets_one_line_and_a_non_zero_exit(files, case, command, capsys, tmp_path):
    if command == "inspect" and case in INSPECTABLE:
        pytest.skip("inspect describes this file (tests/test_ros2_inspect.py)")
    path, what = files[case]
    rc, out, err = run_cli(COMMANDS[command](path, tmp_path), capsys)
    lines = err.strip().splitlines()
    assert rc != 0, (case, command, out, err)
    assert len(lines) == 1 and "Traceback" not in err, err
    assert what in lines[0], lines[0]
    assert advice(case, command) in lines[0], lines[0]
    assert out == "", out                                  # no table of dashes, no "replayed 0 messages"
    assert not (tmp_path / "bag").exists() and not (tmp_path / "fox.mcap").exists()


def test_a_ros2_bag_with_a_map_is_not_for_score_and_a_recording_takes_no_map(files, capsys):
    """The user's first two tries: score the bag; replay their own recording with a --map."""
    rc, out, err = run_cli(["score", str(files["ros2 bag, mcap storage"][0]), "--json"], capsys)
    assert rc == 2 and out == "" and "keyservo import rosbag" in err
    ours = files["text file"][0].with_name("ours.mcap")
    rc, out, err = run_cli(["replay", str(ours), "--map", "/camera/color/image_raw=camera/image"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "--map is for ROS 2 bags" in err


def test_import_rosbag_of_a_file_that_is_not_a_bag_is_one_line(files, capsys, tmp_path):
    for case in ("mcap of json", "text file", "missing", "ros2 mcap cut short"):
        path, what = files[case]
        rc, out, err = run_cli(["import", "rosbag", str(path), str(tmp_path / "o.mcap"), "--map", "/a=camera/image"],
                               capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and what in err, (case, err)
        assert not (tmp_path / "o.mcap").exists()
