"""keyservo.data.datagen: the traversal law and path, the frame pipeline, resumability, markers off, undetected
counts."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tomllib
import types

import cv2
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from common.dataset import load_dataset  # noqa: E402
from common.profiles import get_profile  # noqa: E402
from common.rig_toml import dumps  # noqa: E402
from keyservo.data import datagen  # noqa: E402
from keyservo.data.datagen import DatagenError, DatagenSettings, run_datagen  # noqa: E402
from keyservo.data.labels import (  # noqa: E402
    label_error_stats,
    marker_masks,
    scale_quad,
    square_boxes,
    tight_box,
    undetected_counts,
)
from keyservo.data.traversal import Sweep, Traversal, joint_speeds  # noqa: E402

FAST = ["--profile", "planar3", "--quiet"]


def _settings(out, **kw) -> DatagenSettings:
    return DatagenSettings(**{"profile": "planar3", "frames": 5, "out": str(out), "quiet": True, **kw})


def _labels(out) -> dict[str, dict]:
    return {p.name: json.loads(p.read_text()) for p in sorted((out / "labels").glob("*.json"))}


# --------------------------------------------------------------------------------------------- traversal


def test_velocity_law_and_step_counts():
    v = joint_speeds(np.array([1.0, 2.0, 0.4]), res=10, dt=0.2, v_max=0.6)
    np.testing.assert_allclose(v, [0.5, 0.6, 0.2])          # M/(res dt) = 0.5, 1.0 -> v_max, 0.2
    p = get_profile("planar3")
    s = Sweep.build(p, p.active, res=10, dt=0.2, v_max=0.3)   # ranges 0.7, 1.0, 1.0: M/(res dt) = 0.35, 0.5
    assert s.steps == (12, 17, 17)                          # v_max binds: n = ceil(M / (v_max dt))
    assert (s.step <= 0.3 * 0.2 + 1e-12).all()


def test_boustrophedon_visits_every_node_once_with_unit_steps():
    p = get_profile("planar3")
    s = Sweep(index=(0, 1, 2), low=(0.0, 0.0, 0.0), high=(1.0, 1.0, 1.0), steps=(2, 3, 4))
    nodes = np.array([s.node(k) for k in range(s.nodes)])
    assert len({tuple(n) for n in nodes}) == s.nodes == 3 * 4 * 5
    diff = np.abs(np.diff(nodes, axis=0))
    assert (diff.sum(axis=1) == 1).all()                    # one joint, one step, every time
    np.testing.assert_allclose(s.point(0), [0, 0, 0])
    np.testing.assert_allclose(s.point(1.5), s.point(1) + 0.5 * (s.point(2) - s.point(1)))
    assert p.name == "planar3"


def test_phase_two_adds_joint1_only_for_the_out_of_plane_profile():
    t4 = Traversal.build(get_profile("panda-4j6kp"), DatagenSettings(profile="panda-4j6kp", frames=10, out="x"))
    names = [[get_profile("panda-4j6kp").joints[k] for k in ph.index] for ph in t4.phases]
    assert names == [["panda_joint2", "panda_joint4", "panda_joint6"],
                     ["panda_joint1", "panda_joint2", "panda_joint4", "panda_joint6"]]
    assert t4.phase_frames == (5, 5)
    q_first, phase_first = t4.candidate(0)
    q_last, phase_last = t4.candidate(9)
    assert phase_first == 1 and q_first[0] == 0.0           # joint 1 at home in Phase I
    assert phase_last == 2
    t3 = Traversal.build(get_profile("panda-3j5kp"), DatagenSettings(frames=10, out="x"))
    assert len(t3.phases) == 1 and t3.phase_frames == (10,)


def test_the_out_of_plane_joints_are_the_rig_files():
    """Phase II is the rig's data (``joints.out_of_plane``), not a joint name in code."""
    p = dataclasses.replace(get_profile("planar3"), out_of_plane=("planar_joint1",))
    t = Traversal.build(p, _settings("x", frames=10))
    assert [ph.index for ph in t.phases] == [(1, 2), (0, 1, 2)]
    assert len(Traversal.build(get_profile("planar3"), _settings("x", frames=10)).phases) == 1


def test_frame_state_is_deterministic_and_inside_the_box():
    p = get_profile("planar3")
    a = Traversal.build(p, _settings("x", frames=50, seed=3))
    b = Traversal.build(p, _settings("x", frames=50, seed=3))
    c = Traversal.build(p, _settings("x", frames=50, seed=4))
    for i in (0, 17, 49):
        np.testing.assert_array_equal(a.candidate(i, 2)[0], b.candidate(i, 2)[0])
    assert not np.array_equal(a.candidate(17)[0], c.candidate(17)[0])
    qs = np.array([a.candidate(i, k)[0] for i in range(50) for k in (0, 5)])
    assert (qs >= np.array(p.goal_low) - 1e-12).all() and (qs <= np.array(p.goal_high) + 1e-12).all()
    span = qs.max(axis=0) - qs.min(axis=0)
    assert (span > 0.6 * (np.array(p.goal_high) - np.array(p.goal_low))).all()   # the sweep covers the box


# --------------------------------------------------------------------------------------------- geometry, stats


def test_masks_boxes_and_stats():
    quad = np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0], [10.0, 20.0]])
    big = scale_quad(quad, np.array([15.0, 15.0]), 1.5)
    np.testing.assert_allclose(tight_box(big), [7.5, 7.5, 22.5, 22.5])
    mask = marker_masks((40, 40), {0: big, 2: quad + 15})
    assert set(np.unique(mask)) == {0, 1, 3}
    assert mask[15, 15] == 1 and mask[30, 30] == 3 and mask[8, 8] == 1 and mask[5, 5] == 0
    np.testing.assert_allclose(square_boxes(np.array([[50.0, 60.0]]), 20), [[40, 50, 60, 70]])
    vis = np.array([[True, False], [True, True], [True, False]])
    assert undetected_counts(vis) == {"0": 0, "1": 2}
    xy = np.zeros((3, 2, 2))
    truth = np.zeros((3, 2, 2))
    truth[:, :, 0] = [[0.1, 99.0], [0.3, 0.2], [0.2, 99.0]]
    st = label_error_stats(xy, vis, truth)
    assert st["n"] == 4 and st["max"] == pytest.approx(0.3) and st["mean"] == pytest.approx(0.2)
    assert st["per_keypoint_mean"] == {"0": pytest.approx(0.2), "1": pytest.approx(0.2)}


# --------------------------------------------------------------------------------------------- runs


def test_round_trip_markers_on(tmp_path):
    out = tmp_path / "dg"
    assert datagen.main([*FAST, "--frames", "4", "--out", str(out), "--also-removed", "telea,none"]) == 0
    for d in ("images", "raw", "clean", "masks", "removed_telea", "removed_none", "labels"):
        assert len(list((out / d).iterdir())) == 4, d
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] and meta["markers"] == "on" and meta["undetected"] == {str(k): 0 for k in range(5)}
    assert meta["label_error_px"]["mean"] < 0.5 and meta["image_size"] == [480, 480]
    assert meta["traversal"]["res"] == 10 and meta["also_removed"] == ["none", "telea"]
    ds = load_dataset(out)
    assert len(ds) == 4 and ds.n_keypoints == 5 and ds.layout == "keyservo"
    s = ds[1]
    assert s.visible.all() and np.linalg.norm(s.keypoints - s.truth, axis=1).max() < 1.0
    np.testing.assert_allclose(s.bboxes[:, 2:] - s.bboxes[:, :2], 20.0)            # planar: fixed square
    raw = cv2.imread(str(out / "raw" / "000001.png"))
    img, clean = s.load_image(), load_dataset(out, variant="clean")[1].load_image()
    mask = cv2.imread(str(out / "masks" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert mask.ndim == 2 and set(np.unique(mask)) == set(range(6))
    inside, outside = mask > 0, mask == 0
    assert (img[outside] == raw[outside]).all() and (img[inside] != raw[inside]).any()
    # Telea leaves the black marker cells behind less than the raw render: closer to the clean twin.
    err = lambda a: np.abs(a[inside].astype(int) - clean[inside].astype(int)).mean()  # noqa: E731
    assert err(img) < err(raw)
    np.testing.assert_array_equal(load_dataset(out, variant="removed_none")[1].load_image(), raw)
    for fid, ks in enumerate(s.keypoints):
        assert mask[int(round(ks[1])), int(round(ks[0]))] == fid + 1                # each centre in its own mask


def test_datagen_takes_a_rig_files_path(tiny_rig, tmp_path):
    out = tmp_path / "dg"
    assert datagen.main(["--profile", str(tiny_rig), "--frames", "3", "--out", str(out), "--quiet"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["profile"] == "tiny" and meta["rig"] == str(tiny_rig) and meta["complete"]
    assert meta["undetected"] == {str(k): 0 for k in range(5)}
    q = np.array([label["q"] for label in _labels(out).values()])
    assert (q[:, 0] == 0.3).all() and (q[:, 1:].std(axis=0) > 0).all()    # joint 1 held at home, 2 and 3 swept


def test_images_take_the_rig_cameras_size_unless_told(tiny_rig):
    doc = tomllib.loads(tiny_rig.read_text())
    doc["camera"].update(width=200, height=150)
    tiny_rig.write_text(dumps(doc))
    s = _settings("x", profile=str(tiny_rig))
    assert (s.width, s.height) == (200, 150) and (s.scene_settings().width, s.scene_settings().height) == (200, 150)
    assert (_settings("x", profile=str(tiny_rig), width=64).width, _settings("x").width) == (64, 480)


def test_resume_skips_done_frames_and_redoes_missing_ones_identically(tmp_path):
    out = tmp_path / "dg"
    first = run_datagen(_settings(out))
    assert (first["written"], first["skipped"]) == (5, 0)
    before = _labels(out)
    again = run_datagen(_settings(out))
    assert (again["written"], again["skipped"]) == (0, 5)
    (out / "labels" / "000002.json").unlink()
    (out / "clean" / "000004.png").unlink()                                   # a frame missing an output
    (out / "images" / ".000003.png.999.tmp").write_bytes(b"half a png")       # left by a killed writer
    third = run_datagen(_settings(out))
    assert (third["written"], third["skipped"]) == (2, 3)
    assert _labels(out) == before                                             # same states, same labels
    assert not list(out.rglob("*.tmp"))


def test_a_run_killed_mid_frame_leaves_no_half_frame(tmp_path, monkeypatch):
    out = tmp_path / "dg"
    real = datagen.write_label
    calls = {"n": 0}

    def dying(path, **kw):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt            # as if killed between the images and the label
        real(path, **kw)

    monkeypatch.setattr(datagen, "write_label", dying)
    with pytest.raises(KeyboardInterrupt):
        run_datagen(_settings(out))
    assert sorted(_labels(out)) == ["000000.json", "000001.json", "000002.json"]
    assert (out / "images" / "000003.png").is_file()                          # images written, label not
    assert not json.loads((out / "meta.json").read_text())["complete"]
    monkeypatch.setattr(datagen, "write_label", real)
    resumed = run_datagen(_settings(out))
    assert (resumed["written"], resumed["skipped"]) == (2, 3)
    assert json.loads((out / "meta.json").read_text())["complete"]


def test_other_settings_error_names_the_setting(tmp_path, capsys):
    out = tmp_path / "dg"
    run_datagen(_settings(out, frames=2))
    assert datagen.main([*FAST, "--frames", "2", "--out", str(out), "--seed", "7"]) == 2
    err = capsys.readouterr().err
    assert "seed" in err and "new --out" in err and err.count("\n") == 1


@pytest.mark.parametrize("argv, words", [
    (["--markers", "maybe"], "choose on or off"),
    (["--mask-scale", "0.5"], "--mask-scale"),
    (["--removal", "no-such"], "MODULE:FUNC"),
    (["--res", "0"], "--res"),
    ([], "--out DIR is required"),
])
def test_bad_settings_give_one_line_errors(argv, words, capsys, tmp_path):
    base = [*FAST] + ([] if argv == [] else ["--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit) as e:
        datagen.main(base + argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1


def test_markers_off_is_the_marker_free_image_set(tmp_path):
    out = tmp_path / "off"
    summary = run_datagen(_settings(out, frames=3, markers="off"))
    assert sorted(p.name for p in out.iterdir()) == ["images", "labels", "meta.json"]
    assert summary["label_error_px"] is None and summary["undetected"] == {str(k): 0 for k in range(5)}
    meta = json.loads((out / "meta.json").read_text())
    assert meta["markers"] == "off" and meta["removal"] == "none"
    ds = load_dataset(out)
    for s in ds:
        assert s.visible.all()
        np.testing.assert_allclose(s.keypoints, s.truth, atol=1e-3)
    # same state as the markers-on run of the same seed, without plates: no ArUco marker in the image
    from services.detect.aruco import ArucoBackend
    assert ArucoBackend(5).detect_corners(ds[0].load_image()) == {}
    on = tmp_path / "on"
    run_datagen(_settings(on, frames=3))
    assert load_dataset(on)[2].q.tolist() == ds[2].q.tolist()


def test_undetected_markers_are_counted_not_dropped(tmp_path, monkeypatch):
    from services.detect.aruco import ArucoBackend

    real = ArucoBackend.detect_corners
    monkeypatch.setattr(ArucoBackend, "detect_corners",
                        lambda self, img: {k: v for k, v in real(self, img).items() if k != 1})
    out = tmp_path / "dg"
    summary = run_datagen(_settings(out, frames=3))
    assert summary["undetected"] == {"0": 0, "1": 3, "2": 0, "3": 0, "4": 0}
    assert json.loads((out / "meta.json").read_text())["undetected"]["1"] == 3
    ds = load_dataset(out)
    assert len(ds) == 3 and not ds[0].visible[1] and ds[0].visible[[0, 2, 3, 4]].all()
    assert ds[0].keypoints[1].tolist() == [0.0, 0.0] and ds[0].bboxes[1].tolist() == [0, 0, 0, 0]
    assert summary["label_error_px"]["n"] == 3 * 4
    mask = cv2.imread(str(out / "masks" / "000000.png"), cv2.IMREAD_UNCHANGED)
    t = ds[0].truth[1]
    assert mask[int(round(t[1])), int(round(t[0]))] == 2     # still masked where the sim projects it


def test_removal_by_module_function(tmp_path, monkeypatch):
    mod = types.ModuleType("fake_marker_inpaint")
    seen = []

    def paint_grey(image, mask):
        seen.append((mask.dtype, set(np.unique(mask))))
        out = image.copy()
        out[mask > 0] = 128
        return out

    mod.paint_grey = paint_grey
    mod.broken = lambda image, mask: image[:10]
    monkeypatch.setitem(sys.modules, "fake_marker_inpaint", mod)
    out = tmp_path / "dg"
    run_datagen(_settings(out, frames=2, removal="fake_marker_inpaint:paint_grey",
                          also_removed="grey=fake_marker_inpaint:paint_grey"))
    assert seen[0] == (np.uint8, {0, 255})
    mask = cv2.imread(str(out / "masks" / "000000.png"), cv2.IMREAD_UNCHANGED)
    for d in ("images", "removed_grey"):
        img = cv2.imread(str(out / d / "000000.png"))
        assert (img[mask > 0] == 128).all()
    with pytest.raises(DatagenError, match="must return uint8 BGR"):
        run_datagen(_settings(tmp_path / "b", frames=1, removal="fake_marker_inpaint:broken"))
    with pytest.raises(DatagenError, match="cannot load"):
        run_datagen(_settings(tmp_path / "c", frames=1, removal="fake_marker_inpaint:nope"))


def test_an_extra_removal_variant_can_be_added_later(tmp_path):
    out = tmp_path / "dg"
    run_datagen(_settings(out, frames=2))
    before = _labels(out)
    added = run_datagen(_settings(out, frames=2, also_removed="telea"))
    assert (added["written"], added["skipped"]) == (2, 0)                     # frames redone for the new folder
    assert len(list((out / "removed_telea").glob("*.png"))) == 2 and _labels(out) == before
    np.testing.assert_array_equal(cv2.imread(str(out / "removed_telea" / "000001.png")),
                                  cv2.imread(str(out / "images" / "000001.png")))
    assert json.loads((out / "meta.json").read_text())["also_removed"] == ["telea"]


# --------------------------------------------------------------------------------------------- occlusion pairs


OCC = dict(frames=6, markers="off", occlusion="on", width=160, height=160)


def _png_bytes(out) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.suffix in (".png", ".json")
            and p.name != "meta.json"}


@pytest.fixture(scope="module")
def occ_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("occ") / "dg"
    summary = run_datagen(_settings(out, **OCC))
    return out, summary


def test_occlusion_on_writes_pairs_and_masks(occ_set):
    out, summary = occ_set
    assert (summary["written"], summary["skipped"]) == (6, 0)
    assert sorted(p.name for p in out.iterdir()) == ["images", "labels", "meta.json", "occluded", "occluder_masks"]
    for d in ("images", "occluded", "occluder_masks", "labels"):
        assert len(list((out / d).iterdir())) == 6, d
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] and meta["occlusion"] == "on" and meta["render3d_share"] == 0.4
    assert meta["image_size"] == [160, 160] and meta["markers"] == "off"
    kinds = set()
    for fid, lab in _labels(out).items():
        stem = fid.removesuffix(".json")
        img = cv2.imread(str(out / "images" / f"{stem}.png"))
        occ = cv2.imread(str(out / "occluded" / f"{stem}.png"))
        mask = cv2.imread(str(out / "occluder_masks" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == occ.shape == (160, 160, 3) and mask.shape == (160, 160) and mask.dtype == np.uint8
        assert set(np.unique(mask)) <= {0, 255}
        np.testing.assert_array_equal(mask == 255, (occ != img).any(axis=2))   # 255 exactly where it changed
        assert mask.any()                                                      # every frame is occluded
        assert lab["occlusion"] in ("render3d", "object", "shapes", "fragment")
        assert lab["occluded_share"] == pytest.approx((mask > 0).mean(), abs=1e-5)
        assert lab["image_rgb"] == f"images/{stem}.png"
        kinds.add(lab["occlusion"])
    assert "render3d" in kinds and len(kinds) >= 2                             # seed 0: both 3D and 2D frames
    ds = load_dataset(out)                                                     # images/ stays the clean set
    for s in ds:
        np.testing.assert_allclose(s.keypoints, s.truth, atol=1e-3)


def test_occlusion_images_are_the_unoccluded_render(occ_set, tmp_path):
    out, _ = occ_set
    plain = tmp_path / "plain"
    run_datagen(_settings(plain, frames=6, markers="off", width=160, height=160))
    for i in range(6):
        a = cv2.imread(str(out / "images" / f"{i:06d}.png"))
        b = cv2.imread(str(plain / "images" / f"{i:06d}.png"))
        np.testing.assert_array_equal(a, b)                                    # no pool occluder leaks into images/


def test_occlusion_resume_skips_and_redoes_frames_byte_identically(occ_set, tmp_path):
    import shutil

    src, _ = occ_set
    out = tmp_path / "dg"
    shutil.copytree(src, out)
    before = _png_bytes(out)
    again = run_datagen(_settings(out, **OCC))
    assert (again["written"], again["skipped"]) == (0, 6)
    assert _png_bytes(out) == before
    labels = _labels(out)
    redo = [int(n[:6]) for n, lab in labels.items() if lab["occlusion"] == "render3d"][:1] + \
        [int(n[:6]) for n, lab in labels.items() if lab["occlusion"] != "render3d"][:1]
    assert len(redo) == 2
    (out / "occluded" / f"{redo[0]:06d}.png").unlink()          # a 3D frame missing its occluded image
    (out / "labels" / f"{redo[1]:06d}.json").unlink()           # a 2D frame missing its label
    third = run_datagen(_settings(out, **OCC))
    assert (third["written"], third["skipped"]) == (2, 4)
    assert _png_bytes(out) == before                            # the same draws, whatever ran before
    with pytest.raises(DatagenError, match="render3d_share"):
        run_datagen(_settings(out, **OCC, render3d_share=0.9))   # other occlusion settings: a new --out


def test_occlusion_with_markers_occludes_the_clean_twin(tmp_path):
    """With markers on, raw/ and clean/ show no occluder and occluded/ is clean/ with the occluders: the ArUco
    labels (from raw/) hold for it, the hidden keypoints' included."""
    out = tmp_path / "dg"
    run_datagen(_settings(out, frames=4, occlusion="on", render3d_share=1.0))
    plain = tmp_path / "plain"
    run_datagen(_settings(plain, frames=4))
    assert {"raw", "clean", "masks", "occluded", "occluder_masks"} <= {p.name for p in out.iterdir()}
    for i in range(4):
        stem = f"{i:06d}.png"
        for d in ("raw", "clean"):                                             # no pool occluder leaks in
            np.testing.assert_array_equal(cv2.imread(str(out / d / stem)), cv2.imread(str(plain / d / stem)))
        clean, occ = (cv2.imread(str(out / d / stem)) for d in ("clean", "occluded"))
        mask = cv2.imread(str(out / "occluder_masks" / stem), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(mask == 255, (occ != clean).any(axis=2))
        assert mask.any()
    labels = _labels(out)
    assert all(lab["occlusion"] == "render3d" for lab in labels.values()), labels
    plain_labels = _labels(plain)
    for k, lab in labels.items():
        assert lab["keypoints"] == plain_labels[k]["keypoints"]               # the labels of the clean twin


@pytest.mark.parametrize("argv, words", [
    (["--occlusion", "on", "--markers", "off", "--occluder", "small"], "--occluder none"),
    (["--occlusion", "on", "--occluder", "moving"], "--occluder none"),     # markers on (the default)
    (["--occlusion", "maybe", "--markers", "off"], "choose on or off"),
    (["--markers", "off", "--occlusion", "on", "--render3d-share", "1.5"], "--render3d-share"),
    (["--markers", "off", "--background", "white"], "--background"),
])
def test_bad_occlusion_settings_give_one_line_errors(argv, words, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        datagen.main([*FAST, "--out", str(tmp_path / "x")] + argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()                        # rejected before anything is written


# --------------------------------------------------------------------------------------------- randomised scenes

RANDOM = dict(background="room", camera_jitter="on", light_jitter="on", material_jitter="on")


@pytest.fixture(scope="module")
def room_set(tmp_path_factory):
    """The smoke configuration of randomised data: planar3 in a new room per frame, every jitter on, markers on."""
    import time

    out = tmp_path_factory.mktemp("room") / "dg"
    t0 = time.perf_counter()
    summary = run_datagen(_settings(out, frames=4, **RANDOM))
    return out, summary, time.perf_counter() - t0


def test_randomised_smoke_run_records_a_scene_per_frame(room_set):
    out, summary, seconds = room_set
    assert seconds < 60 and (summary["written"], summary["skipped"]) == (4, 0)
    meta = json.loads((out / "meta.json").read_text())
    rnd = meta["randomize"]
    assert rnd["room"] and rnd["camera"] and rnd["lights"] and rnd["material"] and rnd["scene_every"] == 1
    assert "rocket" in rnd["held_out_photos"] and "rocket" not in rnd["ranges"]["photos"]
    assert meta["label_error_px"]["mean"] < 0.5 and sum(meta["undetected"].values()) == 0
    labels = list(_labels(out).values())
    assert [lab["scene"]["draw"] for lab in labels] == [0, 1, 2, 3]
    assert len({json.dumps(lab["scene"]["camera"]) for lab in labels}) == 4     # a new camera per frame
    assert all({"lights", "surfaces", "distractors", "arm"} <= set(lab["scene"]) for lab in labels)
    ds = load_dataset(out)
    for s in ds:                                    # the labels follow each frame's own (jittered) camera
        assert np.linalg.norm(s.keypoints - s.truth, axis=1).max() < 1.0


def test_the_clean_twin_shows_the_same_room_and_camera(room_set):
    out = room_set[0]
    for i in range(4):
        raw = cv2.imread(str(out / "raw" / f"{i:06d}.png"))
        clean = cv2.imread(str(out / "clean" / f"{i:06d}.png"))
        mask = cv2.imread(str(out / "masks" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
        near = cv2.dilate(mask.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0   # plates and their shading
        assert (raw[~near] == clean[~near]).all() and (raw[mask] != clean[mask]).any()


def test_randomised_resume_redoes_frames_byte_identically(room_set, tmp_path):
    import shutil

    out = tmp_path / "dg"
    shutil.copytree(room_set[0], out)
    before, labels = _png_bytes(out), _labels(out)
    (out / "raw" / "000002.png").unlink()
    (out / "labels" / "000001.json").unlink()
    again = run_datagen(_settings(out, frames=4, **RANDOM))
    assert (again["written"], again["skipped"]) == (2, 2)
    assert _png_bytes(out) == before and _labels(out) == labels
    with pytest.raises(DatagenError, match="randomize"):
        run_datagen(_settings(out, frames=4, **{**RANDOM, "camera_jitter": "off"}))


def test_scene_every_draws_one_scene_per_group(tmp_path):
    out = tmp_path / "dg"
    run_datagen(_settings(out, frames=3, markers="off", width=160, height=160, background="room", scene_every=2))
    scenes = [lab["scene"] for lab in _labels(out).values()]
    assert [s["draw"] for s in scenes] == [0, 0, 1]
    assert scenes[0] == scenes[1] != scenes[2]


def test_occlusion_pairs_over_random_rooms(tmp_path):
    out = tmp_path / "dg"
    run_datagen(_settings(out, **{**OCC, "frames": 3, "background": "room"}))
    for i in range(3):
        img, occ = (cv2.imread(str(out / d / f"{i:06d}.png")) for d in ("images", "occluded"))
        mask = cv2.imread(str(out / "occluder_masks" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(mask == 255, (occ != img).any(axis=2))
        assert (img.max(axis=2) > 0).mean() > 0.9 and mask.any()              # a room behind, an occluder on top


@pytest.mark.parametrize("argv, words", [
    (["--camera-jitter", "yes"], "choose on or off"),
    (["--scene-every", "0"], "--scene-every"),
    (["--background", "lab.png"], "no such file"),
    (["--camera-offset", "0,0,0"], "DX,DY,DZ,ROLL,PITCH,YAW"),
])
def test_bad_scene_settings_give_one_line_errors(argv, words, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        datagen.main([*FAST, "--out", str(tmp_path / "x")] + argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1


def test_a_scene_that_admits_no_state_is_redrawn_and_recorded(tmp_path, monkeypatch):
    """Fault injection: frame 1's first draw has no valid state (as a far-jittered camera can); it is redrawn."""
    from keyservo.data import traversal

    real = traversal.find_state
    failed = []

    def find_state(scene, trav, i, margin_px):
        if i == 1 and not failed:
            failed.append(i)
            raise DatagenError(f"frame {i}: no state (injected)")
        return real(scene, trav, i, margin_px)

    monkeypatch.setattr(datagen, "find_state", find_state)
    out = tmp_path / "dg"
    kw = dict(frames=3, markers="off", width=160, height=160, background="room")
    run_datagen(_settings(out, **kw))
    scenes = {k: lab["scene"] for k, lab in _labels(out).items()}
    assert scenes["000001.json"]["redraw"] == 1 and "redraw" not in scenes["000000.json"]
    before = _png_bytes(out)
    (out / "images" / "000001.png").unlink()
    (out / "labels" / "000001.json").unlink()
    failed.clear()
    run_datagen(_settings(out, **kw))                       # the resumed frame takes the same redraw
    assert _png_bytes(out) == before


def test_a_frame_fails_after_every_redraw_with_the_frame_named(tmp_path, monkeypatch):
    def find_state(scene, trav, i, margin_px):
        raise DatagenError(f"frame {i}: no state (injected)")

    monkeypatch.setattr(datagen, "find_state", find_state)
    with pytest.raises(DatagenError, match="frame 0"):
        run_datagen(_settings(tmp_path / "dg", frames=1, markers="off", width=160, height=160, background="room"))
