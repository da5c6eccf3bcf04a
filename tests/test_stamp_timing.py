"""Control timed by the stamps: the real track and servo stages in this process, on the MuJoCo Panda.

The loop runs on a virtual clock (no sleeping): robot_sim's physics (:class:`ArmSim`) moves the arm, the
scene's truth projection plus ±0.3 px noise stands in for the detector, and each frame goes through
:class:`TrackStage` and :class:`ServoStage` with its capture stamp, as the services do over Zenoh. The
true Jacobian comes from the scene (``camera/truth``'s ``mj_jacSite`` one) at each frame's capture.
Conditions: every third frame dropped before the track (a latest-only inbox), ±30 % jitter of the frame
period, a 200 ms offset of the camera's or the servo's clock, and an arm with command latency and a
first-order velocity lag. The Jacobian error is the median over servo steps of ‖Ĵ − J‖_F / ‖J‖_F.
"""

from __future__ import annotations

import functools
import heapq
import logging
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np
import pytest

from common.messages import JointCommand, Keypoints
from services.robot_sim.sim import ArmSim
from services.servo.stage import ServoServiceSettings, ServoStage
from services.track.stage import TrackServiceSettings, TrackStage
from sim.scene import Scene, SceneSettings, sample_goal

EPOCH_S = 1.7e9          # wall-clock-like times, so float precision is tested as it is on a rig
PERIOD_S = 0.1


class _Limited:
    def __init__(self) -> None:
        self.warnings: list[str] = []

    def warn(self, key: str, msg: str) -> None:
        self.warnings.append(msg)


class FakeService:
    """What the servo stage uses of a Service: publish, log and the rate-limited warnings."""

    def __init__(self) -> None:
        self.log = logging.getLogger("test.stamp_timing")
        self.limited = _Limited()
        self.published: list[tuple[str, object]] = []

    def publish(self, stream: str, msg: object) -> None:
        self.published.append((stream, msg))


@dataclass
class Loop:
    """One closed-loop run's conditions."""

    profile: str = "panda-3j5kp"
    seed: int = 1
    drop_every: int = 0            # drop every n-th frame before the track (0: none)
    jitter: float = 0.0            # frame period drawn from (1 ± jitter)·PERIOD_S
    camera_offset_s: float = 0.0   # added to the camera host's clock
    servo_offset_s: float = 0.0    # added to the servo host's clock
    pipeline_s: tuple[float, float] = (0.02, 0.03)   # capture → servo latency, uniform
    command_latency_s: float = 0.0   # servo → arm
    lag_s: float = 0.0               # the arm's first-order velocity lag (time constant)
    timing: str = "stamps"           # the servo's rule; "dt" is the old q̇·dt one
    track_stamps: bool = True        # False: the track sees no capture stamps (the old fixed-dt filters)
    duration_s: float = 30.0
    servo: dict = field(default_factory=dict)


@dataclass
class Result:
    converged: bool
    jac_err: float               # median ‖Ĵ − J‖/‖J‖ over servo steps
    overshoot_pct: float
    final_truth_px: float
    delay_s: float
    steps: int


def overshoot_pct(traj: np.ndarray, goal: np.ndarray) -> float:
    """The overshoot of docs/protocol.md, "Metrics": mean over coordinates with |Δ| > 10 px of
    max(0, max_t (s−s0)/Δ − 1)·100."""
    s0 = traj[0]
    delta = goal - s0
    m = np.abs(delta) > 10.0
    return float(np.mean(np.maximum(0.0, ((traj[:, m] - s0[m]) / delta[m]).max(0) - 1.0)) * 100.0)


@functools.lru_cache(maxsize=2)
def _models(profile: str) -> tuple[Scene, ArmSim]:
    """The scene and the arm, compiled once per profile (compiling the Panda takes seconds)."""
    return Scene(SceneSettings(profile=profile, markers=False)), ArmSim(profile)


def _at_home(arm: ArmSim) -> ArmSim:
    """The cached arm put back to its freshly built state: home, at rest, clock unset."""
    home = np.asarray(arm.profile.home, float)
    mujoco.mj_resetData(arm.model, arm.data)
    arm.data.qpos[arm._qadr] = home
    mujoco.mj_forward(arm.model, arm.data)
    arm._ref, arm._vref = home.copy(), np.zeros(len(home))
    arm._t0, arm._steps, arm._t_cmd, arm._moving = None, 0, -math.inf, False
    return arm


def run_loop(c: Loop) -> Result:
    """Drive the arm to a random goal through the real track and servo stages; see the module docstring."""
    rng = np.random.default_rng(c.seed)
    scene, arm = _models(c.profile)
    arm = _at_home(arm)
    prof = scene.profile
    ctrl = list(prof.control)
    rows = np.ravel([[2 * i, 2 * i + 1] for i in ctrl])
    goal_q = sample_goal(scene, np.random.default_rng([c.seed, 7]))
    scene.set_q(goal_q)
    goal_xy = scene.truth().copy()
    track = TrackStage(TrackServiceSettings(profile=c.profile, dt=PERIOD_S))
    clock = {"servo_ns": 0}
    servo = ServoStage(ServoServiceSettings(profile=c.profile, dt=PERIOD_S, timing=c.timing, **c.servo),
                       clock=lambda: clock["servo_ns"])
    svc = FakeService()
    servo.on_goal(svc, Keypoints(seq=1, kind="goal", xy=goal_xy))
    events: list[tuple[float, int, str, object]] = []     # (true time, order, kind, payload)
    order = 0

    def push(t: float, kind: str, payload: object) -> None:
        nonlocal order
        order += 1
        heapq.heappush(events, (t, order, kind, payload))

    push(0.0, "capture", 1)
    v_cmd, v_arm, t_arm = np.zeros(len(prof.active)), np.zeros(len(prof.active)), 0.0
    arm.advance(EPOCH_S)
    errs, traj, phases = [], [], []
    converged = False

    def run_arm(t: float) -> None:
        """Physics up to true time t; with a lag the velocity reference is filtered in 2 ms steps."""
        nonlocal v_arm, t_arm
        if c.lag_s <= 0:
            arm.advance(EPOCH_S + t)
            t_arm = t
            return
        while t_arm + 0.002 <= t:
            t_arm += 0.002
            v_arm = v_arm + (v_cmd - v_arm) * (1.0 - math.exp(-0.002 / c.lag_s))
            arm.command(list(prof.active), v_arm, EPOCH_S + t_arm)

    while events:
        t, _, kind, payload = heapq.heappop(events)
        if t > c.duration_s:
            break
        run_arm(t)
        if kind == "capture":
            seq = int(payload)
            scene.set_q(arm.q)
            truth = scene.truth().copy()
            j_true = scene.jacobian()[rows]
            period = PERIOD_S * (1.0 + rng.uniform(-c.jitter, c.jitter)) if c.jitter else PERIOD_S
            push(t + period, "capture", seq + 1)
            noise = rng.uniform(-0.3, 0.3, truth.shape)
            if c.drop_every and seq % c.drop_every == 0:
                continue
            stamp = round((EPOCH_S + t + c.camera_offset_s) * 1e9)
            det = Keypoints(seq=seq, stamps={"capture": stamp}, kind="detect", xy=truth + noise,
                            image_size=(scene.settings.width, scene.settings.height))
            if not c.track_stamps:
                det.stamps = {}
            push(t + rng.uniform(*c.pipeline_s), "servo", (det, truth, j_true, stamp))
        elif kind == "servo":
            det, truth, j_true, stamp = payload
            tracked = track.process(det)
            tracked.stamps["capture"] = stamp
            clock["servo_ns"] = round((EPOCH_S + t + c.servo_offset_s) * 1e9)
            n_before = len(svc.published)
            servo.on_track(svc, tracked)
            cmd = next(m for k, m in svc.published[n_before:] if isinstance(m, JointCommand))
            phase = servo.ibvs.phase
            phases.append(phase)
            traj.append(truth[ctrl].ravel())
            if phase == "servo":
                errs.append(np.linalg.norm(servo.ibvs.jhat - j_true) / np.linalg.norm(j_true))
            if phase == "converged":
                converged = True
                break
            push(t + c.command_latency_s, "command", cmd.qdot.copy())
        else:
            if c.lag_s > 0:
                v_cmd = np.asarray(payload)
            else:
                arm.command(list(prof.active), payload, EPOCH_S + t)
    scene.set_q(arm.q)
    final = float(np.linalg.norm(scene.truth()[ctrl] - goal_xy[ctrl]))
    servo_from = phases.index("servo") if "servo" in phases else 0
    traj_a = np.array(traj[servo_from:])
    return Result(converged=converged, jac_err=float(np.median(errs)) if errs else math.inf,
                  overshoot_pct=overshoot_pct(traj_a, goal_xy[ctrl].ravel()) if len(traj_a) else math.inf,
                  final_truth_px=final, delay_s=servo.ibvs.delay_s, steps=len(phases))


CONDITIONS = {"no-drop": {}, "drop-every-third": {"drop_every": 3}, "jitter-30%": {"jitter": 0.3}}


@pytest.fixture(scope="module")
def baseline() -> Result:
    return run_loop(Loop())


@pytest.mark.parametrize("name", ["drop-every-third", "jitter-30%"])
def test_dropped_and_jittered_frames_keep_the_jacobian_error_within_1_5x_of_the_steady_run(baseline, name) -> None:
    r = run_loop(Loop(**CONDITIONS[name]))
    print(f"{name}: Ĵ error {r.jac_err:.3f} (no-drop {baseline.jac_err:.3f}), L̂ = {r.delay_s * 1e3:.0f} ms")
    assert baseline.converged and r.converged, (baseline, r)
    assert r.final_truth_px <= 3.0, r
    assert r.jac_err <= 1.5 * baseline.jac_err, (name, r.jac_err, baseline.jac_err)


def test_the_old_q_dot_dt_rule_shows_the_error_the_stamps_fix(baseline) -> None:
    """The same dropped frames through the fixed-dt rule (servo ``timing="dt"``, track without stamps)."""
    old = run_loop(Loop(drop_every=3, timing="dt", track_stamps=False))
    print(f"old rule, every third frame dropped: Ĵ error {old.jac_err:.3f} (stamps, no drop {baseline.jac_err:.3f})")
    assert old.jac_err > 2.0 * baseline.jac_err, (old, baseline)


@pytest.mark.parametrize("where", ["camera", "servo"])
def test_a_200ms_clock_offset_changes_nothing(baseline, where: str) -> None:
    """A host clock 200 ms ahead: frame intervals stay on the camera's clock, command intervals on the servo's,
    and κ = min(receive − capture) − L̂ absorbs the offset, so the run is the no-offset one up to rounding."""
    r = run_loop(Loop(**{f"{where}_offset_s": 0.2}))
    print(f"{where} clock +200 ms: Ĵ error {r.jac_err:.3f} (no offset {baseline.jac_err:.3f})")
    assert r.converged and r.final_truth_px <= 3.0, r
    assert r.jac_err == pytest.approx(baseline.jac_err, rel=0.05, abs=0.005)
    assert r.delay_s == pytest.approx(baseline.delay_s, abs=0.006)


def test_the_loop_delay_is_measured_from_the_stamps() -> None:
    """30 ms command latency: the fitted L̂ (fastest pipeline + command latency) moves by about 30 ms."""
    fast = run_loop(Loop(duration_s=4.0))
    slow = run_loop(Loop(duration_s=4.0, command_latency_s=0.03))
    assert 0.015 <= slow.delay_s - fast.delay_s <= 0.045, (fast.delay_s, slow.delay_s)


def test_the_track_stage_predicts_over_the_capture_interval_and_counts_bad_stamps() -> None:
    """At a steady 10 Hz (the ablation's stamps) the stage gives the fixed-dt tracker's output; a missing or
    repeated stamp falls back to seq step · dt and is counted."""
    from services.track.filters import KeypointTracker

    stage = TrackStage(TrackServiceSettings(profile="planar3", dt=PERIOD_S))
    ref = KeypointTracker(5, stage.settings)
    rng = np.random.default_rng(2)
    for i in range(30):
        xy = np.array([[100.0 + 3 * i + 10 * j, 200.0 - 2 * i] for j in range(5)]) + rng.uniform(-0.3, 0.3, (5, 2))
        out = stage.process(Keypoints(seq=i + 1, stamps={"capture": int(i / 10.0 * 1e9)}, kind="detect", xy=xy))
        np.testing.assert_allclose(out.xy, ref.update(xy, np.ones(5, bool)).xy, atol=1e-6)
    assert stage.stamp_fallbacks == 0
    xy = out.xy
    stage.process(Keypoints(seq=31, stamps={}, kind="detect", xy=xy))
    stage.process(Keypoints(seq=33, stamps={"capture": 1}, kind="detect", xy=xy))
    assert stage.stamp_fallbacks == 2


def test_the_track_stage_starts_over_when_the_camera_restarts_within_the_seq_gap() -> None:
    """A camera restarted 40 frames in steps back in seq by less than SEQ_RESTART_GAP, but its frames were
    captured later: the tracker starts over (its first frame is a first detection), no stamp fallback."""
    stage = TrackStage(TrackServiceSettings(profile="planar3", dt=PERIOD_S))
    xy = np.array([[100.0 + 10 * j, 200.0] for j in range(5)])
    for i in range(40):
        stage.process(Keypoints(seq=i + 1, stamps={"capture": int(i * PERIOD_S * 1e9)}, kind="detect",
                                xy=xy + [3.0 * i, 0.0]))
    moved = xy + [300.0, 50.0]                      # far from the old track: its gate would reject it
    out = stage.process(Keypoints(seq=1, stamps={"capture": int(45 * PERIOD_S * 1e9)}, kind="detect", xy=moved))
    np.testing.assert_allclose(out.xy, moved)
    assert out.visible.all() and stage.stamp_fallbacks == 0


@pytest.mark.parametrize("seed", range(1, 6))
def test_a_laggy_arm_converges_without_overshoot(seed: int) -> None:
    """30 ms command latency and a 60 ms first-order velocity lag (tests/drivers/laggy.py's arm, in process):
    the fitted L̂ takes in both, the delay-compensated law converges with overshoot ≤ 5 %."""
    r = run_loop(Loop(seed=seed, command_latency_s=0.03, lag_s=0.06))
    print(f"laggy arm seed {seed}: overshoot {r.overshoot_pct:.2f} %, L̂ = {r.delay_s * 1e3:.0f} ms, "
          f"Ĵ error {r.jac_err:.3f}, {r.steps} frames")
    assert r.converged and r.final_truth_px <= 3.0, r
    assert r.overshoot_pct <= 5.0, r
    assert 0.09 <= r.delay_s <= 0.17, r


def test_the_recursive_update_keeps_the_out_of_plane_panda_within_5_percent_overshoot() -> None:
    """panda-4j6kp (the base joint turns out of the image plane): with the paper's window update Ĵ's columns
    of the weakly seen joints drift as the arm moves, and a coordinate overshoots its goal by more than 5 % on
    some seed; the default recursive least squares (started from the excitation's fit, its uncertainty
    bounded by the excitation's) keeps every seed within 5 %."""
    rls = [run_loop(Loop(profile="panda-4j6kp", seed=seed)) for seed in range(1, 6)]
    window = [run_loop(Loop(profile="panda-4j6kp", seed=seed, servo={"update": "window"})) for seed in range(1, 6)]
    print("overshoot %, rls:", [round(r.overshoot_pct, 2) for r in rls], "window:",
          [round(r.overshoot_pct, 2) for r in window])
    assert all(r.converged and r.final_truth_px <= 3.0 for r in rls + window)
    assert max(r.overshoot_pct for r in rls) <= 5.0, rls
    assert max(r.overshoot_pct for r in window) > 5.0                 # what the default's choice rests on
