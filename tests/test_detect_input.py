"""services.detect.stage.InputSelector: inpainted frames first, raw frames while the inpainter is silent."""

from __future__ import annotations

import numpy as np
import pytest

from common.messages import Frame
from services.detect.stage import DetectSettings, InputSelector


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
    s = DetectSettings(input="inpaint", fallback_s=0.25)
    assert s.input == "inpaint" and s.fallback_s == 0.25
    with pytest.raises(ValueError, match="--input"):
        DetectSettings(input="both")
