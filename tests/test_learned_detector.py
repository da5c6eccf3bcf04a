"""The learned backend: coordinate maps, sub-pixel decoding, weights files and the batch-1 detect path.

The tiny random models here run in torch; the other inference runtimes are tests/test_runtime.py's (on the
committed weights).
"""

import numpy as np
import pytest
import torch

from keyservo.torch_io import save_detector
from services.detect.learned import (
    HeatmapModel,
    LearnedBackend,
    LearnedSettings,
    ModelConfig,
    ModelError,
    cells_to_frame,
    count_macs,
    decode,
    frame_to_cells,
    load_model,
)

TINY = dict(input_size=64, widths=(4, 8, 8, 8, 8), blocks=(1, 0, 0, 0), fpn_width=8, head_width=8)


def _detector(k=3, seed=0):
    torch.manual_seed(seed)
    model = HeatmapModel(ModelConfig(n_keypoints=k, image_size=(96, 80), profile="test", **TINY))
    for m in model.modules():                       # non-trivial statistics, so BatchNorm folding is tested
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
    return model.eval()


def test_frame_and_cell_coordinates_are_inverse_and_keep_pixel_areas_aligned():
    cfg = ModelConfig(n_keypoints=1, input_size=256)
    xy = np.array([[-0.5, -0.5], [479.5, 479.5], [123.25, 7.75]])
    c = frame_to_cells(xy, cfg, (480, 480))
    np.testing.assert_allclose(c[0], [-0.5, -0.5])            # the frame's outer edge is the grid's outer edge
    np.testing.assert_allclose(c[1], [cfg.grid - 0.5] * 2)
    np.testing.assert_allclose(cells_to_frame(c, cfg, (480, 480)), xy, atol=1e-12)


def test_decode_recovers_a_subcell_peak_from_consistent_offsets():
    h = w = 16
    truth = torch.tensor([[5.3, 9.8], [0.2, 15.0]])               # (cx, cy) per keypoint, cells
    jj, ii = torch.meshgrid(torch.arange(w).float(), torch.arange(h).float(), indexing="xy")
    logits = torch.stack([-((jj - x) ** 2 + (ii - y) ** 2) for x, y in truth])[None]
    offsets = torch.stack([t for x, y in truth for t in (x - jj, y - ii)])[None]
    cells, conf = decode(logits.numpy(), offsets.numpy())
    np.testing.assert_allclose(cells[0], truth.numpy(), atol=1e-5)
    peak = torch.sigmoid(logits.amax(dim=(-1, -2)))
    np.testing.assert_allclose(conf, peak.numpy(), atol=1e-6)


def test_decode_weights_the_votes_of_the_3x3_cells_around_the_peak_by_their_heat():
    """A peak on the grid's edge (the 3x3 clipped) and uneven heat: cx = Σ H_n (j_n + ox_n) / Σ H_n."""
    logits = np.full((1, 1, 4, 5), -20.0, np.float32)
    logits[0, 0, 0, 4] = 2.0                                      # the peak, in a corner
    logits[0, 0, 1, 3] = 0.0                                      # one neighbour, H = 0.5
    offsets = np.zeros((1, 2, 4, 5), np.float32)
    offsets[0, 0, 0, 4], offsets[0, 1, 1, 3] = 0.25, -0.5
    cells, conf = decode(logits, offsets)
    h = 1 / (1 + np.exp(-np.array([2.0, 0.0, -20.0])))
    # the clipped 3x3 repeats the edge cells: (0, 4) counts 4 times, (1, 4) twice, (0, 3) twice, (1, 3) once
    wts = np.array([4 * h[0], 2 * h[2], 2 * h[2], h[1]])
    vx = np.array([4.25, 4.0, 3.0, 3.0])
    vy = np.array([0.0, 1.0, 0.0, 0.5])
    np.testing.assert_allclose(cells[0, 0], [wts @ vx / wts.sum(), wts @ vy / wts.sum()], rtol=1e-6)
    np.testing.assert_allclose(conf[0, 0], h[0], rtol=1e-6)


def test_heatmap_model_output_shapes_and_macs():
    model = HeatmapModel(ModelConfig(n_keypoints=5, **TINY))
    logits, offsets = model(torch.zeros(2, 3, 64, 64))
    assert logits.shape == (2, 5, 16, 16) and offsets.shape == (2, 10, 16, 16)
    stem = 32 * 32 * 4 * 3 * 9                                   # the first convolution alone
    assert stem < count_macs(model) < 20 * stem


def test_weights_file_round_trip_and_detect_contract(tmp_path):
    model = _detector()
    path = save_detector(tmp_path / "m.pt", model)
    loaded = load_model(path, 3)
    assert loaded.config == model.config
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values()):
        torch.testing.assert_close(a.float(), b.float(), atol=2e-3, rtol=1e-3)   # float16 storage
    img = np.random.default_rng(0).integers(0, 255, (80, 96, 3), dtype=np.uint8)
    eager = LearnedBackend(3, path, LearnedSettings(threshold=0.0, fuse=False, warmup=0, runtime="torch")).detect(img)
    det = LearnedBackend(3, path, LearnedSettings(threshold=0.0, runtime="torch")).detect(img)
    assert det.xy.shape == (3, 2) and det.visible.shape == (3,) and det.confidence.dtype == np.float32
    assert ((det.confidence >= 0) & (det.confidence <= 1)).all() and det.visible.all()
    np.testing.assert_allclose(det.xy, eager.xy, atol=1e-2)        # BatchNorm folding keeps the outputs
    none = LearnedBackend(3, path, LearnedSettings(threshold=1.0, runtime="torch")).detect(img)
    assert not none.visible.any() and np.isnan(none.xy).all()      # visible = confidence >= threshold


def test_bad_weights_files_raise_model_errors_that_say_what_to_do(tmp_path):
    path = save_detector(tmp_path / "m.pt", _detector(k=3))
    with pytest.raises(ModelError, match="detects 3 keypoints.*this rig has 5"):
        LearnedBackend(5, path)
    with pytest.raises(ModelError, match="no detector model"):
        load_model(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ModelError, match="not a readable torch checkpoint"):
        load_model(junk)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(ModelError):
        load_model(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ModelError, match="not a keyservo detector"):
        load_model(foreign)


def test_rejects_images_that_are_not_bgr_uint8(tmp_path):
    path = save_detector(tmp_path / "m.pt", _detector())
    backend = LearnedBackend(3, path, LearnedSettings(warmup=0, runtime="torch"))
    with pytest.raises(ValueError, match="uint8 BGR"):
        backend.detect(np.zeros((80, 96), np.uint8))
