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


def test_inpaint_auto_runs_the_occlusion_trained_detector_where_one_ships(tmp_path, monkeypatch) -> None:
    """auto = keypoint-space recovery when the profile has an occlusion-trained detector, else the gated
    inpainter; on, off, --model and the ArUco baseline are never overridden."""
    from keyservo.rig.up import UpSettings, start_chain

    monkeypatch.setenv("KEYSERVO_MODELS", str(tmp_path))   # an empty models folder first, then the package
    auto = UpSettings(profile="panda-3j5kp", detector="learned")
    assert auto.occlusion_model is not None and auto.occlusion_model.name == "detector_occluded.pt"
    assert (auto.inpaint_mode, auto.detector_model) == ("off", str(auto.occlusion_model))
    assert UpSettings(profile="panda-3j5kp", detector="learned", occluder="large").goal_scene().occluder == "large"
    assert UpSettings(profile="panda-3j5kp", detector="learned", occluder="large",
                      inpaint="off").goal_scene().occluder == "none"
    none_shipped = UpSettings(profile="planar3", detector="learned")   # planar3 has no occlusion-trained one
    assert (none_shipped.occlusion_model, none_shipped.inpaint_mode, none_shipped.detector_model) == \
        (None, "auto", "")
    for kw in ({"inpaint": "on"}, {"inpaint": "off"}, {"model": str(tmp_path / "mine.pt")}):
        s = UpSettings(profile="panda-3j5kp", detector="learned", **kw)
        assert s.occlusion_model is None and s.detector_model == kw.get("model", "")
    assert UpSettings(profile="panda-3j5kp", detector="learned", inpaint="on").inpaint_mode == "on"
    assert UpSettings(profile="panda-3j5kp", detector="aruco").inpaint_mode == "off"

    started = []

    class Recorder:                                       # records what start_chain would launch
        def start(self, name, args, **kw):
            started.append((name, args))

        def wait_ready(self, session, **kw):
            pass

    start_chain(Recorder(), None, auto)
    assert [n for n, _ in started] == ["robot_sim", "detect", "track"]
    detect_args = dict(started)["detect"]
    assert detect_args[detect_args.index("--model") + 1] == str(auto.occlusion_model)
    assert detect_args[detect_args.index("--input") + 1] == "camera"


def test_a_rig_files_path_reaches_every_child_absolute_and_names_the_run(tiny_rig, monkeypatch) -> None:
    from keyservo.rig.up import UpSettings, camera_args

    monkeypatch.chdir(tiny_rig.parent)
    s = UpSettings(profile=tiny_rig.name)                  # relative to this folder
    assert s.profile == str(tiny_rig)                      # what robot_sim, detect, track, servo and camera get
    assert camera_args(s, 10.0)[:2] == ["--profile", str(tiny_rig)]
    assert s.run_dir().name.endswith("-tiny") and s.run_dir().parent == tiny_rig.parent / "runs"
    assert UpSettings(profile="planar3").profile == "planar3"
