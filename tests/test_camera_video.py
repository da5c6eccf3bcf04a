"""The camera's video backend reads a real video file through cv2.VideoCapture."""

import cv2
import numpy as np
import pytest

from services.camera.stage import CameraSettings, VideoCamera


def test_video_file_frames_become_frame_messages(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(5):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    cam = VideoCamera(CameraSettings(backend="video", source=str(path)))
    frames = [cam.capture() for _ in range(6)]
    assert all(f is not None for f in frames[:5]) and frames[5] is None
    assert [f.seq for f in frames[:5]] == [1, 2, 3, 4, 5]
    assert frames[0].image.shape == (48, 64, 3)
    assert abs(int(frames[3].image.mean()) - 120) < 10
    assert "capture" in frames[0].stamps and "camera" in frames[0].stamps


def test_unopenable_source_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="cannot open"):
        VideoCamera(CameraSettings(backend="video", source=str(tmp_path / "missing.mp4")))
