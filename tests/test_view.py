"""keyservo view: a live Foxglove WebSocket bridge of a running rig.

The live test starts a real rig (``keyservo up``, planar3 with ArUco) and the bridge beside it
(:func:`keyservo.rig.view.start_view`), connects a WebSocket client with the ``foxglove.sdk.v1``
subprotocol and checks the server info, the advertised channels, and the decoded image, annotation and
joint-state messages while the arm moves. The fast tests check the bridge's bounds and its one-line errors.
"""

from __future__ import annotations

import ast
import base64
import json
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

from common import keys
from common import messages as msg
from common.zenoh_session import ZenohSettings, free_port, loopback
from keyservo.rig.pipeline import REPO_ROOT, child_env
from keyservo.rig.view import Bridge, ViewSettings, main, start_view
from sim.scene import SceneSettings

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01
T = lambda stream: f"/{keys.key(keys.DEFAULT_RIG, stream)}"  # noqa: E731
WANT = {T(keys.CAMERA_IMAGE): "foxglove.CompressedImage", T(keys.INPAINT_IMAGE): "foxglove.CompressedImage",
        T(keys.DETECT_KEYPOINTS): "foxglove.ImageAnnotations", T(keys.TRACK_KEYPOINTS): "foxglove.ImageAnnotations",
        T(keys.SERVO_GOAL): "foxglove.ImageAnnotations", T(keys.CAMERA_TRUTH): "foxglove.ImageAnnotations",
        T(keys.ROBOT_STATE): "keyservo.JointState", T(keys.SERVO_COMMAND): "keyservo.JointCommand",
        T(keys.SERVO_STATUS): "keyservo.ServoStatus"}
SUBSCRIBE = (T(keys.CAMERA_IMAGE), T(keys.TRACK_KEYPOINTS), T(keys.SERVO_GOAL), T(keys.ROBOT_STATE))


def _decoder(channel: dict):
    """bytes -> value for an advertised channel: its protobuf class (from the base64 FileDescriptorSet), or JSON."""
    if channel["encoding"] == "json":
        return json.loads
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"])).FromString


def _wait_listening(port: int, proc: subprocess.Popen, err: Path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"up exited early: {err.read_text(errors='replace')[-2000:]}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    pytest.fail(f"up's hub did not listen on {port} within {timeout_s} s")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)              # up stops its services (and the bridge dies with it)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_live_bridge_serves_a_moving_rig(tmp_path):
    hub = free_port()
    ws_port = free_port(exclude={hub})
    err = tmp_path / "up.err"
    cmd = [sys.executable, "-m", "keyservo.cli", "up", "--profile", "planar3", "--detector", "aruco", "--goal",
           "random", "--seed", "1", "--duration", "40", "--converged-hold-s", "30", "--listen", loopback(hub),
           "--quiet", "--no-report", "--out", str(tmp_path / "run")]
    up = subprocess.Popen(cmd, env=child_env(), cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=err.open("wb"))
    view = None
    try:
        _wait_listening(hub, up, err, 30)
        view = start_view(ZenohSettings(mode="peer", connect=(loopback(hub),)), port=ws_port,
                          log_path=tmp_path / "view.log")
        assert view.url == f"ws://127.0.0.1:{ws_port}"
        with connect(view.url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=10) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            info = json.loads(ws.recv(timeout=10))
            assert info["op"] == "serverInfo" and info["name"] == f"keyservo {keys.DEFAULT_RIG}"
            adv = json.loads(ws.recv(timeout=10))
            assert adv["op"] == "advertise"
            channels = {c["topic"]: c for c in adv["channels"]}
            assert {t: c["schemaName"] for t, c in channels.items()} == WANT
            subs = {i: (t, _decoder(channels[t])) for i, t in enumerate(SUBSCRIBE, 1)}
            ws.send(json.dumps({"op": "subscribe",
                                "subscriptions": [{"id": i, "channelId": channels[t]["id"]} for i, (t, _) in
                                                  subs.items()]}))
            got: dict[str, list] = {t: [] for t in SUBSCRIBE}
            deadline = time.monotonic() + 45
            while time.monotonic() < deadline and not _enough(got):
                try:
                    frame = ws.recv(timeout=1)
                except TimeoutError:
                    assert up.poll() is None, err.read_text(errors="replace")[-2000:]
                    continue
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    sub_id, t_ns = struct.unpack_from("<IQ", frame, 1)
                    topic, decode = subs[sub_id]
                    got[topic].append((t_ns, decode(frame[13:])))
        assert _enough(got), {t: len(v) for t, v in got.items()}
    finally:
        _stop(up)
        if view is not None:
            view.close()
    _check(got)
    stopped = [ln for ln in (tmp_path / "view.log").read_text().splitlines() if "stopped:" in ln]
    stats = ast.literal_eval(stopped[-1].split("stopped: ", 1)[1])
    assert stats["malformed"] == {} and stats["published"][T(keys.CAMERA_IMAGE)] >= 2


def _q(state: dict) -> np.ndarray:
    return np.asarray(state["q"], float)


def _points(ann) -> np.ndarray:
    return np.array([[p.x, p.y] for p in ann.points[0].points], float)


def _enough(got: dict[str, list]) -> bool:
    """Two images, annotations and states, with the arm and its tracked keypoints seen moving."""
    if any(len(v) < 2 for v in got.values()):
        return False
    qs = [_q(s) for _, s in got[T(keys.ROBOT_STATE)]]
    tracks = [_points(a) for _, a in got[T(keys.TRACK_KEYPOINTS)] if len(a.points[0].points) == 5]
    return np.ptp(np.stack(qs), axis=0).max() > 0.05 and len(tracks) >= 2 and \
        np.abs(tracks[-1] - tracks[0]).max() > 5.0


def _check(got: dict[str, list]) -> None:
    scene = SceneSettings()
    imgs = got[T(keys.CAMERA_IMAGE)]
    first, last = (cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR) for _, m in (imgs[0], imgs[-1]))
    assert imgs[0][1].format == "jpeg" and first.shape == last.shape == (scene.height, scene.width, 3)
    assert np.abs(first.astype(int) - last.astype(int)).mean() > 0.1      # the arm moved between them
    for t_ns, m in imgs:                                                   # log time = capture stamp
        assert t_ns == m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos
    goals = got[T(keys.SERVO_GOAL)]
    assert len(goals[-1][1].points[0].points) == 5                         # planar3: 5 control keypoints
    for _, m in got[T(keys.TRACK_KEYPOINTS)]:
        pts = _points(m)
        assert ((pts >= -0.5) & (pts <= scene.width)).all()
        assert len(m.texts) == len(pts)


# --------------------------------------------------------------------------------------------- fast checks

def _frame(seq: int) -> bytes:
    f = msg.Frame(seq=seq, stamps={"capture": 1_000 + seq}, image=np.zeros((48, 64, 3), np.uint8))
    return f.encode()


def test_images_are_latest_only_and_bad_messages_are_counted():
    bridge = Bridge(ViewSettings(port=0, queue=4))
    for seq in range(5):
        bridge.inbox.put(keys.CAMERA_IMAGE, _frame(seq), seq)
    for seq in range(10):
        bridge.inbox.put(keys.ROBOT_STATE, b"\x00garbage", 100 + seq)
    bridge.inbox.put(keys.TRACK_KEYPOINTS, _frame(9), 200)               # a Frame on a keypoint stream
    taken = bridge.inbox.take(0.1)
    assert [(s, t) for s, _, t in taken if s == keys.CAMERA_IMAGE] == [(keys.CAMERA_IMAGE, 4)]
    assert bridge.inbox.dropped == {keys.CAMERA_IMAGE: 4, keys.ROBOT_STATE: 6}
    for item in taken:                                                      # put back, then convert
        bridge.inbox.put(*item)
    bridge.pump(0.1)                                                        # no client: the image is not encoded
    assert bridge.malformed == {keys.ROBOT_STATE: 4, keys.TRACK_KEYPOINTS: 1}
    assert bridge.published == {}


def test_a_port_in_use_gets_one_line(capsys):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        assert main(["--port", str(port), "--connect", loopback(free_port())]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "in use" in err and "--port" in err


@pytest.mark.parametrize("argv, fragment", [(["--port", "70000"], "--port"), (["--jpeg-quality", "0"], "1..100"),
                                            (["--rig", "a/b"], "rig name"), (["--connect", "nowhere"], "tcp/"),
                                            (["--image-format", "gif"], "jpeg or png")])
def test_bad_arguments_get_one_line(argv, fragment, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and fragment in err


def test_start_view_reports_a_port_in_use():
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        with pytest.raises(ValueError, match="in use"):
            start_view(ZenohSettings(connect=(loopback(free_port()),)), port=held.getsockname()[1])


def test_the_bridge_stops_on_its_event():
    bridge = Bridge(ViewSettings(port=0, zenoh=ZenohSettings()))
    stop = threading.Event()
    bridge.serve()
    try:
        from common.zenoh_session import open_session

        with open_session(ZenohSettings()) as session:
            t = threading.Thread(target=bridge.run, args=(session, stop))
            t.start()
            stop.set()
            t.join(timeout=5)
            assert not t.is_alive()
    finally:
        bridge.close()
