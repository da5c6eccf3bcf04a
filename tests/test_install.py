"""The installed package: the wheel built from this checkout, installed into a fresh venv in a temporary folder
and run from another folder, finds its models as package data and processes frames.

The fresh venv gets keyservo from the wheel only (``--no-deps``); the third-party dependencies (torch, mujoco,
zenoh, ...) come from the test's own venv through a ``.pth`` line naming its site-packages, which adds that folder
to ``sys.path`` without running the ``.pth`` files in it, so the checkout's editable-install finder stays out.
:func:`isolation` proves it: every keyservo package imports from the fresh venv. ``KEYSERVO_MODELS`` is unset, so
the weights can only come from the wheel. The helpers are shared with ``tests/test_compose.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from common import keys
from common.messages import Keypoints
from common.model_paths import ENV
from common.zenoh_session import ZenohSettings, free_port, loopback, open_session

ROOT = Path(__file__).resolve().parents[1]          # the checkout under test (test code, not package code)
DEPS_SITE = Path(sysconfig.get_paths()["purelib"])  # this venv's site-packages: the third-party dependencies
PACKAGES = ("common", "sim", "services", "keyservo", "keyservo_models")
SKIP_TOP = {".git", ".venv", "runs", "data", "build", "dist", ".pytest_cache", ".ruff_cache", ".hypothesis",
            ".mypy_cache"}   # a walk without git skips these top-level folders, and __pycache__ anywhere
PROFILE = "panda-3j5kp"


# --------------------------------------------------------------------------------------------- wheel and venv


def run(argv: Sequence[str], timeout_s: float = 300, cwd: Path | None = None) -> None:
    """Run a build or install step; a failure shows the end of its output."""
    out = subprocess.run(list(argv), cwd=cwd, capture_output=True, text=True, timeout=timeout_s)
    assert out.returncode == 0, f"{' '.join(argv)} failed: {(out.stdout + out.stderr)[-3000:]}"


def source_files(root: Path = ROOT) -> list[Path]:
    """The checkout's files as a build sees them: tracked and untracked-but-not-ignored (a plain walk without git)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=root,
                             capture_output=True, check=True).stdout
        rels = [Path(p) for p in out.decode().split("\0") if p]
    except (OSError, subprocess.CalledProcessError):
        rels = [p.relative_to(root) for p in root.rglob("*") if p.is_file()]
    return sorted(r for r in rels if r.parts[0] not in SKIP_TOP and not r.parts[0].endswith(".egg-info")
                  and "__pycache__" not in r.parts and (root / r).is_file())


def copy_sources(dest: Path, root: Path = ROOT) -> Path:
    """Copy the checkout's sources to ``dest`` (so a build leaves no build/ or egg-info in the checkout)."""
    for rel in source_files(root):
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / rel, dest / rel)
    return dest


def build_wheel(dest: Path, root: Path = ROOT, pip_args: Sequence[str] = ("--no-deps",)) -> Path:
    """Copy the checkout's sources to ``dest/src`` (the checkout gets no build/ or egg-info) and build the wheel
    there, offline: ``pip wheel SRC --no-build-isolation --no-index`` plus ``pip_args``."""
    src, out = copy_sources(dest / "src", root), dest / "wheels"
    run([sys.executable, "-m", "pip", "wheel", str(src), "--no-build-isolation", "--no-index", "-q", "-w", str(out),
         *pip_args])
    (wheel,) = out.glob("keyservo-*.whl")
    return wheel


@dataclass(frozen=True)
class Venv:
    """A fresh venv holding keyservo from a wheel; the dependencies through a ``.pth`` line."""

    path: Path

    @property
    def python(self) -> Path:
        return self.path / "bin" / "python"

    @property
    def site_packages(self) -> Path:
        return self.path / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"

    def env(self) -> dict[str, str]:
        """The environment of a shell in this venv: its bin/ first, no PYTHONPATH, no KEYSERVO_MODELS."""
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", ENV, "VIRTUAL_ENV")}
        env.update(PATH=f"{self.path / 'bin'}{os.pathsep}{env.get('PATH', '')}", VIRTUAL_ENV=str(self.path),
                   MUJOCO_GL=env.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        return env


def install_wheel(wheel: Path, dest: Path, pip_args: Sequence[str] = ()) -> Venv:
    """``python -m venv --without-pip DEST``; the wheel installed with ``--no-deps --no-index`` (this venv's pip,
    run for DEST's interpreter); then the ``.pth`` line that lends DEST the dependencies."""
    run([sys.executable, "-m", "venv", "--without-pip", str(dest)])
    venv = Venv(dest)
    run([sys.executable, "-m", "pip", "--python", str(venv.python), "install", "--no-deps", "--no-index", "-q",
         *pip_args, str(wheel)])
    (venv.site_packages / "_keyservo_test_deps.pth").write_text(f"{DEPS_SITE}\n")
    return venv


def isolation(venv: Venv, cwd: Path) -> dict[str, str]:
    """Where each keyservo package imports from inside ``venv`` (run in ``cwd``), and sys.path."""
    code = ("import importlib.util, json, sys; find = lambda n: getattr(importlib.util.find_spec(n), 'origin', None); "
            f"print(json.dumps({{**{{n: find(n) for n in {list(PACKAGES)!r}}}, 'sys.path': sys.path, "
            "'meta_path': [repr(f) for f in sys.meta_path]}))")
    out = subprocess.run([str(venv.python), "-c", code], cwd=cwd, env=venv.env(), capture_output=True, text=True,
                         check=True, timeout=60).stdout
    return json.loads(out)


def assert_isolated(venv: Venv, cwd: Path) -> None:
    where = isolation(venv, cwd)
    for name in PACKAGES:
        assert where[name], f"{name} is not installed in {venv.path}: the wheel lacks it"
        assert Path(where[name]).is_relative_to(venv.site_packages), f"{name} imports from {where[name]}"
    assert not any(Path(p).resolve() == ROOT for p in where["sys.path"] if p), where["sys.path"]
    assert not any("editable" in f.lower() for f in where["meta_path"]), where["meta_path"]


# --------------------------------------------------------------------------------------------- processes


@dataclass
class Procs:
    """Named child processes started in one folder with one environment, each logging to ``logs/<name>.log``."""

    cwd: Path
    env: dict[str, str]
    children: dict[str, subprocess.Popen] = field(default_factory=dict)

    def start(self, name: str, argv: Sequence[str]) -> subprocess.Popen:
        (self.cwd / "logs").mkdir(exist_ok=True)
        with open(self.cwd / "logs" / f"{name}.log", "wb") as log:
            proc = subprocess.Popen(list(argv), cwd=self.cwd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        self.children[name] = proc
        return proc

    def run_once(self, argv: Sequence[str], timeout_s: float = 60) -> subprocess.CompletedProcess:
        """A short-lived command (a tool, not a service) in the same folder and environment."""
        return subprocess.run(list(argv), cwd=self.cwd, env=self.env, capture_output=True, text=True,
                              timeout=timeout_s)

    def log(self, name: str, tail: int = 1500) -> str:
        path = self.cwd / "logs" / f"{name}.log"
        return path.read_text(errors="replace")[-tail:] if path.exists() else ""

    def dead(self) -> dict[str, str]:
        """Children that have exited, with the end of their logs."""
        return {n: f"rc={p.returncode}: {self.log(n)}" for n, p in self.children.items() if p.poll() is not None}

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGINT to each (the recorder last, so it takes the others' last messages), SIGKILL after ``timeout_s``."""
        order = sorted(self.children, key=lambda n: n == "recorder")
        for group in ([n for n in order if n != "recorder"], [n for n in order if n == "recorder"]):
            for n in group:
                if self.children[n].poll() is None:
                    self.children[n].send_signal(signal.SIGINT)
            for n in group:
                try:
                    self.children[n].wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    self.children[n].kill()
                    self.children[n].wait()

    def __enter__(self) -> Procs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def stats(session, service: str) -> dict[str, int]:
    for reply in session.get(keys.stats(keys.DEFAULT_RIG, service), timeout=2.0):
        if reply.ok:
            return json.loads(reply.ok.payload.to_string())
    return {}


# --------------------------------------------------------------------------------------------- tests


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Venv:
    base = tmp_path_factory.mktemp("install")
    return install_wheel(build_wheel(base), base / "venv")


def test_the_wheel_carries_every_package_folder_the_rig_files_and_the_committed_models(installed):
    for init in sorted(p for top in ("common", "sim", "services", "keyservo")
                       for p in (ROOT / top).rglob("__init__.py")):
        rel = init.parent.relative_to(ROOT)
        assert (installed.site_packages / rel / "__init__.py").is_file(), \
            f"{rel} is not in the wheel: list it in pyproject.toml [tool.setuptools] packages"
    rigs = sorted(p.relative_to(ROOT) for p in (ROOT / "common" / "rigs").iterdir() if p.suffix in (".toml", ".xml"))
    assert rigs, "no built-in rig files under common/rigs/"
    for rel in rigs:
        assert (installed.site_packages / rel).is_file(), f"{rel} is not in the wheel: list it in package-data"
    committed = sorted(p.relative_to(ROOT / "models") for p in (ROOT / "models").rglob("*")
                       if p.suffix in (".pt", ".md") and p.is_file())
    assert committed, "no committed weights under models/"
    for rel in committed:
        shipped = installed.site_packages / "keyservo_models" / rel
        assert shipped.is_file(), f"models/{rel} is not in the wheel as keyservo_models/{rel} (package data)"
        assert shipped.stat().st_size == (ROOT / "models" / rel).stat().st_size, rel


def test_keyservo_models_finds_every_default_as_package_data_from_another_folder(installed, tmp_path):
    assert_isolated(installed, tmp_path)
    out = subprocess.run(["keyservo", "models", "--json"], cwd=tmp_path, env=installed.env(), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    report = json.loads(out.stdout)
    assert Path(report["package"]) == installed.site_packages / "keyservo_models"
    whats = {m["what"] for m in report["models"]}
    assert whats == {"detector", "occlusion-trained detector", "occlusion inpainter", "marker inpainter"}, whats
    for m in report["models"]:
        assert m["found"] and m["source"] == "package", m
        assert Path(m["path"]).is_relative_to(installed.site_packages) and m["size_bytes"] > 0, m


def test_installed_learned_detect_and_inpaint_process_frames_outside_the_checkout(installed, tmp_path):
    """router, robot_sim, camera, inpaint and ``detect --backend learned --input inpaint``, all from the fresh venv,
    in a temporary folder: inpaint publishes frames and detect publishes keypoints read from them."""
    assert_isolated(installed, tmp_path)
    port = free_port()
    ep = ["--connect", loopback(port)]
    prof = ["--profile", PROFILE]
    with Procs(tmp_path, installed.env()) as procs:
        procs.start("router", ["keyservo", "router", "--listen", loopback(port)])
        procs.start("robot_sim", ["keyservo", "run", "robot_sim", *prof, *ep])
        procs.start("camera", ["keyservo", "run", "camera", *prof, "--no-markers", *ep])
        procs.start("inpaint", ["keyservo", "run", "inpaint", "--device", "cpu", *ep])
        procs.start("detect", ["keyservo", "run", "detect", *prof, "--backend", "learned", "--input", "inpaint", *ep])
        seen: list[Keypoints] = []
        with open_session(ZenohSettings(connect=(loopback(port),))) as session:
            sub = session.declare_subscriber(keys.key(keys.DEFAULT_RIG, keys.DETECT_KEYPOINTS),
                                             lambda s: seen.append(Keypoints.decode(s.payload.to_bytes())))
            deadline = time.monotonic() + 75
            inpainted: list[Keypoints] = []
            while time.monotonic() < deadline and len(inpainted) < 5:
                assert not procs.dead(), procs.dead()
                time.sleep(0.5)
                inpainted = [kp for kp in list(seen) if "inpaint" in kp.stamps and kp.visible.sum() >= 3]
            counts = {name: stats(session, name) for name in ("inpaint", "detect")}
            sub.undeclare()
        logs = {n: procs.log(n, 600) for n in ("inpaint", "detect")}
    print(f"{len(seen)} detections ({len(inpainted)} from inpainted frames); stats {counts}")
    assert len(inpainted) >= 5, (f"{len(seen)} detections, {len(inpainted)} from inpainted frames with >= 3 "
                                 f"keypoints; stats {counts}; logs {logs}")
    assert counts["inpaint"].get("published", 0) > 0 and counts["detect"].get("published", 0) > 0, counts


def test_the_wheel_builds_without_setuptools_warnings(tmp_path):
    """pip relays what the build backend warns as ``BuildBackendWarning`` (the pages ``make`` used to print, e.g.
    "Package 'keyservo_models.planar3' is absent from the `packages` configuration"): the package configuration in
    pyproject.toml must build with none. ``pip wheel`` here runs without ``-q``, so a warning would show."""
    src = copy_sources(tmp_path / "src")
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-build-isolation", "--no-index",
                          "--no-deps", "-w", str(tmp_path / "wheels")], capture_output=True, text=True, timeout=300)
    log = out.stdout + out.stderr
    assert out.returncode == 0, log[-3000:]
    warned = [line for line in log.splitlines() if "Warning" in line]
    assert not warned, "the wheel build warns (fix the setuptools configuration in pyproject.toml):\n" + log[-3000:]
