"""services.inpaint.attention_unet: the generator's shape and stages, the gates, the weights file."""

from __future__ import annotations

import pytest
import torch

from keyservo.torch_io import save_generator
from services.inpaint.attention_unet import (
    CHECKPOINT_FORMAT,
    STAGES,
    AttentionGate,
    AttentionUNet,
    GeneratorConfig,
    InpainterModelError,
    load_generator,
)

TINY = GeneratorConfig(input_size=256, widths=(2,) * 8, bottleneck=2)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: on a loaded 2-core machine OpenMP's barriers make two threads ~30x slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tiny() -> AttentionUNet:
    torch.manual_seed(0)
    model = AttentionUNet(TINY)
    model.train()
    with torch.no_grad():                  # move the BatchNorm running stats off their defaults
        for _ in range(2):
            model(torch.rand(2, 3, 256, 256) * 2 - 1)
    return model.eval()


def _image(b: int = 2, seed: int = 1) -> torch.Tensor:
    return torch.rand(b, 3, 256, 256, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def test_output_shape_and_range(tiny: AttentionUNet) -> None:
    with torch.no_grad():
        out = tiny(_image())
    assert out.shape == (2, 3, 256, 256) and out.dtype == torch.float32
    assert torch.isfinite(out).all() and out.abs().max() <= 1.0
    assert out.std() > 0.05                                               # not a constant image


def test_eight_stages_each_gated_at_its_own_resolution(tiny: AttentionUNet) -> None:
    assert STAGES == 8
    assert len(tiny.encoder) == len(tiny.gates) == len(tiny.decoder) == len(tiny.up) == 8
    seen: dict[int, tuple[tuple[int, ...], tuple[int, ...]]] = {}
    hooks = [g.register_forward_hook(lambda m, args, out, k=k: seen.__setitem__(k, (tuple(args[0].shape),
                                                                                        tuple(out.shape))))
             for k, g in enumerate(tiny.gates)]
    try:
        with torch.no_grad():
            tiny(_image(1))
    finally:
        for h in hooks:
            h.remove()
    assert sorted(seen) == list(range(8))                                 # every gate runs once
    for k, (skip, gated) in seen.items():
        side = 256 >> k
        assert skip == gated == (1, 2, side, side), k                      # e_k at S / 2^k, gated in place


def test_a_stride_2_stem_runs_the_stages_from_half_resolution_and_paints_at_full() -> None:
    torch.manual_seed(0)
    model = AttentionUNet(GeneratorConfig(widths=(2,) * 7, bottleneck=2, stem=2)).eval()
    assert len(model.encoder) == len(model.gates) == 7
    seen: dict[int, tuple[int, ...]] = {}
    hooks = [g.register_forward_hook(lambda m, args, out, k=k: seen.__setitem__(k, tuple(args[0].shape)))
             for k, g in enumerate(model.gates)]
    try:
        with torch.no_grad():
            out = model(_image(1))
    finally:
        for h in hooks:
            h.remove()
    assert {k: s[-1] for k, s in seen.items()} == {k: 128 >> k for k in range(7)}   # e_k at S / 2^(k+1)
    assert out.shape == (1, 3, 256, 256)
    assert model.out.in_channels == 2 + 3                     # the upsampled stage-1 feature and the image itself
    # the long skip works at full resolution: at the identity start, fine detail of the input reaches the output
    x = _image(1, seed=3)
    with torch.no_grad():
        model.out.weight[:, :2].zero_()
        model.out.bias.zero_()
        torch.testing.assert_close(model(x), torch.tanh(2.0 * x))
    assert GeneratorConfig().stem == 1 and AttentionUNet(TINY).stem is None     # old weights files load as before


def test_the_output_layer_sees_the_input_and_starts_near_identity() -> None:
    model = AttentionUNet(GeneratorConfig(widths=(3, 3, 3, 3, 3, 3, 3, 3), bottleneck=3))
    assert model.out.in_channels == 3 + 3
    torch.testing.assert_close(model.out.weight[:, 3:, 0, 0], 2.0 * torch.eye(3))


def test_attention_gate_coefficients_are_soft_masks() -> None:
    torch.manual_seed(2)
    gate = AttentionGate(4)
    e, g = torch.randn(3, 4, 16, 12), torch.randn(3, 4, 16, 12)
    alpha = gate.coefficients(e, g)
    assert alpha.shape == (3, 1, 16, 12)
    assert (alpha > 0).all() and (alpha < 1).all()
    assert alpha.std() > 0                                                # one coefficient per pixel
    torch.testing.assert_close(gate(e, g), e * alpha)
    with torch.no_grad():                                                 # α = σ(wᵀ[e; g] + b)
        gate.score.weight.zero_()
        gate.score.bias.fill_(-1e4)
    assert gate(e, g).abs().max() == 0                                    # a closed gate drops the skip


@pytest.mark.parametrize("kwargs, words", [
    (dict(widths=()), "1 to 8 positive entries"),
    (dict(widths=(2,) * 9), "1 to 8 positive entries"),
    (dict(widths=(2, 2, 2, 0, 2, 2, 2, 2)), "1 to 8 positive entries"),
    (dict(bottleneck=0), "positive"),
    (dict(input_size=200), "multiple of 256"),
    (dict(input_size=128), "multiple of 256"),
    (dict(input_size=256.0), "multiple of 256"),
    (dict(stem=3), "stem must be 1"),
    (dict(stem=2), "multiple of 512"),                       # eight poolings after the stem need S ≥ 512
    (dict(widths=(2,) * 7, stem=2, input_size=384), "multiple of 256"),
])
def test_generator_config_is_validated(kwargs: dict[str, object], words: str) -> None:
    with pytest.raises(InpainterModelError, match=words):
        GeneratorConfig(**kwargs)  # type: ignore[arg-type]


def test_config_round_trips_through_a_dict() -> None:
    cfg = GeneratorConfig(input_size=512, widths=(1, 2, 3, 4, 5, 6, 7, 8), bottleneck=9)
    assert GeneratorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(InpainterModelError, match="retrain"):
        GeneratorConfig.from_dict({**cfg.to_dict(), "depth": 3})


def test_save_and_load_round_trip(tiny: AttentionUNet, tmp_path) -> None:
    path = save_generator(tmp_path / "sub" / "g.pt", tiny, {"seed": 7, "note": "x"})
    assert path.is_file()
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == CHECKPOINT_FORMAT and raw["config"] == TINY.to_dict()
    assert all(v.dtype in (torch.float16, torch.int64) for v in raw["state_dict"].values())   # float16 storage
    model, meta = load_generator(path)
    assert meta == {"seed": 7, "note": "x"} and not model.training and model.config == TINY
    x = _image(2, seed=5)
    with torch.no_grad():
        a, b = tiny(x), model(x)
    torch.testing.assert_close(b, a, atol=1e-2, rtol=0)
    assert load_generator(save_generator(tmp_path / "m.pt", tiny))[1] == {}


def test_load_errors_are_helpful(tiny: AttentionUNet, tmp_path) -> None:
    with pytest.raises(InpainterModelError, match="no occlusion inpainter at .*keyservo train inpainter"):
        load_generator(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00not a torch file at all" * 10)
    with pytest.raises(InpainterModelError, match="not a readable torch checkpoint"):
        load_generator(garbage)
    for i, foreign in enumerate(({"format": "keyservo.HeatmapModel/1", "state_dict": {}},
                                 tiny.state_dict(), [1, 2, 3])):
        path = tmp_path / f"foreign{i}.pt"
        torch.save(foreign, path)
        with pytest.raises(InpainterModelError, match="not a keyservo occlusion inpainter"):
            load_generator(path)
    path = save_generator(tmp_path / "g.pt", tiny)
    ck = torch.load(path, weights_only=True)
    ck["config"]["widths"] = [3] * 8                                   # weights of another architecture
    torch.save(ck, path)
    with pytest.raises(InpainterModelError, match="do not fit its config"):
        load_generator(path)
