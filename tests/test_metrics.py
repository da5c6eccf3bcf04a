"""Metric definitions checked against hand-computed and analytic values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.metrics import MetricsInputError, control_metrics, jacobian_metrics, keypoint_metrics, latency_ms

# ------------------------------------------------------------------------------------------------ keypoints


def test_keypoint_metrics_hand_computed():
    ref = np.zeros((2, 3, 2))
    pred = np.array([[[3, 4], [6, 8], [0, 11]],
                     [[0, 0], [np.nan, np.nan], [1, 0]]], float)
    reported = np.array([[1, 1, 1], [1, 0, 1]], bool)
    expected = np.array([[1, 1, 1], [1, 1, 0]], bool)
    m = keypoint_metrics(pred, reported, ref, expected)
    # expected: 5 keypoints; reported among them: d = 5, 10, 11, 0
    assert m["mean_px"] == pytest.approx(26 / 4)
    assert m["rmse_px"] == pytest.approx(math.sqrt((25 + 100 + 121 + 0) / 4))
    assert m["failure_pct"] == pytest.approx(100 * 2 / 5)      # d = 11, and one not reported
    assert m["detection_pct"] == pytest.approx(100 * 4 / 5)
    assert m["within5_pct"] == pytest.approx(100 * 2 / 5)      # 5 and 0
    assert m["within10_pct"] == pytest.approx(100 * 3 / 5)     # 5, 10, 0
    assert m["failure_pct"] == pytest.approx(100 - m["within10_pct"])


def test_keypoint_metrics_nan_reference_is_not_expected_and_empty_is_none():
    ref = np.array([[[0, 0], [np.nan, np.nan]]])
    pred = np.array([[[1, 0], [50, 50]]], float)
    m = keypoint_metrics(pred, np.ones((1, 2), bool), ref)
    assert m["detection_pct"] == 100 and m["mean_px"] == pytest.approx(1.0)
    empty = keypoint_metrics(np.zeros((0, 2, 2)), np.zeros((0, 2), bool), np.zeros((0, 2, 2)))
    assert all(v is None for v in empty.values())
    with pytest.raises(MetricsInputError):
        keypoint_metrics(np.zeros((2, 3, 2)), np.zeros((2, 3), bool), np.zeros((2, 4, 2)))


# ------------------------------------------------------------------------------------------------ control


def test_control_metrics_hand_computed_rise_and_settling():
    t = np.arange(5.0)
    norms = np.array([100, 80, 40, 5, 0], float)
    e = np.stack([norms, np.zeros(5)], axis=1)      # one keypoint, error along x
    m = control_metrics(t, e, converge_px=1.0)
    # y = 0, .2, .6, .95, 1: y=0.1 at t=0.5; y=0.9 between t=2 (.6) and t=3 (.95): 2 + .3/.35
    assert m["rise_s"] == pytest.approx(2 + 0.3 / 0.35 - 0.5)
    # band = max(5, 1) = 5: last sample above it is t=2 (40), next is 5 -> crossing at t=3
    assert m["settling_s"] == pytest.approx(3.0)
    assert m["overshoot_pct"] == pytest.approx(0.0)
    assert m["ee_rise_s"] == m["rise_s"]


def test_control_metrics_hand_computed_overshoot_and_ee():
    t = np.arange(5.0)
    kp0x = [-100, -30, 10, 5, 0]     # Δ = 100: s − s0 = 0, 70, 110, 105, 100 -> 10 %
    kp0y = [20, 10, 0, -4, 0]        # Δ = −20: ratios 0, .5, 1, 1.2, 1 -> 20 %
    kp1x = [3, 2, 1, 0, 0]           # |Δ| <= 10 px: excluded
    kp1y = [-2, -1, 0, 0, 0]
    e = np.array([kp0x, kp0y, kp1x, kp1y], float).T
    m = control_metrics(t, e, converge_px=1.0)
    assert m["overshoot_pct"] == pytest.approx(15.0)
    assert m["ee_overshoot_pct"] is None             # the last keypoint has no 10 px step


def test_control_metrics_first_order_analytic():
    tau, t = 0.5, np.arange(0, 5.0, 0.01)
    e0 = np.array([-60.0, 40.0, 30.0, -80.0])
    e = np.exp(-t / tau)[:, None] * e0
    m = control_metrics(t, e, converge_px=0.1)
    assert m["rise_s"] == pytest.approx(tau * math.log(9), abs=2e-3)       # y from 0.1 to 0.9
    assert m["settling_s"] == pytest.approx(tau * math.log(20), abs=2e-3)  # 5 % band
    assert m["overshoot_pct"] == pytest.approx(0.0, abs=1e-9)
    assert m["ee_rise_s"] == pytest.approx(tau * math.log(9), abs=2e-3)
    # a convergence threshold wider than 5 % sets the band: ||e|| <= 20 px of 100 px
    m = control_metrics(t, e / np.linalg.norm(e0) * 100, converge_px=20.0)
    assert m["settling_s"] == pytest.approx(tau * math.log(5), abs=2e-3)


def test_control_metrics_second_order_overshoot_analytic():
    zeta, wn = 0.3, 4.0
    wd = wn * math.sqrt(1 - zeta ** 2)
    t = np.arange(0, 8.0, 0.001)
    x = np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2) * np.sin(wd * t))
    e = x[:, None] * np.array([50.0, -70.0])
    m = control_metrics(t, e, converge_px=0.5)
    expected = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2))
    assert m["overshoot_pct"] == pytest.approx(expected, abs=0.05)


def test_control_metrics_undefined_values_are_none():
    t = np.arange(4.0)
    e = np.tile([[30.0, 40.0]], (4, 1))              # never moves
    m = control_metrics(t, e, converge_px=2.0)
    assert m["rise_s"] is None and m["settling_s"] is None and m["overshoot_pct"] == 0.0
    m = control_metrics(t, np.zeros((4, 2)), converge_px=2.0)
    assert all(v is None for v in m.values())
    with pytest.raises(MetricsInputError):
        control_metrics(t, np.zeros((4, 3)), converge_px=2.0)


# ------------------------------------------------------------------------------------------------ Jacobian


def _linear_run(j: np.ndarray, steps: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    dq = rng.normal(0, 0.05, (steps, j.shape[1]))
    s = np.concatenate([np.zeros((1, j.shape[0])), np.cumsum(dq @ j.T, axis=0)])[:steps] + 200.0
    return dq, s


def test_jacobian_metrics_exact_and_flipped_estimate():
    rng = np.random.default_rng(1)
    u, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    v, _ = np.linalg.qr(rng.normal(size=(2, 2)))
    j = u[:, :2] @ np.diag([300.0, 60.0]) @ v.T        # κ = 5
    dq, s = _linear_run(j, 40, rng)
    jhat = np.repeat(j[None], 40, axis=0)
    m = jacobian_metrics(jhat, dq, s, jhat.copy(), horizon=10)
    assert m["cond_median"] == pytest.approx(5.0)
    assert m["dir_agree_pct"] == pytest.approx(100.0)
    assert m["cos_median"] == pytest.approx(1.0)
    assert m["rel_err_median"] == pytest.approx(0.0, abs=1e-12)
    m = jacobian_metrics(-jhat, dq, s, jhat, horizon=10)
    assert m["dir_agree_pct"] == 0.0 and m["cos_median"] == pytest.approx(-1.0)
    assert m["rel_err_median"] == pytest.approx(2.0)


def test_jacobian_metrics_relative_error_and_missing_truth():
    rng = np.random.default_rng(2)
    j = rng.normal(0, 100, (4, 2))
    p = rng.normal(0, 10, (4, 2))
    dq, s = _linear_run(j, 15, rng)
    jhat = np.repeat((j + p)[None], 15, axis=0)
    j_true = np.repeat(j[None], 15, axis=0)
    j_true[3] = np.nan                                   # no truth for that step
    m = jacobian_metrics(jhat, dq, s, j_true, horizon=5)
    assert m["rel_err_median"] == pytest.approx(np.linalg.norm(p) / np.linalg.norm(j))
    assert jacobian_metrics(jhat, dq, s, None)["rel_err_median"] is None
    # shorter than the horizon: no direction windows
    short = jacobian_metrics(jhat[:5], dq[:5], s[:5], None, horizon=10)
    assert short["dir_agree_pct"] is None and short["cond_median"] is not None


def test_jacobian_metrics_skips_near_zero_motion():
    j = np.array([[100.0, 0.0], [0.0, 100.0]])
    dq = np.zeros((12, 2))
    s = np.zeros((12, 2))
    m = jacobian_metrics(np.repeat(j[None], 12, axis=0), dq, s, horizon=3)
    assert m["dir_agree_pct"] is None and m["cos_median"] is None
    assert m["cond_median"] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------------ latency


def test_latency_hand_computed_with_skipped_stage():
    ms = 1_000_000
    stamps = []
    for i in range(4):
        t0 = 10**12 + i * 100 * ms
        st = {"capture": t0, "camera": t0 + 4 * ms, "detect": t0 + (14 + 2 * (i % 2)) * ms}
        st["track"] = st["detect"] + 1 * ms
        st["servo"] = st["track"] + 3 * ms
        stamps.append(st)
    lat = latency_ms(stamps)
    assert set(lat) == {"camera", "detect", "track", "servo", "end_to_end"}   # no inpaint, no capture
    assert lat["camera"] == {"p50": 4.0, "p95": 4.0}
    assert lat["detect"]["p50"] == pytest.approx(11.0)              # 10, 12, 10, 12 (from camera)
    assert lat["detect"]["p95"] == pytest.approx(np.percentile([10, 12, 10, 12], 95))
    assert lat["end_to_end"]["p50"] == pytest.approx(19.0)
    assert latency_ms([]) == {"end_to_end": {"p50": None, "p95": None}}
