"""One perception host for several rigs: ``--rig A --rig B`` on inpaint, detect and track.

The parsing rules (a repeated rig, a bad name, a one-rig service given two), the round-robin run loop of
:class:`common.service.Service` (a flooded rig never starves another; each rig has its own counters,
token and stats), each stage's per-rig state on one shared network, and, end to end, two simulated rigs
(each its own robot_sim, camera, servo and recorder) through ONE inpaint, ONE detect and ONE track process:
both loops converge, and every message on one rig's keys derives from that rig's own camera frames.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from common import keys
from common.mcap_io import read_messages
from common.messages import JointCommand, Keypoints, unpack
from common.profiles import get_profile
from common.service import SEVERAL_RIGS, Service, ServiceOptions, ServiceSpec, parse_service_args
from common.zenoh_session import LocalNetwork, ZenohSettings, free_port, loopback, open_session
from keyservo.rig.goal import GoalClient, random_goals, resolve_goal
from keyservo.rig.pipeline import Pipeline, query_stats
from sim.scene import Scene, SceneSettings
from tests.test_service import _wait

SERVICES = ("camera", "inpaint", "detect", "track", "servo", "robot_sim", "recorder")


def _spec(name: str) -> ServiceSpec:
    import importlib

    return importlib.import_module(f"services.{name}.__main__").SPEC


# --------------------------------------------------------------------------------------------- parsing


def _refused(name: str, argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        parse_service_args(_spec(name), argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err                       # one line
    return err


def test_rig_defaults_to_sim0_and_one_rig_works_for_every_service():
    for name in SERVICES:
        assert parse_service_args(_spec(name), [])[0].rigs == (keys.DEFAULT_RIG,)
        options, _ = parse_service_args(_spec(name), ["--rig", "sim1"])
        assert (options.rig, options.rigs) == ("sim1", ("sim1",))


def test_perception_services_take_several_rigs_in_order():
    for name in ("inpaint", "detect", "track"):
        options, _ = parse_service_args(_spec(name), ["--rig", "sim1", "--rig", "sim0", "--rig", "lab-2"])
        assert (options.rig, options.rigs) == ("sim1", ("sim1", "sim0", "lab-2"))


def test_the_services_that_take_several_rigs_are_the_ones_the_help_names():
    assert tuple(n for n in SERVICES if _spec(n).per_rig is not None) == SEVERAL_RIGS == ("inpaint", "detect", "track")


def test_a_repeated_rig_is_refused_in_one_line(capsys):
    err = _refused("detect", ["--rig", "sim0", "--rig", "sim1", "--rig", "sim0"], capsys)
    assert "keyservo run detect: error: --rig sim0 is given twice: name each rig once" in err


def test_a_one_rig_service_refuses_two_rigs_in_one_line(capsys):
    for name in ("camera", "servo", "robot_sim", "recorder"):
        err = _refused(name, ["--rig", "sim0", "--rig", "sim1"], capsys)
        assert f"keyservo run {name}: error: --rig is given 2 times (sim0, sim1), but this serves one rig" in err
        assert "inpaint, detect, track" in err


def test_a_bad_rig_name_is_refused_in_one_line(capsys):
    err = _refused("track", ["--rig", "sim0", "--rig", "a/b"], capsys)
    assert "rig name 'a/b' must be letters, digits" in err


def test_service_options_keep_rig_and_rigs_consistent():
    assert ServiceOptions().rigs == ("sim0",)
    assert ServiceOptions(rig="x").rigs == ("x",)
    assert ServiceOptions(rigs=("a", "b")).rig == "a"


# --------------------------------------------------------------------------------------------- stages


def test_each_rigs_stage_has_its_own_state_on_one_network():
    from services.detect.stage import DetectSettings, DetectStage
    from services.inpaint.stage import InpaintSettings, InpaintStage
    from services.track.stage import TrackServiceSettings, TrackStage

    net = object()                                        # stands in for the loaded inpainter
    a = InpaintStage(InpaintSettings(policy="auto"), network=net)
    b = a.for_rig()
    assert b._inpainter is net and b.gate is not a.gate and b.settings is a.settings
    a.on_detection(Keypoints(kind="detect", xy=np.zeros((5, 2)), visible=np.ones(5, bool),
                             confidence=np.zeros(5, np.float32), image_size=(480, 480)))
    assert a.gate.active(time.monotonic()) and not b.gate.active(time.monotonic())   # one rig's gate only

    d = DetectStage(DetectSettings(profile="panda-3j5kp"))
    e = d.for_rig()
    assert e.backend is d.backend and e.selector is not d.selector and e.goals is not d.goals

    t = TrackStage(TrackServiceSettings(profile="panda-3j5kp"))
    u = t.for_rig()
    assert u.tracker is not t.tracker and u.settings is t.settings


# --------------------------------------------------------------------------------------------- run loop


def test_a_flooded_rig_does_not_starve_another_and_each_rig_has_its_own_counters_and_token():
    """Rig a gets a new command every 2 ms and its handler takes 10 ms, so its inbox is never empty; rig b's
    20 commands, 30 ms apart, are each handled within one of a's handler calls (round-robin), never all at
    the end. Each rig answers its own stats and holds its own liveliness token on the one session."""
    port = free_port()
    options = ServiceOptions(rigs=("a", "b"), zenoh=ZenohSettings(listen=(loopback(port),)))
    handled: dict[str, list[tuple[int, float]]] = {"a": [], "b": []}
    sent_b: dict[int, float] = {}

    def handler(rig: str, busy_s: float):
        def on(cmd: JointCommand) -> None:
            handled[rig].append((cmd.seq, time.monotonic()))
            time.sleep(busy_s)
        return on

    with Service("probe", options) as svc_a:
        svc_b = svc_a.for_rig("b")
        with pytest.raises(ValueError):
            svc_a.for_rig("b")
        ticks = {"a": 0, "b": 0}
        svc_a.subscribe(keys.SERVO_COMMAND, JointCommand, handler("a", 0.010))
        svc_b.subscribe(keys.SERVO_COMMAND, JointCommand, handler("b", 0.0))
        svc_a.every(0.05, lambda: ticks.__setitem__("a", ticks["a"] + 1))
        svc_b.every(0.05, lambda: ticks.__setitem__("b", ticks["b"] + 1))
        runner = threading.Thread(target=svc_a.run, daemon=True)
        runner.start()
        stop_flood = threading.Event()
        try:
            with open_session(ZenohSettings(connect=(loopback(port),))) as client:
                pubs = {r: client.declare_publisher(keys.key(r, keys.SERVO_COMMAND)) for r in "ab"}
                assert _wait(lambda: all(p.matching_status.matching for p in pubs.values()))
                alive = {str(r.ok.key_expr) for r in client.liveliness().get("keyservo/*/alive/probe", timeout=2.0)
                         if r.ok}
                assert alive == {keys.alive("a", "probe"), keys.alive("b", "probe")}

                def flood() -> None:
                    i = 0
                    while not stop_flood.is_set():
                        pubs["a"].put(JointCommand(seq=i, names=["j"], qdot=np.zeros(1)).encode())
                        i += 1
                        time.sleep(0.002)

                flooder = threading.Thread(target=flood, daemon=True)
                flooder.start()
                time.sleep(0.2)
                for i in range(20):
                    sent_b[i] = time.monotonic()
                    pubs["b"].put(JointCommand(seq=i, names=["j"], qdot=np.zeros(1)).encode())
                    time.sleep(0.03)
                assert _wait(lambda: len(handled["b"]) == 20, 5.0), handled["b"]
                stop_flood.set()
                flooder.join(2)
                pubs["b"].put(b"junk")
                assert _wait(lambda: (query_stats(client, "b", "probe") or {}).get("bad") == 1)
                stats = {r: query_stats(client, r, "probe") for r in "ab"}
        finally:
            stop_flood.set()
            svc_a.stop()
            runner.join(5)
    assert [s for s, _ in handled["b"]] == list(range(20))          # every one of b's, in order, none dropped
    waits = [t - sent_b[s] for s, t in handled["b"]]
    print(f"rig b waited at most {1e3 * max(waits):.1f} ms while rig a was handled {len(handled['a'])} times")
    assert max(waits) < 0.1, waits                                  # served within a round, not starved
    assert len(handled["a"]) > 50 and stats["a"]["dropped"] > 0     # a was busy the whole time
    assert stats["b"]["received"] == 21 and stats["b"]["bad"] == 1 and stats["a"]["bad"] == 0
    assert stats["a"]["received"] > 100
    assert ticks["a"] >= 5 and ticks["b"] >= 5                      # each rig's timer runs too


# --------------------------------------------------------------------------------------------- two rigs


PROFILE = "panda-3j5kp"
RATE_HZ = 5.0             # what this 2-core CPU carries for two rigs with inpainting (see the test's print)
RIGS = {"sim0": {"goal_seed": 3, "scene_seed": 11}, "sim1": {"goal_seed": 5, "scene_seed": 12}}
DERIVED = (keys.INPAINT_IMAGE, keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS)


def _alive(session, rig: str) -> set[str]:
    return {str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in session.liveliness().get(keys.alive(rig, "*"), timeout=1.0) if r.ok}


def _recorded(path) -> dict[str, list[dict]]:
    """Stream → the recorded messages' headers (seq, stamps) and, for keypoints, their kind."""
    out: dict[str, list[dict]] = {}
    for m in read_messages(path):
        rig, stream = m.topic.split("/", 2)[1:]
        obj = unpack(m.payload)
        out.setdefault(stream, []).append({"rig": rig, "seq": obj["seq"], "stamps": obj["stamps"],
                                           "kind": obj.get("kind")})
    return out


def test_two_rigs_share_one_inpaint_detect_and_track_process(tmp_path):
    from keyservo.evaluate.score import summarize
    from keyservo.rig.up import HOLD_MARGIN_S, Progress, UpSettings, run_metadata

    t_start = time.monotonic()
    hub = free_port()
    prof = ["--profile", PROFILE]
    dt = ["--dt", str(1.0 / RATE_HZ)]
    others = [a for r in RIGS if r != "sim0" for a in ("--rig", r)]       # sim0's pipeline names sim0 itself
    for rig in RIGS:
        (tmp_path / rig).mkdir()
    network = LocalNetwork(hub_port=hub)
    with open_session(ZenohSettings(listen=(loopback(hub),))) as session, \
            Pipeline(network, rig="sim0", log_dir=tmp_path / "sim0") as p0, \
            Pipeline(network.sibling(), rig="sim1", log_dir=tmp_path / "sim1") as p1:
        pipes = {"sim0": p0, "sim1": p1}
        for pipe in pipes.values():
            pipe.start("robot_sim", prof)
        p0.start("inpaint", [*others, "--policy", "always"])              # the shared perception host
        p0.start("detect", [*others, *prof, "--backend", "learned", "--input", "inpaint"])
        p0.start("track", [*others, *prof, *dt])
        for pipe in pipes.values():
            pipe.wait_ready(session)
        phases = {"chain up": time.monotonic() - t_start}
        for rig in RIGS:                                                  # the shared processes serve each rig
            assert _wait(lambda rig=rig: {"robot_sim", "inpaint", "detect", "track"} <= _alive(session, rig), 30.0), \
                (rig, _alive(session, rig))

        goals, clients, progress = {}, {}, {}
        for rig, cfg in RIGS.items():                                     # each rig's goal, as `up` finds it
            clients[rig] = GoalClient(session, rig)
            with Scene(SceneSettings(profile=PROFILE, markers=False, seed=cfg["scene_seed"])) as scene:
                goals[rig] = resolve_goal(clients[rig], get_profile(PROFILE), random_goals(scene, cfg["goal_seed"]))
            up = UpSettings(profile=PROFILE, detector="learned", inpaint="on", seed=cfg["goal_seed"], rig=rig,
                            camera_hz=RATE_HZ)
            meta = run_metadata(up, goals[rig])
            pipes[rig].start("recorder", ["--out", str(tmp_path / rig / "session.mcap"),
                                          "--metadata", json.dumps(meta)])
            pipes[rig].start("servo", [*prof, *dt])
            progress[rig] = Progress(quiet=True)
            session.declare_subscriber(keys.key(rig, keys.SERVO_STATUS),
                                       lambda s, p=progress[rig]: p.on_sample(keys.SERVO_STATUS, s.payload.to_bytes()))
        for pipe in pipes.values():
            pipe.wait_ready(session)
        phases["goals, recorders, servos"] = time.monotonic() - t_start
        for rig, cfg in RIGS.items():
            pipes[rig].start("camera", [*prof, "--rate-hz", str(RATE_HZ), "--no-markers",
                                        "--scene-seed", str(cfg["scene_seed"])])
        for pipe in pipes.values():
            pipe.wait_ready(session)
        time.sleep(0.5)
        t_loop = time.monotonic()
        next_goal = 0.0
        while time.monotonic() - t_loop < 45.0:
            for pipe in pipes.values():
                pipe.check_alive()
            if time.monotonic() >= next_goal:                             # as `up`: until the servo has it
                for rig in RIGS:
                    if not progress[rig].servo_has_goal():
                        clients[rig].put(goals[rig])
                next_goal = time.monotonic() + 1.0
            if all(p.converged_for() >= 1.0 + HOLD_MARGIN_S for p in progress.values()):
                break
            time.sleep(0.05)
        loop_s = time.monotonic() - t_loop
        phases["cameras up"] = t_loop - t_start
        phases["converged"] = time.monotonic() - t_start
        stats = {rig: query_stats(session, rig, "detect") for rig in RIGS}
        time.sleep(0.3)
        p1.stop()
        p0.stop()
        phases["stopped"] = time.monotonic() - t_start

    recs = {rig: _recorded(tmp_path / rig / "session.mcap") for rig in RIGS}
    summaries = {rig: summarize(tmp_path / rig / "session.mcap") for rig in RIGS}
    frames = {rig: {s: len(recs[rig].get(s, [])) for s in (keys.CAMERA_IMAGE, *DERIVED)} for rig in RIGS}
    phases["scored"] = time.monotonic() - t_start
    print(f"\ntwo rigs at {RATE_HZ:g} Hz, loop {loop_s:.1f} s; messages per rig: {frames}\nat s: " +
          ", ".join(f"{k} {v:.1f}" for k, v in phases.items()))
    for rig, s in summaries.items():
        print(f"{rig}: converged={s['converged']} final_error_px={s['final_error_px']:.2f} "
              f"final_truth_error_px={s['final_truth_error_px']:.2f} frames={s['frames']} "
              f"dropped={s['dropped_frames']} detect stats={stats[rig]}")

    for rig, s in summaries.items():
        assert s["converged"] and s["final_error_px"] <= 3.0, (rig, s)
        assert s["final_truth_error_px"] <= 6.0, (rig, s)
        assert stats[rig] and stats[rig]["published"] > 0, stats   # each rig's own counters
    for rig, rec in recs.items():
        other = next(r for r in RIGS if r != rig)
        assert {m["rig"] for ms in rec.values() for m in ms} == {rig}     # the recorder keeps its own rig
        own = {(m["seq"], m["stamps"]["capture"]) for m in rec[keys.CAMERA_IMAGE]}
        theirs = {(m["seq"], m["stamps"]["capture"]) for m in recs[other][keys.CAMERA_IMAGE]}
        assert own and not own & theirs
        for stream in DERIVED:
            got = [(m["seq"], m["stamps"].get("capture")) for m in rec[stream]]
            # latest-only inboxes drop frames by design when a starved host falls behind; the stream must carry
            # a real share of the rig's frames, and (the point) only the rig's own
            assert len(got) >= max(10, 0.2 * len(own)), (rig, stream, len(got), len(own))
            assert not [g for g in got if g in theirs], f"{other}'s frames on {rig}'s {stream}"
            # every frame is one its camera sent: recorded with the same capture stamp, or one the recorder
            # missed (publishers drop a frame on a congested link by design, so a loaded host's recorder can
            # lose a camera frame that inpaint got): then its seq is absent from the recorded camera stream
            own_seqs = {seq for seq, _ in own}
            unrecorded = [g for g in got if g not in own]
            contradicted = [g for g in unrecorded if g[0] in own_seqs]
            assert not contradicted, f"{rig}'s {stream} carries frames its camera never sent: {contradicted}"
            assert len(unrecorded) <= max(2, 0.02 * len(own)), (rig, stream, unrecorded, len(own))
        inpainted = [("inpaint" in m["stamps"]) for m in rec[keys.DETECT_KEYPOINTS]]
        assert np.mean(inpainted) >= 0.5, f"{rig}: detect mostly on raw frames: the shared inpainter fell behind"
        answers = {m["seq"] for m in rec.get(keys.SERVO_GOAL, []) if m["kind"] == "goal"}
        assert goals[rig].seq in answers and goals[other].seq not in answers, (rig, answers)

