"""keyservo export foxglove: the export, read back with ``mcap`` and the foxglove protobuf schemas it carries,
holds every image, keypoint, joint and servo message of the source recording with the same values, stamped with
the capture times, and the services' warnings as foxglove.Log."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from common import keys
from common import messages as msg
from common.mcap_io import McapRecorder, read_messages, read_metadata
from keyservo.evaluate.foxglove import main, service_warnings, shown_keypoints
from tests.recorded_runs import inpainted_run

KP_STREAMS = (keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS, keys.CAMERA_TRUTH)
JSON_STREAMS = (keys.ROBOT_STATE, keys.SERVO_COMMAND, keys.SERVO_STATUS)


def read_back(path: Path) -> tuple[dict[str, list], dict[str, tuple[str, str]], dict[str, dict[str, str]]]:
    """topic -> [(log ns, decoded)], topic -> (schema name, encoding), and the metadata records."""
    classes: dict[int, type] = {}
    out: dict[str, list] = defaultdict(list)
    schemas: dict[str, tuple[str, str]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            schemas[channel.topic] = (schema.name, schema.encoding)
            if schema.encoding == "protobuf":
                if schema.id not in classes:
                    pool = descriptor_pool.DescriptorPool()
                    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                        pool.Add(fd)
                    classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                value = classes[schema.id].FromString(message.data)
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                value = json.loads(message.data)
            out[channel.topic].append((message.log_time, value))
    return out, schemas, meta


def _ns(ts) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    run_dir = inpainted_run(tmp_path_factory)
    out = tmp_path_factory.mktemp("fox") / "run.foxglove.mcap"
    assert main([str(run_dir / "session.mcap"), str(out)]) == 0
    src: dict[str, list] = defaultdict(list)
    for rec in read_messages(run_dir / "session.mcap"):
        stream = rec.topic.split("/", 2)[2]
        src[stream].append((rec.log_time_ns, msg.decode_any(rec.payload)))
    return run_dir, src, read_back(out)


def T(stream: str) -> str:
    return f"/{keys.key(keys.DEFAULT_RIG, stream)}"


def test_topics_and_schemas(exported):
    _, src, (_, schemas, meta) = exported
    want = {T(keys.CAMERA_IMAGE): ("foxglove.CompressedImage", "protobuf"),
            T(keys.INPAINT_IMAGE): ("foxglove.CompressedImage", "protobuf"),
            **{T(s): ("foxglove.ImageAnnotations", "protobuf") for s in (*KP_STREAMS, keys.SERVO_GOAL)},
            T(keys.ROBOT_STATE): ("keyservo.JointState", "jsonschema"),
            T(keys.SERVO_COMMAND): ("keyservo.JointCommand", "jsonschema"),
            T(keys.SERVO_STATUS): ("keyservo.ServoStatus", "jsonschema"),
            "/keyservo/log": ("foxglove.Log", "protobuf")}
    assert schemas == want
    assert meta["keyservo.run"]["profile"] == "panda-3j5kp"


def test_images_keep_their_pixels_and_capture_times(exported):
    _, src, (got, _, _) = exported
    for stream in (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE):
        pairs = list(zip(src[stream], got[T(stream)]))
        assert len(pairs) == len(src[stream]) == len(got[T(stream)]) > 20
        for (_, frame), (log_ns, img) in pairs:
            assert log_ns == _ns(img.timestamp) == frame.stamps["capture"]
            assert img.format == "jpeg" and img.frame_id == "camera"
        for (_, frame), (_, img) in pairs[::10]:
            dec = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
            assert np.abs(dec.astype(int) - frame.image).mean() < 3


def test_keypoint_annotations_match_the_source_and_their_image(exported):
    _, src, (got, _, _) = exported
    image_times = {log_ns for log_ns, _ in got[T(keys.CAMERA_IMAGE)]}
    for stream in KP_STREAMS:
        assert len(got[T(stream)]) == len(src[stream]) > 20, stream
        for (_, kp), (log_ns, ann) in zip(src[stream], got[T(stream)]):
            (points,) = ann.points
            assert log_ns == _ns(points.timestamp) == kp.stamps["capture"] and log_ns in image_times
            idx = shown_keypoints(stream, kp)
            np.testing.assert_array_equal([[p.x, p.y] for p in points.points], kp.xy[idx])
            assert len(points.outline_colors) == len(idx)
        if stream == keys.TRACK_KEYPOINTS:
            assert any(len(a.texts) for _, a in got[T(stream)])


def test_the_goal_is_annotated_on_every_frame_after_it_arrived(exported):
    _, src, (got, _, _) = exported
    goals = src[keys.SERVO_GOAL]
    frames = [(t, f) for t, f in src[keys.CAMERA_IMAGE] if t >= goals[0][0]]
    anns = got[T(keys.SERVO_GOAL)]
    assert len(anns) == len(frames) > 20
    for (t_frame, f), (log_ns, ann) in zip(frames, anns):
        goal = [g for t, g in goals if t <= t_frame][-1]               # the newest goal before the frame
        assert log_ns == f.stamps["capture"]
        np.testing.assert_array_equal([[p.x, p.y] for p in ann.points[0].points], goal.xy[goal.visible])


def test_json_streams_carry_the_values(exported):
    _, src, (got, _, _) = exported
    for stream in JSON_STREAMS:
        assert len(got[T(stream)]) == len(src[stream]) > 10, stream
    for (_, m), (log_ns, j) in zip(src[keys.ROBOT_STATE], got[T(keys.ROBOT_STATE)]):
        assert j["seq"] == m.seq and j["names"] == m.names and j["q"] == m.q.tolist() and j["qdot"] == m.qdot.tolist()
        assert log_ns == m.stamps.get("capture", min(m.stamps.values()))
    for (_, m), (_, j) in zip(src[keys.SERVO_COMMAND], got[T(keys.SERVO_COMMAND)]):
        assert j["qdot"] == m.qdot.tolist() and j["stamps"] == m.stamps
    for (_, m), (log_ns, j) in zip(src[keys.SERVO_STATUS], got[T(keys.SERVO_STATUS)]):
        assert (j["phase"], j["error_px"], j["reason"]) == (m.phase, m.error_px, m.reason)
        assert j["feature_error"] == (None if m.feature_error is None else m.feature_error.tolist())
        assert log_ns == m.stamps.get("capture", min(m.stamps.values()))


def test_service_warnings_become_foxglove_logs(exported):
    run_dir, _, (got, _, _) = exported
    lines = [ln for p in sorted((run_dir / "logs").glob("*.log")) for ln in p.read_text().splitlines()
             if " WARNING " in ln or " ERROR " in ln or " CRITICAL " in ln]
    logs = got["/keyservo/log"]
    assert len(logs) == len(lines) == len(list(service_warnings(run_dir / "logs")))
    for (log_ns, entry), line in zip(logs, lines):
        assert log_ns == _ns(entry.timestamp) and entry.name.startswith("keyservo.")
        assert line.split(f" {entry.name} ", 1)[1].split(" ", 1)[1].startswith(entry.message.splitlines()[0])


# --------------------------------------------------------------------------------------------- bad input

def test_malformed_messages_are_skipped_counted_and_logged(tmp_path, capsys):
    src = tmp_path / "bad.mcap"
    img = np.zeros((32, 32, 3), np.uint8)
    with McapRecorder(src, metadata={"rig": "sim0"}) as rec:
        rec.write("keyservo/sim0/camera/image", msg.Frame(seq=1, stamps={"capture": 5}, image=img).encode(), 7)
        rec.write("keyservo/sim0/camera/image", b"\xc1", 8)
        rec.write("keyservo/sim0/track/keypoints", msg.JointState(seq=1).encode(), 9)   # wrong type for the key
    out = tmp_path / "out.mcap"
    assert main([str(src), str(out)]) == 0
    assert "skipped malformed" in capsys.readouterr().err
    got, _, meta = read_back(out)
    assert [t for t, _ in got[T(keys.CAMERA_IMAGE)]] == [5]
    assert sorted(e.message for _, e in got["/keyservo/log"]) == [
        "skipped 1 malformed message(s) on camera/image", "skipped 1 malformed message(s) on track/keypoints"]
    assert read_metadata(src) == meta["keyservo.run"]


@pytest.mark.parametrize("case, fragment", [("missing", "no such file"), ("junk", "not an MCAP"),
                                            ("no_dir", "does not exist"), ("format", "--image-format"),
                                            ("same", "is the input"), ("logs", "--logs")])
def test_bad_arguments_get_one_line(tmp_path, capsys, case, fragment):
    good = tmp_path / "in.mcap"
    McapRecorder(good, metadata={"rig": "sim0"}).close()
    (tmp_path / "junk.mcap").write_bytes(b"junk")
    argv = {"missing": [str(tmp_path / "nope.mcap"), str(tmp_path / "o.mcap")],
            "junk": [str(tmp_path / "junk.mcap"), str(tmp_path / "o.mcap")],
            "no_dir": [str(good), str(tmp_path / "x" / "o.mcap")],
            "format": [str(good), str(tmp_path / "o.mcap"), "--image-format", "webp"],
            "same": [str(good), str(good)],
            "logs": [str(good), str(tmp_path / "o.mcap"), "--logs", str(tmp_path / "nologs")]}[case]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("keyservo export foxglove:") and fragment in err, err
    assert not (tmp_path / "o.mcap").exists()
