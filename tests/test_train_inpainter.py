"""keyservo.training.inpainter and .critic: the critic, the smoke recipe end to end, exact resume, and its errors."""

from __future__ import annotations

import contextlib
import io
import math
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from keyservo.data.datagen import DatagenSettings, run_datagen  # noqa: E402
from keyservo.training import inpainter as train_inpainter  # noqa: E402
from keyservo.training.critic import Critic, CriticConfig  # noqa: E402
from keyservo.training.inpainter import (  # noqa: E402
    CONFIGS,
    InpainterTrainConfig,
    TrainInpainterError,
    load_pairs,
    load_pooled,
    train,
)
from services.inpaint.attention_unet import InpainterModelError, load_generator  # noqa: E402

STEPS = 5                  # smoke: 3 L1-only steps, then 2 adversarial ones; checkpoints at 3 and 5
SMOKE = replace(CONFIGS["smoke"], steps=STEPS)


@pytest.fixture(scope="module")
def occ_data(tmp_path_factory):
    """A 6-frame planar3 occlusion set at 160 x 160 (the trainer resizes to 256 x 256)."""
    out = tmp_path_factory.mktemp("occ") / "data"
    run_datagen(DatagenSettings(profile="planar3", frames=6, out=str(out), markers="off", occlusion="on",
                                width=160, height=160, quiet=True))
    return out


@pytest.fixture(scope="module")
def smoke_run(occ_data, tmp_path_factory):
    """``keyservo train inpainter --config smoke --steps 5``: (return code, stdout, weights, checkpoint, argv)."""
    root = tmp_path_factory.mktemp("run")
    weights, ckpt = root / "w" / "smoke.pt", root / "smoke.ckpt.pt"
    argv = ["--data", str(occ_data), "--out", str(weights), "--config", "smoke", "--steps", str(STEPS),
            "--checkpoint", str(ckpt)]
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = train_inpainter.main(argv)
    return rc, stdout.getvalue(), weights, ckpt, argv


def test_critic_scores_each_image() -> None:
    critic = Critic(CriticConfig((2, 4, 4, 4, 4)), input_size=256)
    image = torch.rand(3, 3, 256, 256, generator=torch.Generator().manual_seed(1)) * 2 - 1
    score = critic(image)
    assert score.shape == (3,) and torch.isfinite(score).all()
    assert score[0] != score[1]
    with pytest.raises(InpainterModelError, match="five"):
        CriticConfig((2, 4, 4, 4))


def test_load_pairs_resizes_and_holds_out_a_frame(occ_data):
    train_set, val = load_pairs(occ_data, 256)
    assert len(train_set) == 6 and len(val) == 1                      # < 20 frames: validate on the last one
    assert train_set.occluded.shape == train_set.clean.shape == (6, 256, 256, 3)
    assert train_set.masks.shape == (6, 256, 256) and train_set.masks.dtype == bool
    assert train_set.masks.any(axis=(1, 2)).all()
    assert (train_set.occluded != train_set.clean).any(axis=(1, 2, 3)).all()
    t2, _ = load_pairs(occ_data, 256, max_frames=3)
    assert len(t2) == 3


def test_several_data_folders_are_pooled_and_each_recipe_is_on_the_card(occ_data, tmp_path_factory):
    """``--data A B``: one training set of A's pairs then B's, one validation set; the card names both recipes."""
    other = tmp_path_factory.mktemp("occ2") / "data"
    run_datagen(DatagenSettings(profile="planar3", frames=3, seed=5, out=str(other), markers="off",
                                occlusion="on", width=160, height=160, quiet=True))
    (a, a_val), (b, b_val) = load_pairs(occ_data, 256), load_pairs(other, 256)
    pooled, pooled_val = load_pooled([occ_data, other], 256)
    assert (len(pooled), len(pooled_val)) == (len(a) + len(b), len(a_val) + len(b_val))
    np.testing.assert_array_equal(pooled.clean[len(a):], b.clean)
    np.testing.assert_array_equal(pooled.masks[:len(a)], a.masks)
    root = tmp_path_factory.mktemp("pooled")
    argv = ["--data", str(occ_data), str(other), "--out", str(root / "p.pt"), "--config", "smoke", "--steps", "1",
            "--checkpoint", str(root / "p.ckpt.pt")]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert train_inpainter.main(argv) == 0
    card = (root / "p.md").read_text()
    assert f"{len(pooled)} training pairs" in card and card.count("made with: `keyservo datagen") == 2
    assert f"`{occ_data}`" in card and f"`{other}`" in card and "--seed 5" in card


def test_smoke_config_writes_weights_and_model_card(smoke_run):
    rc, stdout, weights, ckpt, argv = smoke_run
    assert rc == 0 and "weights:" in stdout and "model card" in stdout
    assert weights.is_file() and ckpt.is_file()
    model, meta = load_generator(weights)
    assert model.config.input_size == 256 and model.config.widths == CONFIGS["smoke"].widths
    assert meta["train_config"]["name"] == "smoke" and meta["train_config"]["steps"] == STEPS
    assert meta["seed"] == 0 and meta["train_frames"] == 6 and meta["params"] > 0
    assert [h["step"] for h in meta["history"]] == [0, 3, 5]
    assert [h.get("phase") for h in meta["history"][1:]] == ["l1", "adversarial"]
    for h in meta["history"]:
        assert all(math.isfinite(h[k]) for k in ("val_psnr_mask", "val_psnr_mask_input", "val_psnr_identity"))
    command = meta["command"]
    assert command.startswith("keyservo train inpainter ") and "--config smoke" in command
    card = weights.with_suffix(".md").read_text()
    assert "**Configuration: `smoke`**" in card
    assert command in card and str(weights.name) in card
    assert "--markers off --occlusion on" in card and "--profile planar3" in card
    assert card.count("\n| ") >= 1 + 3                                   # header + one row per history entry


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(smoke_run, occ_data, tmp_path):
    _, _, ref_weights, ref_ckpt, _ = smoke_run
    out, ckpt = tmp_path / "b.pt", tmp_path / "b.ckpt.pt"
    first = train(occ_data, SMOKE, out=out, checkpoint=ckpt, seed=0, progress=False, stop_after=4)
    assert [h["step"] for h in first.history] == [0, 3, 4]              # interrupted inside the adversarial phase
    assert torch.load(ckpt, weights_only=True)["step"] == 4
    second = train(occ_data, SMOKE, out=out, checkpoint=ckpt, seed=0, progress=False, resume=True)
    assert [h["step"] for h in second.history] == [0, 3, 4, 5]
    a, b = torch.load(ref_ckpt, weights_only=True), torch.load(ckpt, weights_only=True)
    assert a["step"] == b["step"] == STEPS
    for part in ("generator", "critic"):
        assert a[part].keys() == b[part].keys()
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
    ga, gb = load_generator(ref_weights)[0].state_dict(), load_generator(out)[0].state_dict()
    assert all(torch.equal(ga[k], gb[k]) for k in ga)


def test_resume_with_other_seed_or_config_is_refused(smoke_run, occ_data, tmp_path):
    _, _, _, ref_ckpt, _ = smoke_run
    before = ref_ckpt.read_bytes()
    with pytest.raises(TrainInpainterError, match="another --config or --seed"):
        train(occ_data, SMOKE, out=tmp_path / "x.pt", checkpoint=ref_ckpt, seed=1, progress=False, resume=True)
    with pytest.raises(TrainInpainterError, match="another --config or --seed"):
        train(occ_data, replace(SMOKE, lr=2e-4), out=tmp_path / "x.pt", checkpoint=ref_ckpt, seed=0,
              progress=False, resume=True)
    assert ref_ckpt.read_bytes() == before and not (tmp_path / "x.pt").exists()


def test_data_folder_errors(occ_data, tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(TrainInpainterError, match="no occluded/"):
        train(tmp_path, SMOKE, out=tmp_path / "x.pt", checkpoint=tmp_path / "c.pt", progress=False)
    one = tmp_path / "one"
    for d in ("images", "occluded"):
        (one / d).mkdir(parents=True)
        (one / d / "000000.png").write_bytes((occ_data / d / "000000.png").read_bytes())
    with pytest.raises(TrainInpainterError, match="at least 2"):
        load_pairs(one, 256)
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "c.pt").exists()


@pytest.mark.parametrize("kwargs", [dict(steps=-1), dict(batch=0), dict(p_fresh=0.8, p_identity=0.5),
                                    dict(widths=(2,) * 9), dict(stem=2), dict(input_size=200), dict(threads=0),
                                    dict(shift_px=256), dict(shift_px=-1), dict(p_shift=1.5)])
def test_train_config_is_validated(kwargs):
    with pytest.raises(ValueError):
        InpainterTrainConfig(**kwargs)  # type: ignore[arg-type]


def test_l1_steps_overrides_the_recipes_warm_up_and_reaches_the_card(occ_data, tmp_path):
    out = tmp_path / "l1.pt"
    argv = ["--data", str(occ_data), "--out", str(out), "--config", "smoke", "--steps", "3", "--l1-steps", "2",
            "--checkpoint", str(tmp_path / "l1.ckpt.pt")]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert train_inpainter.main(argv) == 0
    cfg = load_generator(out)[1]["train_config"]
    assert cfg["l1_steps"] == 2 and cfg["steps"] == 3 and CONFIGS["smoke"].l1_steps != 2
    assert "--l1-steps 2" in out.with_suffix(".md").read_text()


@pytest.mark.parametrize("extra, words", [([], "no occluded/ and images/"), (["--steps", "-1"], "steps >= 0"),
                                          (["--l1-steps", "-1"], "l1_steps >= 0")]
                         + ([(["--device", "cuda"], "no CUDA device")] if not torch.cuda.is_available() else []))
def test_main_reports_bad_input_in_one_line(extra, words, tmp_path, capsys):
    argv = ["--data", str(tmp_path), "--out", str(tmp_path / "x.pt"), "--config", "smoke",
            "--checkpoint", str(tmp_path / "c.pt"), *extra]
    n = torch.get_num_threads()
    assert train_inpainter.main(argv) == 2
    assert torch.get_num_threads() == n                                  # the caller's thread count is kept
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1 and err.startswith("keyservo train inpainter: error:")


def test_the_committed_inpainters_and_their_cards_match():
    """The default (cpu-fast on moved samples too), the former default (cpu-fast), the half-width and the
    full-width inpainter load, say which configuration made them, and their cards quote the command that makes
    them."""
    from common.model_paths import (
        OCCLUSION_INPAINTER_FAST,
        OCCLUSION_INPAINTER_FULL,
        OCCLUSION_INPAINTER_HALF,
        resolve,
    )
    from services.inpaint.inpainter import DEFAULT_INPAINTER

    assert DEFAULT_INPAINTER.name == "occlusion_inpainter_shift.pt"
    for path, config in ((DEFAULT_INPAINTER, "cpu-fast-shift"), (resolve(OCCLUSION_INPAINTER_FAST), "cpu-fast"),
                         (resolve(OCCLUSION_INPAINTER_HALF), "cpu-half"), (resolve(OCCLUSION_INPAINTER_FULL), "cpu")):
        model, meta = load_generator(path)
        assert meta["train_config"]["name"] == config
        assert tuple(meta["train_config"]["widths"]) == CONFIGS[config].widths == model.config.widths
        assert model.config.stem == CONFIGS[config].stem == meta["train_config"].get("stem", 1)
        n = len(CONFIGS[config].widths)
        assert len(model.encoder) == n and len(model.gates) == n and len(model.decoder) == n
        card = path.with_suffix(".md").read_text()
        assert f"**Configuration: `{config}`**" in card and "wall time" in card
        command = next(line for line in card.splitlines() if f"keyservo train inpainter --config {config} " in line)
        assert " --data " in command and " --out models/" in command
        assert path.stat().st_size < 5 * 2**20
        assert meta["train_config"].get("shift_px", 0) == CONFIGS[config].shift_px


def test_a_shifted_sample_moves_input_target_and_mask_together():
    """cpu-fast-shift's augmentation: occluded input, clean target and mask moved by one (dx, dy), black fill."""
    from keyservo.training.inpainter import PairSet, sample_batch

    rng = np.random.default_rng(0)
    clean = rng.integers(1, 256, (3, 256, 256, 3), dtype=np.uint8)          # no black pixel of its own
    occluded, masks = clean.copy(), np.zeros((3, 256, 256), bool)
    occluded[:, 100:140, 90:130], masks[:, 100:140, 90:130] = (0, 0, 255), True
    pairs = PairSet(occluded=occluded, clean=clean, masks=masks)
    cfg = replace(CONFIGS["cpu-fast-shift"], batch=64, p_fresh=0.0, p_identity=0.0)
    assert cfg.shift_px == 96 and cfg.p_shift == 0.5
    x, y, m = sample_batch(pairs, np.random.default_rng(1), cfg)
    moved = 0
    for xi, yi, mi in zip(x, y, m):
        black = (yi == -1.0).all(dim=0)                                      # filled in from outside
        assert torch.equal(black, (xi == -1.0).all(dim=0))                   # the same move for input and target
        assert not mi[0][black].any()
        hole = mi[0].bool()
        assert 0 < hole.sum() <= 1600 and (hole.sum() == 1600 or black.any())  # part of the box may leave
        assert torch.allclose(xi[:, hole], torch.tensor([-1.0, -1.0, 1.0])[:, None])   # the occluder moved with it
        moved += bool(black.any())
    assert 20 <= moved <= 44                                                 # about half of 64
    unmoved = replace(cfg, p_shift=0.0)
    x, y, m = sample_batch(pairs, np.random.default_rng(1), unmoved)
    assert not (y == -1.0).all(dim=1).any()
