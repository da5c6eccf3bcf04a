"""The import rules, checked on every .py file of the checkout (with ast, imports inside functions included).

* ``services/`` never imports ``keyservo`` (a service runs without the offline tools);
* ``common/`` never imports ``keyservo``, ``services`` or ``sim`` (it is what they all build on, and hosts
  without MuJoCo run it);
* ``services/detect``, ``services/track``, ``services/servo`` and ``services/inpaint`` never import ``sim``
  (perception and control hosts run without the simulator; ``services/camera`` and ``services/robot_sim`` do);
* ``sim/`` never imports ``keyservo`` or ``services`` (the simulated world builds on ``common/`` only);
* the room and the envelope (``sim/room.py``, ``sim/envelope.py``) never import the scene (``sim.scene``), not
  even for type checking: they see it through ``sim.model``, which the scene imports, so no import circle;
* ``keyservo/data`` never imports ``keyservo.training`` (data generation does not need the trainers);
* nothing imports ``bench`` (benchmarks are scripts, run by hand);
* the rig loader (``common/profiles.py``, ``common/rig_toml.py``) never imports ``mujoco`` (perception hosts
  read rigs and have no MuJoCo).

Imports are resolved to absolute module names (relative imports against the file's package;
``from A import B`` counts as importing both ``A`` and ``A.B``; ``importlib.import_module("X")`` and
``__import__("X")`` with a literal name count too). Each violation is listed as ``file:line``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Rule:
    """Files under ``under`` (a folder relative to the root; "" for all) must not import ``forbidden``."""

    name: str
    under: str
    forbidden: tuple[str, ...]


RULES = (
    Rule("services/ never imports keyservo", "services", ("keyservo",)),
    Rule("common/ never imports keyservo, services or sim", "common", ("keyservo", "services", "sim")),
    *(Rule("detect, track, servo and inpaint never import sim", f"services/{name}", ("sim",))
      for name in ("detect", "track", "servo", "inpaint")),
    Rule("sim/ never imports keyservo or services", "sim", ("keyservo", "services")),
    Rule("the room and the envelope never import the scene", "sim/room.py", ("sim.scene",)),
    Rule("the room and the envelope never import the scene", "sim/envelope.py", ("sim.scene",)),
    Rule("keyservo/data never imports keyservo/training", "keyservo/data", ("keyservo.training",)),
    Rule("nothing imports bench/", "", ("bench",)),
    Rule("the rig loader never imports MuJoCo", "common/profiles.py", ("mujoco",)),
    Rule("the rig loader never imports MuJoCo", "common/rig_toml.py", ("mujoco",)),
)


def python_files(root: Path) -> Iterator[Path]:
    """Every .py file below ``root``, outside hidden folders (.venv, .git, ...), caches and egg-info."""
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).parts[:-1]
        if any(p.startswith(".") or p == "__pycache__" or p.endswith(".egg-info") for p in parts):
            continue
        yield path


def module_of(rel: Path) -> tuple[str, str]:
    """(module name, package) of a file at ``rel`` (relative to the root)."""
    parts = list(rel.with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
        return ".".join(parts), ".".join(parts)
    return ".".join(parts), ".".join(parts[:-1])


def _resolve(module: str | None, level: int, package: str) -> str:
    if level == 0:
        return module or ""
    base = package.split(".") if package else []
    base = base[: len(base) - (level - 1)] if level > 1 else base
    return ".".join([*base, *([module] if module else [])])


def imports_of(path: Path, root: Path) -> Iterator[tuple[int, str]]:
    """(line, absolute module name) for every import in ``path``."""
    _, package = module_of(path.relative_to(root))
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node.module, node.level, package)
            if base:
                yield node.lineno, base
            for alias in node.names:
                if alias.name != "*":
                    yield node.lineno, f"{base}.{alias.name}" if base else alias.name
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in ("import_module", "__import__"):
                yield node.lineno, node.args[0].value


def _under(rel: str, folder: str) -> bool:
    return not folder or rel == folder or rel.startswith(folder + "/")


def _is(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def violations(root: Path, rules: Sequence[Rule] = RULES) -> list[str]:
    """``file:line: imports MODULE (rule)`` for every import that breaks a rule, in file order."""
    found: list[str] = []
    for path in python_files(root):
        rel = path.relative_to(root).as_posix()
        applicable = [r for r in rules if _under(rel, r.under)]
        if not applicable:
            continue
        try:
            imports = list(imports_of(path, root))
        except SyntaxError as exc:
            found.append(f"{rel}:{exc.lineno}: cannot be parsed, so its imports cannot be checked")
            continue
        seen: set[tuple[int, str]] = set()
        for line, module in imports:
            for rule in applicable:
                hit = next((p for p in rule.forbidden if _is(module, p)), None)
                if hit and (line, rule.name) not in seen:
                    seen.add((line, rule.name))
                    found.append(f"{rel}:{line}: imports {module} ({rule.name})")
    return found


def test_the_import_rules_hold() -> None:
    found = violations(ROOT)
    assert not found, "import rules broken:\n" + "\n".join(found)


def test_the_checker_sees_every_file_of_the_packages() -> None:
    rels = {p.relative_to(ROOT).as_posix() for p in python_files(ROOT)}
    for folder in ("services", "common", "sim", "keyservo/data", "bench", "tests"):
        assert any(r.startswith(folder + "/") for r in rels), folder
    assert "tests/test_imports.py" in rels
    assert not any(r.startswith(".venv/") for r in rels)


SYNTHETIC = {
    "services/__init__.py": "",
    "services/servo/__init__.py": "",
    "services/servo/stage.py": (
        "import numpy as np\n"
        "from common import keys\n"
        "\n"
        "def run():\n"
        "    from keyservo.rig import up   # inside a function still counts\n"
        "    return up\n"),
    "services/detect.py": "import keyservo_extras\nimport importlib\nm = importlib.import_module('keyservo.cli')\n",
    "common/__init__.py": "",
    "services/track/__init__.py": "",
    "services/track/stage.py": "import numpy as np\nfrom sim.scene import Scene\n",
    "services/inpaint/__init__.py": "",
    "services/inpaint/stage.py": "from . import sim\n",             # services.inpaint.sim, not the sim package
    "services/camera/__init__.py": "",
    "services/camera/stage.py": "from sim.scene import Scene\n",    # the camera renders the scene: allowed
    "common/messages.py": "from services.servo import stage as s\nimport keyservo\nfrom sim import room\n",
    "common/keys.py": "from . import messages\n",
    "sim/__init__.py": "",
    "sim/model.py": "from common.profiles import Profile\n",            # sim builds on common: allowed
    "sim/scene.py": "from sim.model import CAMERA_NAME\nfrom sim import room, envelope\n",   # allowed
    "sim/room.py": (
        "from typing import TYPE_CHECKING\n"
        "from .model import SceneView\n"
        "from .scene_objects import CameraFrame\n"                     # sim.scene_objects: allowed
        "if TYPE_CHECKING:\n"
        "    from .scene import Scene   # for type checking only still counts\n"),
    "sim/envelope.py": "from sim import scene\nimport services.camera.stage\n",
    "sim/textures.py": "def f():\n    from keyservo.data import datagen\n",
    "keyservo/__init__.py": "",
    "keyservo/data/__init__.py": "",
    "keyservo/data/datagen.py": (
        "from ..training import detector\n"          # relative, two levels up
        "from keyservo import training\n"
        "from keyservo.evaluate import score\n"),
    "keyservo/rig/__init__.py": "",
    "keyservo/rig/up.py": "from . import bench\nfrom .bench import run\n",   # keyservo.rig.bench: allowed
    "keyservo/training/__init__.py": "from keyservo.data import datagen\n",      # the other way round: allowed
    "tests/test_x.py": "def test():\n    import bench.watchdog\n",
    "bench/render.py": "from bench import common_setup\n",
    ".venv/lib/bad.py": "import bench\n",                                        # not part of the checkout
}


@pytest.fixture
def synthetic_tree(tmp_path: Path) -> Path:
    for rel, text in SYNTHETIC.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return tmp_path


def test_the_checker_catches_violations_in_a_synthetic_tree(synthetic_tree: Path) -> None:
    assert violations(synthetic_tree) == [
        "bench/render.py:1: imports bench (nothing imports bench/)",
        "common/messages.py:1: imports services.servo (common/ never imports keyservo, services or sim)",
        "common/messages.py:2: imports keyservo (common/ never imports keyservo, services or sim)",
        "common/messages.py:3: imports sim (common/ never imports keyservo, services or sim)",
        "keyservo/data/datagen.py:1: imports keyservo.training (keyservo/data never imports keyservo/training)",
        "keyservo/data/datagen.py:2: imports keyservo.training (keyservo/data never imports keyservo/training)",
        "services/detect.py:3: imports keyservo.cli (services/ never imports keyservo)",
        "services/servo/stage.py:5: imports keyservo.rig (services/ never imports keyservo)",
        "services/track/stage.py:2: imports sim.scene (detect, track, servo and inpaint never import sim)",
        "sim/envelope.py:1: imports sim.scene (the room and the envelope never import the scene)",
        "sim/envelope.py:2: imports services.camera.stage (sim/ never imports keyservo or services)",
        "sim/room.py:5: imports sim.scene (the room and the envelope never import the scene)",
        "sim/textures.py:2: imports keyservo.data (sim/ never imports keyservo or services)",
        "tests/test_x.py:2: imports bench.watchdog (nothing imports bench/)",
    ]


def test_a_file_that_does_not_parse_is_reported(synthetic_tree: Path) -> None:
    (synthetic_tree / "services" / "broken.py").write_text("def f(:\n")
    found = violations(synthetic_tree)
    assert "services/broken.py:1: cannot be parsed, so its imports cannot be checked" in found
    assert len(found) == 15


def test_the_real_checker_fails_on_a_violating_file_in_a_copy(tmp_path: Path) -> None:
    """The rules as written, on a copy of services/, common/ and sim/ with one violating import added."""
    for folder in ("services", "common", "sim"):
        for path in python_files(ROOT / folder):
            dest = tmp_path / path.relative_to(ROOT)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_text(path.read_text(encoding="utf-8"))
    assert violations(tmp_path) == []
    stage = tmp_path / "services" / "track" / "stage.py"
    lines = stage.read_text().splitlines()
    n = len(lines) + 2
    stage.write_text("\n".join([*lines, "", "def _late():", "    from keyservo.evaluate.score import load_run",
                                "    return load_run", ""]))
    assert violations(tmp_path) == [
        f"services/track/stage.py:{n + 1}: imports keyservo.evaluate.score (services/ never imports keyservo)"]
