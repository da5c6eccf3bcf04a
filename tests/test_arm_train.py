"""keyservo arm train: a rig file to a detector (datagen, training, eval, card), resumable, and found beside the rig."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from common import model_paths as mp
from common.profiles import builtin_dir
from common.rig_toml import dumps
from keyservo.arm import train as arm_train
from keyservo.arm.paths import find_rig

# a tiny recipe: 16 frames, the smoke network for two epochs of two steps, two frames per background
TINY = ["--frames", "16", "--config", "smoke", "--epochs", "2", "--eval-frames", "2", "--threads", "1",
        "--no-progress"]


def _keyservo(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "keyservo.cli", *args], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "MUJOCO_GL": "egl", **(env or {})})


@pytest.fixture(scope="module")
def myarm(tmp_path_factory) -> Path:
    """planar3 copied to a folder of its own under the name ``myarm`` (a rig that is not built in)."""
    folder = tmp_path_factory.mktemp("rigs") / "myarm"
    folder.mkdir()
    shutil.copy(builtin_dir() / "planar3.xml", folder / "planar3.xml")
    doc = tomllib.loads((builtin_dir() / "planar3.toml").read_text())
    doc["name"] = "myarm"
    (folder / "myarm.toml").write_text(dumps(doc, header="myarm: planar3 under another name (a test rig)"))
    return folder / "myarm.toml"


@pytest.fixture(scope="module")
def trained(myarm):
    """One tiny run, stopped by an interruption after its first epoch, then run again to the end."""
    from keyservo.training import detector

    settings = arm_train.ArmTrainSettings(rig=str(myarm), frames=16, config="smoke", epochs=2, eval_frames=2,
                                          threads=1, progress=False)
    real, calls, stop = detector._epoch, [], [True]

    def counted(*args, **kwargs):            # the epochs each sitting trains; the first stops in its second
        calls.append(args[2])
        if stop[0] and len(calls) == 2:
            stop[0] = False
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    detector._epoch = counted
    try:
        with pytest.raises(KeyboardInterrupt):
            arm_train.run(settings, [str(myarm), *TINY])
        folder = myarm.parent / "myarm"
        first = json.loads((folder / "arm_train.json").read_text())
        data_mtimes = {p: p.stat().st_mtime_ns for p in (folder / "data" / "clean").iterdir()}
        calls.clear()
        rec = arm_train.run(settings, [str(myarm), *TINY])
    finally:
        detector._epoch = real
    return folder, first, rec, data_mtimes, list(calls)


def test_a_run_writes_the_model_its_card_and_the_record(trained, myarm):
    folder, _, rec, _, _ = trained
    assert (folder / "detector.pt").is_file() and (folder / "train.state.pt").is_file()
    assert len(list((folder / "data" / "clean").glob("*.png"))) == 16
    assert set(rec["stages"]["eval"]["rows"]) == {"black", "clutter", "room"}
    assert set(rec["acceptance"]) == {"black", "clutter", "room"}
    card = (folder / "detector.md").read_text()
    assert f"keyservo arm train {myarm} --frames 16" in card          # the exact command
    assert "keyservo datagen --profile" in card and "--background room --camera-jitter on" in card
    for heading in ("## Stages", "## Data", "## Training", "## Accuracy"):
        assert heading in card
    assert "| room |" in card and "| datagen |" in card
    assert "acceptance" in rec["summary"] and "total" in rec["summary"]


def test_a_second_run_resumes_the_training_and_keeps_the_data(trained):
    folder, first, rec, data_mtimes, epochs_run = trained
    assert epochs_run == [1]                                            # only the second epoch was trained again
    assert first["stages"]["datagen"]["done"] and not first["stages"]["train"]["done"]   # stopped in training
    assert first["stages"]["train"]["wall_s"] > 0
    assert rec["stages"]["train"]["resumed_from"] == 1                  # continued at the last whole epoch
    assert rec["stages"]["datagen"]["wall_s"] == first["stages"]["datagen"]["wall_s"]   # no datagen again
    assert {p: p.stat().st_mtime_ns for p in data_mtimes} == data_mtimes
    assert [h["epoch"] for h in rec["stages"]["train"]["history"]] == [1, 2]


def test_the_model_is_found_beside_the_rig_file(trained, myarm, monkeypatch):
    folder = trained[0]
    monkeypatch.delenv(mp.ENV, raising=False)
    loc = mp.locate(mp.detector_name("myarm"), rig=str(myarm))
    assert (loc.path, loc.source) == (folder / "detector.pt", "rig")
    from services.detect.backends import model_path
    assert model_path(str(myarm)) == folder / "detector.pt"
    assert not mp.locate(mp.detector_name("myarm")).found              # without the rig: not searched
    out = _keyservo("models", "--profile", str(myarm), "--json", env={mp.ENV: ""})
    row = next(r for r in json.loads(out.stdout)["models"] if r["what"] == "detector")
    assert (row["profile"], row["source"], row["path"]) == ("myarm", "rig", str(folder / "detector.pt"))


def test_a_third_run_does_nothing_again_and_a_changed_recipe_is_refused(trained, myarm):
    out = _keyservo("arm", "train", str(myarm), *TINY)
    assert out.returncode == 0, out.stderr
    assert "acceptance" in out.stdout
    rec = json.loads((trained[0] / "arm_train.json").read_text())
    assert rec["stages"]["train"]["history"] == trained[2]["stages"]["train"]["history"]
    out = _keyservo("arm", "train", str(myarm), *TINY[:-1], "--epochs", "3", "--no-progress")
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 2 and len(lines) == 1 and "another recipe (epochs: 2, now 3)" in lines[0], out.stderr


@pytest.mark.parametrize("name, hint", [
    ("no-such-arm", "no rig called 'no-such-arm'"),
    ("/no/such/rig.toml", "no such file"),
    (".", "is a folder"),
])
def test_a_name_that_is_no_rig_is_one_line(name, hint, tmp_path):
    out = _keyservo("arm", "train", name, env={"KEYSERVO_RIGS": str(tmp_path)})
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 2 and len(lines) == 1 and hint in lines[0], out.stderr


def test_a_name_in_the_users_rigs_folder_is_found(myarm, monkeypatch):
    monkeypatch.setenv("KEYSERVO_RIGS", str(myarm.parent.parent))
    assert find_rig("myarm").source == str(myarm)
    assert find_rig("planar3").name == "planar3"


def test_train_detector_scores_a_rig_files_dataset_on_that_rig(trained, myarm, tmp_path):
    from keyservo.training.detector import TrainError, TrainSettings, dataset_rig, train

    data = trained[0] / "data"
    meta = json.loads((data / "meta.json").read_text())
    assert (meta["profile"], meta["rig"]) == ("myarm", str(myarm))
    summary = train(TrainSettings(data=str(data), out=str(tmp_path / "d.pt"), state=str(tmp_path / "s.pt"),
                                  config="smoke", variant="clean", epochs=1, eval_frames=1, threads=1, progress=False))
    assert summary["eval"]["profile"] == str(myarm) and summary["eval"]["frames"] == 1
    assert dataset_rig({"profile": "planar3"}) == "planar3"
    with pytest.raises(TrainError, match="is gone"):
        dataset_rig({**meta, "rig": str(tmp_path / "gone.toml")})


def test_an_occlusion_trained_detector_is_the_rigs_occlusion_model_too(trained, myarm):
    """With an occluding recipe `arm train` links detector_occluded.pt to the detector, so `up --inpaint auto`
    runs it on raw frames with no inpainter; a clean recipe leaves no such link (auto: the inpainter)."""
    from keyservo.rig.up import UpSettings

    layout = arm_train.Layout(find_rig(str(myarm)), trained[0].parent)
    assert layout.folder == trained[0] and arm_train.occlusion_trained(arm_train.DEFAULT_CONFIG)
    try:
        arm_train.link_occlusion_model(layout, arm_train.ArmTrainSettings(rig=str(myarm)))
        assert arm_train.occlusion_trained("room-lean-occ")                      # 2D overlays alone count too
        assert layout.occluded.is_symlink() and layout.occluded.read_bytes() == layout.weights.read_bytes()
        up = UpSettings(profile=str(myarm), detector="learned", inpaint="auto", occluder="moving")
        assert up.occlusion_model is not None and up.occlusion_model.samefile(layout.weights)
        assert up.inpaint_mode == "off" and up.min_confidence == 0.6      # its guesses under occluders gated
        assert UpSettings(profile=str(myarm), detector="learned", inpaint="auto",
                          track_min_confidence=0.2).min_confidence == 0.2
    finally:
        arm_train.link_occlusion_model(layout, arm_train.ArmTrainSettings(rig=str(myarm), config="smoke"))
    assert not layout.occluded.is_symlink()
    up = UpSettings(profile=str(myarm), detector="learned", inpaint="auto", occluder="moving")
    assert up.occlusion_model is None and up.inpaint_mode == "auto" and up.min_confidence == 0.0


def test_results_records_the_run_as_a_figure_row(trained, tmp_path):
    from keyservo.evaluate.results import load

    rec = trained[2]
    path = tmp_path / "arm_train.json"
    arm_train.record_figure(rec, "myarm", str(path))
    fig = load(path)
    (row,) = fig.rows
    assert row.key == "myarm" and row.cells["total"].endswith(" min")
    assert set(arm_train.BACKGROUNDS) <= set(row.cells)
    for bg, ev in rec["stages"]["eval"]["rows"].items():
        score = "no detection" if ev["mean_px"] is None else f"{ev['within5_pct']:.1f} % / {ev['mean_px']:.2f} px"
        assert row.cells[bg] == score + ("" if rec["acceptance"][bg] else " (not met)")


def test_a_recipe_that_reads_twins_gets_them_from_its_datagen(myarm):
    """The default recipe reads 3D-occluded twins, so its datagen renders them (all 3D: the trainer draws the 2D
    overlays itself) and says so in the recorded command; a recipe without twins renders none."""
    layout = arm_train.Layout(find_rig(str(myarm)), myarm.parent)
    twins = arm_train.ArmTrainSettings(rig=str(myarm))
    assert twins.recipe()["occlusion"] == "on" and twins.recipe()["render3d_share"] == 1.0
    assert "--occlusion on --render3d-share 1" in arm_train.datagen_command(layout, twins)
    assert arm_train.datagen_settings(layout, twins).occlusion == "on"
    plain = arm_train.ArmTrainSettings(rig=str(myarm), config="room-lean-occ")
    assert "occlusion" not in plain.recipe() and "--occlusion" not in arm_train.datagen_command(layout, plain)
    assert arm_train.datagen_settings(layout, plain).occlusion == "off"
