"""sim.textures: procedural patterns, the scikit-image photographs (offline), image files."""

from __future__ import annotations

import socket

import cv2
import numpy as np
import pytest

from sim import textures
from sim.textures import (
    HELD_OUT_PHOTOS,
    PROCEDURAL,
    TRAIN_PHOTOS,
    TextureError,
    fit_image,
    photo,
    procedural_texture,
    random_texture,
    read_image_rgb,
)


@pytest.fixture
def offline(monkeypatch):
    """Any attempt to open a network connection fails the test."""
    def refuse(*args, **kwargs):
        raise AssertionError("a texture tried to reach the network")
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def test_every_photograph_ships_with_scikit_image_and_loads_offline(offline):
    photo.cache_clear()
    textures._is_grey.cache_clear()
    for name in TRAIN_PHOTOS + HELD_OUT_PHOTOS:
        img = photo(name)
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3, name
        assert min(img.shape[:2]) >= 150 and img.std() > 10, name           # a real picture, not a stub
        assert not img.flags.writeable


def test_the_held_out_photograph_is_never_in_the_training_pool():
    assert HELD_OUT_PHOTOS and not set(HELD_OUT_PHOTOS) & set(TRAIN_PHOTOS)
    assert "cat" not in TRAIN_PHOTOS + HELD_OUT_PHOTOS                       # the same picture as chelsea
    for seed in range(200):
        name, _ = random_texture(np.random.default_rng(seed), 32, photo_share=1.0)
        assert name.removeprefix("photo:") in TRAIN_PHOTOS


def test_unknown_photograph_names_the_valid_ones():
    with pytest.raises(TextureError, match="choose one of"):
        photo("eagle")


@pytest.mark.parametrize("kind", PROCEDURAL)
def test_procedural_textures_are_seeded_rgb_patterns(kind):
    a = procedural_texture(kind, np.random.default_rng(1), 128)
    b = procedural_texture(kind, np.random.default_rng(1), 128)
    c = procedural_texture(kind, np.random.default_rng(2), 128)
    assert a.shape == (128, 128, 3) and a.dtype == np.uint8 and a.flags.c_contiguous
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert len(np.unique(a.reshape(-1, 3), axis=0)) > 8                     # a pattern, not one colour


def test_random_texture_mixes_photographs_and_patterns():
    names = [random_texture(np.random.default_rng(s), 64, photo_share=0.4)[0] for s in range(100)]
    photos = sum(n.startswith("photo:") for n in names)
    assert 20 <= photos <= 60
    assert {n for n in names if not n.startswith("photo:")} == set(PROCEDURAL)
    assert not any(random_texture(np.random.default_rng(s), 64, 0.0)[0].startswith("photo:") for s in range(30))


def test_fit_image_crops_to_the_aspect_then_resizes():
    img = np.zeros((100, 400, 3), np.uint8)
    img[:, 150:250] = 255                                                    # the central quarter is white
    out = fit_image(img, 64, 64, aspect=1.0)                                 # a centred 100 x 100 crop
    assert out.shape == (64, 64, 3) and out.mean() == 255


def test_read_image_file_and_its_errors(tmp_path):
    path = tmp_path / "red.png"
    bgr = np.zeros((8, 8, 3), np.uint8)
    bgr[..., 2] = 255
    cv2.imwrite(str(path), bgr)
    rgb = read_image_rgb(path)
    assert (rgb[..., 0] == 255).all() and (rgb[..., 1:] == 0).all()         # RGB, not OpenCV's BGR
    with pytest.raises(TextureError, match="no such file"):
        read_image_rgb(tmp_path / "none.png")
    (tmp_path / "bad.png").write_bytes(b"not a picture")
    with pytest.raises(TextureError, match="cannot read it as an image"):
        read_image_rgb(tmp_path / "bad.png")
