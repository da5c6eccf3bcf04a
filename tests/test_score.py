"""keyservo score on a synthetic run whose metrics are known in closed form."""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common import messages as msg
from common.mcap_io import McapRecorder
from common.metrics import control_metrics
from keyservo.evaluate.score import StatusSample, _converged, main, summarize

T0 = 1_700_000_000 * 10**9
DT = 0.1
TAU = 0.5
N_IDLE, N_SERVO = 3, 60
CONTROL = [1, 2, 3]
ACTIVE = ["j2", "j4"]
NAMES = ["j1", "j2", "j3", "j4"]
CONVERGE_PX = 2.0
DROPPED = {5, 17}
MS = 1_000_000


class SyntheticRun:
    """A linear camera model p(q) = p0 + A q driven to q* by a first-order loop, e_k = e0·exp(−k·dt/τ)."""

    def __init__(self) -> None:
        rng = np.random.default_rng(7)
        self.A = rng.normal(0, 120, (8, 2))                 # (2K, N), K = 4 keypoints
        self.p0 = np.tile([240.0, 240.0], 4) + rng.normal(0, 40, 8)
        self.q_goal = np.array([0.3, -0.25])
        self.q0 = np.zeros(2)
        self.P = rng.normal(0, 5, (6, 2))                   # Ĵ = A_c + P
        rows = np.ravel([[2 * c, 2 * c + 1] for c in CONTROL])
        self.Ac = self.A[rows]
        n = N_IDLE + N_SERVO
        k = np.clip(np.arange(n) - N_IDLE, 0, None)
        self.q = self.q_goal + (self.q0 - self.q_goal) * np.exp(-k * DT / TAU)[:, None]   # (n, N)
        self.t_ns = T0 + np.arange(n) * int(DT * 1e9)
        self.e = (self.q - self.q_goal) @ self.Ac.T          # (n, 2C)

    def p(self, q: np.ndarray) -> np.ndarray:
        return (self.p0 + self.A @ q).reshape(4, 2)

    def track_xy(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tracker output: kp0 +3 px x; kp1 predicted +12 px y every 10th frame; kp2 missing when i % 7 == 3."""
        xy = self.p(self.q[i]).copy()
        vis = np.ones(4, bool)
        status = np.full(4, msg.KP_MEASURED, np.uint8)
        xy[0, 0] += 3.0
        if i % 10 == 0:
            xy[1, 1] += 12.0
            status[1] = msg.KP_PREDICTED
        if i % 7 == 3:
            vis[2], status[2] = False, msg.KP_MISSING
        return xy, vis, status

    def write(self, path: Path, *, sim: bool = True, garbage: bool = True, close: bool = True) -> None:
        meta = {"rig": "sim0", "profile": "planar3", "detector": "aruco", "inpaint": "off",
                "control": json.dumps(CONTROL), "active": json.dumps(ACTIVE), "dt": str(DT),
                "converge_px": str(CONVERGE_PX)}
        if sim:
            meta.update(goal_q=json.dumps(self.q_goal.tolist()), goal_truth=json.dumps(self.p(self.q_goal).tolist()))
        rec = McapRecorder(path, metadata=meta, chunk_size=8192)
        key = "keyservo/sim0/".__add__
        rec.write(key("servo/goal"), msg.Keypoints(seq=0, xy=self.p(self.q_goal), kind="goal").encode(), T0 - 1)
        converged = False
        for i, t in enumerate(int(x) for x in self.t_ns):
            full_q = np.array([0.1, self.q[i, 0], -0.4, self.q[i, 1]])
            rec.write(key("robot/state"), msg.JointState(seq=i, names=NAMES, q=full_q, qdot=np.zeros(4)).encode(), t)
            rec.write(key("camera/image"), msg.Frame(seq=i, image=np.full((32, 32, 3), i % 255, np.uint8)).encode(),
                      t + 1)
            if sim:
                truth = msg.Keypoints(seq=i, xy=self.p(self.q[i]), kind="truth", jacobian=self.A)
                rec.write(key("camera/truth"), truth.encode(), t + 2)
            if i not in DROPPED:
                xy, vis, st = self.track_xy(i)
                rec.write(key("track/keypoints"),
                          msg.Keypoints(seq=i, xy=xy, visible=vis, status=st, kind="track").encode(), t + 3)
            err = float(np.linalg.norm(self.e[i]))
            if i < N_IDLE:
                phase, dq = "idle", np.zeros(2)
            else:
                converged = converged or err <= CONVERGE_PX
                phase = "converged" if converged else "servo"
                dq = ((self.q[i + 1] if i + 1 < len(self.q) else self.q[i]) - self.q[i]) / DT
                k = i - N_IDLE
                stamps = {"capture": t - 20 * MS, "camera": t - 16 * MS}
                stamps["detect"] = stamps["camera"] + (10 + 2 * (k % 2)) * MS
                stamps["track"] = stamps["detect"] + 1 * MS
                stamps["servo"] = stamps["track"] + 3 * MS
                rec.write(key("servo/command"), msg.JointCommand(seq=i, stamps=stamps, names=ACTIVE, qdot=dq).encode(),
                          t + 4)
            status = msg.ServoStatus(seq=i, phase=phase, error_px=err, cond=1.0, jhat=self.Ac + self.P, dq=dq,
                                     feature_error=self.e[i])
            rec.write(key("servo/status"), status.encode(), t + 5)
            if garbage and i == 10:
                rng = np.random.default_rng(3)
                rec.write(key("servo/status"), rng.bytes(40), t + 6)
                rec.write(key("track/keypoints"), rng.bytes(300), t + 6)
                rec.write(key("camera/truth"), msg.JointState(seq=i, names=["a"], q=np.ones(1),
                                                              qdot=np.ones(1)).encode(), t + 6)
                rec.write("keyservo/sim0/alive/servo", b"", t + 6)                           # not a stream
                rec.write("keyservo/sim1/servo/status", msgpack.packb({"x": 1}), t + 6)    # other rig
        if close:
            rec.close()


@pytest.fixture(scope="module")
def run() -> SyntheticRun:
    return SyntheticRun()


@pytest.fixture(scope="module")
def run_file(run, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("run") / "session.mcap"
    run.write(path)
    return path


@pytest.fixture(scope="module")
def summary(run_file) -> dict:
    return summarize(run_file)


SUMMARY_FIELDS = {"profile", "detector", "inpaint", "converged", "converged_hold_s", "final_error_px", "frames",
                  "dropped_frames", "final_truth_error_px", "final_joint_error_rad", "control", "keypoints",
                  "latency_ms", "jacobian"}


def test_summary_has_every_contract_field(summary):
    assert SUMMARY_FIELDS <= set(summary)
    assert set(summary["control"]) == {"rise_s", "settling_s", "overshoot_pct", "ee_rise_s", "ee_settling_s",
                                       "ee_overshoot_pct"}
    assert set(summary["keypoints"]) == {"mean_px", "rmse_px", "failure_pct", "detection_pct", "within5_pct",
                                         "within10_pct"}
    assert set(summary["jacobian"]) == {"cond_median", "dir_agree_pct", "cos_median", "rel_err_median"}
    json.dumps(summary, allow_nan=False)
    assert (summary["profile"], summary["detector"], summary["inpaint"]) == ("planar3", "aruco", "off")


def test_counts_drops_and_malformed(summary):
    assert summary["frames"] == N_IDLE + N_SERVO
    assert summary["dropped_frames"] == len(DROPPED)
    assert summary["malformed_messages"] == 3
    assert summary["malformed_by_stream"] == {"camera/truth": 1, "servo/status": 1, "track/keypoints": 1}


def test_final_errors(summary, run):
    e_last = float(np.linalg.norm(run.e[-1]))
    assert summary["converged"] is True
    assert summary["final_error_px"] == pytest.approx(e_last, abs=1e-4)
    assert summary["final_truth_error_px"] == pytest.approx(e_last, abs=1e-4)
    assert summary["final_joint_error_rad"] == pytest.approx(float(np.linalg.norm(run.q[-1] - run.q_goal)), abs=1e-4)


def test_control_metrics_match_first_order_response(summary, run):
    c = summary["control"]
    # the idle statuses before servo are excluded: t = 0 at the first servo status
    assert c["rise_s"] == pytest.approx(TAU * math.log(9), abs=0.01)
    assert c["settling_s"] == pytest.approx(TAU * math.log(20), abs=0.01)
    assert c["overshoot_pct"] == pytest.approx(0.0, abs=1e-6)
    assert c["ee_rise_s"] == pytest.approx(TAU * math.log(9), abs=0.01)
    direct = control_metrics(np.arange(N_SERVO) * DT, run.e[N_IDLE:], CONVERGE_PX)
    assert c == pytest.approx({k: round(v, 4) if v is not None else None for k, v in direct.items()}, abs=1e-4)


def test_keypoint_metrics_hand_counted(summary, run):
    errs, expected, reported = [], 0, 0
    fails = w5 = w10 = 0
    for i in range(N_IDLE + N_SERVO):
        if i in DROPPED:
            continue
        xy, vis, _ = run.track_xy(i)
        d = np.linalg.norm(xy - run.p(run.q[i]), axis=1)
        for k in range(4):
            expected += 1
            if not vis[k]:
                fails += 1
                continue
            reported += 1
            errs.append(d[k])
            fails += d[k] > 10
            w5 += d[k] <= 5
            w10 += d[k] <= 10
    errs = np.array(errs)
    kp = summary["keypoints"]
    assert kp["mean_px"] == pytest.approx(errs.mean(), abs=1e-4)
    assert kp["rmse_px"] == pytest.approx(math.sqrt((errs ** 2).mean()), abs=1e-4)
    assert kp["detection_pct"] == pytest.approx(100 * reported / expected, abs=1e-4)
    assert kp["failure_pct"] == pytest.approx(100 * fails / expected, abs=1e-4)
    assert kp["within5_pct"] == pytest.approx(100 * w5 / expected, abs=1e-4)
    assert kp["within10_pct"] == pytest.approx(100 * w10 / expected, abs=1e-4)


def test_latency_from_command_stamps(summary):
    lat = summary["latency_ms"]
    assert set(lat) == {"camera", "detect", "track", "servo", "end_to_end"}
    assert lat["camera"] == {"p50": 4.0, "p95": 4.0}
    assert lat["detect"] == {"p50": 11.0, "p95": 12.0}
    assert lat["end_to_end"] == {"p50": 19.0, "p95": 20.0}


def test_jacobian_metrics_against_true_jacobian(summary, run):
    jac = summary["jacobian"]
    assert jac["cond_median"] == pytest.approx(np.linalg.cond(run.Ac + run.P), abs=1e-3)
    assert jac["rel_err_median"] == pytest.approx(np.linalg.norm(run.P) / np.linalg.norm(run.Ac), abs=1e-4)
    assert jac["dir_agree_pct"] == 100.0
    assert 0.95 < jac["cos_median"] <= 1.0


def test_reference_run_replaces_truth(run_file):
    s = summarize(run_file, reference=run_file)       # the run against itself
    assert s["keypoints"]["mean_px"] == 0.0 and s["keypoints"]["failure_pct"] == 0.0
    assert s["keypoints"]["detection_pct"] == 100.0
    assert s["reference"] == str(run_file)


def test_no_sim_streams_give_nulls(run, tmp_path):
    path = tmp_path / "real.mcap"
    run.write(path, sim=False, garbage=False)
    s = summarize(path)
    assert s["final_truth_error_px"] is None and s["final_joint_error_rad"] is None
    assert all(v is None for v in s["keypoints"].values())
    assert s["jacobian"]["rel_err_median"] is None and s["jacobian"]["cond_median"] is not None
    assert s["malformed_messages"] == 0


def test_unfinished_log_is_scored(run, tmp_path):
    path = tmp_path / "killed.mcap"
    run.write(path, close=False)                     # the recorder died: no summary section
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.7)])   # and a torn last chunk
    s = summarize(path)
    assert 0 < s["frames"] < N_IDLE + N_SERVO
    assert s["profile"] == "planar3"


def test_converged_needs_one_second_or_the_end():
    def series(phases: str) -> list[StatusSample]:
        names = {"s": "servo", "c": "converged"}
        return [StatusSample(i * 100 * MS, i, names[p], 1.0, 1.0, None, None, None) for i, p in enumerate(phases)]
    assert _converged(series("sss" + "c" * 11 + "ss"))         # 1.0 s of converged
    assert not _converged(series("sss" + "c" * 10 + "ss"))     # 0.9 s
    assert _converged(series("sssc"))                           # converged at the end
    assert not _converged([])


def _status_log(path: Path, phases: str, metadata: dict[str, str]) -> Path:
    """A recording of servo/status only, one message each 100 ms: ``s`` servo, ``c`` converged."""
    names = {"s": "servo", "c": "converged"}
    with McapRecorder(path, metadata={"rig": "sim0", **metadata}) as rec:
        for i, p in enumerate(phases):
            st = msg.ServoStatus(seq=i, phase=names[p], error_px=1.0, cond=1.0)
            rec.write("keyservo/sim0/servo/status", st.encode(), T0 + i * 100 * MS)
    return path


@pytest.mark.parametrize("meta, hold, converged", [
    ({}, 1.0, True),                               # an old recording: the 1 s default
    ({"converged_hold_s": "1.0"}, 1.0, True),
    ({"converged_hold_s": "1.5"}, 1.5, True),      # held exactly 1.5 s
    ({"converged_hold_s": "2"}, 2.0, False),       # `keyservo up --converged-hold-s 2`: 1.5 s is not enough
    ({"converged_hold_s": "0.5"}, 0.5, True),
])
def test_converged_is_judged_with_the_runs_hold(tmp_path, meta, hold, converged):
    path = _status_log(tmp_path / "hold.mcap", "sss" + "c" * 16 + "ss", meta)   # converged for 1.5 s, then left
    s = summarize(path)
    assert s["converged"] is converged and s["converged_hold_s"] == hold
    assert not s["warnings"]


def test_a_bad_hold_falls_back_to_the_default_with_a_warning(tmp_path):
    for raw in ("soon", "-1"):
        s = summarize(_status_log(tmp_path / f"bad{raw}.mcap", "sss" + "c" * 11 + "ss", {"converged_hold_s": raw}))
        assert s["converged"] is True and s["converged_hold_s"] == 1.0
        assert any("converged_hold_s" in w for w in s["warnings"])
    assert _converged([StatusSample(i * 100 * MS, i, "converged", 1.0, 1.0, None, None, None) for i in range(11)]
                      + [StatusSample(1100 * MS, 11, "servo", 1.0, 1.0, None, None, None)], hold_s=1.5) is False


def test_cli_json_and_table(run_file, capsys):
    assert main([str(run_file), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert SUMMARY_FIELDS <= set(out)
    assert main([str(run_file.parent)]) == 0         # a run directory works too
    table = capsys.readouterr().out
    assert "rise_s" in table and "final_error_px" in table


def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(np.random.default_rng(0).bytes(1000))
    for argv in ([str(tmp_path / "nope.mcap")], [str(junk)], [str(junk), "--reference", str(tmp_path / "x.mcap")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "keyservo score" in err


def test_rig_comes_from_topics_when_metadata_rig_has_no_streams(tmp_path):
    path = tmp_path / "renamed.mcap"
    with McapRecorder(path, metadata={"rig": "sim9"}) as rec:
        for i in range(3):
            st = msg.ServoStatus(seq=i, phase="servo", error_px=5.0 - i, cond=1.0)
            rec.write("keyservo/lab1/servo/status", st.encode(), T0 + i)
    s = summarize(path)
    assert s["rig"] == "lab1" and s["final_error_px"] == 3.0
    assert any("sim9" in w for w in s["warnings"])


def test_a_status_command_counts_for_as_long_as_it_was_in_force():
    """Direction agreement integrates each command over the interval to the next status (a dropped frame doubles it);
    the last gets dt, and a gap (a hold, a lost link) is clipped to 5·dt."""
    from keyservo.evaluate.score import StatusSample, _held_for

    def at(t_s: float) -> StatusSample:
        return StatusSample(t_ns=int(t_s * 1e9), seq=0, phase="servo", error_px=0.0, cond=0.0, jhat=None, dq=None,
                            feature_error=None)

    held = _held_for([at(0.0), at(0.1), at(0.3), at(3.3), at(3.4)], dt=0.1)
    np.testing.assert_allclose(held, [0.1, 0.2, 0.5, 0.1, 0.1], atol=1e-9)
