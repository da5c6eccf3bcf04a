"""services.detect.stage: InputSelector (inpainted frames first, raw frames while the inpainter is silent),
GoalSelector (a goal frame is answered from the inpainter's version, else from itself), and the input settings."""

from __future__ import annotations

import numpy as np
import pytest

from common.messages import Frame, Keypoints
from services.detect.stage import DetectSettings, GoalSelector, InputSelector


def _f(seq: int, source: str = "sim") -> Frame:
    return Frame(seq=seq, image=np.zeros((2, 2, 3), np.uint8), source=source)


def test_inpainted_frames_are_taken_and_raw_ones_wait_while_they_are_fresh():
    sel = InputSelector(0.5)
    assert sel.take_inpainted(_f(1, "sim+inpainted"), now=10.0)
    sel.offer_raw(_f(2))
    assert sel.due_raw(10.2) is None and sel.due_raw(10.5) is None      # fresh: <= fallback_s
    assert sel.pending is not None and sel.pending.seq == 2              # still waiting
    assert sel.take_inpainted(_f(2, "sim+inpainted"), now=10.3)
    assert not sel.using_raw and sel.fallbacks == 0


def test_fallback_hands_out_the_pending_raw_frame_once():
    sel = InputSelector(0.5)
    sel.take_inpainted(_f(1), now=0.0)
    sel.offer_raw(_f(2))
    sel.offer_raw(_f(3))                                                  # only the newest raw frame waits
    assert sel.due_raw(0.4) is None
    got = sel.due_raw(0.51)
    assert got is not None and got.seq == 3
    assert sel.using_raw and sel.fallbacks == 1 and sel.pending is None
    assert sel.due_raw(0.6) is None                                       # nothing new pending
    sel.offer_raw(_f(4))
    assert sel.due_raw(0.62).seq == 4
    assert sel.fallbacks == 1                                             # still the same fallback


def test_no_inpainter_at_all_falls_back_from_the_start():
    sel = InputSelector(0.5)
    sel.offer_raw(_f(0))
    got = sel.due_raw(0.0)
    assert got is not None and got.seq == 0 and sel.using_raw and sel.fallbacks == 1


def test_an_inpainted_frame_ends_the_fallback_and_a_later_silence_counts_again():
    sel = InputSelector(0.5)
    sel.offer_raw(_f(1))
    assert sel.due_raw(1.0).seq == 1 and sel.using_raw
    assert sel.take_inpainted(_f(2), now=1.1)
    assert not sel.using_raw
    sel.offer_raw(_f(3))
    assert sel.due_raw(1.5) is None                                       # inpainted frames are fresh again
    assert sel.due_raw(1.61).seq == 3
    assert sel.using_raw and sel.fallbacks == 2


def test_frames_older_than_the_last_detected_are_skipped_on_both_streams():
    sel = InputSelector(0.5)
    sel.offer_raw(_f(10))
    assert sel.due_raw(5.0).seq == 10                                     # detected raw frame 10
    assert not sel.take_inpainted(_f(8), now=5.1)                         # a late inpainted frame
    assert not sel.take_inpainted(_f(10), now=5.1)                        # nor the same seq twice
    assert not sel.using_raw                                              # but the inpainter is alive
    assert sel.take_inpainted(_f(11), now=5.2)
    sel.offer_raw(_f(11))
    assert sel.due_raw(6.0) is None and sel.pending is None               # raw 11 was already detected
    sel.offer_raw(_f(5))
    assert sel.due_raw(6.1) is None
    sel.offer_raw(_f(12))
    assert sel.due_raw(6.2).seq == 12


def test_a_restarted_camera_is_accepted():
    sel = InputSelector(0.5)
    assert sel.take_inpainted(_f(500), now=0.0)
    assert not sel.take_inpainted(_f(450), now=0.1)                       # 50 back: a late frame
    assert sel.take_inpainted(_f(0), now=0.2)                             # 500 back: a new camera run
    assert sel.take_inpainted(_f(1), now=0.3)
    sel.offer_raw(_f(0))
    assert sel.due_raw(1.0) is None                                       # old again relative to seq 1
    sel2 = InputSelector(0.5)
    sel2.offer_raw(_f(300))
    assert sel2.due_raw(0.0).seq == 300
    sel2.offer_raw(_f(3))
    assert sel2.due_raw(0.1).seq == 3                                     # raw stream restarts too


@pytest.mark.parametrize("fallback_s", [0.0, -0.5, float("nan")])
def test_detect_settings_reject_a_non_positive_fallback(fallback_s):
    with pytest.raises(ValueError, match="--fallback-s"):
        DetectSettings(fallback_s=fallback_s)


def test_detect_settings_accept_the_inpaint_input():
    s = DetectSettings(backend="learned", input="inpaint", fallback_s=0.25)
    assert s.input == "inpaint" and s.fallback_s == 0.25
    with pytest.raises(ValueError, match="--input"):
        DetectSettings(input="both")


def test_aruco_on_inpainted_frames_is_refused_with_the_reason():
    with pytest.raises(ValueError, match="removes the markers"):
        DetectSettings(backend="aruco", input="inpaint")
    assert DetectSettings(backend="aruco", input="camera").input == "camera"


def test_detect_settings_take_a_runtime_and_name_the_choices_for_a_bad_one():
    assert DetectSettings(backend="learned", runtime="openvino").runtime == "openvino"
    with pytest.raises(ValueError, match=r"--runtime 'cuda': choose one of torch, onnx, openvino, openvino-bf16$"):
        DetectSettings(runtime="cuda")


@pytest.mark.parametrize("wait_s", [0.0, -1.0, float("nan")])
def test_detect_settings_reject_a_non_positive_goal_wait(wait_s):
    with pytest.raises(ValueError, match="--goal-wait-s"):
        DetectSettings(goal_wait_s=wait_s)


# --------------------------------------------------------------------------------------------- goal frames


def _reading(seq: int) -> Keypoints:
    return Keypoints(seq=seq, kind="goal", xy=np.full((3, 2), float(seq)))


def test_a_goal_frame_waits_for_its_inpainted_version():
    sel = GoalSelector(2.0)
    sel.offer_raw(_reading(100), now=0.0)
    assert sel.due_raw(1.0) is None                                       # waiting for inpaint/goal
    assert sel.take_inpainted(_f(100, "goal+inpainted"))
    assert sel.pending is None and sel.due_raw(5.0) is None               # answered: nothing left to fall back on
    assert sel.fallbacks == 0


def test_a_goal_frame_is_answered_from_itself_after_the_wait_and_a_repeat_does_not_restart_it():
    sel = GoalSelector(2.0)
    sel.offer_raw(_reading(100), now=0.0)
    sel.offer_raw(_reading(100), now=1.0)                                 # republished: same goal frame
    assert sel.due_raw(1.9) is None
    got = sel.due_raw(2.01)
    assert got is not None and got.seq == 100 and sel.fallbacks == 1
    assert sel.due_raw(3.0) is None                                       # answered once per arrival
    sel.offer_raw(_reading(100), now=3.0)                                 # a later repeat waits afresh
    assert sel.due_raw(4.0) is None and sel.due_raw(5.01).seq == 100
    assert sel.take_inpainted(_f(100, "goal+inpainted"))                  # a late version still answers


def test_a_silent_inpainter_answers_goal_frames_at_once():
    sel = GoalSelector(2.0)
    sel.offer_raw(_reading(7), now=0.0)
    assert sel.due_raw(0.0, inpainter_silent=True).seq == 7


def test_an_older_goal_frames_late_version_is_not_answered():
    sel = GoalSelector(2.0)
    sel.offer_raw(_reading(100), now=0.0)
    sel.offer_raw(_reading(200), now=0.1)                                 # a new goal came meanwhile
    assert not sel.take_inpainted(_f(100, "goal+inpainted"))
    assert sel.pending is not None and sel.pending.seq == 200
    assert sel.take_inpainted(_f(200, "goal+inpainted"))


def test_goal_frames_do_not_touch_the_live_frame_order():
    """A goal frame's seq is its own: live frames keep their order around it."""
    live, goals = InputSelector(0.5), GoalSelector(2.0)
    assert live.take_inpainted(_f(50), now=0.0)
    goals.offer_raw(_reading(1_800_000_000_000), now=0.0)
    assert goals.take_inpainted(_f(1_800_000_000_000, "goal+inpainted"))
    assert live.take_inpainted(_f(51), now=0.1)


def _at(seq: int, capture_s: float) -> Frame:
    return Frame(seq=seq, stamps={"capture": int(capture_s * 1e9)}, image=np.zeros((2, 2, 3), np.uint8))


def test_a_camera_restarted_within_the_seq_gap_is_told_by_its_capture_stamps():
    """The bench's rate ladder restarts the camera 65 frames in: its new frames step back in seq (within
    SEQ_RESTART_GAP) but were captured later, so they start a new stream; a late frame was captured earlier."""
    sel = InputSelector(0.5)
    assert sel.take_inpainted(_at(65, 6.5), now=0.0)
    assert not sel.take_inpainted(_at(60, 6.0), now=0.1)                  # late: captured before frame 65
    assert not sel.take_inpainted(_at(65, 6.5), now=0.1)                  # repeated
    assert sel.take_inpainted(_at(1, 8.0), now=0.2)                       # restarted: captured after it
    assert sel.take_inpainted(_at(2, 8.05), now=0.3)
    sel.offer_raw(_at(1, 8.0))
    assert sel.due_raw(1.0) is None                                       # raw 1 was already detected
