"""Tests for services.track.filters: model, gate, substitutes, re-acquisition, settings."""

from __future__ import annotations

import numpy as np
import pytest

from common.messages import KP_GATED, KP_MEASURED, KP_MISSING, KP_PREDICTED
from services.track.filters import (
    FILTERS,
    KALMAN_FILTERS,
    InvalidCovariance,
    InvalidFilter,
    InvalidGate,
    InvalidMeasurement,
    InvalidSigmaPoints,
    InvalidTimestep,
    KeypointTracker,
    TrackSettings,
    frame_interval,
    transition,
    transition_matrix,
)

DT = 0.1


def _noise(rng: np.random.Generator, shape: tuple[int, ...], amp: float = 0.3) -> np.ndarray:
    return rng.uniform(-amp, amp, shape)


def test_transition_matches_its_finite_difference_jacobian() -> None:
    rng = np.random.default_rng(7)
    f = transition_matrix(DT)
    for _ in range(5):
        s = rng.normal(0, 50, 6)
        h = 1e-5
        fd = np.stack([(transition(s + h * e, DT) - transition(s - h * e, DT)) / (2 * h) for e in np.eye(6)], 1)
        np.testing.assert_allclose(fd, f, atol=1e-7)
        np.testing.assert_allclose(transition(s, DT), f @ s, atol=1e-9)


def test_the_three_filters_agree_on_a_linear_model() -> None:
    truth = np.array([100.0, 200.0]) + np.outer(np.arange(40), [2.0, -1.5])
    outs = {}
    for kind in KALMAN_FILTERS:
        tr = KeypointTracker(1, TrackSettings(filter=kind))
        r = np.random.default_rng(3)
        outs[kind] = np.array([tr.update(p[None] + _noise(r, (1, 2)), np.ones(1, bool)).xy[0] for p in truth])
    np.testing.assert_allclose(outs["ukf"], outs["kf"], atol=1e-6)
    np.testing.assert_allclose(outs["ekf"], outs["kf"], atol=1e-6)


@pytest.mark.parametrize("kind", KALMAN_FILTERS)
def test_constant_velocity_keypoint_is_tracked_with_small_lag(kind: str) -> None:
    rng = np.random.default_rng(0)
    v = np.array([30.0, -20.0])                     # px/s
    tr = KeypointTracker(1, TrackSettings(filter=kind))
    for k in range(40):
        true = np.array([200.0, 300.0]) + v * k * DT
        res = tr.update((true + _noise(rng, (2,)))[None], np.ones(1, bool))
        assert res.status[0] == KP_MEASURED
        if k >= 15:
            assert np.linalg.norm(res.xy[0] - true) < 0.6
            assert np.linalg.norm(res.velocity[0] - v) < 6.0


def test_a_single_50px_outlier_is_gated_and_the_output_stays_on_track() -> None:
    rng = np.random.default_rng(1)
    v = np.array([20.0, 10.0])
    tr = KeypointTracker(1, TrackSettings())
    for k in range(40):
        true = np.array([150.0, 150.0]) + v * k * DT
        det = true + _noise(rng, (2,))
        if k == 20:
            det = det + np.array([50.0, 0.0])
        res = tr.update(det[None], np.ones(1, bool))
        expected = KP_GATED if k == 20 else KP_MEASURED
        assert res.status[0] == expected, k
        if k >= 10:
            assert np.linalg.norm(res.xy[0] - true) < 1.0, k


def _rigid_turn(hide: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Three keypoints on one rigid body moving at 30 px/s, turning 90° at frame 25; keypoints in
    ``hide`` vanish from frame 20. Returns keypoint 1's position error and velocity per frame. The coast
    bound is lifted (4 s hidden) to show the substitute's long-run behaviour."""
    rng = np.random.default_rng(2)
    offsets = np.array([[0.0, 0.0], [40.0, 5.0], [80.0, -5.0]])
    pos = np.array([100.0, 200.0])
    tr = KeypointTracker(3, TrackSettings(max_coast_s=10.0))
    errs, vels = [], []
    for k in range(60):
        pos = pos + (np.array([30.0, 0.0]) if k < 25 else np.array([0.0, 30.0])) * DT
        true = pos + offsets
        vis = np.ones(3, bool)
        if k >= 20:
            vis[hide] = False
        res = tr.update(true + _noise(rng, (3, 2)), vis)
        if k >= 20:
            assert res.status[1] == KP_PREDICTED and res.visible[1]
        errs.append(np.linalg.norm(res.xy[1] - true[1]))
        vels.append(res.velocity[1])
    return np.array(errs), np.array(vels)


def test_a_missing_keypoint_is_predicted_and_moves_with_its_neighbours() -> None:
    """Keypoint 1 vanishes, then the body turns. Its substitute velocity comes from the visible
    neighbours, so it turns with them; dead reckoning (everything hidden) goes straight on."""
    err, vel = _rigid_turn(hide=[1])
    err_dr, _ = _rigid_turn(hide=[0, 1, 2])
    assert err[:20].max() < 1.0
    assert err[20:25].max() < 2.0                        # before the turn: plain prediction
    assert err.max() < 30.0 and err_dr[-1] > 100.0       # after it: follows the neighbours
    assert err[-1] < 0.7 * err.max()                     # and closes in again
    np.testing.assert_allclose(vel[-10:].mean(axis=0), [0.0, 30.0], atol=6.0)


def test_reacquisition_after_a_gap_near_the_prediction_is_immediate() -> None:
    """Reappearing 60 px from its last accepted position but on the predicted track: accepted."""
    rng = np.random.default_rng(4)
    v = np.array([60.0, 0.0])
    tr = KeypointTracker(2, TrackSettings())
    for k in range(40):
        true = np.array([[100.0, 100.0], [140.0, 100.0]]) + v * k * DT
        vis = np.array([True, not 15 <= k < 25])
        res = tr.update(true + _noise(rng, (2, 2)), vis)
        err = np.linalg.norm(res.xy[1] - true[1])
        if k == 25:
            assert res.status[1] == KP_MEASURED
        assert err < (3.0 if 15 <= k < 25 else 1.0), k


def test_reacquisition_when_the_prediction_is_off_cannot_lock_out_forever() -> None:
    """Alone (no neighbours), the keypoint reverses direction during a gap, so it reappears far from
    the prediction. Its first detection after the gap is gated (nothing confirms it yet); the second,
    within gate_px of the first and within n·gate_px of the last accepted position, is accepted."""
    rng = np.random.default_rng(5)
    settings = TrackSettings(reacquire_frames=4)
    tr = KeypointTracker(1, settings)
    pos = np.array([200.0, 200.0])
    statuses = []
    for k in range(50):
        pos = pos + (np.array([40.0, 0.0]) if k < 15 else np.array([-40.0, 0.0])) * DT
        vis = np.array([not 10 <= k < 20])
        res = tr.update((pos + _noise(rng, (2,)))[None], vis)
        statuses.append(int(res.status[0]))
        if k >= 30:
            assert res.status[0] == KP_MEASURED and np.linalg.norm(res.xy[0] - pos) < 1.0, k
    after = statuses[20:]
    assert after[:2] == [KP_GATED, KP_MEASURED]


def test_a_keypoint_never_seen_is_missing_and_nan() -> None:
    tr = KeypointTracker(2, TrackSettings())
    xy = np.array([[10.0, 10.0], [np.nan, np.nan]])
    for _ in range(3):
        res = tr.update(xy, np.array([True, False]))
    assert res.status.dtype == np.uint8
    assert res.status[1] == KP_MISSING and not res.visible[1] and np.isnan(res.xy[1]).all()
    assert res.status[0] == KP_MEASURED and res.visible[0]
    # a detection flagged visible but NaN counts as missing
    res = tr.update(np.array([[np.nan, 1.0], [np.nan, np.nan]]), np.array([True, True]))
    assert res.status[0] == KP_PREDICTED and res.status[1] == KP_MISSING


def test_no_visible_neighbour_falls_back_to_own_prediction() -> None:
    tr = KeypointTracker(2, TrackSettings())
    for k in range(20):
        tr.update(np.array([[100.0 + 3 * k, 50.0], [200.0 + 3 * k, 50.0]]), np.ones(2, bool))
    res = tr.update(np.full((2, 2), np.nan), np.zeros(2, bool))
    assert (res.status == KP_PREDICTED).all()
    np.testing.assert_allclose(res.xy[:, 0], [160.0, 260.0], atol=1.0)


def test_reset_forgets_everything() -> None:
    tr = KeypointTracker(1, TrackSettings())
    tr.update(np.array([[5.0, 5.0]]), np.ones(1, bool))
    tr.reset()
    res = tr.update(np.array([[np.nan, np.nan]]), np.zeros(1, bool))
    assert res.status[0] == KP_MISSING and not res.visible[0]


@pytest.mark.parametrize("kwargs, error", [
    ({"filter": "pf"}, InvalidFilter),
    ({"filter": "HOLD"}, InvalidFilter),
    ({"min_confidence": -0.1}, InvalidGate),
    ({"min_confidence": 1.01}, InvalidGate),
    ({"min_confidence": float("nan")}, InvalidGate),
    ({"min_confidence": True}, InvalidGate),
    ({"min_confidence": "0.5"}, InvalidGate),
    ({"dt": 0.0}, InvalidTimestep),
    ({"dt": float("nan")}, InvalidTimestep),
    ({"gate_px": -1.0}, InvalidGate),
    ({"reacquire_frames": 1}, InvalidGate),
    ({"p0": (1.0, 1.0)}, InvalidCovariance),
    ({"q": (0.2, 0.2, 1, 1, 0.2, 0.0)}, InvalidCovariance),
    ({"r": (0.1, 0.1, 30, -30)}, InvalidCovariance),
    ({"alpha": 0.0}, InvalidSigmaPoints),
    ({"beta": -1.0}, InvalidSigmaPoints),
    ({"kappa": -6.0}, InvalidSigmaPoints),
    ({"weak_confidence": 0.0}, InvalidGate),
    ({"weak_confidence": 1.5}, InvalidGate),
    ({"weak_confidence": float("nan")}, InvalidGate),
])
def test_bad_settings_raise(kwargs: dict, error: type[Exception]) -> None:
    with pytest.raises(error):
        TrackSettings(**kwargs)


def test_wrong_shapes_raise() -> None:
    tr = KeypointTracker(3, TrackSettings())
    with pytest.raises(InvalidMeasurement):
        tr.update(np.zeros((2, 2)), np.ones(2, bool))
    with pytest.raises(InvalidMeasurement):
        KeypointTracker(0, TrackSettings())
    for bad in (np.ones(2), np.ones((3, 1)), np.ones(4)):
        with pytest.raises(InvalidMeasurement):
            tr.update(np.zeros((3, 2)), np.ones(3, bool), bad)


@pytest.mark.parametrize("kind", FILTERS)
def test_every_filter_and_min_confidence_edges_are_valid_settings(kind: str) -> None:
    assert "hold" in FILTERS
    assert TrackSettings(filter=kind).filter == kind
    assert TrackSettings(filter=kind).min_confidence == 0.0
    assert TrackSettings(min_confidence=1).min_confidence == 1.0
    assert isinstance(TrackSettings(min_confidence=1).min_confidence, float)


# --- confidence (every mode) --------------------------------------------------------------------------


@pytest.mark.parametrize("kind", FILTERS)
def test_a_low_confidence_detection_is_treated_as_missing(kind: str) -> None:
    tr = KeypointTracker(2, TrackSettings(filter=kind, min_confidence=0.5))
    base = np.array([[100.0, 100.0], [200.0, 100.0]])
    for _ in range(5):
        tr.update(base, np.ones(2, bool), np.array([0.9, 0.9]))
    # keypoint 1 confident enough only at the threshold; keypoint 0 below it, and its detection moved
    res = tr.update(base + [[5.0, 0.0], [0.0, 0.0]], np.ones(2, bool), np.array([0.49, 0.5]))
    assert res.status[0] == KP_PREDICTED and res.status[1] == KP_MEASURED
    assert abs(res.xy[0, 0] - 100.0) < 0.5                  # the 5 px move was not taken
    # below threshold the very first detection does not initialise either
    tr2 = KeypointTracker(1, TrackSettings(filter=kind, min_confidence=0.5))
    res = tr2.update(np.array([[1.0, 2.0]]), np.ones(1, bool), np.array([0.2]))
    assert res.status[0] == KP_MISSING and not res.visible[0]
    # NaN confidence: not confident when a threshold is set
    res = tr.update(base, np.ones(2, bool), np.array([np.nan, 0.9]))
    assert res.status[0] == KP_PREDICTED and res.status[1] == KP_MEASURED


@pytest.mark.parametrize("kind", FILTERS)
def test_without_min_confidence_any_confidence_is_accepted(kind: str) -> None:
    tr = KeypointTracker(1, TrackSettings(filter=kind))
    tr.update(np.array([[10.0, 10.0]]), np.ones(1, bool), np.array([0.0]))
    res = tr.update(np.array([[11.0, 10.0]]), np.ones(1, bool), np.array([0.01]))
    assert res.status[0] == KP_MEASURED
    res = tr.update(np.array([[12.0, 10.0]]), np.ones(1, bool))       # None: all confident
    assert res.status[0] == KP_MEASURED


# --- hold (the origami refinement) --------------------------------------------------------------------


def _hold(n: int = 1, **kw: object) -> KeypointTracker:
    return KeypointTracker(n, TrackSettings(filter="hold", **kw))  # type: ignore[arg-type]


def test_hold_keeps_the_last_estimate_through_a_gap_and_ignores_neighbours() -> None:
    """Both keypoints move at 30 px/s; keypoint 1 vanishes for 5 frames. It stays exactly at its last
    detection with zero velocity (no prediction, no neighbour velocity), then is re-accepted."""
    rng = np.random.default_rng(8)
    v = np.array([30.0, 0.0])
    tr = _hold(2)
    dets = []
    for k in range(20):
        det = np.array([[100.0, 100.0], [140.0, 100.0]]) + v * k * DT + _noise(rng, (2, 2))
        dets.append(det)
        vis = np.array([True, not 10 <= k < 15])
        res = tr.update(det, vis)
        assert res.status[0] == KP_MEASURED
        np.testing.assert_array_equal(res.xy[0], det[0])
        if k == 0:
            np.testing.assert_array_equal(res.velocity, 0.0)
        else:
            np.testing.assert_allclose(res.velocity[0], (det[0] - dets[k - 1][0]) / DT)
        if 10 <= k < 15:
            assert res.status[1] == KP_PREDICTED and res.visible[1]
            np.testing.assert_array_equal(res.xy[1], dets[9][1])
            np.testing.assert_array_equal(res.velocity[1], 0.0)
        else:
            assert res.status[1] == KP_MEASURED
            np.testing.assert_array_equal(res.xy[1], det[1])
        if k == 15:  # 6 frames since the last acceptance, 18 px away: within the gate
            np.testing.assert_allclose(res.velocity[1], (det[1] - dets[9][1]) / (6 * DT))


def test_hold_rejects_a_50px_outlier_and_holds() -> None:
    tr = _hold()
    tr.update(np.array([[100.0, 100.0]]), np.ones(1, bool))
    tr.update(np.array([[102.0, 100.0]]), np.ones(1, bool))
    res = tr.update(np.array([[152.0, 100.0]]), np.ones(1, bool))
    assert res.status[0] == KP_GATED and res.visible[0]
    np.testing.assert_array_equal(res.xy[0], [102.0, 100.0])
    np.testing.assert_array_equal(res.velocity[0], 0.0)
    res = tr.update(np.array([[106.0, 100.0]]), np.ones(1, bool))   # back on track: accepted
    assert res.status[0] == KP_MEASURED
    np.testing.assert_array_equal(res.xy[0], [106.0, 100.0])
    np.testing.assert_allclose(res.velocity[0], [4.0 / (2 * DT), 0.0])


def test_hold_accepts_a_displacement_within_the_gate_only() -> None:
    tr = _hold(gate_px=20.0)
    tr.update(np.array([[100.0, 100.0]]), np.ones(1, bool))
    res = tr.update(np.array([[112.0, 116.0]]), np.ones(1, bool))     # 20 px: on the gate, accepted
    assert res.status[0] == KP_MEASURED
    np.testing.assert_array_equal(res.xy[0], [112.0, 116.0])
    np.testing.assert_allclose(res.velocity[0], [120.0, 160.0])
    res = tr.update(np.array([[112.0, 136.5]]), np.ones(1, bool))     # 20.5 px: gated
    assert res.status[0] == KP_GATED
    np.testing.assert_array_equal(res.xy[0], [112.0, 116.0])


def test_hold_lock_out_escape() -> None:
    """The keypoint jumps 60 px and stays: gated ``reacquire_frames − 1`` times, then re-initialised at
    the detection. Outliers that are not self-consistent never are."""
    settings = TrackSettings(filter="hold", reacquire_frames=3)
    tr = KeypointTracker(1, settings)
    for k in range(3):
        tr.update(np.array([[100.0 + k, 100.0]]), np.ones(1, bool))
    statuses = []
    for k in range(6):
        res = tr.update(np.array([[162.0 + k, 100.0]]), np.ones(1, bool))
        statuses.append(int(res.status[0]))
        if k < 2:
            np.testing.assert_array_equal(res.xy[0], [102.0, 100.0])
        else:
            np.testing.assert_array_equal(res.xy[0], [162.0 + k, 100.0])
        if k == 2:
            np.testing.assert_allclose(res.velocity[0], [1.0 / DT, 0.0])
    assert statuses == [KP_GATED, KP_GATED] + [KP_MEASURED] * 4
    # scattered outliers, each > gate from the one before: held for good
    tr = KeypointTracker(1, settings)
    tr.update(np.array([[100.0, 100.0]]), np.ones(1, bool))
    for k in range(10):
        res = tr.update(np.array([[160.0 + 40.0 * (k % 2), 100.0]]), np.ones(1, bool))
        assert res.status[0] == KP_GATED
        np.testing.assert_array_equal(res.xy[0], [100.0, 100.0])


def test_after_a_gap_the_gate_grows_with_the_frames_missed_but_a_lone_outlier_is_still_gated() -> None:
    """n frames after the last accepted position the gate is n·gate_px, once a second detection confirms."""
    tr = KeypointTracker(1, TrackSettings())
    tr.update(np.array([[100.0, 100.0]]), np.ones(1, bool))
    for _ in range(5):
        tr.update(np.full((1, 2), np.nan), np.zeros(1, bool))
    lone = tr.update(np.array([[160.0, 100.0]]), np.ones(1, bool))       # 60 px after 6 frames, unconfirmed
    assert lone.status[0] == KP_GATED
    tr.update(np.full((1, 2), np.nan), np.zeros(1, bool))
    first = tr.update(np.array([[170.0, 100.0]]), np.ones(1, bool))
    second = tr.update(np.array([[175.0, 100.0]]), np.ones(1, bool))     # 75 px after 9 frames, confirmed
    assert first.status[0] == KP_GATED and second.status[0] == KP_MEASURED
    np.testing.assert_allclose(second.xy[0], [175.0, 100.0], atol=3.0)
    far = KeypointTracker(1, TrackSettings())
    far.update(np.array([[100.0, 100.0]]), np.ones(1, bool))
    far.update(np.full((1, 2), np.nan), np.zeros(1, bool))
    far.update(np.array([[150.0, 100.0]]), np.ones(1, bool))
    res = far.update(np.array([[152.0, 100.0]]), np.ones(1, bool))        # 52 px after 3 frames: within 60
    assert res.status[0] == KP_MEASURED
    too_far = KeypointTracker(1, TrackSettings())
    too_far.update(np.array([[100.0, 100.0]]), np.ones(1, bool))
    too_far.update(np.full((1, 2), np.nan), np.zeros(1, bool))
    too_far.update(np.array([[170.0, 100.0]]), np.ones(1, bool))
    res = too_far.update(np.array([[172.0, 100.0]]), np.ones(1, bool))    # 72 px after 3 frames > 60
    assert res.status[0] == KP_GATED


def test_a_keypoint_coasts_at_most_max_coast_s_then_is_reported_missing() -> None:
    """Every detection gone: predicted for max_coast_s (10 frames at 10 Hz), then missing, NaN, not visible."""
    tr = KeypointTracker(2, TrackSettings(max_coast_s=1.0))
    for k in range(10):
        tr.update(np.array([[100.0 + 5 * k, 50.0], [200.0 + 5 * k, 60.0]]), np.ones(2, bool))
    statuses = []
    for _ in range(15):
        res = tr.update(np.full((2, 2), np.nan), np.zeros(2, bool))
        statuses.append(int(res.status[0]))
    assert statuses[:10] == [KP_PREDICTED] * 10
    assert statuses[10:] == [KP_MISSING] * 5
    assert not res.visible.any() and np.isnan(res.xy).all()
    back = np.array([[300.0, 120.0], [np.nan, np.nan]])
    first = tr.update(back, np.array([True, False]))              # after a gap: unconfirmed, not shown
    assert first.status[0] == KP_GATED and not first.visible[0] and np.isnan(first.xy[0]).all()
    res = tr.update(back + [3.0, 0.0], np.array([True, False]))   # confirmed: a fresh start there
    assert res.status[0] == KP_MEASURED and res.visible[0]
    np.testing.assert_allclose(res.xy[0], [303.0, 120.0])
    assert res.status[1] == KP_MISSING and not res.visible[1]


def test_no_coasting_estimate_leaves_the_image() -> None:
    """A keypoint moving out at 300 px/s and then hidden is reported missing once its prediction leaves
    the 480 x 480 image, long before the coast bound."""
    tr = KeypointTracker(1, TrackSettings(max_coast_s=10.0))
    wh = (480, 480)
    for k in range(10):
        tr.update(np.array([[400.0 + 6 * k, 240.0]]), np.ones(1, bool), image_wh=wh)
    seen_inside = []
    for _ in range(20):
        res = tr.update(np.full((1, 2), np.nan), np.zeros(1, bool), image_wh=wh)
        if res.visible[0]:
            assert 0.0 <= res.xy[0, 0] < 480.0
            seen_inside.append(res.xy[0, 0])
    assert res.status[0] == KP_MISSING and len(seen_inside) < 20


def test_max_coast_s_must_be_positive() -> None:
    with pytest.raises(InvalidGate, match="max_coast_s"):
        TrackSettings(max_coast_s=0.0)


# --- weak detections (rules 4 and 5) -----------------------------------------------------------------

WEAK = 0.2          # a confidence below the detector's 0.3 and above weak_confidence (0.1)
THREE = np.array([[100.0, 100.0], [200.0, 100.0], [300.0, 100.0]])


def _frame(xy: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detections as the learned detector sends them: visible at c >= 0.3, xy kept down to 0.1."""
    conf = np.asarray(conf, float)
    xy = np.where((conf >= 0.1)[:, None], xy, np.nan)
    return xy, conf >= 0.3, conf


@pytest.mark.parametrize("kind", FILTERS)
def test_by_default_a_weak_detection_never_starts_a_keypoint(kind: str) -> None:
    """Rule 5 is off by default: a keypoint hidden from the first frame is reported from its first
    confident detection on, never from an unchecked weak peak."""
    tr = KeypointTracker(3, TrackSettings(filter=kind))
    for _ in range(3):
        res = tr.update(*_frame(THREE, [0.9, 0.9, WEAK]))
        assert res.status[2] == KP_MISSING and not res.visible[2] and np.isnan(res.xy[2]).all()
    res = tr.update(*_frame(THREE, [0.9, 0.9, 0.9]))
    assert res.status[2] == KP_MEASURED


@pytest.mark.parametrize("kind", FILTERS)
def test_a_keypoint_hidden_from_the_first_frame_starts_on_its_weak_detection(kind: str) -> None:
    """Rule 5 (weak_start): every other keypoint measured, the never-seen one is reported at its weak
    detection (predicted, not measured); its first confident detection takes over with no gate, even
    40 px away."""
    tr = KeypointTracker(3, TrackSettings(filter=kind, weak_start=True))
    res = tr.update(*_frame(THREE, [0.9, 0.9, WEAK]))
    assert res.visible.all() and list(res.status) == [KP_MEASURED, KP_MEASURED, KP_PREDICTED]
    np.testing.assert_allclose(res.xy[2], THREE[2])
    res = tr.update(*_frame(THREE + [[0, 0], [0, 0], [40.0, 0]], [0.9, 0.9, 0.8]))
    assert res.status[2] == KP_MEASURED
    np.testing.assert_allclose(res.xy[2], [340.0, 100.0])


@pytest.mark.parametrize("kind", FILTERS)
def test_no_weak_start_unless_every_other_keypoint_is_measured(kind: str) -> None:
    tr = KeypointTracker(3, TrackSettings(filter=kind, weak_start=True))
    for _ in range(3):
        res = tr.update(*_frame(THREE, [0.9, 0.05, WEAK]))        # keypoint 1 not found: no evidence
    assert res.status[2] == KP_MISSING and not res.visible[2] and np.isnan(res.xy[2]).all()
    alone = KeypointTracker(1, TrackSettings(filter=kind, weak_start=True))   # no other keypoint: never
    assert not alone.update(*_frame(THREE[:1], [WEAK])).visible[0]
    off = KeypointTracker(3, TrackSettings(filter=kind, weak=False, weak_start=True))
    assert off.update(*_frame(THREE, [0.9, 0.9, WEAK])).status[2] == KP_MISSING
    faint = KeypointTracker(3, TrackSettings(filter=kind, weak_confidence=0.25, weak_start=True))
    assert faint.update(*_frame(THREE, [0.9, 0.9, WEAK])).status[2] == KP_MISSING


@pytest.mark.parametrize("kind", KALMAN_FILTERS)
def test_weak_detections_near_the_prediction_carry_a_track_past_the_coast_bound(kind: str) -> None:
    """Rule 4: a keypoint whose detection fades below the threshold but stays where the track predicts
    is carried on it (predicted, at the weak position), longer than max_coast_s; it is lost max_coast_s
    after the weak detections stop."""
    tr = KeypointTracker(3, TrackSettings(filter=kind, max_coast_s=1.0))
    v = np.array([20.0, 0.0])                                     # px/frame, every keypoint
    for k in range(10):
        tr.update(*_frame(THREE + k * v, [0.9, 0.9, 0.9]))
    for k in range(10, 40):                                       # 3 s of weak detections for keypoint 2
        res = tr.update(*_frame(THREE + k * v, [0.9, 0.9, WEAK]))
        assert res.status[2] == KP_PREDICTED and res.visible[2]
        assert np.linalg.norm(res.xy[2] - (THREE[2] + k * v)) < 1.0
    statuses = []
    for k in range(40, 55):                                       # gone: coast, then lost
        statuses.append(int(tr.update(*_frame(THREE + k * v, [0.9, 0.9, 0.0])).status[2]))
    assert statuses[:10] == [KP_PREDICTED] * 10 and statuses[10:] == [KP_MISSING] * 5


@pytest.mark.parametrize("kind", FILTERS)
def test_a_weak_detection_off_the_prediction_is_ignored_and_never_reacquires(kind: str) -> None:
    """A weak detection 30 px (> gate_px) from the prediction is not taken: the keypoint coasts as if
    missing and is lost after max_coast_s; once lost, weak detections (even on the spot) do not bring it
    back: re-acquisition needs confident, confirmed detections (rules 1-2)."""
    tr = KeypointTracker(3, TrackSettings(filter=kind, max_coast_s=1.0))
    for _ in range(10):
        tr.update(*_frame(THREE, [0.9, 0.9, 0.9]))
    far = THREE + [[0, 0], [0, 0], [30.0, 0.0]]
    statuses = []
    for _ in range(13):
        res = tr.update(*_frame(far, [0.9, 0.9, WEAK]))
        statuses.append(int(res.status[2]))
        if res.visible[2]:
            assert np.linalg.norm(res.xy[2] - THREE[2]) < 1.0     # not pulled towards the far weak peak
    assert statuses[:10] == [KP_PREDICTED] * 10 and statuses[10:] == [KP_MISSING] * 3
    res = tr.update(*_frame(THREE, [0.9, 0.9, WEAK]))
    assert res.status[2] == KP_MISSING and not res.visible[2]
    tr.update(*_frame(THREE, [0.9, 0.9, 0.9]))                      # confident: first unconfirmed ...
    res = tr.update(*_frame(THREE, [0.9, 0.9, 0.9]))                # ... then confirmed
    assert res.status[2] == KP_MEASURED


@pytest.mark.parametrize("kind", FILTERS)
def test_a_weak_detection_never_confirms_a_gated_one(kind: str) -> None:
    """After a gap, a confident detection needs a confident one before it (rule 1); a weak one at the
    same place does not count as that confirmation, nor does it reset the gate's frame count."""
    tr = KeypointTracker(3, TrackSettings(filter=kind, max_coast_s=5.0))
    for _ in range(10):
        tr.update(*_frame(THREE, [0.9, 0.9, 0.9]))
    for _ in range(3):                                             # hidden: predicted
        tr.update(*_frame(THREE, [0.9, 0.9, 0.0]))
    jump = THREE + [[0, 0], [0, 0], [45.0, 0.0]]                   # 45 px: beyond the prediction gate
    tr.update(*_frame(jump, [0.9, 0.9, WEAK]))                      # weak there: ignored (off the prediction)
    res = tr.update(*_frame(jump, [0.9, 0.9, 0.9]))                  # confident, unconfirmed by a confident one
    assert res.status[2] == KP_GATED


# --- time from the stamps


def test_frame_interval_uses_the_stamps_and_falls_back_to_the_seq_step() -> None:
    assert frame_interval(0, 130_000_000, 1, DT, 4.0) == (pytest.approx(0.13), True)
    assert frame_interval(0, 200_000_000, 2, DT, 4.0) == (pytest.approx(0.2), True)     # a frame missed
    assert frame_interval(None, 100_000_000, 1, DT, 4.0) == (pytest.approx(0.1), False)  # no stamp
    assert frame_interval(0, 0, 3, DT, 4.0) == (pytest.approx(0.3), False)               # not after the last
    assert frame_interval(0, 5_000_000_000, 1, DT, 4.0) == (pytest.approx(0.1), False)   # 50 frame periods
    with pytest.raises(InvalidGate):
        TrackSettings(stamp_tolerance=1.0)


@pytest.mark.parametrize("kind", KALMAN_FILTERS)
def test_dropped_and_jittered_frames_are_predicted_over_the_measured_interval(kind: str) -> None:
    """A keypoint at 60 px/s, every third frame lost and the period jittered ±30 %: predicting over the
    capture interval keeps position and velocity on track; the fixed dt reads every gap as one frame."""
    rng = np.random.default_rng(5)
    v = np.array([60.0, -30.0])
    errs = {}
    for stamps in (True, False):
        tr = KeypointTracker(1, TrackSettings(filter=kind))
        t, last, pos_err, vel_err = 0.0, 0.0, [], []
        for k in range(60):
            t += DT * rng.uniform(0.7, 1.3)
            if k % 3 == 2:
                continue
            true = np.array([100.0, 300.0]) + v * t
            res = tr.update((true + _noise(rng, (2,)))[None], np.ones(1, bool), dt=(t - last) if stamps else None)
            last = t
            if k >= 20:
                pos_err.append(np.linalg.norm(res.xy[0] - true))
                vel_err.append(np.linalg.norm(res.velocity[0] - v))
        errs[stamps] = (np.mean(pos_err), np.mean(vel_err))
    assert errs[True][0] < 0.5 and errs[True][1] < 8.0, errs
    assert errs[False][1] > 2 * errs[True][1], errs


def test_the_coast_bound_counts_seconds_not_frames() -> None:
    """Frames arriving at half the configured rate: a keypoint is lost after max_coast_s, i.e. 5 frames."""
    tr = KeypointTracker(1, TrackSettings(max_coast_s=1.0))
    for k in range(5):
        tr.update(np.array([[100.0 + 5 * k, 50.0]]), np.ones(1, bool), dt=0.2)
    statuses = [int(tr.update(np.full((1, 2), np.nan), np.zeros(1, bool), dt=0.2).status[0]) for _ in range(8)]
    assert statuses == [KP_PREDICTED] * 5 + [KP_MISSING] * 3
