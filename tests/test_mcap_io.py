"""McapRecorder and the crash-tolerant readers: round trips, schemas, SIGKILL and truncated files."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common import messages as msg
from common.mcap_io import (
    McapReadError,
    McapRecorder,
    RecorderError,
    json_schema,
    read_messages,
    read_metadata,
    read_schemas,
    topic_matcher,
)

REPO = Path(__file__).resolve().parents[1]
META = {"rig": "sim0", "profile": "planar3", "control": json.dumps([0, 1, 2]), "note": "ünïcode ✓"}


def _sample_messages() -> list[tuple[str, bytes]]:
    rng = np.random.default_rng(0)
    kp = msg.Keypoints(seq=1, xy=rng.normal(240, 30, (5, 2)), kind="truth", jacobian=rng.normal(size=(10, 3)))
    return [
        ("keyservo/sim0/camera/image", msg.Frame(seq=1, image=np.full((48, 64, 3), 7, np.uint8)).encode()),
        ("keyservo/sim0/camera/truth", kp.encode()),
        ("keyservo/sim0/robot/state", msg.JointState(seq=1, names=["a", "b"], q=np.ones(2), qdot=np.zeros(2)).encode()),
        ("keyservo/sim0/servo/command", msg.JointCommand(seq=1, names=["a"], qdot=np.ones(1)).encode()),
        ("keyservo/sim0/servo/status", msg.ServoStatus(seq=1, phase="servo", error_px=3.0, cond=2.0,
                                                       jhat=np.eye(2), dq=np.ones(2),
                                                       feature_error=np.ones(2)).encode()),
        ("keyservo/sim0/servo/status", rng.bytes(57)),                                   # not msgpack
        ("keyservo/sim0/track/keypoints", msgpack.packb({"schema": "keyservo.Nope/9", "seq": 1})),  # unknown
    ]


def _write(path: Path, n_rounds: int = 30, **kw) -> list[tuple[str, int, bytes]]:
    sent = []
    with McapRecorder(path, metadata=META, **kw) as rec:
        for r in range(n_rounds):
            for i, (topic, payload) in enumerate(_sample_messages()):
                t = 10**18 + r * 100_000_000 + i
                rec.write(topic, payload, t)
                sent.append((topic, t, payload))
    return sent


def test_round_trip_keeps_every_message_in_order(tmp_path):
    path = tmp_path / "a.mcap"
    sent = _write(path)
    got = [(m.topic, m.log_time_ns, m.payload) for m in read_messages(path)]
    assert got == sent
    assert read_metadata(path) == META
    cams = list(read_messages(path, topics="keyservo/*/camera/*"))
    assert {m.topic for m in cams} == {"keyservo/sim0/camera/image", "keyservo/sim0/camera/truth"}
    assert len(cams) == 60


def test_channels_get_json_schemas_and_bad_payloads_a_schemaless_channel(tmp_path):
    path = tmp_path / "a.mcap"
    _write(path, n_rounds=2)
    schemas = read_schemas(path)
    assert schemas["keyservo/sim0/camera/image"] == "keyservo.Frame/1"
    assert schemas["keyservo/sim0/servo/status"] == "keyservo.ServoStatus/1"
    assert schemas["keyservo/sim0/track/keypoints"] == ""       # unknown schema: recorded, schema id 0


@pytest.mark.parametrize("topic_payload", _sample_messages()[:5], ids=lambda tp: tp[0].rsplit("/", 1)[-1])
def test_json_schema_describes_the_encoded_fields(topic_payload):
    obj = msgpack.unpackb(topic_payload[1])
    schema = json_schema(obj["schema"])
    assert set(obj) <= set(schema["properties"]), set(obj) - set(schema["properties"])
    assert set(schema["required"]) <= set(obj)
    json.dumps(schema)
    for name, val in obj.items():
        if isinstance(val, dict) and "dtype" in val:
            assert set(schema["properties"][name]["properties"]) == {"dtype", "shape", "data"}


def test_metadata_must_be_strings_and_write_after_close_fails(tmp_path):
    with pytest.raises(RecorderError, match="strings"):
        McapRecorder(tmp_path / "b.mcap", metadata={"dt": 0.1})  # type: ignore[dict-item]
    rec = McapRecorder(tmp_path / "c.mcap")
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RecorderError, match="closed"):
        rec.write("keyservo/sim0/x", b"", 0)
    assert read_metadata(tmp_path / "c.mcap") == {}
    assert list(read_messages(tmp_path / "c.mcap")) == []


def test_not_mcap_or_missing_file_raises_read_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello world, not mcap")
    for p in (bad, tmp_path / "missing.mcap"):
        with pytest.raises(McapReadError):
            list(read_messages(p))
        with pytest.raises(McapReadError):
            read_metadata(p)


def test_truncated_file_reads_a_prefix_at_every_offset(tmp_path):
    path = tmp_path / "full.mcap"
    sent = _write(path, n_rounds=40, chunk_size=4096)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    offsets = sorted({8, 9, 20, 100, 200, 300, *range(500, len(data), max(1, len(data) // 37)), len(data) - 5})
    counts = []
    for off in offsets:
        cut.write_bytes(data[:off])
        got = [(m.topic, m.log_time_ns, m.payload) for m in read_messages(cut)]
        assert got == sent[:len(got)], f"not a prefix at offset {off}"
        counts.append(len(got))
        if off > 400:   # past header and metadata record
            assert read_metadata(cut) == META
    assert counts == sorted(counts) and counts[-1] == len(sent) and counts[0] == 0
    assert len(set(counts)) > 5                      # chunks are small: many distinct prefixes
    for off in (0, 3):
        cut.write_bytes(data[:off])
        with pytest.raises(McapReadError):
            list(read_messages(cut))


def test_open_file_on_disk_loses_at_most_half_a_second(tmp_path):
    """What an unfinished recorder left on disk (what SIGKILL would leave): small 10 Hz messages."""
    path = tmp_path / "open.mcap"
    rec = McapRecorder(path, metadata=META)
    status = msg.ServoStatus(seq=0, phase="servo", error_px=1.0, cond=1.0).encode()
    for i in range(50):
        rec.write("keyservo/sim0/servo/status", status, 10**18 + i * 100_000_000)
    snapshot = tmp_path / "snap.mcap"
    shutil.copyfile(path, snapshot)
    rec.close()
    n = sum(1 for _ in read_messages(snapshot))
    assert 50 - n <= 6, f"{50 - n} messages (> 0.5 s at 10 Hz) only in memory"
    assert read_metadata(snapshot) == META


_CHILD = """
import sys
import numpy as np
from common.mcap_io import McapRecorder
from common.messages import Frame
rng = np.random.default_rng(0)
img = (np.add.outer(np.arange(480), np.arange(480)) % 256).astype(np.uint8)[..., None].repeat(3, -1)
img[::7] = rng.integers(0, 255, (1, 480, 3), dtype=np.uint8)
with McapRecorder(sys.argv[1], metadata={"rig": "sim0", "profile": "planar3"}) as rec:
    for i in range(10**6):
        rec.write("keyservo/sim0/camera/image", Frame(seq=i, image=img).encode(), 10**18 + i * 100_000_000)
        print(i, flush=True)
"""


def test_sigkilled_recorder_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=REPO, env=env)
    last = -1
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            last = int(line)
            if last >= 25:
                break
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    last = max([last, *(int(x) for x in out.split())])
    assert proc.returncode == -signal.SIGKILL and last >= 25
    assert not path.read_bytes().endswith(b"\x89MCAP0\r\n")        # never finished: no summary, no footer
    frames = [msg.Frame.decode(m.payload) for m in read_messages(path)]
    assert [f.seq for f in frames] == list(range(len(frames)))
    print(f"SIGKILL after frame {last}: {len(frames)} frames readable")
    assert last + 1 - len(frames) <= 10, f"lost {last + 1 - len(frames)} frames (> 1 s at 10 Hz)"
    assert frames[-1].image.shape == (480, 480, 3)
    assert read_metadata(path) == {"rig": "sim0", "profile": "planar3"}


@pytest.mark.parametrize("pattern,key,hit", [
    ("keyservo/*/camera/*", "keyservo/sim0/camera/image", True),
    ("keyservo/*/camera/*", "keyservo/sim0/servo/status", False),
    ("keyservo/*/camera/*", "keyservo/a/b/camera/image", False),
    ("keyservo/**", "keyservo/sim0/servo/status", True),
    ("keyservo/**", "keyservo", True),
    ("keyservo/**", "keyservoX/sim0", False),
    ("keyservo/**/status", "keyservo/sim0/servo/status", True),
    ("keyservo/sim?/robot/state", "keyservo/sim1/robot/state", True),
    ("keyservo/sim0/robot/state", "keyservo/sim0/robot/stateX", False),
])
def test_topic_glob(pattern, key, hit):
    assert (topic_matcher(pattern).match(key) is not None) == hit
