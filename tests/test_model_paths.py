"""common.model_paths: one search order for every weights file (explicit path, $KEYSERVO_MODELS, the package), the
users that read defaults through it, ``keyservo models``, and no model path derived from ``__file__``."""

from __future__ import annotations

import ast
import importlib.resources
import json
import shutil
from pathlib import Path

import pytest

from common import model_paths as mp
from keyservo.deploy import models as models_cli

ROOT = Path(__file__).resolve().parents[1]
NAME = "planar3/detector.pt"


@pytest.fixture
def places(tmp_path, monkeypatch):
    """A package folder and a $KEYSERVO_MODELS folder that both hold NAME (different bytes), env unset."""
    pkg, env = tmp_path / "pkg", tmp_path / "env"
    for folder, payload in ((pkg, b"package"), (env, b"environment")):
        (folder / NAME).parent.mkdir(parents=True)
        (folder / NAME).write_bytes(payload)
    monkeypatch.setattr(mp, "package_dir", lambda: pkg)
    monkeypatch.delenv(mp.ENV, raising=False)
    return pkg, env


def test_explicit_then_env_then_package(places, tmp_path, monkeypatch):
    pkg, env = places
    explicit = tmp_path / "mine.pt"
    explicit.write_bytes(b"mine")
    assert mp.locate(NAME, explicit).source == "explicit" and mp.resolve(NAME, explicit) == explicit
    assert mp.locate(NAME) == mp.ModelLocation(NAME, pkg / NAME, "package", mp.locate(NAME).looked)
    monkeypatch.setenv(mp.ENV, str(env))
    assert (mp.resolve(NAME), mp.locate(NAME).source) == (env / NAME, mp.ENV)
    assert mp.resolve(NAME, explicit) == explicit                  # an explicit path beats the environment
    (env / NAME).unlink()                                          # the env folder lacks it: on to the package
    loc = mp.locate(NAME)
    assert (loc.path, loc.source) == (pkg / NAME, "package") and "no such file" in loc.looked[1]


def test_a_rig_files_folder_comes_after_the_env_and_before_the_package(places, tmp_path, monkeypatch, tiny_rig):
    pkg, env = places
    name = mp.detector_name("tiny")
    for folder in (pkg, env, tiny_rig.parent):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(b"x")
    assert mp.locate(name, rig=str(tiny_rig)).source == "rig" == mp.locate(name, rig=tiny_rig).source
    assert mp.locate(name, rig=str(tiny_rig)).path == tiny_rig.parent / name
    assert mp.locate(name).source == "package"                     # no rig given: its folder is not searched
    assert mp.rig_dir("planar3") is None                           # a built-in rig's folder is not a models folder
    monkeypatch.setenv(mp.ENV, str(env))
    assert mp.locate(name, rig=str(tiny_rig)).source == mp.ENV
    monkeypatch.delenv(mp.ENV)
    (tiny_rig.parent / name).unlink()
    loc = mp.locate(name, rig=str(tiny_rig))
    assert loc.source == "package" and f"rig folder: {tiny_rig.parent / name} (no such file)" in loc.looked


def test_an_explicit_path_that_is_missing_is_an_error_not_a_fallback(places, tmp_path):
    with pytest.raises(mp.ModelNotFoundError) as err:
        mp.resolve(NAME, tmp_path / "typo.pt", what="detector model", flag="--model")
    msg = str(err.value)
    assert "\n" not in msg and f"no detector model at {tmp_path / 'typo.pt'} (given with --model)" in msg
    assert mp.ENV in msg and "installed weights" in msg


def test_a_miss_names_all_three_places_and_the_fix_in_one_line(places, tmp_path, monkeypatch):
    monkeypatch.setenv(mp.ENV, str(tmp_path / "empty"))
    with pytest.raises(mp.ModelNotFoundError) as err:
        mp.resolve("nope/detector.pt", what="detector model", flag="--model", train="keyservo train detector")
    msg = str(err.value)
    assert "\n" not in msg and isinstance(err.value, ValueError), msg
    for part in ("--model (not given)", f"${mp.ENV}: {tmp_path / 'empty' / 'nope/detector.pt'} (no such file)",
                 f"package {mp.PACKAGE}: ", "pass --model PATH", f"set {mp.ENV}", "`keyservo train detector`"):
        assert part in msg, (part, msg)


def test_a_missing_package_is_said_so(monkeypatch):
    def files(name):
        raise ModuleNotFoundError(name)
    monkeypatch.setattr(importlib.resources, "files", files)
    monkeypatch.delenv(mp.ENV, raising=False)
    assert mp.package_dir() is None
    assert mp.locate(NAME).looked[-1] == f"package {mp.PACKAGE} (not installed)"


def test_the_installed_package_holds_every_default(monkeypatch):
    monkeypatch.delenv(mp.ENV, raising=False)
    root = mp.package_dir()
    assert root is not None and root == Path(str(importlib.resources.files(mp.PACKAGE))), root
    for m in models_cli.default_models():
        loc = mp.locate(m.name)
        assert loc.source == "package" and loc.path == root / m.name, loc


def test_every_default_reader_goes_through_the_resolver(tmp_path, monkeypatch):
    from keyservo.data.marker_net import default_weights
    from services.detect.backends import default_model_path, model_path
    from services.inpaint.inpainter import default_inpainter, inpainter_path

    names = (mp.detector_name("planar3"), mp.OCCLUSION_INPAINTER, mp.MARKER_INPAINTER)
    for name in names:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(mp.resolve(name), tmp_path / name)
    monkeypatch.setenv(mp.ENV, str(tmp_path))
    assert default_model_path("planar3") == model_path("planar3") == tmp_path / names[0]
    assert default_inpainter() == inpainter_path() == tmp_path / names[1]
    assert default_weights() == tmp_path / names[2]
    import services.inpaint.inpainter as inpainter
    assert inpainter.DEFAULT_INPAINTER == tmp_path / names[1]      # the old constant keeps working, searched


def test_a_service_with_a_missing_model_exits_with_one_line(tmp_path):
    from services.detect.__main__ import main

    with pytest.raises(SystemExit) as err:
        main(["--profile", "planar3", "--backend", "learned", "--model", str(tmp_path / "gone.pt")])
    msg = str(err.value.code)
    assert msg.startswith("keyservo run detect: error: no detector model at") and "\n" not in msg, msg


def test_keyservo_models_lists_each_default_with_its_source(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv(mp.ENV, raising=False)
    assert models_cli.main(["--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    rows = report["models"]
    assert {r["what"] for r in rows} == {"detector", "occlusion-trained detector", "occlusion inpainter",
                                         "marker inpainter"}
    assert all(r["found"] and r["source"] == "package" and r["size_bytes"] > 0 for r in rows), rows
    assert models_cli.main(["--profile", "planar3", "--model", str(tmp_path / "gone.pt")]) == 1
    out = capsys.readouterr()
    assert "MISSING" in out.out and "planar3/detector.pt" in out.err and "\n" not in out.err.strip()
    mine = tmp_path / "mine.pt"
    shutil.copy2(mp.resolve(mp.OCCLUSION_INPAINTER), mine)
    assert models_cli.main(["--inpainter", str(mine), "--json"]) == 0
    (row,) = [r for r in json.loads(capsys.readouterr().out)["models"] if r["what"] == "occlusion inpainter"]
    assert (row["source"], row["path"]) == ("explicit", str(mine))


def _reads_file_dunder(path: Path) -> bool:
    return any(isinstance(n, ast.Name) and n.id == "__file__" for n in ast.walk(ast.parse(path.read_text())))


# keyservo/rig/pipeline.py puts the folder its packages came from on the children's PYTHONPATH (imports, not data)
FILE_DUNDER_ALLOWED = {"keyservo/rig/pipeline.py"}


def test_no_package_module_derives_a_path_from_its_own_file():
    """An installed package has no repository around it: models come from common.model_paths, never __file__."""
    readers = {str(p.relative_to(ROOT)) for top in ("common", "sim", "services", "keyservo", "models")
               for p in (ROOT / top).rglob("*.py") if "__pycache__" not in p.parts and _reads_file_dunder(p)}
    assert readers <= FILE_DUNDER_ALLOWED, f"{sorted(readers - FILE_DUNDER_ALLOWED)} read __file__"
