"""services.inpaint: the stage's settings, the auto gate, the copy and net backends, and the run-time composite.

The tiny random generators here run in torch; the other inference runtimes are tests/test_runtime.py's (on the
committed weights).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from common.messages import Frame, Keypoints, MessageError
from common.views import plan_views
from keyservo.torch_io import save_generator
from services.inpaint.attention_unet import AttentionUNet, GeneratorConfig
from services.inpaint.inpainter import InpainterSettings, OcclusionInpainter, upscale_window
from services.inpaint.stage import AutoGate, InpaintSettings, InpaintStage

TINY = GeneratorConfig(input_size=256, widths=(2,) * 8, bottleneck=2)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """A random tiny generator's weights file (the architecture of the real one, 2 channels a stage)."""
    torch.manual_seed(0)
    return save_generator(tmp_path_factory.mktemp("w") / "tiny.pt", AttentionUNet(TINY).eval(), {"note": "test"})


@pytest.fixture(scope="module")
def identity_weights(tmp_path_factory):
    """out = tanh(1.3 x): within 18 grey levels of the input everywhere, below the 24-level change threshold."""
    torch.manual_seed(0)
    model = AttentionUNet(TINY).eval()
    with torch.no_grad():
        model.out.weight.zero_()
        model.out.bias.zero_()
        model.out.weight[:, 2:, 0, 0] = 1.3 * torch.eye(3)
    return save_generator(tmp_path_factory.mktemp("w") / "identity.pt", model)


@pytest.fixture(scope="module")
def inpainter(weights):
    return OcclusionInpainter(weights, InpainterSettings(runtime="torch"))


def _frame(h: int = 48, w: int = 64, seq: int = 7) -> Frame:
    img = np.random.default_rng(seq).integers(0, 256, (h, w, 3), dtype=np.uint8)
    f = Frame(seq=seq, image=img, source="sim")
    f.stamp("camera", 123)
    return f


def _texture(h: int, w: int) -> np.ndarray:
    return np.random.default_rng(1).integers(0, 256, (h, w, 3), dtype=np.uint8)


# --------------------------------------------------------------------------------------------- settings, gate


@pytest.mark.parametrize("kwargs, words", [
    (dict(backend="magic"), "--backend"),
    (dict(policy="sometimes"), "--policy"),
    (dict(auto_confidence=1.5), "--auto-confidence"),
    (dict(auto_confidence=-0.1), "--auto-confidence"),
    (dict(auto_hold_s=-1.0), "--auto-hold-s"),
    (dict(runtime="tpu"), "--runtime 'tpu': choose one of torch, onnx, openvino"),
])
def test_inpaint_settings_are_validated(kwargs, words):
    with pytest.raises(ValueError, match=words):
        InpaintSettings(**kwargs)


def test_always_gate_is_always_active():
    gate = AutoGate(InpaintSettings(backend="copy", policy="always"))
    assert gate.active(0.0) and gate.active(1e9)
    gate.on_detection(np.ones(5), 10.0)
    assert gate.active(10.0) and gate.active(1e6)


def test_auto_gate_opens_on_an_unsure_detection_and_closes_after_the_hold():
    gate = AutoGate(InpaintSettings(backend="copy", policy="auto", auto_confidence=0.5, auto_hold_s=2.0))
    assert not gate.active(0.0)
    gate.on_detection(np.array([0.9, 0.8, 0.5]), 1.0)          # the lowest at the threshold: sure enough
    gate.on_detection(np.array([], np.float32), 1.0)           # nothing detected says nothing
    assert not gate.active(1.0)
    gate.on_detection(np.array([0.9, 0.49, 0.95]), 10.0)
    assert gate.active(10.0) and gate.active(11.0) and gate.active(12.0)
    assert not gate.active(12.01)
    gate.on_detection(np.array([0.9, 0.9, 0.9]), 11.5)          # a sure detection does not close it early
    assert gate.active(11.9)
    gate.on_detection(np.array([0.0, 1.0, 1.0]), 13.0)          # a lost keypoint (0) reopens it
    assert gate.active(14.5) and not gate.active(15.5)


# --------------------------------------------------------------------------------------------- stage


def test_copy_backend_forwards_the_frame_and_stamps_it():
    stage = InpaintStage(InpaintSettings(backend="copy"))
    f = _frame()
    out = stage.process(f, now=5.0)
    assert out.seq == f.seq and out.source == "sim"
    assert out.image is f.image
    assert out.stamps["camera"] == 123 and "inpaint" in out.stamps and out.stamps["inpaint"] > 0
    assert "inpaint" not in f.stamps                            # the input message is not modified


def test_net_backend_always_repaints(weights):
    stage = InpaintStage(InpaintSettings(backend="net", model=str(weights), runtime="torch", policy="always"))
    for h, w in ((48, 64), (120, 90)):
        f = _frame(h, w)
        out = stage.process(f, now=0.0)
        assert out.image.shape == f.image.shape and out.image.dtype == np.uint8
        assert out.source == "sim+inpainted" and out.seq == f.seq and "inpaint" in out.stamps
    Frame.decode(out.encode())                                  # still a valid message


def test_net_backend_auto_passes_sure_frames_and_repaints_unsure_ones(weights):
    stage = InpaintStage(InpaintSettings(backend="net", model=str(weights), runtime="torch", policy="auto"))
    f = _frame()
    out = stage.process(f)
    assert out.source == "sim" and out.image is f.image
    stage.on_detection(Keypoints(seq=6, xy=np.zeros((3, 2)), confidence=np.array([1.0, 0.9, 0.95])))
    assert stage.process(f).source == "sim"
    stage.on_detection(Keypoints(seq=7, xy=np.zeros((3, 2)), confidence=np.array([1.0, 0.1, 0.95])))
    out = stage.process(f)                                      # within auto_hold_s of the unsure detection
    assert out.source == "sim+inpainted" and out.image.shape == f.image.shape


def _goal_reading(seq: int, confidence) -> Keypoints:
    return Keypoints(seq=seq, kind="goal", xy=np.zeros((3, 2)), confidence=np.asarray(confidence, np.float32))


def test_always_repaints_a_goal_frame_at_once(weights):
    stage = InpaintStage(InpaintSettings(backend="net", model=str(weights), runtime="torch", policy="always"))
    goal = _frame(seq=1_800_000_000_000)
    out = stage.on_goal_image(goal)
    assert out is not None and out.seq == goal.seq and out.source == "sim+inpainted" and "inpaint" in out.stamps


def test_auto_repaints_a_goal_frame_only_when_detect_is_unsure_of_it(weights):
    stage = InpaintStage(InpaintSettings(backend="net", model=str(weights), runtime="torch", policy="auto"))
    goal = _frame(seq=100)
    assert stage.on_goal_image(goal) is None                        # waits for detect's reading of it
    assert stage.on_goal_reading(_goal_reading(99, [1.0, 1.0, 1.0])) is None   # another goal frame's reading
    out = stage.on_goal_reading(_goal_reading(100, [1.0, 0.9, 0.95]))
    assert out is not None and out.seq == 100 and out.source == "sim" and out.image is goal.image
    assert stage.on_goal_reading(_goal_reading(100, [1.0, 0.9, 0.95])) is None  # answered once per arrival
    assert stage.on_goal_reading(_goal_reading(101, [1.0, 0.1, 0.95])) is None  # reading first, frame later
    out = stage.on_goal_image(_frame(seq=101))
    assert out is not None and out.seq == 101 and out.source == "sim+inpainted"


def test_goal_frames_leave_the_live_gate_alone(weights):
    stage = InpaintStage(InpaintSettings(backend="net", model=str(weights), runtime="torch", policy="auto"))
    stage.on_goal_image(_frame(seq=5))
    assert stage.on_goal_reading(_goal_reading(5, [0.0, 0.0, 0.0])).source == "sim+inpainted"
    assert stage.process(_frame()).source == "sim"                   # an unsure goal does not open the live gate
    stage.on_detection(Keypoints(seq=6, xy=np.zeros((3, 2)), confidence=np.array([1.0, 0.1, 0.95])))
    stage.on_goal_image(_frame(seq=6))
    assert stage.on_goal_reading(_goal_reading(6, [1.0, 1.0, 1.0])).source == "sim"  # nor the live gate a sure goal


def test_a_goal_reading_must_be_of_kind_goal(weights):
    stage = InpaintStage(InpaintSettings(backend="copy", policy="auto"))
    with pytest.raises(MessageError, match="kind 'goal'"):
        stage.on_goal_reading(Keypoints(seq=1, xy=np.zeros((3, 2))))


def test_net_backend_without_weights_names_the_fix(tmp_path):
    with pytest.raises(ValueError, match="keyservo train inpainter"):
        InpaintStage(InpaintSettings(backend="net", model=str(tmp_path / "none.pt")))


# --------------------------------------------------------------------------------------------- run-time inpainter


@pytest.mark.parametrize("h, w", [(480, 480), (240, 320)])
def test_inpainter_keeps_shape_and_dtype(inpainter, h, w):
    img = _texture(h, w)
    out = inpainter(img)
    assert out.shape == (h, w, 3) and out.dtype == np.uint8
    assert 0.0 <= inpainter.changed_share <= 1.0
    np.testing.assert_array_equal(img, _texture(h, w))          # the input is not modified in place


MAGENTA = (255, 0, 255)


@pytest.mark.parametrize("src_hw, out_hw", [((256, 256), (480, 480)), ((256, 341), (480, 640)),
                                            ((144, 256), (720, 1280)), ((193, 257), (720, 1280)),
                                            ((97, 131), (311, 509)), ((256, 256), (256, 256))])
def test_upscale_window_is_the_whole_resize_cropped(src_hw, out_hw):
    """The composite's upscale of G's output and of the soft mask, from only the window the box needs: bit for
    bit the whole image's INTER_LINEAR resize cut to the box, at the edges and at gcd-1 (one-period) sizes too."""
    rng = np.random.default_rng(sum(src_hw + out_hw))
    (h, w), (big_h, big_w) = src_hw, out_hw
    images = [cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), np.uint8), (5, 5), 1.5),
              rng.random((h, w), dtype=np.float32)]
    boxes = [(0, big_w, 0, big_h), (0, 1, big_h - 1, big_h)]
    for _ in range(30):
        x0, y0 = int(rng.integers(0, big_w)), int(rng.integers(0, big_h))
        boxes.append((x0, int(rng.integers(x0 + 1, big_w + 1)), y0, int(rng.integers(y0 + 1, big_h + 1))))
    for src in images:
        whole = cv2.resize(src, (big_w, big_h), interpolation=cv2.INTER_LINEAR)
        for x0, x1, y0, y1 in boxes:
            np.testing.assert_array_equal(upscale_window(src, (big_w, big_h), (x0, x1, y0, y1)), whole[y0:y1, x0:x1])


@pytest.mark.parametrize("h, w, fit", [(480, 480, "tiles"), (240, 320, "tiles"), (480, 640, "tiles"),
                                       (720, 1280, "tiles"), (480, 640, "letterbox"), (320, 240, "letterbox")])
def test_composite_repaints_what_every_view_repaints_and_keeps_the_rest(weights, h, w, fit, monkeypatch):
    """A generator that repaints a magenta square green wherever a view sees it (as G treats an occluder): the
    square comes back green, and outside it (and its soft edge) the frame is untouched."""
    inpainter = OcclusionInpainter(weights, InpainterSettings(runtime="torch", fit=fit))

    def paint_magenta(small):
        out = small.copy()
        out[(small == MAGENTA).all(axis=2)] = (0, 255, 0)
        return out

    monkeypatch.setattr(inpainter, "generate", paint_magenta)
    img = _texture(h, w)
    x0, y0, x1, y1 = w * 3 // 8, h * 3 // 8, w * 5 // 8, h * 5 // 8
    img[y0:y1, x0:x1] = MAGENTA
    out = inpainter(img)
    assert out.shape == img.shape and out.dtype == np.uint8
    sw, sh = plan_views((w, h), inpainter.size, fit)[0].scaled_wh
    mx, my = 8 * w / sw, 8 * h / sh                              # dilate 2 + blur 2 + resize, at S x S
    ys, xs = np.mgrid[:h, :w]
    near = (ys >= y0 - my) & (ys < y1 + my) & (xs >= x0 - mx) & (xs < x1 + mx)
    inner = (ys >= y0 + my) & (ys < y1 - my) & (xs >= x0 + mx) & (xs < x1 - mx)
    np.testing.assert_array_equal(out[~near], img[~near])
    assert inner.any()
    assert np.abs(out[inner].astype(int) - (0, 255, 0)).max() <= 1
    assert 0.0 < inpainter.changed_share < 0.2


def test_tiles_repaint_only_where_every_tile_that_sees_a_pixel_repaints_it(weights, monkeypatch):
    """1280x720: tiles at 0, 100 and 199 of the 455 px resized frame. The first tile alone paints two boxes:
    one where it is the only tile (kept), one that the centred tile sees unchanged (dropped)."""
    inpainter = OcclusionInpainter(weights, InpainterSettings(runtime="torch"))
    calls = []

    def first_tile_paints(small):
        calls.append(1)
        out = small.copy()
        if len(calls) == 1:
            out[100:150, 20:60] = (0, 255, 0)                    # resized-frame x 20..60: tile 0's alone
            out[100:150, 150:200] = (0, 255, 0)                  # x 150..200: the centred tile sees it too
        return out

    monkeypatch.setattr(inpainter, "generate", first_tile_paints)
    img = _texture(720, 1280)
    out = inpainter(img)
    assert len(calls) == 3
    k = 720 / 256
    alone = out[round(110 * k):round(140 * k), round(30 * k):round(50 * k)]
    seen_twice = (slice(round(95 * k), round(155 * k)), slice(round(145 * k), round(205 * k)))
    assert np.abs(alone.astype(int) - (0, 255, 0)).max() <= 1
    np.testing.assert_array_equal(out[seen_twice], img[seen_twice])


def test_a_letterbox_pad_the_network_repaints_is_not_composited(weights, monkeypatch):
    """G may paint the pad (it is not the frame): the frame comes back as it is."""
    inpainter = OcclusionInpainter(weights, InpainterSettings(runtime="torch", fit="letterbox"))

    def paint_pad(small):
        out = small.copy()
        out[:32], out[224:] = 255, 255                           # 640x480 → 256x192 at rows 32..224
        return out

    monkeypatch.setattr(inpainter, "generate", paint_pad)
    img = _texture(480, 640)
    assert inpainter(img) is img and inpainter.changed_share == 0.0


def test_tiles_run_the_network_on_each_tile(weights, monkeypatch):
    inpainter = OcclusionInpainter(weights, InpainterSettings(runtime="torch"))
    seen = []
    monkeypatch.setattr(inpainter, "generate", lambda small: seen.append(small.shape) or small.copy())
    inpainter(_texture(720, 1280))
    assert seen == [(256, 256, 3)] * 3                           # the cover's two and the centred one


def test_an_unchanged_frame_comes_back_as_it_is(identity_weights):
    inp = OcclusionInpainter(identity_weights, InpainterSettings(runtime="torch"))
    for h, w in ((480, 480), (240, 320), (720, 1280)):
        img = _texture(h, w)
        out = inp(img)
        assert inp.changed_share == 0.0
        assert out is img


def test_inpainter_rejects_non_bgr_images(inpainter):
    for bad in (np.zeros((64, 64), np.uint8), np.zeros((64, 64, 1), np.uint8), np.zeros((64, 64, 4), np.uint8),
                np.zeros((64, 64, 3), np.float32), np.zeros((0, 64, 3), np.uint8)):
        with pytest.raises(ValueError, match="uint8 BGR"):
            inpainter(bad)
