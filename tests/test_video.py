"""report/run.mp4: one H.264 frame per camera frame at the camera's rate, marks drawn where the recording puts
them (checked on the decoded pixels), the inpainted frame beside the raw one, and a rig recording without truth."""

from __future__ import annotations

import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from common import keys
from common import messages as msg
from common.mcap_io import McapRecorder, read_messages
from keyservo.evaluate import video
from keyservo.evaluate.report import main as report_main
from keyservo.evaluate.score import reported
from keyservo.evaluate.video import VideoError, VideoSettings, write_video
from tests.recorded_runs import inpainted_run, record_like

STREAMS = (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE, keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS, keys.CAMERA_TRUTH)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return inpainted_run(tmp_path_factory)


def _recording(path: Path) -> dict:
    """The camera frames in file order, each with what the recording holds for its seq, and the goal in force."""
    frames, by_seq, goals = [], {s: {} for s in STREAMS[1:]}, []
    for rec in read_messages(path):
        stream = rec.topic.split("/", 2)[2]
        if stream not in (*STREAMS, keys.SERVO_GOAL):
            continue
        m = msg.decode_any(rec.payload)
        if stream == keys.CAMERA_IMAGE:
            frames.append((rec.log_time_ns, m))
        elif stream == keys.SERVO_GOAL:
            goals.append((rec.log_time_ns, m))
        else:
            by_seq[stream][m.seq] = m
    rows = []
    for log_ns, f in frames:
        goal = [g for t, g in goals if t <= log_ns]
        rows.append({"frame": f, "goal": goal[-1] if goal else None,
                     **{s: by_seq[s].get(f.seq) for s in STREAMS[1:]}})
    return {"rows": rows}


def _decode(path: Path) -> tuple[list[np.ndarray], Fraction, float, list[float]]:
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        assert st.codec_context.name == "h264"
        imgs, times = [], []
        for fr in c.decode(st):
            imgs.append(fr.to_ndarray(format="bgr24"))
            times.append(float(fr.pts * fr.time_base))
        return imgs, st.average_rate, c.duration / 1e6, times


def _score(img: np.ndarray, xy: tuple[int, int], color: str, r: int = 1) -> int:
    """How strongly the window around ``xy`` shows ``color`` (the best pixel; > 60 is a clear mark)."""
    x, y = xy
    win = img[max(0, y - r): y + r + 1, max(0, x - r): x + r + 1].astype(int)
    b, g, rr = win[..., 0], win[..., 1], win[..., 2]
    s = {"yellow": np.minimum(rr, g) - b, "cyan": np.minimum(g, b) - rr, "red": rr - np.maximum(g, b),
         "green": g - np.maximum(rr, b)}[color]
    return int(s.max())


def _px(p: np.ndarray) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def _isolated(p: np.ndarray, others: list[np.ndarray], dist: float) -> bool:
    return all(np.linalg.norm(p - q) >= dist for q in others)


def test_one_video_frame_per_camera_frame_at_the_camera_rate(run_dir):
    rec = _recording(run_dir / "session.mcap")
    n = len(rec["rows"])
    imgs, rate, duration, times = _decode(run_dir / "report" / "run.mp4")   # written by `keyservo up`
    assert n >= 30 and len(imgs) == n
    assert rate == 10                                                     # the run's camera rate (dt 0.1)
    assert duration == pytest.approx(n / 10, abs=1e-3)
    np.testing.assert_allclose(times, np.arange(n) / 10, atol=1e-6)
    assert imgs[0].shape == (480, 960, 3)                                # the inpainter ran: raw | inpainted


def test_marks_are_drawn_where_the_recording_puts_them(run_dir):
    rows = _recording(run_dir / "session.mcap")["rows"]
    imgs, *_ = _decode(run_dir / "report" / "run.mp4")
    checked = {"goal": 0, "track": 0, "detect": 0, "truth": 0}
    for i in range(0, len(rows), 5):
        row, img = rows[i], imgs[i]
        raw = row["frame"].image
        det, trk, tru, goal = (row[keys.DETECT_KEYPOINTS], row[keys.TRACK_KEYPOINTS], row[keys.CAMERA_TRUTH],
                               row["goal"])
        if trk is None or goal is None or det is None or tru is None:
            continue
        measured = reported(trk) & (trk.status == msg.KP_MEASURED)
        centres = {"detect": [det.xy[k] for k in np.flatnonzero(det.visible)],
                   "track": [trk.xy[k] for k in np.flatnonzero(measured)],       # filled dots
                   "truth": [tru.xy[k] for k in np.flatnonzero(tru.visible)],
                   "goal": [goal.xy[k] for k in np.flatnonzero(goal.visible)]}
        for kind, color, offsets in (("goal", "yellow", [(0, 0)]), ("track", "cyan", [(0, 0)]),
                                     ("detect", "red", [(10, 0), (-10, 0), (0, 10), (0, -10)]),
                                     ("truth", "green", [(4, 4), (-4, -4), (4, -4), (-4, 4)])):
            others = [q for k2, qs in centres.items() if k2 != kind and (kind == "goal" or k2 == "goal")
                      for q in qs]  # a keypoint's own detect, track and truth marks nest without touching
            for p in centres[kind]:
                spots = [(_px(p)[0] + dx, _px(p)[1] + dy) for dx, dy in offsets]
                if not _isolated(p, others, 28) or any(_score(raw, at, color, r=0) >= 30 for at in spots):
                    continue  # overlapping marks, or the scene itself has the colour there (an occluder)
                for at in spots:
                    assert _score(img, at, color) > 60, (i, kind, p, at)
                checked[kind] += 1
    assert min(checked.values()) >= 5, checked


def test_the_inpainted_frame_stands_beside_the_raw_one(run_dir):
    rows = _recording(run_dir / "session.mcap")["rows"]
    imgs, *_ = _decode(run_dir / "report" / "run.mp4")
    compared = 0
    for row, img in zip(rows, imgs):
        inp = row[keys.INPAINT_IMAGE]
        if inp is None or not inp.source.endswith("+inpainted"):
            continue
        raw = row["frame"].image.astype(int)
        painted = inp.image.astype(int)
        changed = np.abs(raw - painted).max(axis=2) > 60       # where the inpainter repainted an occluder
        changed[:40] = False                                   # the label box
        if changed.sum() < 200:
            continue
        left, right = img[:, :480].astype(int), img[:, 480:].astype(int)
        assert np.abs(right - painted)[changed].mean() < np.abs(right - raw)[changed].mean() / 3
        assert np.abs(left - raw)[changed].mean() < np.abs(left - painted)[changed].mean() / 3
        compared += 1
    assert compared >= 5


def test_a_rig_recording_without_truth_gets_a_video(tmp_path_factory, tmp_path, capsys):
    path = record_like(tmp_path_factory)
    out = tmp_path / "report"
    assert report_main([str(path), "--video", "--out", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    assert str(out / "run.mp4") in printed and str(out / "index.html") in printed
    rows = _recording(path)["rows"]
    imgs, rate, duration, _ = _decode(out / "run.mp4")
    assert len(imgs) == len(rows) and rate == 10                   # the rate read off the capture stamps
    assert duration == pytest.approx(len(rows) / 10, abs=1e-3)
    greens = [_score(img, (_px(p)[0] + 4, _px(p)[1] + 4), "green")
              for row, img in zip(rows, imgs) if row[keys.TRACK_KEYPOINTS] is not None
              for p in row[keys.TRACK_KEYPOINTS].xy[reported(row[keys.TRACK_KEYPOINTS])]]
    assert greens and np.mean(np.array(greens) > 60) < 0.05       # no truth, so no truth crosses


def test_writing_is_faster_than_half_the_run(run_dir, tmp_path):
    rows = _recording(run_dir / "session.mcap")["rows"]
    t0 = time.perf_counter()
    res = write_video(run_dir / "session.mcap", tmp_path / "v.mp4")
    took = time.perf_counter() - t0
    assert res.frames == len(rows) and res.side_by_side
    assert took <= 0.5 * res.duration_s, f"{took:.2f} s for a {res.duration_s:.1f} s run"


# --------------------------------------------------------------------------------------------- bad input

def _frame(seq: int, t: int) -> bytes:
    img = np.zeros((64, 64, 3), np.uint8)
    img[20:40, 20:40] = 200
    return msg.Frame(seq=seq, stamps={"capture": t}, image=img).encode()


def test_malformed_messages_are_skipped_and_counted(tmp_path):
    path = tmp_path / "bad.mcap"
    with McapRecorder(path, metadata={"rig": "sim0", "dt": "0.1"}) as rec:
        for i in range(4):
            rec.write("keyservo/sim0/camera/image", _frame(i, 10**18 + i * 10**8), 10**18 + i * 10**8)
        rec.write("keyservo/sim0/camera/image", b"\x93not a frame", 10**18 + 5 * 10**8)
        rec.write("keyservo/sim0/track/keypoints", msg.Keypoints(seq=1, xy=[[np.nan, 1.0]], kind="track")
                  .encode()[:-3], 10**18 + 10**8)
    res = write_video(path, tmp_path / "v.mp4", poster_path=tmp_path / "p.jpg")
    assert res.frames == 4 and res.rate == 10 and (res.width, res.height) == (64, 64)
    assert res.malformed == {"camera/image": 1, "track/keypoints": 1}
    assert res.poster is not None and res.poster.stat().st_size > 0


def test_no_frames_or_not_mcap_is_one_error(tmp_path):
    empty = tmp_path / "empty.mcap"
    McapRecorder(empty, metadata={"rig": "sim0"}).close()
    with pytest.raises(VideoError, match="no camera/image frames"):
        write_video(empty, tmp_path / "v.mp4")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"nope")
    with pytest.raises(VideoError, match="not an MCAP file"):
        write_video(junk, tmp_path / "v.mp4")
    assert not (tmp_path / "v.mp4").exists() and not list(tmp_path.glob("*.part"))
    with pytest.raises(VideoError, match="crf"):
        VideoSettings(crf=99)


def test_camera_rate_comes_from_dt_else_the_capture_stamps():
    assert video.camera_rate({"dt": "0.1"}, []) == 10
    assert video.camera_rate({}, [0, 33_400_000, 66_600_000, 100_100_000]) == 30
    assert video.camera_rate({"dt": "bad"}, [0]) is None
