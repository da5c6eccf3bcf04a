"""Malformed payloads on every input key of every service: all stay alive, count them, go on."""

import time

import msgpack
import numpy as np

from common import keys
from common.messages import Frame, JointCommand, JointState, Keypoints, encode_array
from keyservo.rig.pipeline import query_stats
from tests.conftest import Tap

RIG = keys.DEFAULT_RIG
PROFILE = "planar3"


def _tampered(msg, **changes) -> bytes:
    obj = msgpack.unpackb(msg.encode(), raw=False)
    obj.update(changes)
    return msgpack.packb(obj, use_bin_type=True)


def junk_for(stream: str) -> list[bytes]:
    """Random bytes, a wrong schema, wrong shapes, NaN and inf, for one input stream."""
    rng = np.random.default_rng(7)
    common = [rng.bytes(64), b"", msgpack.packb({"schema": "keyservo.Nope/1", "seq": 1, "stamps": {}}),
              JointState(names=["a"], q=np.zeros(1), qdot=np.zeros(1)).encode() if stream != keys.ROBOT_STATE
              else Frame(image=np.zeros((4, 4, 3), np.uint8)).encode()]
    if stream == keys.SERVO_COMMAND:
        good = JointCommand(names=["planar_joint1"], qdot=np.zeros(1))
        return common + [_tampered(good, qdot=encode_array(np.array([np.nan]))),
                         _tampered(good, qdot=encode_array(np.array([np.inf]))),
                         _tampered(good, qdot=encode_array(np.zeros((1, 2)))),
                         JointCommand(names=["no_such_joint"], qdot=np.ones(1)).encode()]
    if stream == keys.ROBOT_STATE:
        good = JointState(names=["planar_joint1"], q=np.zeros(1), qdot=np.zeros(1))
        return common + [_tampered(good, q=encode_array(np.array([np.nan]))),
                         _tampered(good, qdot=encode_array(np.array([np.inf]))),
                         JointState(names=["other"], q=np.zeros(1), qdot=np.zeros(1)).encode()]
    if stream == keys.CAMERA_IMAGE:
        good = Frame(image=np.zeros((8, 8, 3), np.uint8))
        return common + [_tampered(good, image=encode_array(np.zeros((8, 8), np.uint8))),
                         _tampered(good, image=encode_array(np.zeros((8, 8, 3), np.float64)))]
    good = Keypoints(kind="track" if stream == keys.TRACK_KEYPOINTS else
                     "goal" if stream == keys.SERVO_GOAL else "detect", xy=np.ones((5, 2)))
    return common + [_tampered(good, xy=encode_array(np.full((5, 2), np.nan))),
                     _tampered(good, xy=encode_array(np.full((5, 2), np.inf))),
                     _tampered(good, xy=encode_array(np.ones((5, 3)))),
                     Keypoints(kind=good.kind, xy=np.ones((2, 2))).encode()]  # wrong K for the profile


INPUTS = {  # service → its input streams
    "robot_sim": [keys.SERVO_COMMAND],
    "camera": [keys.ROBOT_STATE],
    "inpaint": [keys.CAMERA_IMAGE],
    "detect": [keys.CAMERA_IMAGE],
    "track": [keys.DETECT_KEYPOINTS],
    "servo": [keys.TRACK_KEYPOINTS, keys.SERVO_GOAL],
}
OUTPUTS = [keys.ROBOT_STATE, keys.CAMERA_IMAGE, keys.INPAINT_IMAGE, keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS,
           keys.SERVO_COMMAND]


def test_every_service_survives_and_counts_malformed_input(rig_net, tmp_path):
    session, pipe, _ = rig_net
    prof = ["--profile", PROFILE]
    pipe.start("recorder", ["--out", str(tmp_path / "junk.mcap")])
    pipe.start("robot_sim", prof)
    pipe.start("camera", [*prof, "--rate-hz", "10"])
    pipe.start("inpaint", [])
    pipe.start("detect", prof)
    pipe.start("track", prof)
    pipe.start("servo", prof)
    pipe.wait_ready(session)
    tap = Tap(session, RIG, OUTPUTS)
    assert tap.wait_for(keys.TRACK_KEYPOINTS, 3), "the chain never produced tracked keypoints"

    pubs = {s: session.declare_publisher(keys.key(RIG, s)) for ins in INPUTS.values() for s in ins}
    time.sleep(0.5)
    junk = {s: junk_for(s) for s in pubs}

    def short_of_three() -> list[str]:
        return [svc for svc in INPUTS if (query_stats(session, RIG, svc) or {}).get("bad", 0) < 3]

    # rounds interleaved with the good traffic: a busy service's latest-only inbox may replace a junk
    # payload by a good frame before it is read (counted as dropped), so send rounds until each has counted 3
    deadline = time.monotonic() + 20.0
    rounds = 0
    while rounds < 3 or (short_of_three() and time.monotonic() < deadline):
        rounds += 1
        for stream, payloads in junk.items():
            for p in payloads:
                pubs[stream].put(p)
                time.sleep(0.01)
        time.sleep(0.2)

    # good messages still processed: a goal 8 px off the current view makes the servo command
    _, payload = tap.get(keys.TRACK_KEYPOINTS)[-1]
    current = Keypoints.decode(payload)
    goal = Keypoints(kind="goal", xy=current.xy + 8.0, visible=current.visible)
    tap.clear()
    for _ in range(3):
        pubs[keys.SERVO_GOAL].put(goal.encode())
        time.sleep(0.3)
    time.sleep(1.0)
    pipe.check_alive()
    for stream in OUTPUTS:
        assert tap.count(stream) > 0, f"nothing on {stream} after the junk"
    for service in INPUTS:
        stats = query_stats(session, RIG, service)
        assert stats is not None, f"{service} does not answer"
        assert stats["bad"] >= 3, f"{service} counted {stats}"
    commands = [JointCommand.decode(p) for _, p in tap.get(keys.SERVO_COMMAND)]
    assert any(np.abs(c.qdot).max() > 0 for c in commands), "servo never moved after a good goal"
