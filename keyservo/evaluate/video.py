"""``report/run.mp4``: a recorded run as an annotated H.264 video (PyAV), one video frame per camera frame.

Each video frame is the camera image with, drawn by OpenCV:

* the detected keypoints (``detect/keypoints``, visible ones): red rings;
* the tracked keypoints (``track/keypoints``): cyan dots, filled when measured, hollow when predicted;
* the goal (the newest ``servo/goal`` at the frame's log time): yellow stars;
* the truth (``camera/truth``, sim only): green diagonal crosses;
* ‖e‖ and the servo phase (the frame's ``servo/status``, else the last one) and the capture time as text.

When the recording holds ``inpaint/image`` (or its metadata says the inpainter ran), the inpainted frame of the
same seq stands beside the raw one, with the same marks; for a frame the inpainter dropped (latest-only inbox),
its newest earlier output stands there unmarked, labelled with its seq. The frame rate is the camera's: ``1 / dt``
of the run metadata, else the median interval of the capture stamps (a recording made by ``keyservo record`` on a
real rig), so the video lasts frames / rate.

The recording is read once, in file order; a frame is drawn ``lag_s`` of log time after it arrived, by when its
keypoints and status have arrived too, so memory stays bounded for long runs. Malformed messages are skipped and
counted (:attr:`VideoResult.malformed`).
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np

from common import keys
from common import messages as msg
from common.mcap_io import McapReadError, read_messages, read_metadata
from keyservo.evaluate.score import reported

BGR = tuple[int, int, int]
DETECT_BGR: BGR = (40, 40, 255)      # red ring
TRACK_BGR: BGR = (255, 255, 0)       # cyan dot
GOAL_BGR: BGR = (0, 255, 255)        # yellow star
TRUTH_BGR: BGR = (0, 255, 0)         # green diagonal cross
DETECT_RADIUS = 10
TRACK_RADIUS = 3
GOAL_SIZE = 20
TRUTH_SIZE = 10
_STREAMS = frozenset({keys.CAMERA_IMAGE, keys.INPAINT_IMAGE, keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS,
                      keys.CAMERA_TRUTH, keys.SERVO_GOAL, keys.SERVO_STATUS})
_FONT = cv2.FONT_HERSHEY_SIMPLEX


class VideoError(ValueError):
    """A recording that cannot be made into a video (not MCAP, no camera frames, bad settings)."""


@dataclass(frozen=True)
class VideoSettings:
    """How the video is made. ``rate_hz``: None = the camera's rate (metadata dt, else the capture stamps)."""

    rig: str | None = None
    rate_hz: float | None = None
    crf: int = 23
    preset: str = "veryfast"
    lag_s: float = 2.0
    poster_quality: int = 85

    def __post_init__(self) -> None:
        if self.rate_hz is not None and not (0 < self.rate_hz <= 1000):
            raise VideoError(f"rate_hz={self.rate_hz} must be in (0, 1000] Hz, or None for the camera's rate")
        if not 0 <= self.crf <= 51:
            raise VideoError(f"crf={self.crf} must be 0..51 (lower is better quality)")
        if not self.lag_s > 0:
            raise VideoError(f"lag_s={self.lag_s} must be > 0 s")


@dataclass
class VideoFrame:
    """One camera frame and what the recording says about it."""

    seq: int
    capture_ns: int
    image: np.ndarray
    inpainted: msg.Frame | None = None
    detect: msg.Keypoints | None = None
    track: msg.Keypoints | None = None
    truth: msg.Keypoints | None = None
    goal: msg.Keypoints | None = None
    status: msg.ServoStatus | None = None


@dataclass
class VideoResult:
    """What :func:`write_video` wrote."""

    path: Path
    poster: Path | None
    frames: int
    rate: Fraction
    width: int
    height: int
    side_by_side: bool
    malformed: dict[str, int] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.frames / self.rate)


# --------------------------------------------------------------------------------------------- drawing

def _pixel(xy: np.ndarray, w: int, h: int) -> tuple[int, int] | None:
    x, y = float(xy[0]), float(xy[1])
    if not (np.isfinite(x) and np.isfinite(y)) or not (-w <= x <= 2 * w and -h <= y <= 2 * h):
        return None
    return int(round(x)), int(round(y))


def _points(kp: msg.Keypoints | None, mask: np.ndarray | None, w: int, h: int) -> list[tuple[int, tuple[int, int]]]:
    if kp is None:
        return []
    use = np.asarray(kp.visible, bool) if mask is None else mask
    out = []
    for k in np.flatnonzero(use):
        p = _pixel(kp.xy[k], w, h)
        if p is not None:
            out.append((int(k), p))
    return out


def draw_marks(img: np.ndarray, f: VideoFrame) -> None:
    """Draw the frame's detect, truth, track and goal marks on ``img`` in place (that order: goal on top)."""
    h, w = img.shape[:2]
    for _, p in _points(f.detect, None, w, h):
        cv2.circle(img, p, DETECT_RADIUS, DETECT_BGR, 2, cv2.LINE_AA)
    for _, p in _points(f.truth, None, w, h):
        cv2.drawMarker(img, p, TRUTH_BGR, cv2.MARKER_TILTED_CROSS, TRUTH_SIZE, 2, cv2.LINE_8)
    if f.track is not None:
        rep = reported(f.track)
        measured = rep & (f.track.status == msg.KP_MEASURED)
        for k, p in _points(f.track, rep, w, h):
            cv2.circle(img, p, TRACK_RADIUS, TRACK_BGR, -1 if measured[k] else 1, cv2.LINE_AA)
    for _, p in _points(f.goal, None, w, h):
        cv2.drawMarker(img, p, GOAL_BGR, cv2.MARKER_STAR, GOAL_SIZE, 2, cv2.LINE_8)


def _text(img: np.ndarray, lines: list[str], org: tuple[int, int], scale: float = 0.5) -> None:
    """White text on a dark box, top-left corner at ``org``."""
    sizes = [cv2.getTextSize(s, _FONT, scale, 1)[0] for s in lines]
    lh = max(s[1] for s in sizes) + 8
    x0, y0 = org
    cv2.rectangle(img, (x0, y0), (x0 + max(s[0] for s in sizes) + 10, y0 + lh * len(lines) + 4), (0, 0, 0), -1)
    for i, s in enumerate(lines):
        cv2.putText(img, s, (x0 + 5, y0 + lh * (i + 1) - 2), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)


def _legend(img: np.ndarray, f: VideoFrame) -> None:
    items = [(n, c) for n, c, kp in (("detect", DETECT_BGR, f.detect), ("track", TRACK_BGR, f.track),
                                      ("goal", GOAL_BGR, f.goal), ("truth", TRUTH_BGR, f.truth)) if kp is not None]
    if not items:
        return
    h = img.shape[0]
    x = 6
    cv2.rectangle(img, (0, h - 22), (12 + 70 * len(items), h), (0, 0, 0), -1)
    for name, color in items:
        cv2.circle(img, (x + 5, h - 11), 4, color, -1, cv2.LINE_AA)
        cv2.putText(img, name, (x + 13, h - 6), _FONT, 0.42, color, 1, cv2.LINE_AA)
        x += 70


def _status_line(st: msg.ServoStatus | None) -> str:
    if st is None:
        return "|e|    -      no servo status"
    line = f"|e| {st.error_px:7.2f} px  {st.phase}"
    if st.reason:
        line += f": {st.reason[:48]}"
    return line


def annotate(f: VideoFrame, *, t_s: float, side_by_side: bool) -> np.ndarray:
    """The video frame (bgr8) for one camera frame: marks, text and, side by side, the inpainted twin."""
    raw = np.array(f.image)
    draw_marks(raw, f)
    _text(raw, [f"t {t_s:6.2f} s   frame {f.seq}", _status_line(f.status)], (4, 4))
    _legend(raw, f)
    if not side_by_side:
        return raw
    h, w = raw.shape[:2]
    inp = f.inpainted
    if inp is not None and inp.image.shape == raw.shape:
        right = np.array(inp.image)
        label = "inpainted" if inp.source.endswith("+inpainted") else "inpaint: passed through"
        if inp.seq == f.seq:
            draw_marks(right, f)
        else:
            label += f" (frame {inp.seq}: inpaint skipped {f.seq})"
    else:
        right = np.full_like(raw, 40)
        label = "no inpainted frame"
    _text(right, [label], (4, 4))
    return np.hstack([raw, right])


# --------------------------------------------------------------------------------------------- reading

def _capture_ns(m: msg.Message, fallback: int) -> int:
    return int(m.stamps.get("capture", fallback))


class _BySeq:
    """seq -> (log ns, message), oldest first; entries older than a cutoff are dropped."""

    def __init__(self) -> None:
        self._d: dict[int, tuple[int, Any]] = {}

    def put(self, seq: int, log_ns: int, m: Any) -> None:
        self._d.pop(seq, None)
        self._d[seq] = (log_ns, m)

    def pop(self, seq: int) -> Any:
        item = self._d.pop(seq, None)
        return None if item is None else item[1]

    def prune(self, cutoff_ns: int) -> None:
        while self._d:
            seq, (t, _) = next(iter(self._d.items()))
            if t >= cutoff_ns:
                return
            del self._d[seq]


class FrameAssembler:
    """Pairs each camera frame with its keypoints, goal and status, in file order, ``lag_ns`` after it arrived."""

    def __init__(self, lag_ns: int) -> None:
        self.lag_ns = lag_ns
        self.pending: deque[tuple[int, msg.Frame]] = deque()
        self.by_stream = {s: _BySeq() for s in (keys.INPAINT_IMAGE, keys.DETECT_KEYPOINTS,
                                                keys.TRACK_KEYPOINTS, keys.CAMERA_TRUTH, keys.SERVO_STATUS)}
        self.goals: list[tuple[int, msg.Keypoints]] = []
        self.status: msg.ServoStatus | None = None      # the last status, for frames the servo skipped
        self.inpainted: msg.Frame | None = None         # the last inpainted frame, for frames inpaint dropped
        self.saw_inpaint = False

    def add(self, stream: str, log_ns: int, m: msg.Message) -> list[VideoFrame]:
        """File one decoded message; return the frames now complete."""
        if stream == keys.CAMERA_IMAGE and isinstance(m, msg.Frame):
            self.pending.append((log_ns, m))
        elif stream == keys.SERVO_GOAL and isinstance(m, msg.Keypoints):
            self.goals.append((log_ns, m))
        elif stream in self.by_stream:
            self.saw_inpaint |= stream == keys.INPAINT_IMAGE
            self.by_stream[stream].put(m.seq, log_ns, m)
        return self._ready(log_ns - self.lag_ns)

    def finish(self) -> list[VideoFrame]:
        return self._ready(None)

    def _goal_at(self, log_ns: int) -> msg.Keypoints | None:
        goal = None
        for t, g in self.goals:
            if t > log_ns:
                break
            goal = g
        if len(self.goals) > 1 and goal is not None:  # older goals are never needed again
            self.goals = [(t, g) for t, g in self.goals if t >= log_ns or g is goal]
        return goal

    def _ready(self, before_ns: int | None) -> list[VideoFrame]:
        out = []
        while self.pending and (before_ns is None or self.pending[0][0] < before_ns):
            log_ns, fr = self.pending.popleft()
            b = self.by_stream
            self.status = b[keys.SERVO_STATUS].pop(fr.seq) or self.status
            self.inpainted = b[keys.INPAINT_IMAGE].pop(fr.seq) or self.inpainted
            out.append(VideoFrame(seq=fr.seq, capture_ns=_capture_ns(fr, log_ns), image=fr.image,
                                  inpainted=self.inpainted,
                                  detect=b[keys.DETECT_KEYPOINTS].pop(fr.seq),
                                  track=b[keys.TRACK_KEYPOINTS].pop(fr.seq),
                                  truth=b[keys.CAMERA_TRUTH].pop(fr.seq),
                                  goal=self._goal_at(log_ns), status=self.status))
            for s in b.values():
                s.prune(log_ns - self.lag_ns)
        return out


def camera_rate(metadata: dict[str, str], capture_ns: list[int]) -> Fraction | None:
    """The camera's rate: 1/dt of the run metadata, else from the median capture interval; None if unknown."""
    try:
        dt = float(metadata.get("dt", "nan"))
    except ValueError:
        dt = float("nan")
    if np.isfinite(dt) and dt > 0:
        return Fraction(1 / dt).limit_denominator(1001)
    steps = np.diff(np.asarray(capture_ns, np.int64))
    steps = steps[steps > 0]
    if steps.size == 0:
        return None
    hz = 1e9 / float(np.median(steps))
    return Fraction(round(hz)) if abs(hz - round(hz)) < 0.02 * hz and round(hz) > 0 \
        else Fraction(hz).limit_denominator(1001)


# --------------------------------------------------------------------------------------------- writing

class _Encoder:
    """H.264 (yuv420p, faststart) into ``path``; opened on the first frame."""

    def __init__(self, path: Path, rate: Fraction, s: VideoSettings) -> None:
        self.path, self.rate, self.s = path, rate, s
        self.container: Any = None
        self.stream: Any = None
        self.n = 0
        self.size = (0, 0)

    def write(self, img: np.ndarray) -> None:
        h, w = img.shape[:2]
        if self.container is None:
            self.size = (w + w % 2, h + h % 2)
            self.container = av.open(str(self.path), mode="w", format="mp4", options={"movflags": "+faststart"})
            self.stream = self.container.add_stream("libx264", rate=self.rate)
            self.stream.width, self.stream.height = self.size
            self.stream.pix_fmt = "yuv420p"
            self.stream.options = {"crf": str(self.s.crf), "preset": self.s.preset}
            self.stream.codec_context.time_base = Fraction(1) / self.rate
        if (w, h) != self.size:
            img = cv2.copyMakeBorder(img[: self.size[1], : self.size[0]], 0, max(0, self.size[1] - h), 0,
                                     max(0, self.size[0] - w), cv2.BORDER_CONSTANT)
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="bgr24")
        frame.pts = self.n
        self.n += 1
        for packet in self.stream.encode(frame):
            self.container.mux(packet)

    def close(self) -> None:
        if self.container is None:
            return
        for packet in self.stream.encode(None):
            self.container.mux(packet)
        self.container.close()


def _rig_of(topic: str) -> tuple[str, str] | None:
    parts = topic.split("/", 2)
    if len(parts) != 3 or parts[0] != keys.PREFIX or parts[2] not in _STREAMS:
        return None
    return parts[1], parts[2]


def write_video(mcap_path: str | os.PathLike[str], out_path: str | os.PathLike[str],
                settings: VideoSettings = VideoSettings(), *,
                poster_path: str | os.PathLike[str] | None = None) -> VideoResult:
    """Write the annotated video of the recording ``mcap_path`` to ``out_path`` (and a JPEG poster frame).

    The rig: ``settings.rig``, else the metadata "rig", else the rig of the first camera frame.
    Raises :class:`VideoError` for a file that is not MCAP or holds no camera frame of the rig.
    """
    src, out = Path(mcap_path), Path(out_path)
    try:
        meta = read_metadata(src)
        records = read_messages(src, topics=f"{keys.PREFIX}/**")
    except McapReadError as exc:
        raise VideoError(str(exc)) from None
    rig = settings.rig or meta.get("rig")
    lag_ns = int(settings.lag_s * 1e9)
    assemblers: dict[str, FrameAssembler] = {}
    malformed: dict[str, int] = {}
    tmp = out.with_name(out.name + ".part")
    enc: _Encoder | None = None
    poster: np.ndarray | None = None   # the first frame with track and goal, else the first frame
    poster_set = False
    side = False
    t0: int | None = None
    backlog: list[VideoFrame] = []

    def emit(frames: list[VideoFrame], final: bool = False) -> None:
        nonlocal enc, poster, poster_set, side, t0
        backlog.extend(frames)
        if enc is None:
            if not backlog:
                return
            asm = assemblers[rig]
            captures = [f.capture_ns for f in backlog] + [_capture_ns(fr, t) for t, fr in asm.pending]
            rate = (Fraction(settings.rate_hz).limit_denominator(1001) if settings.rate_hz
                    else camera_rate(meta, captures))
            if rate is None and not final:
                return  # wait for a second frame to learn the rate
            side = asm.saw_inpaint or meta.get("inpaint") in ("on", "auto")
            enc = _Encoder(tmp, rate or Fraction(10), settings)
        for f in backlog:
            t0 = f.capture_ns if t0 is None else t0
            img = annotate(f, t_s=(f.capture_ns - t0) / 1e9, side_by_side=side)
            if poster is None or (not poster_set and f.track is not None and f.goal is not None):
                poster, poster_set = img, f.track is not None and f.goal is not None
            enc.write(img)
        backlog.clear()

    try:
        for rec in records:
            where = _rig_of(rec.topic)
            if where is None or (rig is not None and where[0] != rig):
                continue
            r, stream = where
            try:
                m = msg.decode_any(rec.payload)
            except msg.MessageError:
                malformed[stream] = malformed.get(stream, 0) + 1
                continue
            asm = assemblers.setdefault(r, FrameAssembler(lag_ns))
            if rig is None and stream == keys.CAMERA_IMAGE:
                rig = r
            if rig is not None and r == rig:
                emit(asm.add(stream, rec.log_time_ns, m))
            else:
                asm.add(stream, rec.log_time_ns, m)
                asm.pending.clear()  # a rig not chosen yet keeps its goal and status only
        if rig is not None and rig in assemblers:
            emit(assemblers[rig].finish(), final=True)  # a single frame without dt: 10 Hz
        if enc is None or enc.n == 0:
            raise VideoError(f"{src}: no camera/image frames{f' of rig {rig!r}' if rig else ''}; "
                             "a video needs a recording with camera/image")
        enc.close()
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    poster_out = None
    if poster_path is not None and poster is not None:
        poster_out = Path(poster_path)
        cv2.imwrite(str(poster_out), poster, [cv2.IMWRITE_JPEG_QUALITY, settings.poster_quality])
    return VideoResult(out, poster_out, enc.n, enc.rate, enc.size[0], enc.size[1], side, malformed)
