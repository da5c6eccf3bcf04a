"""keyservo.rig.up: the launcher stops on the span the score judges by (first to newest converged status)."""

from __future__ import annotations

import time

from common import keys
from common.messages import ServoStatus
from keyservo.rig.up import Progress


def _status(phase: str) -> bytes:
    return ServoStatus(seq=1, phase=phase, error_px=1.0).encode()


def test_converged_for_is_the_span_between_statuses_not_the_time_since_the_first() -> None:
    p = Progress(quiet=True)
    assert p.converged_for() == 0.0
    p.on_sample(keys.SERVO_STATUS, _status("converged"))
    time.sleep(0.2)
    p.on_sample(keys.SERVO_STATUS, _status("converged"))
    span = p.converged_for()
    assert 0.15 <= span < 1.0
    time.sleep(0.3)                                     # no newer status: the span a recording shows stays
    assert p.converged_for() == span
    p.on_sample(keys.SERVO_STATUS, _status("servo"))   # left converged: a new stretch must start
    assert p.converged_for() == 0.0
