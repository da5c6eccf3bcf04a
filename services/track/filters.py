"""Per-keypoint tracking: one filter per keypoint, an outlier gate and neighbour-velocity substitutes.

See docs/servo-and-tracker.md for the math; each rule below names its section there.

**Model** (section "Tracker model"). State s = [x, y, vx, vy, ax, ay] (px, px/s, px/s²), constant
acceleration, s' = F(Δt)·s; measurement z = [x, y, vx, vy] = H·s, H = [I₄ 0], the velocity being the finite
difference of consecutive accepted positions. P₀ = diag(50, 50, 30, 30, 10, 10), Q = diag(.2, .2, 1, 1, .2, .2),
R = diag(.1, .1, 30, 30). Filters: ``ukf`` (default, :class:`services.track.ukf.UnscentedFilter`), ``kf``,
``ekf`` (they agree to rounding, the model being linear) and ``hold`` (no model).

**Time from the stamps** (section "Tracker timing"). Δt is the capture interval h = c_k − c_{k−1}; the
prediction uses F(h) and Q·h/dt, finite differences divide by the time they span, and an implausible stamp
falls back to n_seq·dt (:func:`frame_interval`).

A detection counts when it is visible, finite and c ≥ ``min_confidence``. Per frame, for every keypoint
already seen: predict, then (section "Per-frame rules")

1. **Gate.** Accept z when ‖z − z_a‖ ≤ g·``gate_px`` (g = max(n, elapsed/dt), n frames since the last
   accepted z_a; for n > 1 the previous frame's detection must confirm z), or after a gap when z lies within
   ``gate_px`` of the prediction; else it is gated. A keypoint accepted after a gap re-initialises its filter.
2. **Lock-out escape.** ``reacquire_frames`` consecutive gated but self-consistent detections re-initialise
   the filter at the detection.
3. **Substitute.** A gated or missing keypoint is updated with [x̂⁻, ŷ⁻, v_nb], v_nb the measured velocity
   of the nearest accepted keypoint (else its own predicted velocity).

**Weak detections** (section "Weak detections"): flagged not visible, yet finite with c ≥
max(``weak_confidence``, ``min_confidence``). They never enter rules 1-2 and are used in two cases only:

4. **Carry.** A tracked keypoint with no accepted detection takes its weak one when it lies within ``gate_px``
   of the prediction (status predicted; it refreshes the coast bound).
5. **Start** (``weak_start``, off by default). A keypoint never seen starts at its weak detection when every
   other keypoint is measured.

**Bounded coast** (section "Bounded coast"): a keypoint whose last accepted measurement is older than
``max_coast_s``, or whose estimate leaves the image, is lost: reported not visible with NaN position.

**Hold** (section "Hold mode"): the estimate is the last accepted detection; rules 1, 2 and 4 apply, 3 does not.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter

from common.checks import InvalidTimestep, check_timestep, finite_number, positive_number  # noqa: F401 (one of its errors)
from common.messages import KP_GATED, KP_MEASURED, KP_MISSING, KP_PREDICTED
from services.track.ukf import UnscentedFilter

KALMAN_FILTERS = ("ukf", "kf", "ekf")
FILTERS = (*KALMAN_FILTERS, "hold")
DIM_X, DIM_Z = 6, 4


class TrackError(ValueError):
    """Base class of the track stage's errors."""


class InvalidFilter(TrackError):
    """``filter`` names no known filter."""


class InvalidGate(TrackError):
    """``gate_px``, ``reacquire_frames`` or ``min_confidence`` is out of range."""


class InvalidCovariance(TrackError):
    """A diagonal of P₀, Q or R has the wrong length or a non-positive entry."""


class InvalidSigmaPoints(TrackError):
    """The Merwe sigma-point parameters are out of range."""


class InvalidMeasurement(TrackError):
    """``xy``, ``visible`` or ``confidence`` has the wrong shape."""


@dataclass
class TrackSettings:
    """Settings of the per-keypoint tracker (defaults: the paper's values).

    ``alpha``, ``beta``, ``kappa`` are Van der Merwe's sigma-point parameters. Defaults α = 0.1,
    β = 2 (optimal for Gaussians), κ = 0. For a linear model any valid choice gives the KF answer;
    α = 0.1 keeps the centre weight W₀ = 1 − 1/α² ≈ −99 moderate (α = 1e-3 gives ≈ −10⁶ and loses
    precision in P).

    ``min_confidence`` in [0, 1]: a detection less confident than this is treated as missing (every
    mode). ``max_coast_s``: the longest a keypoint is predicted without a measurement before it is
    reported missing (the bounded coast). ``weak``/``weak_confidence``: whether to use weak detections
    (flagged not visible, finite, c ≥ max(weak_confidence, min_confidence)) to carry a track (rule 4);
    ``weak_start``: also to start a keypoint never seen (rule 5; off: a start is unchecked).
    ``p0`` … ``kappa`` are unused by ``hold``. ``stamp_tolerance``: a capture interval h is used
    when n_seq·dt/tol ≤ h ≤ tol·n_seq·dt, else replaced by n_seq·dt (:func:`frame_interval`).
    All of them: docs/servo-and-tracker.md, section "Tracker settings".
    """

    filter: str = "ukf"
    dt: float = 0.1
    gate_px: float = 20.0
    p0: tuple[float, ...] = (50.0, 50.0, 30.0, 30.0, 10.0, 10.0)
    q: tuple[float, ...] = (0.2, 0.2, 1.0, 1.0, 0.2, 0.2)
    r: tuple[float, ...] = (0.1, 0.1, 30.0, 30.0)
    alpha: float = 0.1
    beta: float = 2.0
    kappa: float = 0.0
    reacquire_frames: int = 5
    min_confidence: float = 0.0
    max_coast_s: float = 1.0
    weak: bool = True
    weak_confidence: float = 0.1
    weak_start: bool = False
    stamp_tolerance: float = 4.0

    def __post_init__(self) -> None:
        if not (finite_number(self.stamp_tolerance) and float(self.stamp_tolerance) > 1.0):
            raise InvalidGate(f"stamp_tolerance {self.stamp_tolerance!r} must be a number > 1 (how far a capture "
                              "interval may stray from seq step · dt before it is replaced); try 4")
        if self.filter not in FILTERS:
            raise InvalidFilter(f"filter {self.filter!r} unknown; use one of {FILTERS}")
        check_timestep(self.dt)
        if not positive_number(self.max_coast_s):
            raise InvalidGate(f"max_coast_s {self.max_coast_s!r} must be a positive number of seconds "
                              "(about 1 s bridges an occlusion without servoing blind)")
        if not positive_number(self.gate_px):
            raise InvalidGate(f"gate_px {self.gate_px!r} must be a positive number of pixels")
        if isinstance(self.reacquire_frames, bool) or not isinstance(self.reacquire_frames, int) \
                or self.reacquire_frames < 2:
            raise InvalidGate(f"reacquire_frames {self.reacquire_frames!r} must be an int >= 2 "
                              "(1 would accept every outlier)")
        if not (finite_number(self.min_confidence) and 0.0 <= float(self.min_confidence) <= 1.0):
            raise InvalidGate(f"min_confidence {self.min_confidence!r} must be a number in [0, 1]")
        self.min_confidence = float(self.min_confidence)
        if not (finite_number(self.weak_confidence) and 0.0 < float(self.weak_confidence) <= 1.0):
            raise InvalidGate(f"weak_confidence {self.weak_confidence!r} must be a number in (0, 1] (the least "
                              "confidence of a weak detection); try 0.1, or weak=False to use none")
        self.weak_confidence = float(self.weak_confidence)
        for name, n in (("p0", DIM_X), ("q", DIM_X), ("r", DIM_Z)):
            val = tuple(getattr(self, name))
            if len(val) != n or not all(positive_number(v) for v in val):
                raise InvalidCovariance(f"{name} {val!r} must be {n} positive variances "
                                        f"(the diagonal of {name.upper()})")
            setattr(self, name, tuple(float(v) for v in val))
        if not (positive_number(self.alpha) and self.alpha <= 1.0):
            raise InvalidSigmaPoints(f"alpha {self.alpha!r} must be in (0, 1]; 0.1 is a safe choice")
        if not (np.isfinite(self.beta) and self.beta >= 0):
            raise InvalidSigmaPoints(f"beta {self.beta!r} must be >= 0; 2 is optimal for Gaussians")
        if not (np.isfinite(self.kappa) and self.kappa > -DIM_X):
            raise InvalidSigmaPoints(f"kappa {self.kappa!r} must be > -{DIM_X}; 0 or {3 - DIM_X} are usual")


def frame_interval(c_prev_ns: int | None, c_ns: int | None, frames: int, dt: float,
                   tolerance: float) -> tuple[float, bool]:
    """(h, measured): the capture interval h = (c − c_prev) s when both stamps exist and
    n·dt/tolerance ≤ h ≤ tolerance·n·dt (n = max(1, ``frames``), the seq step), else (n·dt, False)."""
    n = max(1, int(frames))
    nominal = n * dt
    if c_prev_ns is None or c_ns is None:
        return nominal, False
    h = (int(c_ns) - int(c_prev_ns)) / 1e9
    if nominal / tolerance <= h <= tolerance * nominal:
        return h, True
    return nominal, False


def transition_matrix(dt: float) -> np.ndarray:
    """F(Δt) of the constant-acceleration model, s' = F·s (also ∂f/∂s)."""
    f = np.eye(DIM_X)
    f[0, 2] = f[1, 3] = f[2, 4] = f[3, 5] = dt
    f[0, 4] = f[1, 5] = 0.5 * dt * dt
    return f


def transition(s: np.ndarray, dt: float) -> np.ndarray:
    """f(s, Δt): the constant-acceleration step, written out as in the paper (s (6,), or (6, N): one state a column)."""
    x, y, vx, vy, ax, ay = s
    return np.array([x + vx * dt + 0.5 * ax * dt * dt, y + vy * dt + 0.5 * ay * dt * dt,
                     vx + ax * dt, vy + ay * dt, ax, ay])


MEASUREMENT_MATRIX = np.hstack([np.eye(DIM_Z), np.zeros((DIM_Z, DIM_X - DIM_Z))])


def measurement(s: np.ndarray) -> np.ndarray:
    """h(s) = [x, y, vx, vy] (s (6,), or (6, N): one state a column)."""
    return np.asarray(s)[:DIM_Z].copy()


def _measurement_jacobian(s: np.ndarray) -> np.ndarray:
    return MEASUREMENT_MATRIX


class KeypointFilter:
    """One keypoint's filter: a thin adapter giving ukf/kf/ekf the same init/predict/update."""

    substitutes = True  # a gated or missing keypoint is updated with the neighbour-velocity substitute

    def __init__(self, settings: TrackSettings) -> None:
        self.kind = settings.filter
        self._p0 = np.diag(settings.p0)
        dt = settings.dt
        f: Any
        if self.kind == "ukf":
            f = UnscentedFilter(DIM_X, DIM_Z, fx=transition, hx=measurement,
                                alpha=settings.alpha, beta=settings.beta, kappa=settings.kappa)
        elif self.kind == "kf":
            f = KalmanFilter(dim_x=DIM_X, dim_z=DIM_Z)
            f.F, f.H = transition_matrix(dt), MEASUREMENT_MATRIX.copy()
        else:
            f = ExtendedKalmanFilter(dim_x=DIM_X, dim_z=DIM_Z)
            f.F = transition_matrix(dt)
        f.Q = np.diag(settings.q)
        f.R = np.diag(settings.r)
        self._f = f
        self._dt, self._q = dt, np.diag(settings.q)

    @property
    def x(self) -> np.ndarray:
        return np.asarray(self._f.x, float).reshape(DIM_X)

    @property
    def P(self) -> np.ndarray:
        return np.asarray(self._f.P, float)

    def init(self, xy: np.ndarray, v: np.ndarray | None = None) -> None:
        s = np.zeros(DIM_X)
        s[:2] = xy
        if v is not None:
            s[2:4] = v
        self._set(s, self._p0.copy())

    def _set(self, s: np.ndarray, p: np.ndarray) -> None:
        self._f.x = s.reshape(-1, 1) if self.kind != "ukf" else s.copy()
        self._f.P = p

    def predict(self, dt: float | None = None) -> np.ndarray:
        """Prior state s⁻ = f(s, Δt) with process noise Q·Δt/dt (Δt = ``dt``, default the configured one)."""
        h = self._dt if dt is None else float(dt)
        q = self._q if h == self._dt else self._q * (h / self._dt)
        if self.kind == "ukf":
            self._f.Q = q
            self._f.predict(dt=h)
        elif self.kind == "kf":
            self._f.predict(F=transition_matrix(h), Q=q)
        else:
            self._f.F, self._f.Q = transition_matrix(h), q
            self._f.predict()
        self._symmetrise()
        return self.x

    def update(self, z: np.ndarray) -> None:
        z = np.asarray(z, float)
        if self.kind == "ukf":
            self._f.update(z)
        elif self.kind == "kf":
            self._f.update(z.reshape(-1, 1))
        else:
            self._f.update(z.reshape(-1, 1), HJacobian=_measurement_jacobian,
                           Hx=lambda s: measurement(np.ravel(s)).reshape(-1, 1))
        self._symmetrise()

    def _symmetrise(self) -> None:
        p = self._f.P
        self._f.P = 0.5 * (p + p.T)


class HoldFilter:
    """``hold``: no model; the state is the last accepted detection, with zero velocity while held.

    Same interface as :class:`KeypointFilter`; ``update`` takes z = [x, y, vx, vy] as the new state.
    """

    substitutes = False  # held, not moved by neighbours

    def __init__(self, settings: TrackSettings) -> None:
        self._s = np.full(DIM_X, np.nan)

    @property
    def x(self) -> np.ndarray:
        return self._s.copy()

    def init(self, xy: np.ndarray, v: np.ndarray | None = None) -> None:
        self._s = np.zeros(DIM_X)
        self.update(np.concatenate([xy, np.zeros(2) if v is None else v]))

    def predict(self, dt: float | None = None) -> np.ndarray:
        """The held state: same position, zero velocity (whatever Δt)."""
        self._s[2:] = 0.0
        return self.x

    def update(self, z: np.ndarray) -> None:
        self._s[:DIM_Z] = np.asarray(z, float)


def make_filter(settings: TrackSettings) -> KeypointFilter | HoldFilter:
    """The per-keypoint filter ``settings.filter`` names."""
    return HoldFilter(settings) if settings.filter == "hold" else KeypointFilter(settings)


@dataclass
class TrackResult:
    """One frame's tracker output for K keypoints.

    ``xy`` (K, 2) px and ``velocity`` (K, 2) px/s: the posterior estimates (NaN for a keypoint never
    seen or lost); ``status`` (K,) uint8, one of KP_MEASURED / KP_PREDICTED / KP_GATED / KP_MISSING;
    ``visible`` (K,) bool, False for a keypoint never seen or lost (past the coast bound).
    """

    xy: np.ndarray
    velocity: np.ndarray
    status: np.ndarray
    visible: np.ndarray


class KeypointTracker:
    """K independent keypoint filters with the outlier gate and (Kalman modes) neighbour-velocity substitutes.

    The model and the per-frame rules: docs/servo-and-tracker.md, sections "Tracker model" to "Hold mode".
    """

    def __init__(self, n_keypoints: int, settings: TrackSettings | None = None) -> None:
        if isinstance(n_keypoints, bool) or not isinstance(n_keypoints, (int, np.integer)) or n_keypoints < 1:
            raise InvalidMeasurement(f"n_keypoints {n_keypoints!r} must be a positive int")
        self.n = int(n_keypoints)
        self.settings = settings if settings is not None else TrackSettings()
        self.reset()

    def reset(self) -> None:
        """Forget every keypoint (all filters uninitialised)."""
        k = self.n
        self._filters = [make_filter(self.settings) for _ in range(k)]
        self._seen = np.zeros(k, bool)
        self._last_acc = np.full((k, 2), np.nan)      # last accepted position
        self._age = np.zeros(k, int)                  # frames since the last accepted position
        self._last_raw = np.full((k, 2), np.nan)      # previous frame's detection (NaN if none)
        self._gated_run = np.zeros(k, int)            # consecutive self-consistent gated detections
        self._lost = np.zeros(k, bool)                # seen, but past the coast bound (reported missing)
        self._coast = np.zeros(k, int)                # frames since the last accepted measurement, weak included
        self._age_s = np.zeros(k)                     # seconds since the last accepted position
        self._coast_s = np.zeros(k)                   # seconds since the last accepted measurement, weak included
        self._h = self.settings.dt                    # this frame's interval (s)
        self._weak_start = np.zeros(k, bool)          # started by a weak detection (rule 5), no confident one yet

    def update(self, xy: np.ndarray, visible: np.ndarray, confidence: np.ndarray | None = None,
               image_wh: tuple[int, int] | None = None, dt: float | None = None) -> TrackResult:
        """Advance every filter by ``dt`` s (the capture interval since the previous frame; None: the
        configured dt) with detections ``xy`` (K, 2) px, flags ``visible`` (K,), ``confidence`` (K,) in
        [0, 1] (None: all confident) and the image size ``(W, H)`` px (None: unknown, no image bound)."""
        if dt is not None and not positive_number(dt):
            raise InvalidMeasurement(f"dt {dt!r} must be a positive number of seconds")
        h = self._h = self.settings.dt if dt is None else float(dt)
        xy = np.asarray(xy, float)
        visible = np.asarray(visible)
        if xy.shape != (self.n, 2) or visible.shape != (self.n,):
            raise InvalidMeasurement(f"xy {xy.shape} / visible {visible.shape}: expected ({self.n}, 2) / "
                                     f"({self.n},); build the tracker with the stream's keypoint count")
        s = self.settings
        finite = np.isfinite(xy).all(axis=1)
        visible = visible.astype(bool) & finite
        weak = np.zeros(self.n, bool)                 # rules 4-5: below the bar, yet a peak the detector sent
        if confidence is not None:
            conf = np.asarray(confidence, float)
            if conf.shape != (self.n,):
                raise InvalidMeasurement(f"confidence {conf.shape}: expected ({self.n},)")
            c = np.nan_to_num(conf, nan=0.0)
            if s.weak:
                weak = finite & ~visible & (c >= max(s.weak_confidence, s.min_confidence))
            visible &= c >= s.min_confidence
        k = self.n
        status = np.full(k, KP_MISSING, np.uint8)
        prior = np.full((k, DIM_X), np.nan)
        for i in np.flatnonzero(self._seen & ~self._lost):
            prior[i] = self._filters[i].predict(None if dt is None else h)
        self._age[self._seen] += 1
        self._coast[self._seen] += 1
        self._age_s[self._seen] += h
        self._coast_s[self._seen] += h

        accepted = np.zeros(k, bool)   # accepted and updated with a real measurement this frame
        v_meas = np.full((k, 2), np.nan)  # their finite-difference velocities
        for i in range(k):
            if not visible[i]:
                self._gated_run[i] = 0
                continue
            z = xy[i]
            if not self._seen[i] or self._weak_start[i]:   # a first detection (after a weak start: rule 5)
                self._filters[i].init(z)
                self._seen[i] = True
                self._accept(i, z)
                status[i] = KP_MEASURED
                continue
            n = self._age[i]
            prev = self._last_raw[i]
            consistent = bool(np.isfinite(prev).all() and np.linalg.norm(z - prev) <= s.gate_px)
            g = max(n, self._frames(self._age_s[i]))      # nominal frames elapsed (= n at a steady rate)
            near_last = np.linalg.norm(z - self._last_acc[i]) <= s.gate_px * g and (n == 1 or consistent)
            if near_last or (n > 1 and np.linalg.norm(z - prior[i, :2]) <= s.gate_px):
                v = (z - prev) / h if consistent else (z - self._last_acc[i]) / self._age_s[i]
                if n > 1 and self._filters[i].substitutes:   # back after a gap: start again from it
                    self._filters[i].init(z, v)
                else:
                    self._filters[i].update(np.concatenate([z, v]))
                self._accept(i, z)
                accepted[i] = True
                v_meas[i] = v
                status[i] = KP_MEASURED
                continue
            self._gated_run[i] = self._gated_run[i] + 1 if consistent else 1
            if self._gated_run[i] >= s.reacquire_frames:
                self._filters[i].init(z, (z - prev) / h)
                self._accept(i, z)
                status[i] = KP_MEASURED
            else:
                status[i] = KP_GATED

        carried = self._take_weak(xy, weak, status, prior, accepted, v_meas)
        substitute = self._seen & ~self._lost & (status != KP_MEASURED) & ~carried
        for i in np.flatnonzero(substitute):
            if self._filters[i].substitutes:
                v_nb = self._neighbour_velocity(prior[i, :2], accepted, v_meas)
                if v_nb is None:
                    v_nb = prior[i, 2:4]
                self._filters[i].update(np.concatenate([prior[i, :2], v_nb]))
            if status[i] == KP_MISSING:
                status[i] = KP_PREDICTED

        self._last_raw = np.where(visible[:, None], xy, np.nan)
        self._lose_coasting(status, image_wh)
        out_xy = np.full((k, 2), np.nan)
        out_v = np.full((k, 2), np.nan)
        shown = self._seen & ~self._lost
        for i in np.flatnonzero(shown):
            st = self._filters[i].x
            out_xy[i], out_v[i] = st[:2], st[2:4]
        return TrackResult(xy=out_xy, velocity=out_v, status=status, visible=shown)

    def _take_weak(self, xy: np.ndarray, weak: np.ndarray, status: np.ndarray, prior: np.ndarray,
                   accepted: np.ndarray, v_meas: np.ndarray) -> np.ndarray:
        """Rules 4 (carry) and 5 (start) for the weak detections; (K,) bool of the keypoints they updated."""
        s = self.settings
        took = np.zeros(self.n, bool)
        all_others = self.n >= 2 and int(np.sum(status == KP_MEASURED)) >= self.n - 1
        for i in np.flatnonzero(weak & (status != KP_MEASURED)):
            z = xy[i]
            if not self._seen[i]:
                if s.weak_start and all_others:
                    self._filters[i].init(z)
                    self._seen[i] = self._weak_start[i] = True
                    self._last_acc[i] = z
                    self._coast[i] = 0
                    self._coast_s[i] = 0.0
                    took[i] = True
                    status[i] = KP_PREDICTED
                continue
            if self._lost[i] or np.linalg.norm(z - prior[i, :2]) > s.gate_px:
                continue
            v_nb = self._neighbour_velocity(prior[i, :2], accepted, v_meas) if self._filters[i].substitutes \
                else np.zeros(2)
            self._filters[i].update(np.concatenate([z, prior[i, 2:4] if v_nb is None else v_nb]))
            self._coast[i] = 0
            self._coast_s[i] = 0.0
            took[i] = True
            if status[i] == KP_MISSING:
                status[i] = KP_PREDICTED
        return took

    def _lose_coasting(self, status: np.ndarray, image_wh: tuple[int, int] | None) -> None:
        """Mark lost every unmeasured keypoint past the coast bound or off the image (predicted → missing)."""
        s = self.settings
        for i in np.flatnonzero(self._seen & (status != KP_MEASURED)):
            x, y = self._filters[i].x[:2]
            off_image = image_wh is not None and not (0.0 <= x < image_wh[0] and 0.0 <= y < image_wh[1])
            if self._lost[i] or self._frames(self._coast_s[i]) * s.dt > s.max_coast_s or off_image:
                self._lost[i] = True
                if status[i] == KP_PREDICTED:
                    status[i] = KP_MISSING

    def _accept(self, i: int, z: np.ndarray) -> None:
        self._lost[i] = False
        self._weak_start[i] = False
        self._last_acc[i] = z
        self._age[i] = self._coast[i] = 0
        self._age_s[i] = self._coast_s[i] = 0.0
        self._gated_run[i] = 0

    def _frames(self, seconds: float) -> float:
        """Elapsed time in nominal frames, to 1e-6 frame (so a steady rate gives exact counts)."""
        return round(float(seconds) / self.settings.dt, 6)

    def _neighbour_velocity(self, at: np.ndarray, accepted: np.ndarray, v_meas: np.ndarray) -> np.ndarray | None:
        """Measured velocity of the accepted keypoint nearest to ``at``, or None if none was accepted."""
        idx = np.flatnonzero(accepted)
        if idx.size == 0:
            return None
        pos = np.array([self._filters[j].x[:2] for j in idx])
        return v_meas[idx[int(np.argmin(np.linalg.norm(pos - at, axis=1)))]]
