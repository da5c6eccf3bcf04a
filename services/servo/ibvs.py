"""Adaptive image-based visual servoing with an online estimate of the composite image Jacobian.

Encoder-free: the servo never reads joint angles, only its own commands and the tracked features. The math
is stated once in docs/servo-and-tracker.md; each rule below names its section there.

* **Control law** (section "Servo: feature error and control law"). e = p − p* over the flattened control
  keypoints; q̇ = −λ Ĵ⁺ ê over the rows of the measured keypoints (all, when every one was seen), with the
  damped pseudo-inverse Ĵ⁺ = (ĴᵀĴ + μ²I)⁻¹Ĵᵀ (:func:`damped_pinv`), then
  q̇ ← q̇ · min(1, q̇_max / max|q̇ᵢ|) (:func:`saturate`). Durations are seconds, counted in frames at ``dt``.
* **Pairs** (section "Data pairs and stamp timing"). Δp_k = p_k − p_{k−1}, only between frames whose control
  keypoints were all measured (``step(measured=...)``); with ``timing = "stamps"``
  Δq_k = ∫ u(σ) dσ over [c_{k−1} + κ, c_k + κ] (:func:`integrate_commands`), u the commands sent (servo
  clock), c the capture stamps (camera clock), κ = min(r − c) − L̂ over the last ``offset_window`` frames;
  with ``timing = "dt"`` Δq_k = q̇_{k−1}·dt. A bad capture stamp is replaced by r − min(r − c) and counted.
* **Loop delay** (section "Loop delay fit"). At the end of every excitation, L̂ = argmin over a grid of L of
  min_Ĵ ‖ΔQ(L) Ĵᵀ − ΔP‖, batched in one product (the step's command is stamped with its send time).
* **Delay compensation** (section "Delay compensation"). ê_k = e_k + Ĵ ∫ u over [c_k + κ, r_k].
* **Excitation** (section "Initial excitation"). Each joint in turn at ±``excite_amplitude`` for m = ⌊E/2N⌋
  frames then the reverse (:func:`excitation_pattern`); Ĵ is the least-squares fit over the steady pairs.
* **Update** (section "Jacobian update"). ``update = "rls"`` (the default): recursive least squares over
  every pair with ‖Δq‖ ≥ ``min_excitation``·a·dt, forgetting f = exp(−dt/``window_s``) per pair, started
  from the excitation's fit and its P = (ΔQᵀΔQ)⁻¹, P's eigenvalues kept at most the excitation's largest
  (:func:`rls_update`). ``update = "window"``: row-wise over the window, the paper's descent step (its sign
  printed flipped there) Ĵᵢ ← Ĵᵢ − γ ΔQᵀ(ΔQ Ĵᵢ − ΔPᵢ), γ = gamma / max(λ_max(ΔQᵀΔQ), n·(a·dt)²)
  (:func:`jacobian_update`); skipped when no pair has ‖Δq‖ ≥ ``min_excitation``·a·dt.
* **Gain** (section "Gain rule"). λ = ``gain``, else min(``gain_per_frame``/dt, ``delay_margin``/L̂).
* **Convergence** (section "Convergence and re-arm"). ‖e‖ ≤ ``converge_px`` → "converged", q̇ = 0; left after
  ``rearm_s`` above ``rearm_factor``·``converge_px``.
* **Re-excitation, unreachable goal** (section "Re-excitation and unreachable goal"). A stall of ``stall_s``
  above ``stall_px`` re-runs the excitation, each joint's first leg back the way the servo moved it and its
  amplitude sized to ‖e‖ by Ĵ, at most ``max_reexcite`` times per goal; the next stall holds
  (phase "hold", :attr:`AdaptiveIBVS.reason`) until :meth:`AdaptiveIBVS.set_goal` or
  :meth:`AdaptiveIBVS.reset`.

Stability (section "Stability bound"): with a perfect Ĵ, e_{k+1} = (1 − λΔt) e_k; with one extra frame of
latency e_{k+1} = e_k − λΔt e_{k−1}, free of oscillation for λΔt ≤ ¼; the default λΔt is 0.2.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from common.checks import InvalidTimestep, check_timestep, finite_number  # noqa: F401 (one of its errors)

PHASES = ("excite", "servo", "converged", "hold")
TIMINGS = ("stamps", "dt")
UPDATES = ("rls", "window")


class ServoError(ValueError):
    """Base class of the servo's errors."""


class InvalidGain(ServoError):
    """λ is not a positive finite number."""


class InvalidWindow(ServoError):
    """The window length n is not a positive int."""


class InvalidGamma(ServoError):
    """The normalised adaptation step is outside (0, 2)."""


class InvalidDamping(ServoError):
    """μ is negative or not finite."""


class InvalidVelocityLimit(ServoError):
    """q̇_max is not a positive finite number."""


class InvalidExcitation(ServoError):
    """The excitation pattern cannot identify Ĵ (too short, or an amplitude out of range)."""


class InvalidThreshold(ServoError):
    """The convergence threshold or its re-arm factor is out of range."""


class InvalidSeed(ServoError):
    """The seed is not a non-negative int."""


class InvalidShape(ServoError):
    """A feature vector or the problem size does not match."""


class InvalidTiming(ServoError):
    """A timing setting is out of range."""


class GoalNotSet(ServoError):
    """``step`` was called before ``set_goal``."""


def _int(v: object) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


@dataclass
class ServoSettings:
    """Settings of :class:`AdaptiveIBVS` (the math: docs/servo-and-tracker.md; the table: section "Servo settings").

    ``gain`` λ (1/s), None: from the rate and the loop delay (``gain_per_frame``, ``delay_margin``, section
    "Gain rule"); ``window_s`` (s) of pairs in the update window; ``gamma`` normalised adaptation step
    in (0, 2); ``damping`` μ (px/rad) of the damped pseudo-inverse; ``qdot_max`` (rad/s) per joint;
    ``dt`` (s) = 1 / loop rate; ``excite_s`` (s) of excitation (≥ 2 frames per joint);
    ``excite_amplitude`` (rad/s); ``converge_px`` threshold on ‖e‖ (px, whole vector);
    ``rearm_factor``/``rearm_s`` leave "converged" after rearm_s seconds above rearm_factor·converge_px;
    ``min_excitation`` the update needs a pair with ‖Δq‖ ≥ min_excitation·excite_amplitude·dt;
    ``stall_s``/``stall_px`` re-excite when ‖e‖ > stall_px has not fallen below 0.9× its best for stall_s
    seconds (0: never); ``max_reexcite`` re-excitations per goal, after which the next stall holds (phase
    "hold") until a new goal; ``reexcite_floor`` a re-excitation's smallest amplitude per joint, as a share
    of ``excite_amplitude`` (:meth:`AdaptiveIBVS._reexcite_gain`); ``seed`` the excitation's signs;
    ``update`` the Jacobian update, "rls" or the paper's "window" (``window_s`` is the RLS memory, ``gamma``
    the window rule's step).

    Timing (section "Data pairs and stamp timing"): ``timing`` "stamps" (Δq integrated over the capture
    interval, when :meth:`AdaptiveIBVS.step` gets times) or "dt" (Δq = q̇·dt always); ``delay_s`` the
    loop delay L assumed before the first fit; ``max_delay_s``/``delay_step_s`` the fit's grid;
    ``max_interval_s`` the longest plausible capture interval; ``offset_window`` frames over which
    m = min(r − c); ``predict_delay`` act on the delay-compensated error.
    """

    gain: float | None = None
    gain_per_frame: float = 0.2
    delay_margin: float = 0.5
    window_s: float = 1.0
    gamma: float = 0.5
    damping: float = 10.0
    qdot_max: float = 0.5
    dt: float = 0.1
    excite_s: float = 2.4
    excite_amplitude: float = 0.2
    converge_px: float = 2.0
    rearm_factor: float = 1.5
    rearm_s: float = 0.5
    min_excitation: float = 0.25
    stall_s: float = 2.0
    stall_px: float = 5.0
    max_reexcite: int = 2
    reexcite_floor: float = 1.0
    seed: int = 0
    timing: str = "stamps"
    delay_s: float = 0.0
    max_delay_s: float = 0.6
    delay_step_s: float = 0.005
    max_interval_s: float = 1.0
    offset_window: int = 50
    predict_delay: bool = True
    update: str = "rls"

    def __post_init__(self) -> None:
        check_timestep(self.dt)
        if self.gain is not None:
            if not (finite_number(self.gain) and self.gain > 0):
                raise InvalidGain(f"gain {self.gain!r} must be a positive number (1/s); try 2.0, or leave it "
                                  "unset to follow the rate")
            if self.gain * self.dt >= 1.0:
                raise InvalidGain(f"gain·dt = {self.gain * self.dt:.3g} must be < 1 or the loop overshoots every "
                                  f"step; lower gain below {1.0 / self.dt:.3g}")
        if not (finite_number(self.gain_per_frame) and 0 < self.gain_per_frame < 1):
            raise InvalidGain(f"gain_per_frame {self.gain_per_frame!r} must be in (0, 1) (λ·dt); try 0.2")
        if not (finite_number(self.delay_margin) and self.delay_margin > 0):
            raise InvalidGain(f"delay_margin {self.delay_margin!r} must be a positive number (λ·L, rad); try 0.5")
        if not (finite_number(self.window_s) and self.window_s >= self.dt):
            raise InvalidWindow(f"window_s {self.window_s!r} must be at least one frame (dt = {self.dt} s); try 1.0")
        if not (finite_number(self.gamma) and 0 < self.gamma < 2):
            raise InvalidGamma(f"gamma {self.gamma!r} must be in (0, 2) (normalised step); try 0.5")
        if not (finite_number(self.damping) and self.damping >= 0):
            raise InvalidDamping(f"damping {self.damping!r} must be >= 0 (px/rad); try 10")
        if not (finite_number(self.qdot_max) and self.qdot_max > 0):
            raise InvalidVelocityLimit(f"qdot_max {self.qdot_max!r} must be a positive number (rad/s)")
        if not (finite_number(self.excite_s) and self.excite_s > 0 and self.excite_steps >= 2):
            raise InvalidExcitation(f"excite_s {self.excite_s!r} must last at least 2 frames (dt = {self.dt} s); "
                                    "try 2.4")
        if not (finite_number(self.excite_amplitude) and 0 < self.excite_amplitude <= self.qdot_max):
            raise InvalidExcitation(f"excite_amplitude {self.excite_amplitude!r} must be in (0, qdot_max = "
                                    f"{self.qdot_max}] rad/s")
        if not (finite_number(self.min_excitation) and 0 < self.min_excitation <= 1):
            raise InvalidExcitation(f"min_excitation {self.min_excitation!r} must be in (0, 1]")
        if not (finite_number(self.converge_px) and self.converge_px > 0):
            raise InvalidThreshold(f"converge_px {self.converge_px!r} must be a positive number of px")
        if not (finite_number(self.rearm_factor) and self.rearm_factor >= 1):
            raise InvalidThreshold(f"rearm_factor {self.rearm_factor!r} must be >= 1")
        if not (finite_number(self.rearm_s) and self.rearm_s >= 0):
            raise InvalidThreshold(f"rearm_s {self.rearm_s!r} must be a number of seconds >= 0 (0: leave "
                                   "converged at the first frame above the band); try 0.5")
        if not (finite_number(self.stall_s) and self.stall_s >= 0):
            raise InvalidThreshold(f"stall_s {self.stall_s!r} must be a number of seconds >= 0 (0 disables "
                                   "re-excitation)")
        if not (_int(self.max_reexcite) and self.max_reexcite >= 0):
            raise InvalidThreshold(f"max_reexcite {self.max_reexcite!r} must be an int >= 0 (re-excitations per goal "
                                   "before the servo holds; 0 holds at the first stall); try 2")
        top = self.qdot_max / self.excite_amplitude
        if not (finite_number(self.reexcite_floor) and 0 < self.reexcite_floor <= top):
            raise InvalidExcitation(f"reexcite_floor {self.reexcite_floor!r} must be in (0, qdot_max / "
                                    f"excite_amplitude = {top:.3g}]; try 1.0")
        if not (finite_number(self.stall_px) and self.stall_px >= self.converge_px):
            raise InvalidThreshold(f"stall_px {self.stall_px!r} must be >= converge_px ({self.converge_px})")
        if not (_int(self.seed) and self.seed >= 0):
            raise InvalidSeed(f"seed {self.seed!r} must be a non-negative int")
        if self.update not in UPDATES:
            raise InvalidWindow(f"update {self.update!r}: use one of {', '.join(UPDATES)}")
        if self.timing not in TIMINGS:
            raise InvalidTiming(f"timing {self.timing!r}: use one of {', '.join(TIMINGS)}")
        if not (finite_number(self.max_delay_s) and 0 <= self.max_delay_s <= 5.0):
            raise InvalidTiming(f"max_delay_s {self.max_delay_s!r} must be in [0, 5] s; try 0.6")
        if not (finite_number(self.delay_s) and 0 <= self.delay_s <= self.max_delay_s):
            raise InvalidTiming(f"delay_s {self.delay_s!r} must be in [0, max_delay_s = {self.max_delay_s}] s")
        if not (finite_number(self.delay_step_s) and 0 < self.delay_step_s
                and self.max_delay_s / self.delay_step_s <= 1000):
            raise InvalidTiming(f"delay_step_s {self.delay_step_s!r} must be > 0 and at least max_delay_s / 1000; "
                                "try 0.005")
        if not (finite_number(self.max_interval_s) and self.max_interval_s > 0):
            raise InvalidTiming(f"max_interval_s {self.max_interval_s!r} must be a positive number of seconds")
        if not (_int(self.offset_window) and self.offset_window >= 1):
            raise InvalidTiming(f"offset_window {self.offset_window!r} must be a positive int (frames); try 50")

    def frames(self, seconds: float) -> int:
        """A duration as a count of loop steps at ``dt``: round(seconds / dt)."""
        return int(round(seconds / self.dt))

    @property
    def excite_steps(self) -> int:
        return self.frames(self.excite_s)

    @property
    def window(self) -> int:
        return max(1, self.frames(self.window_s))

    @property
    def rearm_steps(self) -> int:
        return max(1, self.frames(self.rearm_s))

    @property
    def stall_steps(self) -> int:
        return self.frames(self.stall_s)


@dataclass
class ServoStep:
    """One control step: command ``qdot`` (N,) rad/s, ``phase``, ``error`` e = p − p* (2K,),
    ``error_px`` = ‖e‖, ``cond`` = κ(Ĵ) (inf before Ĵ exists), ``updated`` whether Ĵ was adapted,
    ``fitted`` whether this step ended an excitation (L̂ and Ĵ fitted afresh), ``saturated`` whether q̇
    was scaled down to q̇_max, ``reason`` why the servo holds (phase "hold" only, else empty)."""

    qdot: np.ndarray
    phase: str
    error: np.ndarray
    error_px: float
    cond: float
    updated: bool = False
    saturated: bool = False
    reason: str = ""
    fitted: bool = False


def damped_pinv(j: np.ndarray, mu: float) -> np.ndarray:
    """Ĵ⁺ = (ĴᵀĴ + μ²I)⁻¹Ĵᵀ (N × 2K); the Moore–Penrose inverse for μ = 0 and full column rank."""
    if mu == 0:
        return np.linalg.pinv(j)
    n = j.shape[1]
    return np.linalg.solve(j.T @ j + mu * mu * np.eye(n), j.T)


def saturate(qdot: np.ndarray, qdot_max: float) -> np.ndarray:
    """Scale the whole vector so that max|q̇ᵢ| ≤ q̇_max (direction kept)."""
    peak = float(np.max(np.abs(qdot))) if qdot.size else 0.0
    return qdot * (qdot_max / peak) if peak > qdot_max else qdot


def jacobian_update(j: np.ndarray, dq: np.ndarray, dp: np.ndarray, gamma: float,
                    lam_floor: float = 0.0) -> np.ndarray:
    """One windowed descent step on every row: Ĵᵢ ← Ĵᵢ − γ ΔQᵀ(ΔQ Ĵᵢ − ΔPᵢ),
    γ = gamma / max(λ_max(ΔQᵀΔQ), lam_floor).

    ``j`` (2K, N), ``dq`` (n, N), ``dp`` (n, 2K). Returns the new Ĵ (unchanged if ΔQ = 0).
    """
    lam = max(float(np.linalg.eigvalsh(dq.T @ dq)[-1]), lam_floor)
    if lam <= 0:
        return j.copy()
    resid = dq @ j.T - dp                    # (n, 2K): column i is ΔQ Ĵᵢ − ΔPᵢ
    return j - (gamma / lam) * (resid.T @ dq)


def rls_update(j: np.ndarray, p: np.ndarray, dq: np.ndarray, dp: np.ndarray, forget: float,
               p_max: float) -> tuple[np.ndarray, np.ndarray]:
    """One recursive-least-squares step on the pair (Δq, Δp) for every row at once, forgetting ``forget``:
    k = PΔq / (f + ΔqᵀPΔq), Ĵ ← Ĵ + (Δp − ĴΔq)kᵀ, P ← (P − kΔqᵀP)/f, then P's eigenvalues clipped to
    ``p_max`` (no direction grows less certain than the excitation left its weakest one). Returns (Ĵ, P)."""
    pd = p @ dq
    k = pd / (forget + dq @ pd)
    j = j + np.outer(dp - j @ dq, k)
    p = (p - np.outer(k, pd)) / forget
    p = 0.5 * (p + p.T)
    w, v = np.linalg.eigh(p)
    if w[-1] > p_max:
        p = (v * np.minimum(w, p_max)) @ v.T
    return j, p


def integrate_commands(times: np.ndarray, values: np.ndarray, a: float | np.ndarray,
                       b: float | np.ndarray) -> np.ndarray:
    """∫ u(σ) dσ over [a, b] for the piecewise-constant u(σ) = values[j] on [times[j], times[j+1]) (the
    last one held on; zero before times[0]). ``times`` (M,) ascending, ``values`` (M, N); zero if b ≤ a.

    Scalar a, b give (N,); arrays of P intervals give (P, N), all in one product:
    Σ_j (clip(t_{j+1}, a, b) − clip(t_j, a, b)) · values[j]."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = values.shape[1] if values.ndim == 2 else 0
    if len(times) == 0:
        return np.zeros((*a.shape, n))
    lo, hi = a[..., None], np.maximum(a, b)[..., None]         # b ≤ a: an empty interval
    ends = np.append(times[1:], np.inf)
    return (np.clip(ends, lo, hi) - np.clip(times, lo, hi)) @ values


def excitation_pattern(n_joints: int, steps: int, amplitude: float, seed: int) -> np.ndarray:
    """(steps, N) joint velocities: joint j in turn at ±amplitude for m frames then ∓ for m frames.

    m = max(1, steps // (2N)); the pattern repeats if steps > 2mN; the first sign of each joint is
    drawn from ``seed``.
    """
    m = max(1, steps // (2 * n_joints))
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=n_joints)
    out = np.zeros((steps, n_joints))
    for s in range(steps):
        j = (s // (2 * m)) % n_joints
        out[s, j] = amplitude * signs[j] * (1.0 if s % (2 * m) < m else -1.0)
    return out


class AdaptiveIBVS:
    """q̇ = −λ Ĵ⁺ (p − p*), Ĵ estimated online from (Δq, Δp) pairs (docs/servo-and-tracker.md).

    Call :meth:`set_goal` once, then :meth:`step` once per frame with the tracked features. While
    features are stale call :meth:`hold` instead: it returns zero and keeps Ĵ and the phase, and the
    gap is not used as a data pair.
    """

    def __init__(self, n_joints: int, n_features: int, settings: ServoSettings | None = None) -> None:
        if not (_int(n_joints) and n_joints >= 1):
            raise InvalidShape(f"n_joints {n_joints!r} must be a positive int")
        if not (_int(n_features) and n_features >= 2 and n_features % 2 == 0):
            raise InvalidShape(f"n_features {n_features!r} must be 2K, a positive even int")
        self.settings = settings if settings is not None else ServoSettings()
        if self.settings.excite_steps < 2 * n_joints:
            s = self.settings
            raise InvalidExcitation(f"excite_s {s.excite_s} ({s.excite_steps} frames) cannot excite {n_joints} "
                                    f"joints; raise it to at least {2 * n_joints * s.dt:.3g} s (2 frames per "
                                    "joint; 4 per joint is better)")
        self.n_joints, self.n_features = int(n_joints), int(n_features)
        self._pattern = excitation_pattern(self.n_joints, self.settings.excite_steps,
                                           self.settings.excite_amplitude, self.settings.seed)
        self._history = max(256, 4 * (self.settings.excite_steps + self.settings.window))
        self.reset()

    def reset(self) -> None:
        """Forget Ĵ, the data and the goal; the next goal starts with a fresh excitation."""
        self.jhat = np.zeros((self.n_features, self.n_joints))
        self._has_jhat = False
        self._rls_p = np.zeros((self.n_joints, self.n_joints))     # RLS: P, from each excitation's fit
        self._rls_p_max = 0.0
        self._exciting = True
        self._best_err = np.inf
        self._since_best = 0
        self._reexcites = 0
        self._hold_reason = ""
        self._excite_i = 0
        self._excite_gain = np.ones(self.n_joints)           # this excitation's per-joint factor on the pattern
        self._travel = np.zeros(self.n_joints)               # Σ q̇·dt servoing to this goal (the way it came)
        self._excite_dq: list[np.ndarray] = []
        self._excite_dp: list[np.ndarray] = []
        self._win_dq: deque[np.ndarray] = deque(maxlen=self.settings.window)
        self._win_dp: deque[np.ndarray] = deque(maxlen=self.settings.window)
        self._goal: np.ndarray | None = None
        self._excite_steady: list[bool] = []
        self._p_prev: np.ndarray | None = None
        self._q_prev: np.ndarray | None = None
        self._q_prev2: np.ndarray | None = None
        self._measured_prev = True                            # whether p_prev was measured (section "Pairs")
        self._converged = False
        self._above = 0                                       # steps in a row above the re-arm band
        self._excite_span: list[tuple[float, float]] = []   # (c_{k−1}, c_k) of timed pairs, NaN if untimed
        self._c_prev: float | None = None                     # capture time of the previous frame (camera clock)
        self._cmd_t: deque[float] = deque(maxlen=self._history)      # send times s_j (servo clock)
        self._cmd_v: deque[np.ndarray] = deque(maxlen=self._history)
        self._lat: deque[float] = deque(maxlen=self.settings.offset_window)   # r_k − c_k
        self._delay = float(self.settings.delay_s)
        self.stamp_fallbacks = 0

    @property
    def cond(self) -> float:
        """κ(Ĵ) = σ_max/σ_min; inf before Ĵ is estimated."""
        if not self._has_jhat:
            return float("inf")
        return float(np.linalg.cond(self.jhat))

    @property
    def phase(self) -> str:
        if self._hold_reason:
            return "hold"
        if self._exciting:
            return "excite"
        return "converged" if self._converged else "servo"

    @property
    def reason(self) -> str:
        """Why the servo holds at an unreachable goal (phase "hold"); empty otherwise."""
        return self._hold_reason

    @property
    def delay_s(self) -> float:
        """L̂ (s): the loop delay of the last fit (``delay_s`` before one)."""
        return self._delay

    @property
    def delay_at_bound(self) -> bool:
        """Whether L̂ sits at the top of the fit's grid (``max_delay_s``): the loop is slower than the grid."""
        s = self.settings
        return self._delay >= s.max_delay_s - 0.5 * s.delay_step_s

    @property
    def gain(self) -> float:
        """λ (1/s) in force: ``settings.gain``, else min(gain_per_frame/Δt, delay_margin/L̂) (section "Gain rule")."""
        s = self.settings
        if s.gain is not None:
            return float(s.gain)
        rate = s.gain_per_frame / s.dt
        return min(rate, s.delay_margin / self._delay) if self._delay > 0 else rate

    @property
    def kappa(self) -> float | None:
        """κ = m − L̂ (s): a frame captured at camera time c shows the commands sent up to c + κ (servo
        clock); None before a timed frame."""
        return min(self._lat) - self._delay if self._lat else None

    @property
    def reexcitations(self) -> int:
        """Re-excitations started for the current goal (at most ``max_reexcite``)."""
        return self._reexcites

    def set_goal(self, p_star: np.ndarray) -> None:
        """Set p* (2K,) and re-arm: leave "converged" and "hold", and refill the re-excitation budget.
        Ĵ and its data are kept (an unfinished excitation continues)."""
        self._goal = self._features(p_star, "p_star")
        self._converged, self._above = False, 0
        self._best_err, self._since_best = np.inf, 0
        self._reexcites, self._hold_reason = 0, ""
        self._travel = np.zeros(self.n_joints)

    def hold(self, t_now: float | None = None) -> np.ndarray:
        """Zero command, sent at servo time ``t_now`` (s) if given; Ĵ, phase and goal kept. The next step
        starts a fresh data pair."""
        self._p_prev = self._q_prev = self._q_prev2 = None
        self._c_prev = None
        zero = np.zeros(self.n_joints)
        if t_now is not None:
            self._record(t_now, zero)
        return zero

    def _record(self, t: float, qdot: np.ndarray) -> None:
        """Add a sent command to u(σ); a repeat of the command in force is not stored."""
        if self._cmd_t and t < self._cmd_t[-1]:
            t = self._cmd_t[-1]                     # the servo's clock never runs back inside u(σ)
        if self._cmd_v and np.array_equal(self._cmd_v[-1], qdot):
            return
        self._cmd_t.append(float(t))
        self._cmd_v.append(np.array(qdot, float))

    def _integral(self, a: float, b: float) -> np.ndarray:
        """∫ u(σ) dσ over [a, b] (servo clock)."""
        if not self._cmd_t:
            return np.zeros(self.n_joints)
        return integrate_commands(np.array(self._cmd_t), np.array(self._cmd_v), a, b)

    def _capture_time(self, t_capture: float | None, t_now: float | None) -> float | None:
        """Frame time c_k on the camera clock for a timed pair, or None (the q̇·Δt rule)."""
        if self.settings.timing != "stamps" or t_now is None:
            return None
        ok = t_capture is not None and bool(np.isfinite(t_capture)) and (
            self._c_prev is None or 0.0 < t_capture - self._c_prev <= self.settings.max_interval_s)
        if ok:
            self._lat.append(float(t_now - t_capture))
            return float(t_capture)
        self.stamp_fallbacks += 1
        if not self._lat:
            return None
        c = float(t_now) - min(self._lat)            # captured as if through the fastest pipeline
        return c if self._c_prev is None or c > self._c_prev else None

    def step(self, p: np.ndarray, t_capture: float | None = None, t_now: float | None = None,
             measured: bool | np.ndarray = True) -> ServoStep:
        """One control step from the current features p (2K,), captured at ``t_capture`` (s, camera
        clock) and stepped at ``t_now`` (s, servo clock: when the command is sent). Without times, or
        with ``timing = "dt"``, the pair uses Δq = q̇·dt. ``measured``: True, or a (2K,) mask of the rows
        whose keypoint was seen in the image; when not all were (the tracker predicted one under an
        occluder), only the seen rows steer, a pair with such a frame at either end is not data for Ĵ, and
        the frame does not count toward a stall (section "Data pairs and stamp timing")."""
        if self._goal is None:
            raise GoalNotSet("call set_goal(p_star) before step(p)")
        p = self._features(p, "p")
        s = self.settings
        c = self._capture_time(t_capture, t_now)
        new_pair = self._p_prev is not None and self._q_prev is not None
        seen = np.broadcast_to(np.asarray(measured, bool), (self.n_features,))
        all_seen = bool(seen.all())
        trusted = all_seen and self._measured_prev
        if new_pair:
            dp = p - self._p_prev
            timed = c is not None and self._c_prev is not None
            if timed:
                kappa = min(self._lat) - self._delay
                dq = self._integral(self._c_prev + kappa, c + kappa)
                span = (self._c_prev, c)
            else:
                dq, span = self._q_prev * s.dt, (np.nan, np.nan)
            if trusted:
                self._win_dq.append(dq)
                self._win_dp.append(dp)
            if self._exciting:
                steady = trusted and self._q_prev2 is not None and \
                    bool(np.array_equal(self._q_prev2, self._q_prev))
                self._excite_dq.append(dq)
                self._excite_dp.append(dp)
                self._excite_steady.append(steady)
                self._excite_span.append(span)
        self._c_prev = c
        e = p - self._goal
        err = float(np.linalg.norm(e))
        updated = saturated = fitted = False
        if self._exciting and self._excite_i >= s.excite_steps:
            self._fit_initial()
            fitted = not self._exciting
        if not self._exciting and not self._hold_reason:   # a hold is left only by set_goal or reset
            updated = self._adapt() if new_pair and trusted else False
            self._above = self._above + 1 if self._converged and err > s.rearm_factor * s.converge_px else 0
            if self._converged and self._above >= s.rearm_steps:
                self._converged, self._above = False, 0
                self._best_err, self._since_best = np.inf, 0
            elif not self._converged and err <= s.converge_px:
                self._converged = True
            if not self._converged and all_seen and self._stalled(err):
                if self._reexcites < s.max_reexcite:
                    self._reexcites += 1
                    self._exciting, self._excite_i = True, 0   # Ĵ is kept until the new fit replaces it
                    self._excite_gain = self._reexcite_gain(err)
                else:
                    self._hold_reason = (
                        f"goal not reached: ‖e‖ = {err:.2f} px has not fallen below 0.9× its best "
                        f"({self._best_err:.2f} px) for {s.stall_steps} steps after {self._reexcites} "
                        f"re-excitation(s) (max_reexcite = {s.max_reexcite}); holding until a new goal")
        if self._hold_reason:
            qdot = np.zeros(self.n_joints)
        elif self._exciting:
            qdot = self._pattern[self._excite_i] * self._excite_gain
            self._excite_i += 1
        else:
            if self._converged:
                qdot = np.zeros(self.n_joints)
            else:
                e_ctrl = e
                if s.predict_delay and c is not None and t_now is not None:
                    kappa = min(self._lat) - self._delay
                    e_ctrl = e + self.jhat @ self._integral(c + kappa, float(t_now))   # ê_k: motion in flight
                raw = -self.gain * (damped_pinv(self.jhat[seen], s.damping) @ e_ctrl[seen])
                qdot = saturate(raw, s.qdot_max)
                saturated = bool(np.max(np.abs(raw)) > s.qdot_max)
                self._travel += qdot * s.dt
        self._p_prev, self._q_prev, self._q_prev2 = p, qdot, self._q_prev
        self._measured_prev = all_seen
        if s.timing == "stamps" and t_now is not None:
            self._record(float(t_now), qdot)
        return ServoStep(qdot=qdot.copy(), phase=self.phase, error=e, error_px=err, cond=self.cond,
                         updated=updated, saturated=saturated, reason=self._hold_reason, fitted=fitted)

    def _fit_delay(self, dq: np.ndarray, dp: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """L̂ = argmin_L min_Ĵ ‖ΔQ(L) Ĵᵀ − ΔP‖ over the timed excitation pairs (untimed pairs keep their
        q̇·Δt); returns (ΔQ(L̂), steady mask at L̂), or None when no pair is timed."""
        s = self.settings
        span = np.array(self._excite_span, float).reshape(-1, 2)
        timed = np.isfinite(span).all(axis=1)
        if not timed.any() or not self._lat or not self._cmd_t:
            return None
        times, values = np.array(self._cmd_t), np.array(self._cmd_v)
        m = min(self._lat)
        delays = np.arange(0.0, s.max_delay_s + 0.5 * s.delay_step_s, s.delay_step_s)       # (D,)
        cands = np.repeat(dq[None], len(delays), axis=0)                                     # (D, P, N)
        shift = m - delays[:, None]
        cands[:, timed] = integrate_commands(times, values, span[timed, 0] + shift, span[timed, 1] + shift)
        full = np.linalg.matrix_rank(cands) == self.n_joints
        if not full.any():
            return None
        cands, delays = cands[full], delays[full]
        res = np.linalg.norm(cands @ (np.linalg.pinv(cands) @ dp) - dp, axis=(1, 2))   # ‖ΔQ(L) Ĵ(L)ᵀ − ΔP‖
        best = int(np.flatnonzero(res <= res.min() + 1e-12)[0])   # the shortest delay among equal fits
        self._delay, dq = float(delays[best]), cands[best]
        steady = np.array(self._excite_steady, bool)
        kappa = m - self._delay
        for i in np.flatnonzero(timed):   # one command in force over [a − Δt, b]: no change sent in it
            a, b = span[i] + kappa
            steady[i] = not bool(np.any((times > a - s.dt) & (times <= b)))
        return dq, steady

    def _fit_initial(self) -> None:
        """Ĵ = argmin ‖ΔQ Ĵᵀ − ΔP‖ over the excitation pairs (needs ΔQ of full column rank); with stamp
        timing the loop delay L̂ is fitted first."""
        dq = np.array(self._excite_dq).reshape(-1, self.n_joints)
        dp = np.array(self._excite_dp).reshape(-1, self.n_features)
        steady = np.array(self._excite_steady, bool)
        if len(dq):
            fitted = self._fit_delay(dq, dp)
            if fitted is not None:
                dq, steady = fitted
        if steady.any() and np.linalg.matrix_rank(dq[steady]) == self.n_joints:
            dq, dp = dq[steady], dp[steady]
        elif len(dq) == 0 or np.linalg.matrix_rank(dq) < self.n_joints:
            self._excite_i = 0  # holds swallowed a joint's pairs: run the pattern again (data kept)
            return
        self.jhat = np.linalg.lstsq(dq, dp, rcond=None)[0].T
        self._rls_p = np.linalg.pinv(dq.T @ dq)
        self._rls_p_max = float(np.linalg.eigvalsh(self._rls_p)[-1])
        self._has_jhat = True
        self._exciting = False
        self._best_err, self._since_best = np.inf, 0
        self._excite_dq, self._excite_dp, self._excite_steady, self._excite_span = [], [], [], []
        self._win_dq.clear()  # the window restarts with servo pairs: the excitation's sign changes
        self._win_dp.clear()  # are already weighed out of the fit above

    def _reexcite_gain(self, err: float) -> np.ndarray:
        """(N,) the factor on each joint's column of the pattern for a re-excitation (section "Re-excitation
        and unreachable goal"). Its size: the leg (±a for m frames) that moves the features by ‖e‖ as Ĵ
        predicts it, as a share of a within [``reexcite_floor``, q̇_max/a], so that a joint the camera sees
        weakly is moved further and its column is fitted as well as the others. Its sign: each joint's
        first leg goes back the way the servo has moved that joint toward this goal (ground the arm has
        just crossed), never on past the goal."""
        s = self.settings
        leg = s.excite_amplitude * s.dt * max(1, s.excite_steps // (2 * self.n_joints))
        swing = leg * np.linalg.norm(self.jhat, axis=0)
        want = np.divide(err, swing, out=np.ones(self.n_joints), where=swing > 0)
        share = np.clip(want, s.reexcite_floor, s.qdot_max / s.excite_amplitude)
        first = np.sign(self._pattern[np.argmax(self._pattern != 0, axis=0), np.arange(self.n_joints)])
        back = np.where(self._travel == 0, first, -np.sign(self._travel))
        return share * back * first

    def _stalled(self, err: float) -> bool:
        """True when ‖e‖ > stall_px has not fallen below 0.9× its best for stall_steps steps."""
        s = self.settings
        if err < 0.9 * self._best_err:
            self._best_err, self._since_best = err, 0
            return False
        self._since_best += 1
        return s.stall_steps > 0 and self._since_best >= s.stall_steps and err > s.stall_px

    def _adapt(self) -> bool:
        s = self.settings
        if not self._win_dq:
            return False
        if s.update == "rls":
            dq, dp = self._win_dq[-1], self._win_dp[-1]
            if np.linalg.norm(dq) < s.min_excitation * s.excite_amplitude * s.dt:
                return False
            self.jhat, self._rls_p = rls_update(self.jhat, self._rls_p, dq, dp, float(np.exp(-s.dt / s.window_s)),
                                                self._rls_p_max)
            return True
        dq, dp = np.array(self._win_dq), np.array(self._win_dp)
        if np.max(np.linalg.norm(dq, axis=1)) < s.min_excitation * s.excite_amplitude * s.dt:
            return False
        floor = s.window * (s.excite_amplitude * s.dt) ** 2
        self.jhat = jacobian_update(self.jhat, dq, dp, s.gamma, floor)
        return True

    def _features(self, v: np.ndarray, name: str) -> np.ndarray:
        v = np.asarray(v, float).reshape(-1)
        if v.shape != (self.n_features,):
            raise InvalidShape(f"{name}: {v.shape[0]} values, expected 2K = {self.n_features}")
        if not np.isfinite(v).all():
            raise InvalidShape(f"{name}: NaN or inf; hold() instead of stepping on missing features")
        return v
