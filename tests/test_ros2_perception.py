"""A user's ROS 2 bag through the perception chain: frames rendered along a known joint path, written with
``rosbags`` alone (not this project's code) in both storages, raw and compressed, then played with
``keyservo replay BAG --map`` into real inpaint, detect and track processes; and one bag imported with
``keyservo import rosbag`` and its recording replayed (the offline re-run). The tracked keypoints must lie
within 2 px (mean) of the true projections."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from common import keys
from common.messages import Keypoints
from common.profiles import get_profile
from keyservo.cli import main as cli
from keyservo.rig.pipeline import REPO_ROOT, child_env
from sim.scene import Scene, SceneSettings
from tests.conftest import Tap

PROFILE = "panda-3j5kp"
FRAMES = 30
PERIOD_NS = 100_000_000                     # the camera's 10 Hz
T0_NS = 1_700_000_000 * 1_000_000_000       # a plausible wall clock
ROS = get_typestore(Stores.ROS2_HUMBLE)
T = ROS.types


def render_path() -> tuple[list[np.ndarray], np.ndarray, list[float]]:
    """BGR frames of the arm (no markers) moving its active joints, the true keypoints (N, K, 2), and its joints."""
    prof = get_profile(PROFILE)
    home = np.array(prof.home, float)
    images, truth, qs = [], [], []
    with Scene(SceneSettings(profile=PROFILE, markers=False)) as scene:
        for i in range(FRAMES):
            q = home.copy()
            for n, j in enumerate(prof.active_index):
                q[j] += 0.15 * np.sin(2 * np.pi * i / FRAMES + n)
            scene.set_q(q)
            images.append(scene.render().copy())
            truth.append(scene.truth().copy())
            qs.append(q)
    return images, np.array(truth), qs


def header(ns: int):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id="camera_color_optical_frame")


def write_bag(path: Path, storage: StoragePlugin, images, qs, *, t0: int, raw_encoding: str, fmt: str) -> None:
    """A bag as a user's camera driver records it: raw and compressed colour topics, joint states, and an
    unrelated topic; message timestamps a little after the header stamps."""
    names = list(get_profile(PROFILE).joints)
    with Writer(path, version=9, storage_plugin=storage) as w:
        raw = w.add_connection("/camera/color/image_raw", "sensor_msgs/msg/Image", typestore=ROS)
        comp = w.add_connection("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                                typestore=ROS)
        js = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=ROS)
        log = w.add_connection("/rosout_text", "std_msgs/msg/String", typestore=ROS)
        for i, (img, q) in enumerate(zip(images, qs)):
            t = t0 + i * PERIOD_NS
            h, wd = img.shape[:2]
            pixels = img[..., ::-1] if raw_encoding == "rgb8" else img
            m = T["sensor_msgs/msg/Image"](header=header(t), height=h, width=wd, encoding=raw_encoding,
                                           is_bigendian=0, step=wd * 3, data=np.ascontiguousarray(pixels).reshape(-1))
            w.write(raw, t + 3_000_000, ROS.serialize_cdr(m, "sensor_msgs/msg/Image"))
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90]) if fmt == "jpeg" else \
                cv2.imencode(".png", img)
            assert ok
            c = T["sensor_msgs/msg/CompressedImage"](header=header(t), format=fmt, data=buf.reshape(-1))
            w.write(comp, t + 4_000_000, ROS.serialize_cdr(c, "sensor_msgs/msg/CompressedImage"))
            j = T["sensor_msgs/msg/JointState"](header=header(t), name=names[::-1],
                                                position=np.ascontiguousarray(q[::-1]), velocity=np.zeros(0),
                                                effort=np.zeros(0))
            w.write(js, t + 1_000_000, ROS.serialize_cdr(j, "sensor_msgs/msg/JointState"))
            w.write(log, t + 2_000_000, ROS.serialize_cdr(T["std_msgs/msg/String"](data=f"frame {i}"),
                                                          "std_msgs/msg/String"))


def tracked_seqs(tap: Tap) -> set[int]:
    return {Keypoints.decode(p).seq for _, p in tap.get(keys.TRACK_KEYPOINTS)}


def wait_until(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


@pytest.fixture(scope="module")
def user_bags(tmp_path_factory):
    """(storage, topic) → a bag to play it from, and the truth. Each bag has its own clock: a chain that has
    tracked one stream takes the next as a new one because its frames were captured later."""
    images, truth, qs = render_path()
    root = tmp_path_factory.mktemp("user_bags")
    bags = {}
    cases = [(StoragePlugin.MCAP, "bgr8", "jpeg"), (StoragePlugin.SQLITE3, "rgb8", "png")]
    for k, (storage, enc, fmt) in enumerate(cases):
        for c, topic in enumerate(("/camera/color/image_raw", "/camera/color/image_raw/compressed")):
            path = root / f"bag_{storage.name.lower()}_{c}"
            write_bag(path, storage, images, qs, t0=T0_NS + (2 * k + c) * 10**12, raw_encoding=enc, fmt=fmt)
            bags[(storage.name.lower(), topic)] = path
    imported = root / "bag_to_import"          # the offline re-run: import the bag, replay the recording
    write_bag(imported, StoragePlugin.MCAP, images, qs, t0=T0_NS + 4 * 10**12, raw_encoding="bgr8", fmt="jpeg")
    bags[("imported", "/camera/color/image_raw")] = imported
    return bags, truth


def test_a_users_bag_is_tracked_within_2_px_on_both_storages_raw_and_compressed(user_bags, rig_net):
    bags, truth = user_bags
    session, pipe, network = rig_net
    prof = ["--profile", PROFILE]
    pipe.start("inpaint", ["--policy", "always"])
    pipe.start("detect", [*prof, "--backend", "learned", "--input", "inpaint"])
    pipe.start("track", prof)
    pipe.wait_ready(session)
    tap = Tap(session, keys.DEFAULT_RIG, [keys.TRACK_KEYPOINTS])
    results = {}
    for (storage, topic), bag in bags.items():
        tap.clear()
        maps = ["--map", f"{topic}=camera/image", "--map", "/joint_states=robot/state", "--profile", PROFILE]
        if storage == "imported":
            run = bag.with_name("imported.mcap")
            assert cli(["import", "rosbag", str(bag), str(run), *maps]) == 0
            source, maps = run, []
        else:
            source = bag
        cmd = [sys.executable, "-m", "keyservo.cli", "replay", str(source), *maps, "--keys", "camera/image",
               "--rate", "1", "--connect", network.hub()]
        out = subprocess.run(cmd, env=child_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        assert f"replayed {FRAMES} messages" in out.stdout, out.stdout
        # the last frame is never displaced from the stages' one-frame inboxes: it is tracked
        assert wait_until(lambda: FRAMES - 1 in tracked_seqs(tap), timeout_s=30), f"{storage} {topic}"
        tracked = {kp.seq: kp for kp in (Keypoints.decode(p) for _, p in tap.get(keys.TRACK_KEYPOINTS))}
        errors = [np.linalg.norm(kp.xy - truth[s], axis=1).mean() for s, kp in tracked.items()]
        results[(storage, topic)] = (len(tracked), float(np.mean(errors)))
    print("tracked frames and mean px error:", results)
    for (storage, topic), (n, err) in results.items():
        # the stages keep only their newest frame, so a loaded host drops some (half of them, seen on 2 busy
        # cores): the accuracy is over the frames tracked, and a third of them must be
        assert n >= FRAMES // 3, f"{storage} {topic}: only {n} of {FRAMES} frames tracked"
        assert err <= 2.0, f"{storage} {topic}: tracked keypoints {err:.2f} px from the truth"
