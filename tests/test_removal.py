"""keyservo.data.removal: the remover protocol, the built-ins, loading by name (old names too), checks."""

from __future__ import annotations

import subprocess
import sys
import types

import numpy as np
import pytest

from keyservo.data.errors import DatagenError, RemovalError
from keyservo.data.removal import (
    NET_TARGET,
    apply_remover,
    load_remover,
    no_removal,
    parse_removal,
    resolve_target,
    telea,
)


@pytest.fixture
def fake_module(monkeypatch):
    mod = types.ModuleType("fake_removers")

    class Painter:
        made = 0

        def __init__(self) -> None:
            Painter.made += 1

        def __call__(self, image, mask):
            out = image.copy()
            out[mask > 0] = 7
            return out

    class NoWeights:
        def __init__(self) -> None:
            raise ValueError("no weights at /nowhere.pt")

    mod.Painter, mod.NoWeights, mod.number = Painter, NoWeights, 3
    monkeypatch.setitem(sys.modules, "fake_removers", mod)
    return mod


def _pair() -> tuple[np.ndarray, np.ndarray]:
    img = np.full((20, 30, 3), 200, np.uint8)
    mask = np.zeros((20, 30), np.uint8)
    mask[5:10, 8:16] = 255
    return img, mask


def test_builtins() -> None:
    assert load_remover("telea") is telea and load_remover("none") is no_removal
    img, mask = _pair()
    broken = img.copy()
    broken[mask > 0] = 0
    assert np.abs(telea(broken, mask).astype(int) - img).max() <= 3
    np.testing.assert_array_equal(apply_remover(no_removal, "none", broken, mask), broken)
    with pytest.raises(RemovalError, match="mask must be"):
        telea(img, mask[:5])


def test_a_class_target_gives_a_new_instance_per_load(fake_module) -> None:
    a, b = load_remover("fake_removers:Painter"), load_remover("fake_removers:Painter")
    assert isinstance(a, fake_module.Painter) and a is not b and fake_module.Painter.made == 2
    img, mask = _pair()
    assert (apply_remover(a, "images", img, mask)[mask > 0] == 7).all()


def test_load_errors_are_one_datagen_error(fake_module) -> None:
    assert issubclass(RemovalError, DatagenError) and issubclass(RemovalError, ValueError)
    with pytest.raises(RemovalError, match="cannot load it"):
        load_remover("fake_removers:nope")
    with pytest.raises(RemovalError, match="cannot load it"):
        load_remover("no_such_module_xyz:f")
    with pytest.raises(RemovalError, match=r"NoWeights\(\) failed: no weights"):
        load_remover("fake_removers:NoWeights")
    with pytest.raises(RemovalError, match="not callable"):
        load_remover("fake_removers:number")


def test_apply_checks_what_comes_back() -> None:
    img, mask = _pair()
    with pytest.raises(RemovalError, match="must return uint8 BGR"):
        apply_remover(lambda i, m: i.astype(np.float32), "images", img, mask)
    with pytest.raises(RemovalError, match="'images' failed: mask must be"):
        apply_remover(lambda i, m: telea(i, m[:3]), "images", img, mask)


def test_specs_and_moved_names() -> None:
    assert parse_removal("telea", default_name="net") == ("telea", "telea")
    assert parse_removal("a.b:f", default_name="net") == ("net", "a.b:f")
    assert parse_removal("grey=a.b:f", default_name="net") == ("grey", "a.b:f")
    with pytest.raises(RemovalError, match="MODULE:FUNC"):
        parse_removal("no-such", default_name="net")
    assert resolve_target("keyservo.marker_inpaint:remove_markers") == NET_TARGET
    assert resolve_target("keyservo.data.marker_removal:remove_markers") == NET_TARGET
    assert resolve_target("keyservo.marker_inpaint:MarkerRemover") == NET_TARGET
    assert resolve_target("keyservo.marker_inpaint:telea") == "keyservo.data.marker_removal:telea"
    assert resolve_target("pkg.mod:f") == "pkg.mod:f"


def test_no_torch_until_a_target_needs_it() -> None:
    code = ("import sys, keyservo.data.removal, keyservo.data.datagen; "
            "sys.exit('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
