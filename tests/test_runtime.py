"""Inference runtimes (common.inference) on the committed weights: parity with torch, fallbacks, the export
cache, the ``--runtime`` setting, and the detect and inpaint services on their default runtimes.

Tolerances. f32 runtimes (onnx, openvino) compute what torch computes in another order: keypoints within
1e-3 px and confidences within 1e-4 of torch's, repainted frames within 2 grey levels. bf16 keeps 8 mantissa
bits: keypoints within 0.5 px, confidences within 0.05, repainted frames within 0.5 grey levels on average
and PSNR inside the occluder masks within 0.2 dB of torch's.
"""

from __future__ import annotations

import logging
import os
import sys
import time

import numpy as np
import pytest

from common import inference, keys
from common.inference import DETECTOR_RUNTIME, INPAINTER_RUNTIME, RUNTIMES, ExportCache, check_runtime, network_threads
from common.messages import Frame, Keypoints
from common.model_paths import OCCLUSION_INPAINTER, detector_name, resolve
from services.detect.learned import LearnedBackend, LearnedSettings
from services.detect.stage import DetectSettings
from services.inpaint.inpainter import InpainterSettings, OcclusionInpainter
from services.inpaint.stage import InpaintSettings
from tests.conftest import Tap

PROFILE = "panda-3j5kp"
K = 5
FAST = [r for r in RUNTIMES if r != "torch"]


@pytest.fixture(scope="module")
def detector_path():
    return resolve(detector_name(PROFILE))


@pytest.fixture(scope="module")
def inpainter_path():
    return resolve(OCCLUSION_INPAINTER)


@pytest.fixture(scope="module")
def frames():
    """Three marker-free renders at random poses with the small occluders, and their unoccluded twins."""
    from sim.scene import Scene, SceneSettings, sample_goal

    rng = np.random.default_rng(5)
    out = []
    with Scene(SceneSettings(PROFILE, markers=False, occluder="small", seed=5)) as scene:
        for _ in range(3):
            scene.set_q(sample_goal(scene, rng))
            out.append((scene.render(), scene.render(occluders=False), scene.truth()))
    return out


@pytest.fixture(scope="module")
def torch_detector(detector_path):
    return LearnedBackend(K, detector_path, LearnedSettings(runtime="torch"))


@pytest.fixture(scope="module")
def torch_inpainter(inpainter_path):
    return OcclusionInpainter(inpainter_path, InpainterSettings(runtime="torch"))


def _psnr_in_masks(outs, frames) -> float:
    se = n = 0.0
    for out, (occluded, clean, _) in zip(outs, frames):
        m = np.abs(occluded.astype(np.int16) - clean).max(axis=2) > 0
        se += float(((out[m].astype(np.float64) - clean[m]) ** 2).sum())
        n += 3 * int(m.sum())
    return 10 * np.log10(255.0 ** 2 / (se / n))


# --------------------------------------------------------------------------------------------- parity


@pytest.mark.parametrize("runtime", FAST)
def test_detector_runtime_matches_torch_on_the_committed_weights(runtime, detector_path, torch_detector, frames):
    det = LearnedBackend(K, detector_path, LearnedSettings(runtime=runtime))
    assert det.runtime == runtime                      # no fallback: the runtime itself ran
    xy_tol, conf_tol = (0.5, 0.05) if runtime.endswith("bf16") else (1e-3, 1e-4)
    for _, clean, truth in frames:
        xy, conf = det.predict(clean)
        xy0, conf0 = torch_detector.predict(clean)
        assert np.abs(xy - xy0).max() <= xy_tol and np.abs(conf - conf0).max() <= conf_tol
        assert np.linalg.norm(xy - truth, axis=1).max() < 5.0        # and it still finds the arm
        assert (conf >= 0.3).all()


@pytest.mark.parametrize("runtime", FAST)
def test_inpainter_runtime_matches_torch_on_the_committed_weights(runtime, inpainter_path, torch_inpainter, frames):
    inp = OcclusionInpainter(inpainter_path, InpainterSettings(runtime=runtime))
    assert inp.runtime == runtime
    outs, refs = [inp(f[0]) for f in frames], [torch_inpainter(f[0]) for f in frames]
    diff = np.array([np.abs(a.astype(np.int16) - b) for a, b in zip(outs, refs)])
    if runtime.endswith("bf16"):
        assert diff.mean() <= 0.5
    else:
        assert diff.max() <= 2
    assert _psnr_in_masks(outs, frames) >= _psnr_in_masks(refs, frames) - 0.2
    assert _psnr_in_masks(refs, frames) > _psnr_in_masks([f[0] for f in frames], frames) + 3   # it does repaint


# --------------------------------------------------------------------------------------------- fallbacks, cache


@pytest.mark.parametrize("runtime, package", [("onnx", "onnxruntime"), ("openvino", "openvino")])
def test_a_missing_runtime_package_falls_back_to_torch_with_one_warning(runtime, package, detector_path,
                                                                        torch_detector, frames, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, package, None)          # `import <package>` now raises ImportError
    with caplog.at_level(logging.WARNING, logger="keyservo.inference"):
        det = LearnedBackend(K, detector_path, LearnedSettings(runtime=runtime))
    assert det.runtime == "torch"
    warned = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warned) == 1 and package in warned[0].getMessage() and "torch" in warned[0].getMessage()
    np.testing.assert_array_equal(det.predict(frames[0][1])[0], torch_detector.predict(frames[0][1])[0])


def test_a_failed_export_falls_back_to_torch(inpainter_path, tmp_path, monkeypatch, caplog):
    def broken(*_a, **_k):
        raise RuntimeError("exporter broke")

    monkeypatch.setattr(inference, "export_onnx", broken)
    with caplog.at_level(logging.WARNING, logger="keyservo.inference"):
        inp = OcclusionInpainter(inpainter_path, InpainterSettings(runtime="openvino", cache_dir=str(tmp_path)))
    assert inp.runtime == "torch"
    assert any("exporter broke" in r.getMessage() for r in caplog.records)


def test_a_runtime_off_torch_on_the_start_up_check_falls_back(detector_path, monkeypatch, caplog):
    real = inference._build

    class Off:
        def __init__(self, net):
            self.net, self.runtime = net, net.runtime

        def __call__(self, *x):
            return tuple(o + 1.0 for o in self.net(*x))      # a runtime that computes something else

    monkeypatch.setattr(inference, "_build", lambda *a: Off(real(*a)))
    with caplog.at_level(logging.WARNING, logger="keyservo.inference"):
        det = LearnedBackend(K, detector_path, LearnedSettings(runtime="onnx"))
    assert det.runtime == "torch"
    assert any("start-up check" in r.getMessage() for r in caplog.records)


def test_the_export_is_cached_by_the_weights_sha256_and_reused(detector_path, tmp_path, monkeypatch):
    LearnedBackend(K, detector_path, LearnedSettings(runtime="onnx", cache_dir=str(tmp_path)))
    files = list(tmp_path.glob("*.onnx"))
    assert len(files) == 1 and files[0].name.startswith(inference.file_sha256(detector_path) + "-")
    assert not list(tmp_path.glob("*.part"))

    def no_export(*_a, **_k):
        raise AssertionError("exported again")

    monkeypatch.setattr(inference, "export_onnx", no_export)      # a second start reads the file
    again = LearnedBackend(K, detector_path, LearnedSettings(runtime="openvino", cache_dir=str(tmp_path)))
    assert again.runtime == "openvino" and len(list(tmp_path.glob("*.onnx"))) == 1


def test_the_cache_key_changes_with_what_the_graph_computes():
    cache, x = ExportCache("/nonexistent"), [np.zeros((1, 8, 8, 3), np.uint8)]
    key = cache.key("ab" * 32, "DetectorGraph/1 fuse=True", x)
    assert key != cache.key("cd" * 32, "DetectorGraph/1 fuse=True", x)
    assert key != cache.key("ab" * 32, "DetectorGraph/1 fuse=False", x)
    assert key != cache.key("ab" * 32, "DetectorGraph/1 fuse=True", [np.zeros((1, 16, 16, 3), np.uint8)])


def test_an_unwritable_cache_folder_only_costs_the_export(detector_path, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    det = LearnedBackend(K, detector_path, LearnedSettings(runtime="onnx", cache_dir=str(blocker / "cache")))
    assert det.runtime == "onnx"


# --------------------------------------------------------------------------------------------- the setting


def test_a_bad_runtime_is_one_line_naming_the_choices():
    with pytest.raises(ValueError) as err:
        check_runtime("tensorrt")
    msg = str(err.value)
    assert "\n" not in msg and "--runtime 'tensorrt'" in msg and all(r in msg for r in RUNTIMES)
    for build in (lambda: LearnedSettings(runtime="gpu"), lambda: InpainterSettings(runtime="gpu")):
        with pytest.raises(ValueError, match="choose one of torch, onnx, openvino"):
            build()


def test_threads_default_to_two_for_a_runtime_and_one_for_torch(monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    assert network_threads(0, "onnx") == network_threads(0, "openvino") == 2 and network_threads(0, "torch") == 1
    assert network_threads(3, "torch") == 3 and network_threads(1, "onnx") == 1    # a count given is kept
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert network_threads(0, "onnx") == 1
    for build in (lambda: LearnedSettings(threads=-1), lambda: InpainterSettings(threads=-1),
                  lambda: DetectSettings(threads=-1), lambda: InpaintSettings(threads=-2)):
        with pytest.raises(ValueError, match="--threads"):
            build()


@pytest.mark.parametrize("module", ["services.detect.__main__", "services.inpaint.__main__"])
def test_a_bad_runtime_flag_exits_2_with_one_line(module, capsys):
    import importlib

    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as exc:
        main(["--runtime", "tensorrt"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--runtime 'tensorrt'" in err and "openvino" in err


def test_eval_detector_and_bench_take_the_runtime(capsys):
    from keyservo.evaluate import detector as eval_detector
    from keyservo.rig.bench import BenchSettings

    assert eval_detector.main(["--profile", PROFILE, "--runtime", "nope"]) == 2
    assert "--runtime 'nope'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="choose one of"):
        BenchSettings(runtime="nope")
    assert BenchSettings(runtime="openvino").runtime == "openvino"


def test_up_and_bench_pass_the_runtime_to_detect_and_inpaint_only():
    from keyservo.rig.up import UpSettings, start_chain

    class Launch:                                         # what start_chain would start, by name
        def __init__(self):
            self.started = {}

        def start(self, name, args, **kw):
            self.started[name] = args

        def wait_ready(self, session, **kw):
            pass

    for runtime, want in (("openvino", ["--runtime", "openvino"]), ("", [])):
        launch = Launch()
        start_chain(launch, None, UpSettings(profile=PROFILE, detector="learned", inpaint="on", runtime=runtime))
        for name, args in launch.started.items():
            got = args[args.index("--runtime"):args.index("--runtime") + 2] if "--runtime" in args else []
            assert got == (want if name in ("detect", "inpaint") else []), (name, args)
    with pytest.raises(ValueError, match="choose one of"):
        UpSettings(runtime="nope")


def test_eval_detector_reports_the_runtime_it_ran(capsys):
    from keyservo.evaluate import detector as eval_detector

    result = eval_detector.evaluate(eval_detector.EvalSettings(profile=PROFILE, frames=2, runtime="openvino"))
    assert result["runtime"] == "openvino" and result["within5_pct"] == 100.0
    assert eval_detector.main(["--profile", PROFILE, "--frames", "1", "--runtime", "onnx"]) == 0
    assert "(onnx)" in capsys.readouterr().out                 # the text report names what ran


# --------------------------------------------------------------------------------------------- the services


def test_detect_and_inpaint_stages_run_on_their_default_runtimes(frames):
    from services.detect.stage import DetectSettings, DetectStage
    from services.inpaint.stage import InpaintSettings, InpaintStage

    assert DetectSettings().runtime == DETECTOR_RUNTIME and InpaintSettings().runtime == INPAINTER_RUNTIME
    detect = DetectStage(DetectSettings(profile=PROFILE, backend="learned", input="inpaint"))
    inpaint = InpaintStage(InpaintSettings(device="cpu"))
    assert detect.backend.runtime == DETECTOR_RUNTIME
    assert inpaint._inpainter.runtime == INPAINTER_RUNTIME
    occluded, _, truth = frames[0]
    raw = Frame(seq=3, image=occluded, source="sim")
    raw.stamp("camera")
    repainted = inpaint.process(raw)
    assert repainted.source == "sim+inpainted" and "inpaint" in repainted.stamps
    kp = detect.process(repainted)
    assert kp.seq == 3 and kp.image_size == (480, 480) and "detect" in kp.stamps
    found = kp.visible
    assert found.sum() >= 4 and np.linalg.norm(kp.xy[found] - truth[found], axis=1).max() < 5.0


def test_detect_and_inpaint_services_run_on_their_default_runtimes(rig_net, frames, tmp_path, detector_path,
                                                                  inpainter_path):
    """Real processes: camera/image → inpaint → detect over Zenoh, each logging the runtime it runs."""
    session, pipe, _ = rig_net
    pipe.start("inpaint", ["--policy", "always", "--device", "cpu"])
    pipe.start("detect", ["--profile", PROFILE, "--backend", "learned", "--input", "inpaint"])
    pipe.wait_ready(session, timeout_s=120)
    tap = Tap(session, keys.DEFAULT_RIG, [keys.DETECT_KEYPOINTS])
    occluded, _, truth = frames[0]

    def inpainted() -> list[Keypoints]:    # detect may start on camera/image, before an inpainted frame came
        return [kp for kp in (Keypoints.decode(p) for _, p in tap.get(keys.DETECT_KEYPOINTS)) if "inpaint" in kp.stamps]

    deadline, seq = time.monotonic() + 60, 0
    while time.monotonic() < deadline and not inpainted():
        seq += 1
        f = Frame(seq=seq, image=occluded, source="sim")
        f.stamp("camera")
        session.put(keys.key(keys.DEFAULT_RIG, keys.CAMERA_IMAGE), f.encode())
        time.sleep(0.2)
    assert inpainted(), "no detection on an inpainted frame"
    kp = inpainted()[0]
    assert kp.visible.sum() >= 4
    assert np.linalg.norm(kp.xy[kp.visible] - truth[kp.visible], axis=1).max() < 5.0
    pipe.stop()
    detect_log, inpaint_log = (tmp_path / "detect.log").read_text(), (tmp_path / "inpaint.log").read_text()
    assert f"runtime {DETECTOR_RUNTIME} (asked: {DETECTOR_RUNTIME})" in detect_log
    assert f"runtime {INPAINTER_RUNTIME} (asked: {INPAINTER_RUNTIME})" in inpaint_log
    # two threads for each network's runtime and resize (on a host with two cores or more), one in the process's
    # pools: torch's OpenMP and OpenCV's would wait at their barriers whenever another process holds the other core
    threads = min(2, os.cpu_count() or 1)
    assert f"{threads} thread(s); process: torch 1, OpenCV 1" in detect_log
    assert f"{threads} thread(s); process: torch 1, OpenCV 1" in inpaint_log
    # which weights each service loaded: the defaults, as `keyservo models` resolves them
    assert f"; weights {detector_path}" in detect_log
    assert f"; weights {inpainter_path}" in inpaint_log
