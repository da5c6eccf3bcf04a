"""The marker inpainter (keyservo.data.marker_net, .marker_removal; keyservo.training.marker_inpainter): network,
run-time removal, metrics, training."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from keyservo.data.marker_net import (
    InpainterConfig,
    MarkerInpainter,
    MarkerInpaintError,
    default_weights,
    load_model,
)
from keyservo.data.marker_removal import MarkerRemover, plan_windows, telea
from keyservo.data.removal import load_remover
from keyservo.evaluate.image_metrics import psnr, ssim, ssim_map
from keyservo.evaluate.marker_removal import evaluate, format_table
from keyservo.torch_io import save_marker_inpainter
from keyservo.training import marker_inpainter as tmi

SMALL = InpainterConfig(widths=(4, 8, 8), ffc_blocks=1, crop=32, margin=4)


def _arm_image(rng: np.random.Generator, size: int = 160) -> np.ndarray:
    """A black frame with a few thick white-ish shaded bars: a stand-in for the rendered arm."""
    img = np.zeros((size, size, 3), np.uint8)
    for _ in range(3):
        p0 = tuple(int(v) for v in rng.integers(20, size - 20, 2))
        p1 = tuple(int(v) for v in rng.integers(20, size - 20, 2))
        shade = int(rng.integers(170, 235))
        cv2.line(img, p0, p1, (shade, shade + 8, shade + 3), int(rng.integers(14, 26)))
    return cv2.GaussianBlur(img, (3, 3), 0)


@pytest.fixture(scope="module")
def small_remover() -> MarkerRemover:
    torch.manual_seed(0)
    return MarkerRemover(MarkerInpainter(SMALL), threads=1)


# --------------------------------------------------------------------------------------------- network


def test_forward_shape_range_and_bad_sizes() -> None:
    torch.manual_seed(0)
    net = MarkerInpainter(SMALL)
    x = torch.rand(2, 3, 32, 64)
    m = (torch.rand(2, 1, 32, 64) > 0.7).float()
    y = net(x, m)
    assert y.shape == x.shape and float(y.detach().min()) >= 0.0 and float(y.detach().max()) <= 1.0
    with pytest.raises(MarkerInpaintError, match="multiples of 4"):
        net(torch.rand(1, 3, 30, 32), torch.zeros(1, 1, 30, 32))
    with pytest.raises(MarkerInpaintError):
        net(x, m[:, :, :16])
    with pytest.raises(MarkerInpaintError, match="multiple"):
        InpainterConfig(widths=(8, 16, 32), crop=34)


def test_pixels_under_the_hole_never_reach_the_output() -> None:
    torch.manual_seed(1)
    net = MarkerInpainter(SMALL).eval()
    x = torch.rand(1, 3, 32, 32)
    m = torch.zeros(1, 1, 32, 32)
    m[..., 8:20, 10:24] = 1
    x2 = x.clone()
    x2[..., 8:20, 10:24] = torch.rand(1, 3, 12, 14)
    torch.testing.assert_close(net(x, m), net(x2, m))


def test_weights_round_trip_without_pickled_classes(tmp_path: Path) -> None:
    torch.manual_seed(2)
    net = MarkerInpainter(SMALL).eval()
    path = save_marker_inpainter(tmp_path / "w.pt", net, {"note": "test"})
    payload = torch.load(path, weights_only=True)        # tensors and plain containers only
    assert payload["config"]["widths"] == [4, 8, 8]
    loaded, meta = load_model(path)
    assert meta == {"note": "test"} and loaded.config == SMALL
    x, m = torch.rand(1, 3, 32, 32), torch.ones(1, 1, 32, 32)
    torch.testing.assert_close(loaded(x, m), net(x, m))
    torch.save({"format": "other"}, tmp_path / "bad.pt")
    with pytest.raises(MarkerInpaintError, match="not a"):
        load_model(tmp_path / "bad.pt")
    with pytest.raises(MarkerInpaintError, match="train them"):
        load_model(tmp_path / "missing.pt")


# --------------------------------------------------------------------------------------------- run-time removal


def test_windows_cover_each_component_with_margin() -> None:
    union = np.zeros((120, 120), np.uint8)
    union[10:20, 10:20] = 1          # small, near the corner
    union[50:110, 60:75] = 1         # taller than crop - 2 margin: its window grows
    windows, labels = plan_windows(union, SMALL)
    assert len(windows) == 2 and labels.max() == 2
    for win in windows:
        ys, xs = np.nonzero(labels == win.label)
        assert win.size % SMALL.multiple == 0 and win.size >= SMALL.crop
        assert win.x + SMALL.margin <= xs.min() and xs.max() < win.x + win.size - SMALL.margin
        assert win.y + SMALL.margin <= ys.min() and ys.max() < win.y + win.size - SMALL.margin


def test_remover_only_writes_inside_the_mask(small_remover: MarkerRemover) -> None:
    rng = np.random.default_rng(3)
    img = _arm_image(rng)
    labels = np.zeros(img.shape[:2], np.uint8)
    cv2.fillConvexPoly(labels, np.array([[40, 30], [62, 36], [56, 58], [34, 52]], np.int32), 1)
    labels[0:12, 150:160] = 2                         # touches the frame border
    labels[90:150, 100:112] = 3                       # bigger than one crop
    out = small_remover(img, labels)
    assert out.shape == img.shape and out.dtype == np.uint8
    outside = labels == 0
    np.testing.assert_array_equal(out[outside], img[outside])
    assert not np.array_equal(out[~outside], img[~outside])
    np.testing.assert_array_equal(small_remover(img, np.zeros_like(labels)), img)
    with pytest.raises(MarkerInpaintError):
        small_remover(img, labels[:10])


def test_the_committed_weights_keep_the_outside() -> None:
    weights = default_weights()     # found as the defaults find it: $KEYSERVO_MODELS, then the installed package
    assert weights.is_file(), "commit models/marker_inpainter.pt (keyservo train marker-inpainter)"
    assert weights.stat().st_size < 3 * 1024 * 1024
    img = _arm_image(np.random.default_rng(4), 480)
    mask = np.zeros((480, 480), np.uint8)
    for i, (x, y) in enumerate(((100, 120), (300, 200), (240, 400))):
        cv2.circle(mask, (x, y), 20, i + 1, -1)
    out = MarkerRemover()(img, mask)
    np.testing.assert_array_equal(out[mask == 0], img[mask == 0])


def test_each_load_of_the_network_target_is_its_callers_own() -> None:
    # the spec names the class: every load is a new instance with its own network (no module-level cache),
    # and the old names in committed model cards and meta.json files load the same thing
    a = load_remover("keyservo.data.marker_removal:MarkerRemover")
    b = load_remover("keyservo.marker_inpaint:remove_markers")
    c = load_remover("keyservo.data.marker_removal:remove_markers")
    assert all(isinstance(r, MarkerRemover) for r in (a, b, c))
    assert a is not b and a.model is not b.model and b.model is not c.model
    assert load_remover("keyservo.marker_inpaint:telea") is telea


def test_telea_fills_a_constant_image_exactly() -> None:
    img = np.full((40, 40, 3), 200, np.uint8)
    mask = np.zeros((40, 40), np.uint8)
    mask[10:25, 12:30] = 7                            # any non-zero label is a hole
    broken = img.copy()
    broken[mask > 0] = 0
    filled = telea(broken, mask)
    assert np.abs(filled.astype(int) - img).max() <= 3 and psnr(filled, img, mask) > 45


# --------------------------------------------------------------------------------------------- metrics


def test_psnr_known_values_and_identical_images() -> None:
    a = np.zeros((20, 20, 3), np.uint8)
    b = np.full((20, 20, 3), 10, np.uint8)
    assert psnr(a, b) == pytest.approx(10 * math.log10(255**2 / 100.0))
    assert psnr(a, a) == math.inf
    mask = np.zeros((20, 20), np.uint8)
    mask[:5] = 1
    c = a.copy()
    c[10:] = 255                                     # outside the mask: ignored
    assert psnr(a, c, mask) == math.inf
    assert math.isnan(psnr(a, b, np.zeros((20, 20), np.uint8)))


def test_ssim_known_values() -> None:
    rng = np.random.default_rng(5)
    x = rng.integers(0, 256, (48, 48, 3)).astype(np.uint8)
    assert ssim(x, x) == pytest.approx(1.0)
    a = np.full((32, 32), 100, np.uint8)
    b = np.full((32, 32), 150, np.uint8)
    c1 = (0.01 * 255) ** 2                            # flat images: only the luminance term is left
    assert ssim(a, b) == pytest.approx((2 * 100 * 150 + c1) / (100**2 + 150**2 + c1))
    noisy = np.clip(x.astype(int) + rng.normal(0, 40, x.shape), 0, 255).astype(np.uint8)
    assert 0.0 < ssim(x, noisy) < 0.9
    mask = np.zeros((48, 48), np.uint8)
    mask[0:6, 20:30] = 1                              # at the frame edge: the bbox crop must be exact
    mask[30:34, 30:33] = 1
    assert ssim(x, noisy, mask) == pytest.approx(float(ssim_map(x, noisy)[mask > 0].mean()), abs=1e-12)


def _write_eval_dir(root: Path, frames: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for sub in ("raw", "clean", "masks"):
        (root / sub).mkdir(parents=True)
    for i in range(frames):
        clean = _arm_image(rng)
        mask = np.zeros(clean.shape[:2], np.uint8)
        raw = clean.copy()
        for k in range(2):
            x, y = (int(v) for v in rng.integers(30, 130, 2))
            cv2.rectangle(mask, (x - 8, y - 8), (x + 8, y + 8), k + 1, -1)
            cv2.rectangle(raw, (x - 6, y - 6), (x + 6, y + 6), (0, 0, 0), -1)   # a "marker"
        name = f"{i:06d}.png"
        cv2.imwrite(str(root / "raw" / name), raw)
        cv2.imwrite(str(root / "clean" / name), clean)
        cv2.imwrite(str(root / "masks" / name), mask)


def test_evaluate_reports_both_methods(tmp_path: Path, small_remover: MarkerRemover) -> None:
    _write_eval_dir(tmp_path / "eval", 3, 6)
    res = evaluate(tmp_path / "eval", remover=small_remover)
    assert res["frames"] == 3 and res["masked_px"] > 0
    assert set(res["methods"]) == {"none", "telea", "net"}
    for v in res["methods"].values():
        assert v["psnr_pooled"] is not None and -1.0 <= v["ssim_mean"] <= 1.0
    assert res["methods"]["telea"]["frames_won"] + res["methods"]["net"]["frames_won"] == 3
    assert res["methods"]["telea"]["psnr_pooled"] > res["methods"]["none"]["psnr_pooled"]
    json.dumps(res, allow_nan=False)
    assert "Telea" in format_table(res)
    with pytest.raises(MarkerInpaintError, match="raw/"):
        evaluate(tmp_path, remover=small_remover)


# --------------------------------------------------------------------------------------------- training


def _write_train_dir(root: Path, frames: int) -> None:
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(7)
    for i in range(frames):
        cv2.imwrite(str(root / "images" / f"{i:06d}.png"), _arm_image(rng))
    (root / "meta.json").write_text(json.dumps({"profile": "test", "markers": "off"}))


TINY = replace(tmi.CONFIGS["smoke"], crops_per_epoch=96, threads=1)


def test_smoke_training_lowers_the_loss_and_resumes_identically(tmp_path: Path) -> None:
    _write_train_dir(tmp_path / "data", 21)
    full = tmi.train(tmp_path / "data", replace(TINY, epochs=3), out=tmp_path / "a.pt",
                     checkpoint=tmp_path / "a.ckpt", seed=3, progress=False)
    assert full.history[0]["epoch"] == 0 and full.history[-1]["epoch"] == 3
    assert full.history[-1]["val_l1"] < 0.9 * full.history[0]["val_l1"]        # the untrained net's score
    tmi.train(tmp_path / "data", replace(TINY, epochs=3), out=tmp_path / "b.pt", checkpoint=tmp_path / "b.ckpt",
              seed=3, progress=False, stop_after=1)                               # "interrupted" after epoch 1
    tmi.train(tmp_path / "data", replace(TINY, epochs=3), out=tmp_path / "b.pt", checkpoint=tmp_path / "b.ckpt",
              seed=3, resume=True, progress=False)
    a = torch.load(tmp_path / "a.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "b.pt", weights_only=True)["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    with pytest.raises(tmi.TrainError, match="--seed"):
        tmi.train(tmp_path / "data", replace(TINY, epochs=3), out=tmp_path / "b.pt", checkpoint=tmp_path / "b.ckpt",
                  seed=4, resume=True, progress=False)


def test_cli_trains_writes_a_model_card_and_evaluates(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    _write_train_dir(tmp_path / "data", 6)
    _write_eval_dir(tmp_path / "eval", 2, 8)
    out = tmp_path / "m" / "inp.pt"
    rc = tmi.main(["--data", str(tmp_path / "data"), "--out", str(out), "--config", "smoke", "--epochs", "1",
                   "--threads", "1", "--checkpoint", str(tmp_path / "ck.pt"), "--eval", str(tmp_path / "eval"),
                   "--json"])
    assert rc == 0 and out.is_file()
    printed = capsys.readouterr().out.strip().splitlines()
    assert json.loads(printed[-1])["frames"] == 2
    card = out.with_suffix(".md").read_text()
    assert "keyservo train marker-inpainter --data" in card and "Telea" in card and "wall time" in card
    _, meta = load_model(out)
    assert meta["train_config"]["name"] == "smoke" and meta["evaluations"][0]["frames"] == 2


def test_training_refuses_a_marker_folder(tmp_path: Path) -> None:
    _write_train_dir(tmp_path / "data", 3)
    (tmp_path / "data" / "meta.json").write_text(json.dumps({"markers": "on"}))
    with pytest.raises(tmi.TrainError, match="markers off"):
        tmi.train(tmp_path / "data", TINY, out=tmp_path / "x.pt", progress=False)
    with pytest.raises(tmi.TrainError, match="no PNG"):
        tmi.train(tmp_path / "nothing", TINY, out=tmp_path / "x.pt", progress=False)
