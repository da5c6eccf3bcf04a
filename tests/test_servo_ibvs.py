"""Tests for services.servo.ibvs: the update step, the inverse, saturation, and closed-loop convergence
against a nonlinear numpy plant (a 3-link arm seen by a pinhole camera, one-frame delay, ±0.3 px noise)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.servo.ibvs import (
    AdaptiveIBVS,
    GoalNotSet,
    InvalidDamping,
    InvalidExcitation,
    InvalidGain,
    InvalidGamma,
    InvalidSeed,
    InvalidShape,
    InvalidThreshold,
    InvalidTimestep,
    InvalidTiming,
    InvalidVelocityLimit,
    InvalidWindow,
    ServoSettings,
    damped_pinv,
    excitation_pattern,
    integrate_commands,
    jacobian_update,
    rls_update,
    saturate,
)

# --- the plant: 3 pitch joints in the x-z plane (optionally a base yaw first), 5 points, pinhole camera


FOCAL, CENTRE, DEPTH, CAM_X, CAM_Z = 500.0, 240.0, 1.5, 0.3, 0.35
LINKS = (0.30, 0.25, 0.20)


def project(q: np.ndarray) -> np.ndarray:
    """Features p (10,) px of the 5 points (mid link 1, joint 2, mid link 2, joint 3, tip).

    Three entries: a planar arm facing the camera. Four: q[0] is a base yaw about the vertical axis,
    which moves the points out of the plane (toward or away from the camera)."""
    q = np.asarray(q, float)
    yaw, pitch = (q[0], q[1:]) if len(q) == 4 else (0.0, q)
    x, z, a = 0.0, 0.1, 0.0
    pts = []
    for i, (length, qi) in enumerate(zip(LINKS, pitch)):
        a += qi
        if i < 2:
            pts.append((x + 0.5 * length * np.cos(a), z + 0.5 * length * np.sin(a)))
        x, z = x + length * np.cos(a), z + length * np.sin(a)
        pts.append((x, z))
    r, h = np.array(pts).T
    wx, wy, wz = r * np.cos(yaw), r * np.sin(yaw), h
    depth = wy + DEPTH
    return np.stack([CENTRE + FOCAL * (wx - CAM_X) / depth, CENTRE - FOCAL * (wz - CAM_Z) / depth], 1).ravel()


def plant_jacobian(q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    q = np.asarray(q, float)
    return np.stack([(project(q + h * e) - project(q - h * e)) / (2 * h) for e in np.eye(len(q))], 1)


def sample_start_goal(rng: np.random.Generator, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """A start and a goal pose whose features are 40 to 200 px apart (‖p(goal) − p(start)‖)."""
    while True:
        q0 = np.array([rng.uniform(0.4, 1.3), rng.uniform(-1.4, -0.4), rng.uniform(-1.2, 0.2)])
        dq = rng.uniform(-0.5, 0.5, 3)
        if n_joints == 4:
            q0, dq = np.r_[rng.uniform(0.2, 0.5), q0], np.r_[rng.uniform(-0.2, 0.2), dq]
        if 40.0 <= np.linalg.norm(project(q0 + dq) - project(q0)) <= 200.0:
            return q0, q0 + dq


def overshoot_pct(traj: np.ndarray, goal: np.ndarray) -> float:
    """The overshoot of docs/protocol.md, "Metrics": mean over coordinates with |Δ| > 10 px of
    max(0, max_t (s−s0)/Δ − 1)·100."""
    s0 = traj[0]
    delta = goal - s0
    m = np.abs(delta) > 10.0
    return float(np.mean(np.maximum(0.0, ((traj[:, m] - s0[m]) / delta[m]).max(0) - 1.0)) * 100.0)


def closed_loop(q0: np.ndarray, q1: np.ndarray, seed: int, settings: ServoSettings | None = None,
                steps: int = 150, extra_latency: float = 0.0) -> dict:
    """Run the servo on the plant. The command issued at step k moves the arm during frame k, so it
    shows in p at step k+1 (one-frame delay); ``extra_latency`` (0..1) of each frame still runs
    the previous command. Noise ±0.3 px uniform on every feature."""
    rng = np.random.default_rng(seed)
    settings = settings or ServoSettings()
    ctrl = AdaptiveIBVS(len(q0), 10, settings)
    goal = project(q1)
    ctrl.set_goal(goal)
    q, prev = q0.astype(float), np.zeros(len(q0))
    truth, converged_at, servo_at = [], None, None
    for k in range(steps):
        s = project(q)
        truth.append(s)
        out = ctrl.step(s + rng.uniform(-0.3, 0.3, s.shape))
        assert np.all(np.abs(out.qdot) <= settings.qdot_max + 1e-12)
        if out.phase != "excite" and servo_at is None:
            servo_at = k
        if out.phase == "converged":
            converged_at = k
            break
        q = q + settings.dt * (extra_latency * prev + (1 - extra_latency) * out.qdot)
        prev = out.qdot
    traj = np.array(truth)
    return {"converged_at": converged_at, "servo_at": servo_at, "final_px": float(np.linalg.norm(project(q) - goal)),
            "overshoot": overshoot_pct(traj[servo_at:], goal), "ctrl": ctrl, "q": q}


# --- unit tests


@pytest.mark.parametrize("seed", range(3))
def test_the_windowed_update_pulls_a_wrong_estimate_to_the_plant_jacobian(seed: int) -> None:
    """After excitation Ĵ is replaced by a wrong one (40-70 % off); servoing to ten goals in turn, the
    window updates alone (no re-excitation) must bring Ĵ to the plant's Jacobian. The plant here is
    the test arm linearised at a pose, p = p(q0) + J (q − q0) with J its true Jacobian, ±0.3 px noise."""
    rng = np.random.default_rng(seed)
    q0 = np.array([0.8, -0.9, -0.4])
    j_true, p0 = plant_jacobian(q0), project(q0)
    s = ServoSettings(stall_s=0)
    ctrl = AdaptiveIBVS(3, 10, s)

    def features(dq: np.ndarray) -> np.ndarray:
        return p0 + j_true @ dq + rng.uniform(-0.3, 0.3, 10)

    def rel_err() -> float:
        return float(np.linalg.norm(ctrl.jhat - j_true) / np.linalg.norm(j_true))

    dq = np.zeros(3)
    ctrl.set_goal(p0)
    while ctrl.phase == "excite":
        dq = dq + s.dt * ctrl.step(features(dq)).qdot
    assert rel_err() < 0.1                                    # the excitation's fit
    ctrl.jhat = j_true @ (np.eye(3) + rng.choice([-1.0, 1.0], (3, 3)) * rng.uniform(0.2, 0.4, (3, 3)))
    start = rel_err()
    assert start > 0.35
    errors = []
    for _ in range(10):
        goal = dq + rng.uniform(-0.25, 0.25, 3)
        ctrl.set_goal(p0 + j_true @ goal)
        for _ in range(100):
            out = ctrl.step(features(dq))
            dq = dq + s.dt * out.qdot
            if out.phase == "converged":
                break
        assert out.phase == "converged", f"goal {len(errors)} not reached; Ĵ error {rel_err():.3f}"
        errors.append(rel_err())
    assert errors[-1] <= 0.1 and errors[-1] <= start / 4, (start, np.round(errors, 3))


def test_jacobian_update_reduces_the_window_residual() -> None:
    rng = np.random.default_rng(0)
    j_true = rng.normal(0, 200, (10, 3))
    j = j_true + rng.normal(0, 100, (10, 3))
    dq = rng.normal(0, 0.02, (10, 3))
    dp = dq @ j_true.T + rng.normal(0, 0.2, (10, 10))
    before = np.linalg.norm(dq @ j.T - dp)
    for gamma in (0.2, 0.5, 1.0, 1.9):
        after = np.linalg.norm(dq @ jacobian_update(j, dq, dp, gamma).T - dp)
        assert after < before
    # repeated steps converge to the least-squares fit
    jj = j
    for _ in range(2000):
        jj = jacobian_update(jj, dq, dp, 1.0)
    np.testing.assert_allclose(jj, np.linalg.lstsq(dq, dp, rcond=None)[0].T, atol=1e-6)
    # no excitation: no change
    np.testing.assert_array_equal(jacobian_update(j, np.zeros((5, 3)), rng.normal(size=(5, 10)), 0.5), j)


def test_jacobian_update_is_a_descent_step_with_the_sign_the_paper_misprints() -> None:
    j_true = np.array([[100.0, 0.0], [0.0, 50.0]])
    dq = np.array([[0.01, 0.0], [0.0, 0.01]])
    dp = dq @ j_true.T
    j = jacobian_update(np.zeros((2, 2)), dq, dp, 1.0)
    np.testing.assert_allclose(j, j_true, atol=1e-9)


def test_damped_pinv_equals_pinv_when_mu_is_zero() -> None:
    rng = np.random.default_rng(1)
    j = rng.normal(0, 100, (10, 4))
    np.testing.assert_allclose(damped_pinv(j, 0.0), np.linalg.pinv(j), atol=1e-12)
    mu = 30.0
    u, s, vt = np.linalg.svd(j, full_matrices=False)
    np.testing.assert_allclose(damped_pinv(j, mu), vt.T @ np.diag(s / (s**2 + mu**2)) @ u.T, atol=1e-12)


def test_saturation_keeps_direction() -> None:
    v = np.array([2.0, -0.5, 1.0])
    out = saturate(v, 0.5)
    assert np.max(np.abs(out)) == pytest.approx(0.5)
    np.testing.assert_allclose(out / np.linalg.norm(out), v / np.linalg.norm(v))
    small = np.array([0.1, -0.2])
    np.testing.assert_array_equal(saturate(small, 0.5), small)


def test_excitation_pattern_returns_to_start_and_excites_every_joint() -> None:
    for n in (2, 3, 4):
        pat = excitation_pattern(n, 24, 0.2, seed=3)
        assert pat.shape == (24, n)
        np.testing.assert_allclose(pat.sum(0), 0.0, atol=1e-12)
        assert np.linalg.matrix_rank(pat) == n
        assert ((pat != 0).sum(1) <= 1).all()          # one joint at a time
        assert np.abs(pat).max() == pytest.approx(0.2)


@pytest.mark.parametrize("latency", [0.0, 0.5, 1.0])
def test_excitation_identifies_a_linear_plant_even_with_extra_latency(latency: float) -> None:
    """Steady pairs only: the initial Ĵ is exact for a linear plant with up to a frame of extra lag."""
    rng = np.random.default_rng(4)
    j_true = rng.normal(0, 200, (6, 3))
    settings = ServoSettings()
    ctrl = AdaptiveIBVS(3, 6, settings)
    ctrl.set_goal(np.zeros(6))
    p, prev = np.full(6, 100.0), np.zeros(3)
    while True:
        out = ctrl.step(p)
        if out.phase != "excite":
            break
        p = p + j_true @ (settings.dt * (latency * prev + (1 - latency) * out.qdot))
        prev = out.qdot
    np.testing.assert_allclose(ctrl.jhat, j_true, rtol=1e-9, atol=1e-9)
    assert np.isfinite(ctrl.cond)


# --- closed loop on the nonlinear plant


@pytest.mark.parametrize("seed", range(5))
def test_closed_loop_converges_on_the_planar_3_link_arm(seed: int) -> None:
    q0, q1 = sample_start_goal(np.random.default_rng(seed), 3)
    r = closed_loop(q0, q1, seed=100 + seed)
    assert r["converged_at"] is not None and r["converged_at"] <= 80, r
    assert r["final_px"] <= 2.5
    assert r["overshoot"] <= 10.0


@pytest.mark.parametrize("seed", range(3))
def test_closed_loop_converges_with_an_out_of_plane_base_joint(seed: int) -> None:
    q0, q1 = sample_start_goal(np.random.default_rng(50 + seed), 4)
    r = closed_loop(q0, q1, seed=200 + seed)
    assert r["converged_at"] is not None and r["converged_at"] <= 80, r
    assert r["final_px"] <= 2.5
    assert r["overshoot"] <= 10.0


def test_closed_loop_tolerates_a_frame_of_extra_latency() -> None:
    q0, q1 = sample_start_goal(np.random.default_rng(7), 3)
    r = closed_loop(q0, q1, seed=7, extra_latency=1.0)
    assert r["converged_at"] is not None and r["converged_at"] <= 100, r
    assert r["overshoot"] <= 15.0


@pytest.mark.parametrize("seed", range(3))
def test_settings_in_seconds_and_the_default_gain_converge_sooner_at_30_hz(seed: int) -> None:
    """Durations are in seconds: at 30 Hz the excitation swings each joint as far as at 10 Hz; the default
    gain keeps λΔt = 0.2, so the servo phase (after the excitation's 2.4 s, the same at both rates) is
    shorter at 30 Hz; a fixed λ (1/s) takes the seconds its discrete decay predicts: e falls by (1 − λΔt) a frame,
    a rate of −ln(1 − λΔt)/Δt per second, 7.6 % slower at 30 Hz than at 10 Hz for λ = 2 (within one frame)."""
    q0, q1 = sample_start_goal(np.random.default_rng(seed), 3)
    seconds = {}
    for hz in (10, 30):
        s = ServoSettings(dt=1.0 / hz)
        assert s.excite_steps == 24 * hz // 10 and s.window == hz and s.stall_steps == 2 * hz
        swing = np.abs(np.cumsum(excitation_pattern(3, s.excite_steps, s.excite_amplitude, 0), 0) * s.dt).max(0)
        np.testing.assert_allclose(swing, 0.4 * s.excite_amplitude, rtol=1e-9)   # a·E·Δt/2N = a·2.4/6 rad
        for gain in (None, 2.0):
            r = closed_loop(q0, q1, seed=300 + seed, settings=replace(s, gain=gain), steps=15 * hz)
            assert r["converged_at"] is not None and r["final_px"] <= 2.5, (hz, gain, r)
            assert r["overshoot"] <= 10.0, (hz, gain, r)
            seconds[hz, gain] = (r["converged_at"] - r["servo_at"]) * s.dt
    assert seconds[30, None] <= 0.7 * seconds[10, None], seconds
    rate = {hz: -np.log(1.0 - 2.0 / hz) * hz for hz in (10, 30)}          # 1/s, the discrete decay at λ = 2
    assert seconds[30, 2.0] <= seconds[10, 2.0] * rate[10] / rate[30] + 1.0 / 30, seconds


def test_the_estimate_points_the_right_way_after_excitation() -> None:
    q0, q1 = sample_start_goal(np.random.default_rng(3), 3)
    ctrl = AdaptiveIBVS(3, 10, ServoSettings())
    ctrl.set_goal(project(q1))
    rng = np.random.default_rng(3)
    q = q0.copy()
    while ctrl.phase == "excite":
        out = ctrl.step(project(q) + rng.uniform(-0.3, 0.3, 10))
        q = q + 0.1 * out.qdot
    j = plant_jacobian(q0)
    assert np.linalg.norm(ctrl.jhat - j) / np.linalg.norm(j) < 0.15


# --- phases, hold, validation


def test_converged_commands_zero_and_rearms_when_the_error_grows() -> None:
    s = ServoSettings(excite_s=0.4)
    ctrl = AdaptiveIBVS(2, 4, s)
    j = np.array([[100.0, 0.0], [0.0, 100.0], [50.0, 50.0], [0.0, 80.0]])
    goal = np.array([10.0, 20.0, 30.0, 40.0])
    ctrl.set_goal(goal)
    q = np.zeros(2)
    for _ in range(60):
        out = ctrl.step(goal + j @ (q - np.array([0.2, -0.1])))
        q = q + s.dt * out.qdot
    assert out.phase == "converged" and not out.qdot.any() and out.error_px <= s.converge_px
    # a small disturbance inside the hysteresis band keeps it converged; a bigger one shorter than rearm_s
    # (a passing occluder) leaves the arm still; one that lasts rearm_s re-arms
    assert ctrl.step(goal + np.array([2.5, 0.0, 0.0, 0.0])).phase == "converged"
    spike = goal + np.array([10.0, 0.0, 0.0, 0.0])
    for _ in range(s.rearm_steps - 1):
        out = ctrl.step(spike)
        assert out.phase == "converged" and not out.qdot.any()
    assert ctrl.step(goal).phase == "converged"                  # the spike ends: the count starts over
    for _ in range(s.rearm_steps - 1):
        assert ctrl.step(spike).phase == "converged"
    out2 = ctrl.step(spike)
    assert s.rearm_steps == 5 and out2.phase == "servo" and out2.qdot.any()
    # set_goal re-arms from converged too
    ctrl.step(goal)
    ctrl.set_goal(goal + 50.0)
    assert ctrl.step(goal).phase == "servo"


def test_a_stall_triggers_a_fresh_excitation_and_the_loop_recovers() -> None:
    """The arm is blocked for a while (commands have no effect): the error stops falling, the servo
    re-excites after ``stall_steps``, and converges once the arm moves again."""
    s = ServoSettings()
    j = np.array([[100.0, 0.0], [0.0, 100.0], [50.0, 50.0], [0.0, 80.0]])
    ctrl = AdaptiveIBVS(2, 4, s)
    goal = np.zeros(4)
    ctrl.set_goal(goal)
    q = np.array([0.4, -0.3])
    phases = []
    for k in range(150):
        out = ctrl.step(j @ q)
        phases.append(out.phase)
        if not 26 <= k < 60:
            q = q + s.dt * out.qdot
    first_servo = phases.index("servo")
    assert "excite" in phases[first_servo:first_servo + s.stall_steps + 15]
    assert phases[-1] == "converged"


@pytest.mark.parametrize("seed", range(4))
def test_a_re_excitation_near_the_goal_probes_back_toward_the_start_never_past_the_goal(seed: int) -> None:
    """The arm is blocked 8 px from the goal until the servo re-excites: each joint's first leg moves the
    features back along the way they came (their progress toward the goal never beyond where they
    stalled, but for noise), whatever the excitation's own signs (``seed``); a joint the camera sees
    weakly is moved further than a strong one; the loop then converges."""
    s = ServoSettings(seed=seed)
    j = np.array([[100.0, 0.0], [0.0, 30.0], [50.0, 10.0], [0.0, 20.0]])   # joint 1 weakly seen
    ctrl = AdaptiveIBVS(2, 4, s)
    rng = np.random.default_rng(seed)
    ctrl.set_goal(np.zeros(4))
    q = np.array([0.4, -0.9])
    start = j @ q
    u = -start / np.linalg.norm(start)                 # the direction from the start to the goal
    blocked, stall_progress, probe, phases = False, None, [], []
    for _ in range(300):
        p = j @ q + rng.uniform(-0.3, 0.3, 4)
        out = ctrl.step(p)
        phases.append(out.phase)
        if phases.count("servo") and out.phase == "servo" and out.error_px < 8.0 and stall_progress is None:
            blocked, stall_progress = True, float((p - start) @ u)
        if out.phase == "excite" and stall_progress is not None:
            blocked = False
            probe.append((float((p - start) @ u), out.qdot))
        if not blocked:
            q = q + s.dt * out.qdot
        if out.phase == "converged":
            break
    assert probe, "the blocked arm never stalled into a re-excitation"
    assert max(a for a, _ in probe) <= stall_progress + 1.0, (stall_progress, [round(a, 1) for a, _ in probe])
    amplitudes = np.max(np.abs([dq for _, dq in probe]), axis=0)
    assert amplitudes[1] > amplitudes[0] >= s.excite_amplitude - 1e-12   # the weak joint moved further
    assert phases[-1] == "converged"


def test_frames_with_a_predicted_control_keypoint_neither_teach_jhat_nor_count_toward_a_stall() -> None:
    """An occluder hides a keypoint and the tracker's guess for it wanders (here: 30 px off): the servo still
    steers on it, but no pair with such a frame at either end changes Ĵ, and a long run of such frames
    starts no re-excitation; the same frames marked measured do both."""
    s = ServoSettings()
    j = np.array([[100.0, 0.0], [0.0, 100.0], [50.0, 50.0], [0.0, 80.0]])
    guess = np.array([30.0, 0.0, 0.0, 0.0])

    def run(measured: bool) -> tuple[float, list[str]]:
        ctrl = AdaptiveIBVS(2, 4, s)
        ctrl.set_goal(np.zeros(4))
        q = np.array([0.4, -0.3])
        while ctrl.phase == "excite":
            q = q + s.dt * ctrl.step(j @ q).qdot
        before, phases = ctrl.jhat.copy(), []
        for k in range(3 * s.stall_steps):              # the arm blocked, the guess off: the error flat
            phases.append(ctrl.step(j @ q + guess * (k % 2), measured=measured).phase)
        return float(np.abs(ctrl.jhat - before).max()), phases

    change, phases = run(measured=False)
    assert change == 0.0 and "excite" not in phases
    change, phases = run(measured=True)
    assert change > 1.0 and "excite" in phases


@pytest.mark.parametrize("guess", [0.0, 25.0, -60.0])
def test_the_command_does_not_depend_on_the_guess_for_an_unseen_keypoint(guess: float) -> None:
    """Rows of a control keypoint that was not measured do not steer: whatever the tracker guesses for it,
    the servo sends the command that the seen rows alone give, −λ (Ĵ_seen)⁺ e_seen."""
    s = ServoSettings()
    j = np.array([[100.0, 0.0], [0.0, 100.0], [50.0, 50.0], [0.0, 80.0], [30.0, -20.0], [-10.0, 60.0]])
    seen = np.array([True, True, True, True, False, False])
    commands = []
    for g in (0.0, guess):
        ctrl = AdaptiveIBVS(2, 6, s)
        ctrl.set_goal(np.zeros(6))
        q = np.array([0.4, -0.3])
        while ctrl.phase == "excite":
            q = q + s.dt * ctrl.step(j @ q).qdot
        p = j @ q + np.where(seen, 0.0, g)
        out = ctrl.step(p, measured=seen)
        commands.append(out.qdot)
        expected = -ctrl.gain * damped_pinv(ctrl.jhat[seen], s.damping) @ (p - ctrl._goal)[seen]
        np.testing.assert_allclose(out.qdot, saturate(expected, s.qdot_max), atol=1e-12)
    np.testing.assert_array_equal(commands[0], commands[1])


def _unreachable_goal() -> tuple[np.ndarray, np.ndarray, float]:
    """A start pose and a goal the 3-link plant cannot reach: the features of a reachable pose with every
    point moved 10 px sideways (the base is fixed, so the arm cannot translate). Also the least ‖e‖ any
    pose gives, found by Gauss-Newton from the reachable pose."""
    q0, q1 = sample_start_goal(np.random.default_rng(4), 3)
    goal = project(q1) + np.tile([10.0, 0.0], 5)
    q = q1.copy()
    for _ in range(50):
        q = q - np.linalg.lstsq(plant_jacobian(q), project(q) - goal, rcond=None)[0]
    return q0, goal, float(np.linalg.norm(project(q) - goal))


def test_a_goal_the_loop_cannot_reach_ends_in_a_hold_after_at_most_max_reexcite_kicks() -> None:
    """The law of the docstring's "Unreachable goal": the error stalls above stall_px, the servo
    re-excites at most ``max_reexcite`` times, then holds (q̇ = 0, phase "hold", a reason) for good: no
    periodic kick. A new goal re-arms it, and a reachable one is then reached."""
    q0, goal, least = _unreachable_goal()
    s = ServoSettings()
    assert least > s.stall_px                           # no pose gets ‖e‖ under stall_px: unreachable
    rng = np.random.default_rng(0)
    ctrl = AdaptiveIBVS(3, 10, s)
    ctrl.set_goal(goal)
    q, phases, qdots = q0.copy(), [], []
    for _ in range(600):
        out = ctrl.step(project(q) + rng.uniform(-0.3, 0.3, 10))
        phases.append(out.phase)
        qdots.append(out.qdot)
        q = q + s.dt * out.qdot
    excitations = sum(1 for a, b in zip(phases, phases[1:]) if b == "excite" and a != "excite")
    assert excitations == s.max_reexcite == ctrl.reexcitations
    held = phases.index("hold")
    assert held < 300 and set(phases[held:]) == {"hold"}          # held early, and for good
    assert not np.any(qdots[held:])                                 # holding still
    assert "goal not reached" in out.reason and f"{s.max_reexcite} re-excitation" in out.reason
    assert ctrl.phase == "hold" and ctrl.reason == out.reason
    assert out.error_px >= least - 1.0                               # it did get close to the best it can
    # a new (reachable) goal re-arms the loop and the budget
    ctrl.set_goal(project(q0))
    assert ctrl.phase != "hold" and ctrl.reason == "" and ctrl.reexcitations == 0
    for _ in range(150):
        out = ctrl.step(project(q) + rng.uniform(-0.3, 0.3, 10))
        q = q + s.dt * out.qdot
        if out.phase == "converged":
            break
    assert out.phase == "converged" and out.reason == ""


@pytest.mark.parametrize("budget", [0, 1, 3])
def test_a_blocked_arm_gets_exactly_max_reexcite_kicks_then_holds(budget: int) -> None:
    """Commands have no effect at all (the arm is blocked): max_reexcite re-excitations, then a hold."""
    s = ServoSettings(max_reexcite=budget)
    j = np.array([[100.0, 0.0], [0.0, 100.0], [50.0, 50.0], [0.0, 80.0]])
    ctrl = AdaptiveIBVS(2, 4, s)
    ctrl.set_goal(np.zeros(4))
    q = np.array([0.4, -0.3])
    phases = []
    for k in range(400):
        out = ctrl.step(j @ q)
        phases.append(out.phase)
        if k < s.excite_steps:                  # the first excitation moves it, so Ĵ is identified
            q = q + s.dt * out.qdot
    starts = [k for k in range(1, len(phases)) if phases[k] == "excite" and phases[k - 1] != "excite"]
    assert len(starts) == budget
    held = phases.index("hold")
    assert set(phases[held:]) == {"hold"} and not out.qdot.any()
    # the hold follows the last excitation's fit by one stall period
    last = starts[-1] + s.excite_steps if starts else s.excite_steps
    assert held <= last + s.stall_steps + 2


def test_hold_returns_zero_keeps_state_and_skips_the_gap_pair() -> None:
    s = ServoSettings(excite_s=0.4)
    ctrl = AdaptiveIBVS(2, 4, s)
    j = np.array([[100.0, 0.0], [0.0, 100.0], [50.0, 50.0], [0.0, 80.0]])
    ctrl.set_goal(np.zeros(4))
    q = np.array([0.3, 0.2])
    for _ in range(8):
        out = ctrl.step(j @ q)
        q = q + s.dt * out.qdot
    jhat, phase = ctrl.jhat.copy(), ctrl.phase
    assert not ctrl.hold().any() and ctrl.hold().shape == (2,)
    assert ctrl.phase == phase
    np.testing.assert_array_equal(ctrl.jhat, jhat)
    q = q + np.array([0.2, -0.2])       # the arm drifted while held: must not become a data pair
    ctrl.step(j @ q)
    np.testing.assert_array_equal(ctrl.jhat, jhat)


def test_step_before_goal_and_wrong_shapes_raise() -> None:
    ctrl = AdaptiveIBVS(3, 10, ServoSettings())
    with pytest.raises(GoalNotSet):
        ctrl.step(np.zeros(10))
    with pytest.raises(InvalidShape):
        ctrl.set_goal(np.zeros(8))
    ctrl.set_goal(np.zeros(10))
    with pytest.raises(InvalidShape):
        ctrl.step(np.full(10, np.nan))
    with pytest.raises(InvalidShape):
        AdaptiveIBVS(3, 9, ServoSettings())
    with pytest.raises(InvalidExcitation):
        AdaptiveIBVS(4, 10, ServoSettings(excite_s=0.6))
    assert ctrl.cond == float("inf") and not ctrl.jhat.any()


@pytest.mark.parametrize("kwargs, error", [
    ({"gain": 0.0}, InvalidGain),
    ({"gain": 12.0}, InvalidGain),              # gain·dt ≥ 1
    ({"window_s": 0.0}, InvalidWindow),
    ({"window_s": 0.05}, InvalidWindow),          # shorter than one frame at dt = 0.1
    ({"window_s": float("nan")}, InvalidWindow),
    ({"gamma": 2.0}, InvalidGamma),
    ({"gamma": 0.0}, InvalidGamma),
    ({"update": "broyden"}, InvalidWindow),
    ({"damping": -1.0}, InvalidDamping),
    ({"qdot_max": 0.0}, InvalidVelocityLimit),
    ({"dt": -0.1}, InvalidTimestep),
    ({"excite_s": 0.1}, InvalidExcitation),       # one frame at dt = 0.1
    ({"stall_s": -1.0}, InvalidThreshold),
    ({"excite_amplitude": 0.0}, InvalidExcitation),
    ({"excite_amplitude": 1.0, "qdot_max": 0.5}, InvalidExcitation),
    ({"min_excitation": 0.0}, InvalidExcitation),
    ({"converge_px": 0.0}, InvalidThreshold),
    ({"rearm_factor": 0.5}, InvalidThreshold),
    ({"rearm_s": -1.0}, InvalidThreshold),
    ({"max_reexcite": -1}, InvalidThreshold),
    ({"reexcite_floor": 0.0}, InvalidExcitation),
    ({"reexcite_floor": 3.0}, InvalidExcitation),
    ({"max_reexcite": 1.5}, InvalidThreshold),
    ({"seed": -1}, InvalidSeed),
    ({"seed": 1.5}, InvalidSeed),
    ({"timing": "wall"}, InvalidTiming),
    ({"delay_s": 0.7}, InvalidTiming),            # above max_delay_s (0.6)
    ({"max_delay_s": -0.1}, InvalidTiming),
    ({"delay_step_s": 0.0}, InvalidTiming),
    ({"max_interval_s": 0.0}, InvalidTiming),
    ({"offset_window": 0}, InvalidTiming),
])
def test_bad_settings_raise(kwargs: dict, error: type[Exception]) -> None:
    with pytest.raises(error):
        ServoSettings(**kwargs)


# --- stamp timing


def test_integrate_commands_is_the_integral_of_the_piecewise_constant_history() -> None:
    times = np.array([1.0, 2.0, 2.5])
    values = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 0.0]])
    np.testing.assert_allclose(integrate_commands(times, values, 0.0, 1.5), [0.5, 0.0])   # zero before 1.0
    np.testing.assert_allclose(integrate_commands(times, values, 1.5, 3.0), [0.5 - 0.5, 1.0])
    np.testing.assert_allclose(integrate_commands(times, values, 3.0, 2.0), [0.0, 0.0])
    # many intervals at once (the delay fit's batch): each row is its own scalar integral
    rng = np.random.default_rng(0)
    a = rng.uniform(0.0, 3.5, (4, 6))
    b = a + rng.uniform(-0.5, 1.5, a.shape)
    batch = integrate_commands(times, values, a, b)
    assert batch.shape == (4, 6, 2)
    for i, j in np.ndindex(a.shape):
        np.testing.assert_allclose(batch[i, j], integrate_commands(times, values, a[i, j], b[i, j]), atol=1e-12)
    assert integrate_commands(times[:0], values[:0], a, b).shape == (4, 6, 2)


def timed_loop(j_true: np.ndarray, settings: ServoSettings, *, drop_every: int = 0, jitter: float = 0.0,
               offset: float = 0.2, pipeline: float = 0.02, latency: float = 0.04, steps: int = 200,
               seed: int = 0, until_fit: bool = False) -> tuple[AdaptiveIBVS, list[str], np.ndarray]:
    """A linear plant p = p0 + J q; frames captured every 0.1·(1 ± jitter) s (camera clock), every
    ``drop_every``-th one lost; the servo (its clock ``offset`` s ahead) steps ``pipeline`` s after each
    capture, and its command moves the arm ``latency`` s after it is sent. Exact, noise free. Returns the
    servo, its phases and the features seen."""
    rng = np.random.default_rng(seed)
    n = j_true.shape[1]
    ctrl = AdaptiveIBVS(n, j_true.shape[0], settings)
    p0 = np.full(j_true.shape[0], 100.0)
    ctrl.set_goal(p0 + j_true @ np.linspace(0.1, -0.1, n))
    arm_t, arm_v = [], []          # the arm's velocity history, true time
    t, phases, seen = 1.7e9, [], []
    for k in range(steps):
        t += 0.1 * (1 + rng.uniform(-jitter, jitter)) if jitter else 0.1
        if drop_every and k % drop_every == drop_every - 1:
            continue
        q = integrate_commands(np.array(arm_t), np.array(arm_v).reshape(-1, n), 1.7e9, t) if arm_t else np.zeros(n)
        seen.append(p0 + j_true @ q)
        out = ctrl.step(seen[-1], t_capture=t, t_now=t + pipeline + offset)
        phases.append(out.phase)
        arm_t.append(t + pipeline + latency)
        arm_v.append(out.qdot)
        if out.phase == "converged" or (until_fit and out.phase != "excite"):
            break
    return ctrl, phases, np.array(seen)


@pytest.mark.parametrize("drop_every, jitter", [(0, 0.0), (3, 0.0), (0, 0.3), (3, 0.3)])
def test_stamp_timing_identifies_the_plant_and_the_loop_delay_through_drops_jitter_and_offset(
        drop_every: int, jitter: float) -> None:
    """Noise free and linear: the excitation's fit is exact and L̂ = pipeline + latency (60 ms), whatever the
    frame drops, the jitter and the 200 ms clock offset; the loop then converges."""
    j_true = np.random.default_rng(4).normal(0, 200, (6, 3))
    first, _, _ = timed_loop(j_true, ServoSettings(stall_s=0), drop_every=drop_every, jitter=jitter,
                             until_fit=True)
    np.testing.assert_allclose(first.jhat, j_true, rtol=1e-6, atol=1e-6)
    assert first.delay_s == pytest.approx(0.06, abs=1e-9) and first.stamp_fallbacks == 0
    ctrl, phases, _ = timed_loop(j_true, ServoSettings(stall_s=0), drop_every=drop_every, jitter=jitter)
    assert phases[-1] == "converged", phases[-10:]


def test_the_dt_rule_misreads_the_plant_when_frames_drop() -> None:
    """The same dropped frames under ``timing="dt"``: Δq = q̇·dt for a pair that spans two frame periods."""
    j_true = np.random.default_rng(4).normal(0, 200, (6, 3))
    ctrl, _, _ = timed_loop(j_true, ServoSettings(timing="dt", stall_s=0), drop_every=3, until_fit=True)
    assert np.linalg.norm(ctrl.jhat - j_true) / np.linalg.norm(j_true) > 0.2


def test_a_bad_capture_stamp_is_timed_by_the_receive_time_and_counted() -> None:
    ctrl = AdaptiveIBVS(2, 4, ServoSettings(excite_s=0.4))
    ctrl.set_goal(np.zeros(4))
    for k, stamp in enumerate([1.0, 1.1, None, 1.1, 1.4, float("nan"), 1.6]):   # missing, repeated, NaN
        ctrl.step(np.full(4, 10.0 + k), t_capture=stamp, t_now=5.0 + 0.1 * k + 0.02)
    assert ctrl.stamp_fallbacks == 3
    assert ctrl.kappa == pytest.approx(4.02 - ctrl.delay_s)


def test_delay_compensation_removes_the_overshoot_of_a_slow_arm() -> None:
    """250 ms of command latency (L = 270 ms, 2.7 frames) at a fixed λ = 2 s⁻¹: with the Smith predictor the
    loop converges with no overshoot; acting on the stale error instead overshoots."""
    j_true = np.random.default_rng(4).normal(0, 200, (6, 3))
    overshoot = {}
    for predict in (True, False):
        ctrl, phases, seen = timed_loop(j_true, ServoSettings(gain=2.0, stall_s=0, predict_delay=predict),
                                        latency=0.25, steps=150)
        assert ctrl.delay_s == pytest.approx(0.27, abs=1e-9) and phases[-1] == "converged"
        overshoot[predict] = overshoot_pct(seen[phases.index("servo"):], ctrl._goal)
    assert overshoot[True] <= 0.5 < overshoot[False], overshoot


def test_fitted_marks_the_one_step_that_ends_each_excitation() -> None:
    s = ServoSettings(excite_s=0.6)
    ctrl = AdaptiveIBVS(3, 6, s)
    j = np.random.default_rng(1).normal(0, 200, (6, 3))
    ctrl.set_goal(j @ np.array([0.1, -0.1, 0.05]) + 100.0)
    q, steps = np.zeros(3), []
    for _ in range(20):
        steps.append(ctrl.step(j @ q + 100.0))
        q = q + s.dt * steps[-1].qdot
    first_servo = next(i for i, st in enumerate(steps) if st.phase != "excite")
    assert [i for i, st in enumerate(steps) if st.fitted] == [first_servo] == [s.excite_steps]


def test_the_default_gain_follows_the_rate_and_backs_off_for_a_slow_loop() -> None:
    """λ = min(0.2/Δt, 0.5/L̂): 2 s⁻¹ at 10 Hz, 6 s⁻¹ at 30 Hz before a delay is known; the 270 ms loop above
    fits L̂ = 0.27 s and gets λ = 1.85 s⁻¹, which with the predictor does not overshoot; a grid too short for
    the loop is flagged; a fixed gain is kept as given."""
    assert AdaptiveIBVS(3, 6, ServoSettings(dt=0.1)).gain == pytest.approx(2.0)
    assert AdaptiveIBVS(3, 6, ServoSettings(dt=1 / 30)).gain == pytest.approx(6.0)
    assert AdaptiveIBVS(3, 6, ServoSettings(dt=1 / 30, gain=2.5)).gain == 2.5
    j_true = np.random.default_rng(4).normal(0, 200, (6, 3))
    ctrl, phases, seen = timed_loop(j_true, ServoSettings(stall_s=0), latency=0.25, steps=150)
    assert ctrl.delay_s == pytest.approx(0.27, abs=1e-9) and ctrl.gain == pytest.approx(0.5 / 0.27)
    assert phases[-1] == "converged" and overshoot_pct(seen[phases.index("servo"):], ctrl._goal) <= 0.5
    assert not ctrl.delay_at_bound
    short, _, _ = timed_loop(j_true, ServoSettings(stall_s=0, max_delay_s=0.1), latency=0.25, steps=40, until_fit=True)
    assert short.delay_s == pytest.approx(0.1) and short.delay_at_bound     # a grid too short for this loop
    with pytest.raises(InvalidGain):
        ServoSettings(gain_per_frame=1.0)
    with pytest.raises(InvalidGain):
        ServoSettings(delay_margin=0.0)


def test_rls_identifies_the_plant_and_its_uncertainty_stays_within_the_excitations() -> None:
    """From a wrong estimate, pairs along every direction bring Ĵ to the plant; pairs along one direction only
    (a servo moving straight at its goal) leave the other directions as they were, and P, which forgetting
    inflates there pair after pair, stays clipped at the excitation's largest eigenvalue (no windup: a noisy
    pair in a long-unexcited direction cannot throw Ĵ far)."""
    rng = np.random.default_rng(0)
    j_true = rng.normal(size=(6, 3)) * 300.0
    j, p = j_true + rng.normal(size=(6, 3)) * 100.0, np.eye(3) * 1e3
    for _ in range(60):
        dq = rng.normal(size=3) * 0.02
        j, p = rls_update(j, p, dq, j_true @ dq, 0.9, 1e3)
    assert np.linalg.norm(j - j_true) <= 1e-3 * np.linalg.norm(j_true)   # the prior's weight is 0.9⁶⁰ of a pair's
    wrong = j_true.copy()
    wrong[:, 2] += 50.0                                                    # joint 3's column off
    j, p = wrong, np.eye(3) * 10.0
    d = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    for _ in range(200):
        dq = d * 0.02
        j, p = rls_update(j, p, dq, j_true @ dq, 0.9, 10.0)
        assert np.linalg.eigvalsh(p)[-1] <= 10.0 * (1 + 1e-9)
    np.testing.assert_allclose(j @ d, j_true @ d, rtol=1e-6)             # the excited direction: learned
    np.testing.assert_allclose(j[:, 2], wrong[:, 2], rtol=1e-9)           # the unexcited one: left alone
