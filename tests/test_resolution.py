"""Any camera resolution: the learned chain on 640x480 and 1280x720 frames, keypoints in the camera's pixels.

The frames are sim renders (panda-3j5kp, room background, markers off) embedded in a larger canvas as
:func:`embed` says, written as a PNG sequence that the camera's video backend reads, and detected by the real
detect stage. The reference is the 480x480 frame's own detection mapped to the canvas:
x_c = (x + 0.5)·k − 0.5 + o_x, y_c = (y + 0.5)·k − 0.5 (k = H/480, o_x = (W − 480k)/2).

The bounds. A centred frame is whole in the detector's centred tile, which sees it as the 480 frame's own
input does up to a sub-pixel shift and the resampling, so its keypoints must agree within 1 camera px on
average (measured 0.33-0.57 px over 13 poses on two seeds). Elsewhere the network's own
shift sensitivity sets the bound: it is not shift-equivariant below its stride (the same 256² input moved by
1-3 whole pixels moves its keypoints by 0.5-0.7 px on average, up to 2.0 px, in 480-frame px), so an
off-centre frame is held to 1 px mean and 3 px worst in 480-frame px (measured 0.53-0.80 mean); where a tile
sees the 480 frame pixel for pixel, the keypoints are the same to 1e-6.
"""

from __future__ import annotations

import os
import threading
import time

import cv2
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from common.messages import Frame, Keypoints  # noqa: E402
from common.model_paths import detector_name, resolve  # noqa: E402
from common.views import AreaResize  # noqa: E402
from services.camera.stage import CameraSettings, VideoCamera  # noqa: E402
from services.detect.learned import (  # noqa: E402
    InputView,
    LearnedBackend,
    LearnedSettings,
    ModelConfig,
    cells_to_frame,
    frame_to_cells,
    merge_views,
    plan_views,
    resize_input,
)
from services.detect.stage import DetectSettings, DetectStage  # noqa: E402
from sim.scene import Scene, SceneSettings, sample_goal  # noqa: E402

PROFILE = "panda-3j5kp"
SIZES = ((640, 480), (1280, 720))
CENTRED_MEAN, CENTRED_MAX = 1.0, 3.0   # camera px, a centred frame; see the module docstring
OFF_MEAN, OFF_MAX = 1.0, 3.0           # 480-frame px, an off-centre frame


def embed(frame: np.ndarray, size: tuple[int, int], pad: int = 0, shift: int = 0) -> tuple[np.ndarray, float, int]:
    """A square frame in a W x H canvas: resized to H x H (``cv2.INTER_LINEAR``; k = H/side), placed
    horizontally at o_x = (W − H)//2 + ``shift`` (centred by default), the rest ``pad``. Returns (canvas, k, o_x)."""
    w, h = size
    side = frame.shape[0]
    big = frame if h == side else cv2.resize(frame, (h, h), interpolation=cv2.INTER_LINEAR)
    ox = (w - h) // 2 + shift
    canvas = np.full((h, w, 3), pad, np.uint8)
    canvas[:, ox:ox + h] = big
    return canvas, h / side, ox


def to_canvas(xy: np.ndarray, k: float, ox: int) -> np.ndarray:
    return (xy + 0.5) * k - 0.5 + np.array([ox, 0.0])


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    """480x480 renders: home and three random goal poses."""
    rng = np.random.default_rng(3)
    with Scene(SceneSettings(profile=PROFILE, markers=False, background="room")) as scene:
        out = []
        for q in [np.asarray(scene.profile.home)] + [sample_goal(scene, rng) for _ in range(3)]:
            scene.set_q(q)
            out.append(scene.render().copy())
    return out


@pytest.fixture(scope="module")
def stage() -> DetectStage:
    return DetectStage(DetectSettings(profile=PROFILE, backend="learned", runtime="torch"))


def write_sequence(folder, images) -> str:
    """PNG files (lossless) named frame_001.png...; cv2.VideoCapture opens the printf pattern as a sequence."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(images, 1):
        assert cv2.imwrite(str(folder / f"frame_{i:03d}.png"), img)
    return str(folder / "frame_%03d.png")


# --------------------------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("wh", [(480, 480), (640, 480), (1280, 720), (480, 640), (333, 200), (1, 700), (1600, 480)])
@pytest.mark.parametrize("fit,centred", [("tiles", False), ("tiles", True), ("letterbox", False)])
def test_views_cover_the_frame_and_their_maps_are_inverse(wh, fit, centred):
    views = plan_views(wh, 256, fit, centred=centred)
    sw, sh = views[0].scaled_wh
    owned = np.zeros((sh, sw), int)
    for v in views:
        u0, u1, v0, v1 = v.owned
        owned[v0:v1, u0:u1] += 1
        x0, x1, y0, y1 = v.owned_in_input()
        assert 0 <= x0 < x1 <= 256 and 0 <= y0 < y1 <= 256          # what a view owns lies in its input
        xy = np.array([[-0.5, -0.5], [wh[0] - 0.5, wh[1] - 0.5], [12.25, 7.75]])
        np.testing.assert_allclose(v.to_frame(v.to_input(xy)), xy, atol=1e-9)
        np.testing.assert_allclose(v.cells_to_frame(v.frame_to_cells(xy, 4), 4), xy, atol=1e-9)
        np.testing.assert_allclose(v.frame_to_cells(xy, 4), (v.to_input(xy) + 0.5) / 4 - 0.5, atol=1e-12)
    assert (owned == 1).all()                                         # every resized pixel, by one view
    if wh[0] == wh[1]:
        assert len(views) == 1 and views[0].plain


def test_sizes_of_the_camera_resolutions():
    t640, t720 = plan_views((640, 480), 256), plan_views((1280, 720), 256)
    assert [v.offset_xy for v in t640] == [(0, 0), (-85, 0)] and t640[0].scaled_wh == (341, 256)
    assert [v.offset_xy for v in t720] == [(0, 0), (-199, 0)] and t720[0].scaled_wh == (455, 256)
    # the detector's plan adds the centred tile where the cover has an even count, and cuts the overlaps anew
    c640, c720 = plan_views((640, 480), 256, centred=True), plan_views((1280, 720), 256, centred=True)
    assert [v.offset_xy for v in c640] == [(0, 0), (-42, 0), (-85, 0)]
    assert [v.owned[:2] for v in c720] == [(0, 178), (178, 277), (277, 455)]
    assert plan_views((1400, 480), 256, centred=True) == plan_views((1400, 480), 256)      # n = 3: it is there
    assert [v.offset_xy for v in plan_views((480, 640), 256, centred=True)] == [(0, 0), (0, -42), (0, -85)]
    (lb,) = plan_views((1280, 720), 256, "letterbox")
    assert lb.scaled_wh == (256, 144) and lb.offset_xy == (0, 56)
    # the letterbox: x_in = (x + 0.5)·s − 0.5 + p, s = 0.2: the frame's corners are the content's corners
    np.testing.assert_allclose(lb.to_input(np.array([[-0.5, -0.5], [1279.5, 719.5]])), [[-0.5, 55.5], [255.5, 199.5]])


def test_square_frames_take_todays_path_bit_for_bit():
    """Square: one plain resize to S x S and x = (c + 0.5)·r·W/S − 0.5, exactly as before letterboxing."""
    cfg = ModelConfig(n_keypoints=1)
    c = np.random.default_rng(0).uniform(-1, 65, (7, 2))
    scale = np.array([480 * cfg.stride / cfg.input_size] * 2)
    assert np.array_equal(cells_to_frame(c, cfg, (480, 480)), (c + 0.5) * scale - 0.5)
    xy = np.random.default_rng(1).uniform(0, 480, (7, 2))
    assert np.array_equal(frame_to_cells(xy, cfg, (480, 480)),
                          (xy + 0.5) * np.array([cfg.input_size / (480 * cfg.stride)] * 2) - 0.5)
    img = np.random.default_rng(2).integers(0, 256, (480, 480, 3), np.uint8)
    assert np.array_equal(resize_input(img, 256), cv2.resize(img, (256, 256), interpolation=cv2.INTER_AREA))


@pytest.mark.parametrize("in_hw, out_wh", [((480, 480), (256, 256)), ((480, 640), (341, 256)),
                                           ((720, 1280), (455, 256)), ((480, 480), (240, 240)),
                                           ((480, 480), (256, 255)), ((1080, 1920), (455, 256)),
                                           ((77, 101), (50, 40)), ((200, 300), (256, 256)), ((240, 300), (320, 200))])
@pytest.mark.parametrize("workers", [1, 2, 3])
def test_the_banded_area_resize_is_opencvs_bit_for_bit(in_hw, out_wh, workers):
    """Bands of whole blocks (p input rows → q output rows) are the whole INTER_AREA resize exactly; sizes with
    one block, upscales and a wider output take the one call."""
    resize = AreaResize(workers)
    rng = np.random.default_rng(sum(in_hw) + workers)
    for image in (rng.integers(0, 256, in_hw + (3,), np.uint8), rng.integers(0, 256, in_hw, np.uint8),
                  rng.random(in_hw + (3,), np.float32)):
        want = cv2.resize(image, out_wh, interpolation=cv2.INTER_AREA)
        got = resize(image, out_wh)
        assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want)
    bands = resize.bands(in_hw[0], out_wh[1])
    assert bands[0][::2] == (0, 0) and bands[-1][1::2] == (in_hw[0], out_wh[1])
    assert all(a[1] == b[0] and a[3] == b[2] for a, b in zip(bands, bands[1:]))   # they tile both images
    assert all(i1 - i0 == (o1 - o0) * in_hw[0] // out_wh[1] for i0, i1, o0, o1 in bands)


def test_a_band_whose_worker_is_busy_is_resized_by_the_caller():
    """Fault injection: the only worker is held by another job, so the caller does its band too, at once."""
    resize = AreaResize(2)
    release = threading.Event()
    blocker = resize._pool.submit(release.wait, 10)
    try:
        image = np.random.default_rng(3).integers(0, 256, (480, 480, 3), np.uint8)
        t0 = time.monotonic()
        got = resize(image, (256, 256))
        assert time.monotonic() - t0 < 2.0 and not blocker.done()   # it did not wait for the held worker
        assert np.array_equal(got, cv2.resize(image, (256, 256), interpolation=cv2.INTER_AREA))
    finally:
        release.set()
    blocker.result()


def test_the_area_resize_splits_the_sizes_the_networks_see():
    assert len(AreaResize(2).bands(480, 256)) == 2 and len(AreaResize(2).bands(720, 256)) == 2
    assert len(AreaResize(2).bands(77, 40)) == 1 and len(AreaResize(2).bands(200, 256)) == 1   # gcd 1; an upscale
    with pytest.raises(ValueError, match="at least one worker"):
        AreaResize(0)


def test_letterbox_pads_the_short_side():
    img = np.full((480, 640, 3), 200, np.uint8)
    out = resize_input(img, 256, pad=(1, 2, 3))
    assert out.shape == (256, 256, 3)
    assert (out[:32] == (1, 2, 3)).all() and (out[224:] == (1, 2, 3)).all() and (out[32:224] == 200).all()


def test_bad_sizes_and_settings_are_one_line_errors():
    with pytest.raises(ValueError, match="positive size"):
        plan_views((0, 480), 256)
    with pytest.raises(ValueError, match="fit 'stretch'"):
        plan_views((640, 480), 256, "stretch")
    with pytest.raises(ValueError, match="fit"):
        LearnedSettings(fit="stretch")
    with pytest.raises(ValueError, match="pad"):
        LearnedSettings(pad=300)
    assert isinstance(plan_views((640, 480), 256)[0], InputView)


# --------------------------------------------------------------------------------------------- sim frames


def _reference(stage: DetectStage, frames) -> list[np.ndarray]:
    return [stage.process(Frame(seq=i, image=f, source="sim")).xy for i, f in enumerate(frames, 1)]


@pytest.mark.parametrize("wh", [(960, 480), (480, 960)])
def test_a_tile_that_sees_the_480_frame_pixel_for_pixel_gives_its_keypoints_exactly(frames, wh):
    """The frame at the canvas's left (top), black beyond: tile 0 is the 480 frame's own input, so the keypoints
    it owns must be the 480 result to rounding: the maps and the tiles' ownership, checked without the network's
    sensitivity to shifts and context."""
    det = LearnedBackend(5, resolve(detector_name(PROFILE), None), LearnedSettings(runtime="torch", threshold=0.0))
    for f in frames:
        canvas = np.zeros((wh[1], wh[0], 3), np.uint8)
        canvas[:480, :480] = f
        np.testing.assert_allclose(det.predict(canvas)[0], det.predict(f)[0], atol=1e-6)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_video_frames_of_a_camera_size_give_the_480_keypoints_in_camera_pixels(frames, stage, size, tmp_path):
    ref = _reference(stage, frames)
    canvases = [embed(f, size) for f in frames]
    cam = VideoCamera(CameraSettings(backend="video", profile=PROFILE,
                                     source=write_sequence(tmp_path / "seq", [c for c, _, _ in canvases])))
    errs = []
    for (_, k, ox), r in zip(canvases, ref):
        frame = cam.capture()
        assert frame is not None and frame.image.shape == (size[1], size[0], 3)
        kp = stage.process(frame)
        assert kp.image_size == size and kp.visible.all()
        errs.append(np.linalg.norm(kp.xy - to_canvas(r, k, ox), axis=1))         # camera px
    assert cam.capture() is None
    errs = np.concatenate(errs)
    assert errs.mean() <= CENTRED_MEAN and errs.max() <= CENTRED_MAX, (errs.mean(), errs.max())


@pytest.mark.parametrize("size,shift", [((1280, 720), -150), ((1280, 720), 60), ((640, 480), -40)])
def test_an_off_centre_frame_keeps_the_480_keypoints_within_the_networks_shift_sensitivity(frames, stage, size,
                                                                                         shift):
    """The arm nearer one side: no tile sees it as the 480 frame does, but the framing tile holds it whole."""
    errs = []
    for f, r in zip(frames, _reference(stage, frames)):
        canvas, k, ox = embed(f, size, shift=shift)
        kp = stage.process(Frame(seq=1, image=canvas, source="x"))
        assert kp.visible.all()
        errs.append(np.linalg.norm(kp.xy - to_canvas(r, k, ox), axis=1) / k)     # 480-frame px
    errs = np.concatenate(errs)
    assert errs.mean() <= OFF_MEAN and errs.max() <= OFF_MAX, (errs.mean(), errs.max())


def _views(offsets: list[int]) -> tuple[InputView, ...]:
    """Tiles along x of a 455x256 resized 1280x720 frame, each owning up to the middles of its overlaps."""
    cuts = [0] + [(a + 256 + b) // 2 for a, b in zip(offsets, offsets[1:])] + [455]
    return tuple(InputView((1280, 720), 256, (455, 256), (-o, 0), (cuts[i], cuts[i + 1], 0, 256))
                 for i, o in enumerate(offsets))


def test_merge_takes_the_tile_that_frames_the_arm_and_ignores_faint_peaks_in_a_tiles_own_part():
    views = _views([0, 100, 199])
    px = lambda view, x_in: view.to_frame(np.array([[x_in, 128.0]]))[0]     # noqa: E731
    truth = [px(views[1], x) for x in (40.0, 120.0, 200.0)]
    xy = np.array([[truth[0] + 1.0, truth[1] + 1.0, px(views[0], 250.0)],   # tile 0: the third cut at its edge
                   [truth[0], truth[1], truth[2]],                          # tile 1: the arm whole
                   [px(views[2], 10.0), truth[1] - 1.0, truth[2] + 1.0]])   # tile 2: the first cut at its edge
    conf = np.array([[0.9, 0.9, 0.6], [0.8, 0.8, 0.8], [0.5, 0.9, 0.9]])
    merged, c = merge_views(views, xy, conf)
    np.testing.assert_allclose(merged, np.array(truth))        # all three confident in tile 1: the framing tile
    assert np.allclose(c, 0.8)
    # the middle tile misses keypoint 0; tile 2 has a faint peak for it inside its own part, far off
    xy2, conf2 = xy.copy(), conf.copy()
    conf2[1, 0] = 0.05
    xy2[2, 0], conf2[2, 0] = px(views[2], 200.0), 0.2
    merged, c = merge_views(views, xy2, conf2)
    np.testing.assert_allclose(merged[0], xy2[0, 0])           # the confident estimate wins over the faint owned one
    np.testing.assert_allclose(merged[1:], np.array(truth[1:]))
    assert c[0] == pytest.approx(0.9)
    # an arm wider than a tile: none holds every keypoint, so each keeps its own pick (the owning tile's)
    wide = np.array([px(views[0], 20.0), px(views[1], 128.0), px(views[2], 236.0)])
    xy3 = np.stack([wide + 0.5 * i for i in range(3)])
    conf3 = np.full((3, 3), 0.9)
    merged, _ = merge_views(views, xy3, conf3)
    np.testing.assert_allclose(merged, np.array([xy3[0, 0], xy3[1, 1], xy3[2, 2]]))


def test_camera_video_process_to_detect_process_over_zenoh(frames, stage, rig_net, tmp_path):
    """camera (video backend, a 1280x720 PNG sequence) → detect (learned) as real processes."""
    from tests.conftest import Tap

    session, pipe, _ = rig_net
    canvases = [embed(f, (1280, 720)) for f in frames]
    expected = {i: stage.process(Frame(seq=i, image=c, source="x")).xy for i, (c, _, _) in enumerate(canvases, 1)}
    source = write_sequence(tmp_path / "seq", [c for c, _, _ in canvases])
    tap = Tap(session, pipe.rig, ["detect/keypoints"])
    pipe.start("detect", ["--profile", PROFILE, "--backend", "learned", "--runtime", "torch"])
    pipe.wait_ready(session, timeout_s=90)
    time.sleep(1.0)                                   # detect's subscriber matched on the hub
    pipe.start("camera", ["--profile", PROFILE, "--backend", "video", "--source", source, "--rate-hz", "2"])
    assert tap.wait_for("detect/keypoints", len(frames), timeout_s=60), tap.count("detect/keypoints")
    got = {kp.seq: kp for kp in (Keypoints.decode(p) for _, p in tap.get("detect/keypoints"))}
    for seq, xy in expected.items():
        assert got[seq].image_size == (1280, 720)
        np.testing.assert_allclose(got[seq].xy, xy, atol=1e-4)      # the process computes what the stage does
