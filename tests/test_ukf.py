"""Tests for services.track.ukf: the vectorised UKF against filterpy's UnscentedKalmanFilter."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

import services.track.filters as track_filters
from common.messages import KP_GATED, KP_MEASURED, KP_MISSING, KP_PREDICTED
from services.track.filters import DIM_X, DIM_Z, KeypointTracker, TrackSettings, measurement, transition
from services.track.ukf import UnscentedFilter

DT = 0.1
P0 = np.diag([50.0, 50.0, 30.0, 30.0, 10.0, 10.0])
Q = np.diag([0.2, 0.2, 1.0, 1.0, 0.2, 0.2])
R = np.diag([0.1, 0.1, 30.0, 30.0])


def filterpy_ukf(dim_x: int, dim_z: int, fx, hx, alpha: float, beta: float, kappa: float = 0.0):
    """filterpy's UKF built as services.track.filters built it before UnscentedFilter (the reference)."""
    points = MerweScaledSigmaPoints(dim_x, alpha=alpha, beta=beta, kappa=kappa)
    return UnscentedKalmanFilter(dim_x, dim_z, DT, hx=hx, fx=fx, points=points)


def swirl(s: np.ndarray, dt: float) -> np.ndarray:
    """A nonlinear transition (s (6,) or one state a column), on which β and the weights matter."""
    out = transition(s, dt)
    out[2] = out[2] + 20.0 * dt * np.sin(s[1] / 30.0)
    out[3] = out[3] - 20.0 * dt * np.sin(s[0] / 30.0)
    return out


def squint(s: np.ndarray) -> np.ndarray:
    """A nonlinear measurement (s (6,) or one state a column)."""
    return np.array([s[0] + 1e-3 * s[1] * s[1], s[1], s[2] * np.cos(s[0] / 100.0), s[3]])


def pair(alpha: float = 0.1, beta: float = 2.0, kappa: float = 0.0, x0: np.ndarray | None = None,
         fx=transition, hx=measurement):
    new = UnscentedFilter(DIM_X, DIM_Z, fx=fx, hx=hx, alpha=alpha, beta=beta, kappa=kappa)
    ref = filterpy_ukf(DIM_X, DIM_Z, fx, hx, alpha, beta, kappa)
    for f in (new, ref):
        f.x = np.zeros(DIM_X) if x0 is None else x0.copy()
        f.P, f.R = P0.copy(), R.copy()
    return new, ref


def assert_same(new, ref, what: str) -> None:
    for name in ("x", "P"):
        a, b = getattr(new, name), getattr(ref, name)
        assert a.shape == b.shape, f"{what}: {name} shape {a.shape} != {b.shape}"
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.max(np.abs(b)), err_msg=f"{what}: {name}")


def test_weights_are_filterpy_merwe_weights() -> None:
    for alpha, beta, kappa in ((0.1, 2.0, 0.0), (1e-3, 2.0, 0.0), (0.5, 0.0, -3.0), (1.0, 2.0, 1.0)):
        f = UnscentedFilter(DIM_X, DIM_Z, transition, measurement, alpha, beta, kappa)
        pts = MerweScaledSigmaPoints(DIM_X, alpha, beta, kappa)
        np.testing.assert_allclose(f.Wm, pts.Wm, rtol=1e-15)
        np.testing.assert_allclose(f.Wc, pts.Wc, rtol=1e-15)
        rng = np.random.default_rng(0)
        a = rng.normal(size=(DIM_X, DIM_X))
        x, p = rng.normal(0, 50, DIM_X), a @ a.T + np.eye(DIM_X)
        np.testing.assert_allclose(f.sigma_points(x, p), pts.sigma_points(x, p), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed, alpha, beta, kappa", [
    (0, 0.1, 2.0, 0.0), (1, 0.1, 2.0, 0.0), (2, 0.1, 2.0, 0.0),
    (3, 0.5, 0.0, -3.0), (4, 1.0, 2.0, 1.0),
])
@pytest.mark.parametrize("symmetrise", [False, True])
@pytest.mark.parametrize("model", ["linear", "nonlinear"])
def test_random_sequence_matches_filterpy(seed: int, alpha: float, beta: float, kappa: float, symmetrise: bool,
                                          model: str) -> None:
    """Several hundred predict/update steps, dt off the nominal one half the time, random z: same x, P."""
    rng = np.random.default_rng(seed)
    fns = {"fx": transition, "hx": measurement} if model == "linear" else {"fx": swirl, "hx": squint}
    new, ref = pair(alpha, beta, kappa, x0=rng.normal(0, 100, DIM_X), **fns)
    t = 0.0
    for k in range(400):
        dt = DT if rng.random() < 0.5 else float(rng.uniform(0.01, 0.5))
        for f in (new, ref):
            f.Q = Q * (dt / DT)
            f.predict(dt=dt)
            if symmetrise:
                f.P = 0.5 * (f.P + f.P.T)
        assert_same(new, ref, f"seed {seed} step {k} predict")
        t += dt
        truth = [300 + 100 * np.sin(t), 200 + 80 * np.cos(0.7 * t), 100 * np.cos(t), -56 * np.sin(0.7 * t)]
        z = rng.normal(0, 300, DIM_Z) if rng.random() < 0.2 else np.array(truth) + rng.normal(0, 3, DIM_Z)
        for f in (new, ref):
            f.update(z)
            if symmetrise:
                f.P = 0.5 * (f.P + f.P.T)
        assert_same(new, ref, f"seed {seed} step {k} update")
    assert new.x.shape == (DIM_X,)


def test_update_after_setting_x_uses_the_new_state() -> None:
    """Re-initialised between predict and update (x, P set), the update draws sigma points from them."""
    new, ref = pair(x0=np.array([10.0, 20.0, 1.0, -1.0, 0.0, 0.0]))
    for f in (new, ref):
        f.Q = Q
        f.predict(dt=DT)
        f.x, f.P = np.array([300.0, 100.0, 5.0, 5.0, 0.0, 0.0]), P0.copy()
    ref.sigmas_f = ref.points_fn.sigma_points(ref.x, ref.P)   # filterpy keeps the old prior's points otherwise
    z = np.array([301.0, 99.0, 4.0, 6.0])
    new.update(z)
    ref.update(z)
    assert_same(new, ref, "update after re-initialisation")
    ref.sigmas_f = ref.points_fn.sigma_points(ref.x, ref.P)   # a second update without predict: the posterior's
    new.update(z)
    ref.update(z)
    assert_same(new, ref, "second update")


def _frames(n_frames: int, rng: np.random.Generator):
    """Three keypoints moving on the image, with noise, outliers, gaps, weak peaks, and jittered intervals."""
    base = np.array([[100.0, 100.0], [160.0, 130.0], [220.0, 90.0]])
    vel = np.array([[30.0, 10.0], [25.0, -12.0], [-20.0, 15.0]])
    t = 0.0
    for k in range(n_frames):
        h = DT if k % 3 else float(rng.uniform(0.5, 2.5)) * DT
        t += h
        xy = base + vel * t + 0.5 * np.array([3.0, -2.0]) * t * t + rng.normal(0, 0.5, (3, 2))
        vis = np.ones(3, bool)
        conf = np.full(3, 0.9)
        if rng.random() < 0.1:
            xy[rng.integers(3)] += rng.choice([-1, 1], 2) * rng.uniform(40, 90, 2)   # outlier
        if 40 <= k < 46:
            vis[0] = False                            # short gap, substituted
        if 60 <= k < 80:
            vis[1] = False                            # long gap: lost, then re-acquired
        if 95 <= k < 100:
            vis[2], conf[2] = False, 0.3              # weak peaks carry the track
        if 110 <= k < 114:
            xy[0] += 200.0                            # a self-consistent jump: lock-out escape
        yield xy, vis, conf, h


def _run(tracker: KeypointTracker, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for xy, vis, conf, h in _frames(150, rng):
        r = tracker.update(xy, vis, conf, image_wh=(640, 480), dt=h)
        out.append((r.xy, r.velocity, r.status, r.visible))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tracker_output_is_unchanged(monkeypatch: pytest.MonkeyPatch, seed: int) -> None:
    new = KeypointTracker(3, TrackSettings(filter="ukf"))
    assert all(isinstance(f._f, UnscentedFilter) for f in new._filters)
    monkeypatch.setattr(track_filters, "UnscentedFilter", filterpy_ukf)
    ref = KeypointTracker(3, TrackSettings(filter="ukf"))
    monkeypatch.undo()
    assert all(isinstance(f._f, UnscentedKalmanFilter) for f in ref._filters)
    got, want = _run(new, seed), _run(ref, seed)
    seen = set()
    for k, ((xy, v, st, vis), (xy_r, v_r, st_r, vis_r)) in enumerate(zip(got, want)):
        np.testing.assert_array_equal(st, st_r, err_msg=f"frame {k} status")
        np.testing.assert_array_equal(vis, vis_r, err_msg=f"frame {k} visible")
        np.testing.assert_allclose(xy, xy_r, rtol=1e-9, atol=1e-9, err_msg=f"frame {k} xy")
        np.testing.assert_allclose(v, v_r, rtol=1e-9, atol=1e-9, err_msg=f"frame {k} velocity")
        seen.update(int(s) for s in st)
    assert seen == {KP_MEASURED, KP_PREDICTED, KP_GATED, KP_MISSING}   # the sequence exercises every rule


NOT_POSITIVE_DEFINITE = [
    np.diag([50.0, 50.0, -30.0, 30.0, 10.0, 10.0]),        # a negative variance
    np.ones((DIM_X, DIM_X)),                                # singular
    np.diag([50.0, 50.0, 30.0, 30.0, 10.0, 10.0]) + 100.0 * np.eye(DIM_X, k=1) + 100.0 * np.eye(DIM_X, k=-1),
]


@pytest.mark.parametrize("p", NOT_POSITIVE_DEFINITE)
def test_a_covariance_that_is_not_positive_definite_raises_as_filterpy(p: np.ndarray) -> None:
    assert np.linalg.eigvalsh(p).min() <= 0
    new, ref = pair()
    for f in (new, ref):
        f.P, f.Q = p.copy(), Q
        with pytest.raises(np.linalg.LinAlgError):
            f.predict(dt=DT)
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        new.sigma_points(np.zeros(DIM_X), p)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_covariance_raises_as_filterpy(bad: float) -> None:
    p = P0.copy()
    p[1, 3] = p[3, 1] = bad
    new, ref = pair()
    for f in (new, ref):
        f.P, f.Q = p, Q
        with pytest.raises(ValueError):      # filterpy: scipy's check_finite; here a LinAlgError (a ValueError)
            f.predict(dt=DT)
    with pytest.raises(np.linalg.LinAlgError, match="non-finite"):
        new.sigma_points(np.zeros(DIM_X), p)


def test_keypoint_filter_with_a_broken_covariance_raises() -> None:
    """A KeypointFilter whose P is no covariance fails loudly (LinAlgError), as with filterpy, not silently."""
    f = track_filters.KeypointFilter(TrackSettings(filter="ukf"))
    f.init(np.array([10.0, 20.0]))
    f._set(f.x, -P0)
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        f.predict()
