"""The detector trainer: dataset reading, label-consistent augmentation, targets, resume, and the smoke recipe."""

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from keyservo.evaluate import detector as eval_detector
from keyservo.training import detector as train_detector
from keyservo.training.card import reproducing_argv
from keyservo.training.detector import RECIPES, TrainError, TrainSettings, make_targets, train
from keyservo.training.detector_data import (
    augment,
    decoy_mask,
    decoy_remover_spec,
    jpeg_round_trip,
    load_samples,
    load_training_set,
    refill_masks,
)
from services.detect.learned import ModelConfig, decode, load_model


def write_dataset(out: Path, profile: str, n: int, seed: int) -> Path:
    """A marker-free dataset in the `keyservo datagen` layout: random poses in the profile's goal box."""
    from sim.scene import Scene, SceneSettings

    (out / "images").mkdir(parents=True)
    (out / "labels").mkdir()
    rng = np.random.default_rng(seed)
    with Scene(SceneSettings(profile, markers=False)) as scene:
        p = scene.profile
        for i in range(n):
            q = np.array(p.home, float)
            q[list(p.active_index)] = rng.uniform(p.goal_low, p.goal_high)
            scene.set_q(q)
            cv2.imwrite(str(out / "images" / f"{i:06d}.png"), scene.render())
            uv = scene.truth().tolist()
            (out / "labels" / f"{i:06d}.json").write_text(json.dumps({
                "id": f"{i:06d}", "image_rgb": f"images/{i:06d}.png", "bboxes": [[x - 10, y - 10, x + 10, y + 10]
                                                                                for x, y in uv],
                "keypoints": [[[x, y, 1]] for x, y in uv], "truth": uv, "q": q.tolist()}))
    (out / "meta.json").write_text(json.dumps({"profile": profile, "frames": n, "seed": seed, "markers": "off",
                                               "image_size": [480, 480]}))
    return out


@pytest.fixture(scope="module")
def planar3_data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("planar3") / "data", "planar3", 96, seed=3)


@pytest.fixture(scope="module")
def mini_data(tmp_path_factory):
    """16 frames: enough for the resume and error paths (two smoke batches an epoch)."""
    return write_dataset(tmp_path_factory.mktemp("mini") / "data", "planar3", 16, seed=4)


@pytest.fixture(scope="module")
def smoke_run(planar3_data, tmp_path_factory):
    """The smoke recipe on 96 planar3 frames: (training summary, weights path)."""
    out = tmp_path_factory.mktemp("smoke") / "detector.pt"
    argv = ["--data", str(planar3_data), "--out", str(out), "--state", str(out.with_suffix(".state")),
            "--config", "smoke", "--labels", "truth", "--eval-frames", "3", "--no-progress"]
    summary = train(TrainSettings(data=str(planar3_data), out=str(out), state=str(out.with_suffix(".state")),
                                  config="smoke", labels="truth", eval_frames=3, threads=1, progress=False), argv)
    return summary, out


def test_smoke_recipe_learns_and_beats_the_mean_position_baseline(smoke_run, planar3_data):
    summary, out = smoke_run
    losses = [r["loss"] for r in summary["history"]]
    assert losses[-1] < 0.5 * losses[0]
    _, xy, known, _ = load_samples(planar3_data, "images", "truth")
    mean_pos = np.nanmean(np.where(known[..., None], xy, np.nan), axis=0)          # (K, 2)
    res = eval_detector.evaluate(eval_detector.EvalSettings(profile="planar3", model=str(out), frames=12, threads=1),
                                 return_arrays=True)
    baseline = np.linalg.norm(res["truth"] - mean_pos, axis=-1).mean()
    assert res["detection_pct"] >= 90.0
    assert res["mean_px"] < 0.5 * baseline, (res["mean_px"], baseline)
    card = out.with_suffix(".md").read_text()
    assert "--config smoke" in card and '"profile": "planar3"' in card and "Wall time" in card
    assert "## Accuracy" in card and summary["eval"]["frames"] == 3


def test_resume_continues_to_the_same_weights(mini_data, tmp_path):
    def settings(name, epochs, resume=False):
        return TrainSettings(data=str(mini_data), out=str(tmp_path / f"{name}.pt"),
                             state=str(tmp_path / f"{name}.state"), config="smoke", labels="truth",
                             epochs=epochs, seed=5, resume=resume, threads=1, progress=False)
    # 2 epochs straight, against 1 epoch, stop, and resume for the second
    train(settings("straight", 2))
    first = train(dataclasses.replace(settings("resumed", 2), stop_after=1))
    assert [r["epoch"] for r in first["history"]] == [1]
    again = train(settings("resumed", 2, resume=True))
    assert [r["epoch"] for r in again["history"]] == [1, 2]
    a = load_model(tmp_path / "straight.pt").state_dict()
    b = load_model(tmp_path / "resumed.pt").state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=0, rtol=0)


def test_resume_without_a_state_or_with_another_recipe_is_an_error(mini_data, tmp_path):
    base = dict(data=str(mini_data), out=str(tmp_path / "m.pt"), state=str(tmp_path / "m.state"),
                labels="truth", threads=1, progress=False)
    with pytest.raises(TrainError, match="no training state"):
        train(TrainSettings(**base, config="smoke", epochs=1, resume=True))
    train(TrainSettings(**base, config="smoke", epochs=1))
    with pytest.raises(TrainError, match="another model config or epoch count"):
        train(TrainSettings(**base, config="smoke", epochs=3, resume=True))


def test_labels_aruco_ignores_undetected_keypoints_and_truth_uses_the_sim(mini_data, tmp_path):
    planar3_data = mini_data
    data = tmp_path / "d"
    (data / "labels").mkdir(parents=True)
    (data / "images").mkdir()
    (data / "meta.json").write_text((planar3_data / "meta.json").read_text())
    lab = json.loads((planar3_data / "labels" / "000000.json").read_text())
    lab["keypoints"][2] = [[0, 0, 0]]
    (data / "labels" / "000000.json").write_text(json.dumps(lab))
    (data / "images" / "000000.png").write_bytes((planar3_data / "images" / "000000.png").read_bytes())
    _, xy, known, meta = load_samples(data, "images", "aruco")
    assert known.tolist() == [[True, True, False, True, True]] and meta["profile"] == "planar3"
    _, xy_t, known_t, _ = load_samples(data, "images", "truth")
    assert known_t.all() and np.allclose(xy_t[0], lab["truth"])
    with pytest.raises(ValueError, match="removed_telea"):
        load_samples(data, "removed_telea", "aruco")


def test_shift_augmentation_moves_labels_with_the_image():
    s, wh = 64, (128, 128)                                    # frame px = 2 input px
    img = np.zeros((1, s, s, 3), np.uint8)
    img[0, 20, 30] = 255                                      # a dot at input px (30, 20) = frame px (60.5, 40.5)
    xy = np.array([[[60.5, 40.5]]])
    recipe = RECIPES["smoke"].__class__(shift_px=6, shift_p=1.0, gain=0, contrast=0, bias=0, channel_gain=0,
                                        blur_p=0, noise=0)
    rng = np.random.default_rng(1)
    for _ in range(5):
        out, labels = augment(img, xy, np.ones((1, 1), bool), recipe, wh, rng)
        yy, xx = np.unravel_index(out[0, ..., 0].argmax(), (s, s))
        np.testing.assert_allclose((labels[0, 0] + 0.5) / 2 - 0.5, [xx, yy])


def test_decoys_sit_on_the_arm_away_from_markers_and_keypoints():
    img = np.zeros((200, 200, 3), np.uint8)
    img[20:180, 80:120] = 220                                  # a vertical "arm", 40 px wide
    markers = np.zeros((200, 200), np.uint8)
    markers[40:60, 90:110] = 1                                 # marker 0's mask, keypoint at its centre
    xy = np.array([[99.5, 49.5]])
    rng = np.random.default_rng(0)
    for _ in range(10):
        mask = decoy_mask(markers, img, xy, 3, rng)
        n, lab, stats, cent = cv2.connectedComponentsWithStats((mask > 0).astype(np.uint8))
        assert 1 <= n - 1 <= 3
        assert not (mask > 0)[markers > 0].any()
        for c in cent[1:]:
            near = img[int(c[1] - 0.5):int(c[1] + 0.5) + 1, int(c[0] - 0.5):int(c[0] + 0.5) + 1]
            assert near.any()                                                        # centred on the arm
            assert np.hypot(*(c - xy[0])) >= 10                                      # not on a keypoint
        assert (stats[1:, cv2.CC_STAT_AREA] == 400).all()                            # copies of the marker mask


def test_refill_changes_only_the_removal_regions():
    img = np.full((64, 64, 3), 200, np.uint8)
    img[:, :32] = 90
    markers = np.zeros((64, 64), np.uint8)
    markers[10:20, 28:38] = 1
    markers[40:50, 5:15] = 2
    rng = np.random.default_rng(0)
    changed = np.zeros((64, 64), bool)
    for _ in range(20):
        out = refill_masks(img, markers, 1.0, rng)
        assert (out[markers == 0] == img[markers == 0]).all()
        changed |= (out != img).any(-1)
    assert changed[markers == 1].any() and changed[markers == 2].any()
    assert refill_masks(img, markers, 0.0, rng) is img


def test_marker_removed_datasets_load_with_decoys_and_masks(mini_data, tmp_path):
    data = tmp_path / "on"
    shutil.copytree(mini_data, data)
    meta = json.loads((data / "meta.json").read_text())
    (data / "meta.json").write_text(json.dumps({**meta, "markers": "on", "removal": "telea"}))
    (data / "masks").mkdir()
    for lf in sorted((data / "labels").glob("*.json")):
        markers = np.zeros((480, 480), np.uint8)
        for i, (x, y) in enumerate(json.loads(lf.read_text())["truth"]):
            markers[int(y) - 12:int(y) + 12, int(x) - 12:int(x) + 12] = i + 1
        cv2.imwrite(str(data / "masks" / f"{lf.stem}.png"), markers)
    plain = load_training_set(data, "images", "truth", 128)
    ts = load_training_set(data, "images", "truth", 128, decoys=1.0, keep_masks=True, seed=1)
    assert plain.masks is None and plain.decoy_removal == "none"
    assert ts.decoy_removal == "telea" and ts.masks.shape == (16, 128, 128) and ts.masks.max() == 5
    assert (ts.images != plain.images).any()                       # some frames got decoys
    clean = load_training_set(data, "clean" if (data / "clean").is_dir() else "images", "truth", 128,
                              decoys=1.0, decoy_removal="none", keep_masks=True)
    assert clean.decoy_removal == "none" and (clean.images == plain.images).all()


def test_decoy_removal_follows_the_variant():
    on = {"markers": "on", "removal": "telea"}
    assert decoy_remover_spec(on, "images", "auto") == "telea"
    assert decoy_remover_spec({**on, "removal": "net=pkg.mod:fn"}, "images", "auto") == "pkg.mod:fn"
    assert decoy_remover_spec(on, "clean", "auto") == "none"
    assert decoy_remover_spec({"markers": "off"}, "images", "auto") == "none"
    assert decoy_remover_spec(on, "removed_telea", "auto") == "telea"
    assert decoy_remover_spec(on, "removed_net", "auto") == "keyservo.data.marker_removal:MarkerRemover"
    with pytest.raises(TrainError, match="--decoy-removal"):
        decoy_remover_spec(on, "removed_lama", "auto")
    assert decoy_remover_spec(on, "removed_lama", "pkg.mod:fn") == "pkg.mod:fn"


def test_targets_decode_back_to_the_labels():
    cfg = ModelConfig(n_keypoints=3, input_size=128)
    wh = (480, 480)
    xy = np.array([[[100.3, 200.7], [479.2, 0.1], [-20.0, 50.0]]])   # the last is off the frame
    known = np.ones((1, 3), bool)
    heat, mask, present, centre, near = make_targets(xy, known, cfg, wh)
    assert present.tolist() == [[True, True, False]] and heat[0, 2].max() == 0 and heat[0, 0].max() == 1
    g = cfg.grid
    jj, ii = torch.meshgrid(torch.arange(g).float(), torch.arange(g).float(), indexing="xy")
    offsets = torch.stack([t for c in centre[0] for t in (c[0] - jj, c[1] - ii)])[None]
    logits = torch.logit(heat.clamp(1e-6, 1 - 1e-6))
    cells, _ = decode(logits.numpy(), offsets.numpy())
    from services.detect.learned import cells_to_frame
    np.testing.assert_allclose(cells_to_frame(cells[0, :2], cfg, wh), xy[0, :2], atol=1e-3)


def test_missing_model_or_data_is_a_one_line_error(capsys, tmp_path):
    rc = eval_detector.main(["--profile", "planar3", "--model", str(tmp_path / "none.pt"), "--frames", "1"])
    assert rc == 2 and "no detector model" in capsys.readouterr().err
    assert train_detector.main(["--data", str(tmp_path / "nothing"), "--no-progress"]) == 2
    assert "nothing" in capsys.readouterr().err


def test_eval_runs_on_the_clutter_background_and_under_occluders(capsys, smoke_run):
    _, out = smoke_run
    rc = eval_detector.main(["--profile", "planar3", "--model", str(out), "--frames", "2", "--background", "clutter",
                             "--occluder", "large", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert rc == 0 and result["background"] == "clutter" and result["occluder"] == "large"
    assert result["frames"] == 2 and 0.0 <= result["detection_pct"] <= 100.0
    rc = eval_detector.main(["--profile", "planar3", "--model", str(out), "--frames", "1", "--occluder", "huge"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "choose one of" in err and len(err.splitlines()) == 1


def test_eval_json_has_the_contract_fields(capsys, smoke_run):
    _, out = smoke_run
    assert eval_detector.main(["--profile", "planar3", "--model", str(out), "--frames", "2", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert set(figures) == {"within5_pct", "within10_pct", "mean_px", "rmse_px", "detection_pct", "failure_pct",
                            "ms_p50", "frames", "background", "occluder"}


def test_model_card_command_drops_resume_and_stop_after():
    argv = ["--data", "d", "--epochs", "10", "--stop-after", "4", "--resume", "--stop-after=2", "--seed", "0"]
    assert reproducing_argv(argv) == ["--data", "d", "--epochs", "10", "--seed", "0"]


def test_jpeg_augmentation_adds_artefacts_and_keeps_older_recipes_streams():
    """The room recipe's JPEG round trip changes pixels (not labels); with jpeg_p = 0 it draws nothing, so a
    recipe without it gives exactly the batch it gave before the step existed."""
    rng_img = np.random.default_rng(0)
    images = rng_img.integers(0, 256, size=(3, 64, 64, 3), dtype=np.uint8)
    xy = rng_img.uniform(10, 50, size=(3, 2, 2))
    known = np.ones((3, 2), bool)
    base = dataclasses.replace(RECIPES["default"], input_size=64, shift_p=0.0)
    a, la = augment(images, xy, known, base, (64, 64), np.random.default_rng(5))
    b, lb = augment(images, xy, known, dataclasses.replace(base, jpeg_quality=(1, 2)), (64, 64),
                    np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    c, lc = augment(images, xy, known, dataclasses.replace(base, jpeg_p=1.0, jpeg_quality=(10, 10)), (64, 64),
                    np.random.default_rng(5))
    np.testing.assert_array_equal(la, lc)
    assert 0.01 < float(np.abs(c - a).mean()) < 0.3                   # quality 10: visible blocking, same image
    np.testing.assert_allclose(jpeg_round_trip(np.full((16, 16, 3), 0.5, np.float32), 95), 0.5, atol=0.01)
    assert RECIPES["room"].jpeg_p > 0 and RECIPES["default"].jpeg_p == 0


@pytest.mark.parametrize("name, recipe", [("detector.pt", "room-lean"), ("detector_fast.pt", "room-fast")])
def test_the_committed_lean_detectors_match_their_recipe_and_card_and_find_the_arm(name, recipe):
    """models/panda-3j5kp/detector.pt (the default) and detector_fast.pt: their recipe's network, under half the
    MACs of detector_wide.pt (the former default), a card that quotes its command, and sub-2-px keypoints on fresh
    renders."""
    from common.model_paths import resolve
    from keyservo.evaluate.detector import render_frames
    from services.detect.learned import LearnedBackend, count_macs

    path = resolve(f"panda-3j5kp/{name}")
    lean, wide = load_model(path), load_model(resolve("panda-3j5kp/detector_wide.pt"))
    r, c = RECIPES[recipe], lean.config
    assert (c.widths, c.blocks, c.fpn_width, c.head_width) == (r.widths, r.blocks, r.fpn_width, r.head_width)
    assert count_macs(lean) < 0.5 * count_macs(wide)
    card = path.with_suffix(".md").read_text()
    assert f"keyservo train detector --data data/panda-3j5kp-room --config {recipe}" in card
    assert "Wall time" in card and "## Accuracy" in card
    backend = LearnedBackend(5, path)
    errors = [np.linalg.norm(backend.detect(image).xy - truth, axis=1) for image, truth in
              render_frames("panda-3j5kp", 4, 910000)]
    assert np.isfinite(errors).all() and np.mean(errors) < 2.0


def test_occlusion_augmentation_covers_keypoints_and_keeps_labels():
    """occlude_p = 1 pastes occluders near the keypoints and keeps every label (the network learns hidden
    keypoints); occlude_p = 0 draws nothing, so the other recipes keep their exact random streams."""
    images = np.full((4, 64, 64, 3), 90, np.uint8)
    xy = np.tile(np.array([[[40.0, 40.0], [80.0, 90.0]]]), (4, 1, 1))          # frame px, 128 x 128 frames
    known = np.ones((4, 2), bool)
    base = dataclasses.replace(RECIPES["default"], input_size=64, shift_p=0.0, blur_p=0.0, noise=0.0, gain=0.0,
                               contrast=0.0, bias=0.0, channel_gain=0.0)
    a, la = augment(images, xy, known, base, (128, 128), np.random.default_rng(3))
    b, lb = augment(images, xy, known, dataclasses.replace(base, occlude_p=1.0), (128, 128),
                    np.random.default_rng(3))
    np.testing.assert_array_equal(la, lb)                             # hidden or not, each keypoint keeps its label
    changed = np.abs(b - a).max(axis=3) > 0
    assert changed.any(axis=(1, 2)).all()                             # every frame occluded
    near = np.zeros((64, 64), bool)
    near[8:32, 8:32] = near[33:57, 28:52] = True                      # around the two keypoints (input px)
    assert (changed & near).any(axis=(1, 2)).all()                    # over or beside a keypoint
    c, _ = augment(images, xy, known, dataclasses.replace(base, occlude_p=0.0), (128, 128), np.random.default_rng(3))
    np.testing.assert_array_equal(a, c)
    assert RECIPES["room-lean-occ"].occlude_p > 0 and RECIPES["room-lean"].occlude_p == 0


def test_occluded_twins_are_read_with_the_frames_and_replace_them_at_occluded_p(mini_data, tmp_path):
    """A recipe with occluded_p reads each frame's 3D-occluded twin (occluded/) beside it, and augment then
    takes the twin with that chance, labels kept and no 2D overlay on top; a dataset without occluded/ is a
    one-line error naming the datagen option."""
    with pytest.raises(TrainError, match="--occlusion on") as e:
        load_training_set(mini_data, "images", "truth", 64, occluded=True)
    assert "\n" not in str(e.value)
    data = tmp_path / "twins"
    shutil.copytree(mini_data, data)
    (data / "occluded").mkdir()
    for p in sorted((data / "images").glob("*.png")):
        twin = cv2.imread(str(p))
        twin[100:300, 100:300] = (0, 200, 0)                         # a green "occluder"
        cv2.imwrite(str(data / "occluded" / p.name), twin)
    ts = load_training_set(data, "images", "truth", 64, occluded=True)
    assert ts.occluded.shape == ts.images.shape and (ts.occluded != ts.images).any(axis=(1, 2, 3)).all()
    assert load_training_set(data, "images", "truth", 64).occluded is None
    base = dataclasses.replace(RECIPES["default"], input_size=64, shift_p=0.0, blur_p=0.0, noise=0.0, gain=0.0,
                               contrast=0.0, bias=0.0, channel_gain=0.0, jpeg_p=0.0, occlude_p=1.0)
    always = dataclasses.replace(base, occluded_p=1.0)
    out, labels = augment(ts.images, ts.xy, ts.known, always, ts.image_wh, np.random.default_rng(0),
                          occluded=ts.occluded)
    np.testing.assert_allclose(out, ts.occluded.astype(np.float32) / 255.0, atol=1e-6)   # the twin, untouched
    np.testing.assert_array_equal(labels, ts.xy)
    half, _ = augment(ts.images, ts.xy, ts.known, dataclasses.replace(base, occluded_p=0.5), ts.image_wh,
                      np.random.default_rng(0), occluded=ts.occluded)
    twin = np.isclose(half, ts.occluded / 255.0, atol=1e-6).all(axis=(1, 2, 3))
    assert 0 < twin.sum() < len(twin)                                # some frames from their twin, some not
    assert RECIPES["room-lean-occ3d"].occluded_p > 0 and RECIPES["room-lean-occ"].occluded_p == 0
