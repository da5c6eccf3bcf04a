"""compose.yaml and the Dockerfile, checked without a Docker engine.

* The image's install steps, run for real: the Dockerfile's wheel stage copies its sources into a build folder and
  runs its ``pip wheel`` line (offline: ``--no-build-isolation --no-index`` added); its final stage installs the
  pinned torch from ``TORCH_INDEX`` (checked against pyproject's pin) and then only that wheel, which is installed
  here into a clean venv (``tests/test_install.py``'s helpers; the dependencies come from this venv).
* Every compose service's command line runs as a real process from that venv, in a folder outside the checkout,
  with ``tcp/router:7447`` pointing at a loopback ``keyservo router`` and ``/runs`` at a temporary folder; a goal
  picture put with ``keyservo goal --image`` drives the loop until ``servo/status`` reports ``converged``.
* The router image is ``eclipse/zenoh:<the installed eclipse-zenoh version>``; the inpaint service's ``--device``
  suits the image's torch build, and no service reserves a GPU for a CPU-only torch.
"""

from __future__ import annotations

import importlib.metadata
import re
import shlex
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from common import keys
from common.messages import ServoStatus
from common.zenoh_session import ZenohSettings, free_port, loopback, open_session
from keyservo.cli import SERVICES
from keyservo.rig.pipeline import START_TIMEOUT_S
from sim.scene import Scene, SceneSettings, sample_goal
from tests.conftest import Tap
from tests.test_install import ROOT, Procs, assert_isolated, install_wheel, run

ROUTER_EP = "tcp/router:7447"
CPU_INDEX = "https://download.pytorch.org/whl/cpu"
PROFILE = "panda-3j5kp"


def compose() -> dict:
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


# --------------------------------------------------------------------------------------------- the Dockerfile


@dataclass
class Stage:
    name: str
    args: dict[str, str] = field(default_factory=dict)        # ARG name → default
    copies: list[list[str]] = field(default_factory=list)     # COPY tokens
    runs: list[str] = field(default_factory=list)             # RUN shell lines
    workdir: str = "/"


def dockerfile_stages(text: str) -> list[Stage]:
    """The Dockerfile's stages with their ARG, COPY, RUN and WORKDIR instructions (continuations joined)."""
    stages: list[Stage] = []
    for line in re.sub(r"\\\n", " ", text).splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        op, _, rest = line.partition(" ")
        op = op.upper()
        if op == "FROM":
            parts = rest.split()
            stages.append(Stage(parts[2] if len(parts) > 2 and parts[1].upper() == "AS" else str(len(stages))))
        elif op == "ARG":
            name, _, default = rest.partition("=")
            stages[-1].args[name.strip()] = default.strip()
        elif op == "COPY":
            stages[-1].copies.append(shlex.split(rest))
        elif op == "RUN":
            stages[-1].runs.append(rest)
        elif op == "WORKDIR":
            stages[-1].workdir = rest.strip()
    return stages


def pip_commands(stage: Stage) -> list[list[str]]:
    """Each ``pip …`` command of the stage's RUN lines, as tokens (``&&`` chains split)."""
    cmds = []
    for run_line in stage.runs:
        for part in run_line.split("&&"):
            tokens = shlex.split(part)
            if tokens[:1] == ["pip"] or tokens[:3] == ["python", "-m", "pip"]:
                cmds.append(tokens[tokens.index("pip") + 1:])
    return cmds


def torch_pin() -> str:
    (req,) = [r for r in importlib.metadata.requires("keyservo") or [] if re.match(r"torch\b", r)]
    return req.replace(" ", "")


def build_from_dockerfile(dest: Path) -> tuple[Path, list[str]]:
    """Run the wheel stage (its COPY lines, then its ``pip wheel`` line, offline) and return the wheel with the final
    stage's install arguments for it."""
    wheel_stage, final = dockerfile_stages((ROOT / "Dockerfile").read_text())
    src = dest / "context"     # the stage's WORKDIR
    for tokens in wheel_stage.copies:
        *sources, target = (t for t in tokens if not t.startswith("--"))
        into_dir = target.endswith("/") or target in (".", "./") or len(sources) > 1
        for source in sources:
            to = src / target / Path(source).name if into_dir else src / target
            if (ROOT / source).is_dir():
                shutil.copytree(ROOT / source, to, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
            else:
                to.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(ROOT / source, to)
    (wheel_cmd,) = [c for c in pip_commands(wheel_stage) if c[0] == "wheel"]
    out = dest / "wheels"
    argv = [str(out) if t == "/wheels" else t for t in wheel_cmd[1:]]
    run([sys.executable, "-m", "pip", "wheel", *argv, "--no-build-isolation", "--no-index"], cwd=src)
    (wheel,) = out.glob("keyservo-*.whl")
    (install,) = [c for c in pip_commands(final) if c[0] == "install" and any(t.endswith(".whl") for t in c)]
    return wheel, [t for t in install[1:] if not t.endswith(".whl")]


def test_the_image_installs_the_pinned_torch_then_only_the_wheel():
    wheel_stage, final = dockerfile_stages((ROOT / "Dockerfile").read_text())
    copied = {s for tokens in wheel_stage.copies for s in tokens[:-1] if not s.startswith("--")}
    assert {"pyproject.toml", "README.md", "common", "sim", "services", "keyservo", "models"} <= copied, copied
    assert all(any(t.startswith("--from=") for t in tokens) for tokens in final.copies), \
        "the final stage copies from the build context: an image must not need a checkout"
    (wheel_cmd,) = [c for c in pip_commands(wheel_stage) if c[0] == "wheel"]
    assert "--no-deps" in wheel_cmd and wheel_cmd[-1] == ".", wheel_cmd
    installs = [c for c in pip_commands(final) if c[0] == "install"]
    assert len(installs) == 2, installs
    torch_cmd, wheel_install = installs
    assert torch_pin() in torch_cmd and "--index-url" in torch_cmd, (torch_pin(), torch_cmd)
    index = torch_cmd[torch_cmd.index("--index-url") + 1]
    assert index == "${TORCH_INDEX}" and final.args.get("TORCH_INDEX") == CPU_INDEX, (index, final.args)
    assert any(t.startswith("/wheels/") and t.endswith(".whl") for t in wheel_install), wheel_install
    assert not {"-e", "--editable", "."} & set(wheel_install), "the image installs the wheel, not a source folder"
    admitted = {ln[1:].rstrip("/") for ln in (ROOT / ".dockerignore").read_text().splitlines() if ln.startswith("!")}
    assert copied <= admitted, f".dockerignore leaves out {sorted(copied - admitted)}"


def test_the_router_image_is_the_installed_zenoh_version_and_inpaint_fits_the_torch_build():
    services = compose()["services"]
    assert services["router"]["image"] == f"eclipse/zenoh:{importlib.metadata.version('eclipse-zenoh')}"
    final = dockerfile_stages((ROOT / "Dockerfile").read_text())[-1]
    cmd = services["inpaint"]["command"]
    device = cmd[cmd.index("--device") + 1] if "--device" in cmd else "auto"
    if final.args.get("TORCH_INDEX") == CPU_INDEX:   # a CPU-only torch: no GPU to ask for or to use
        assert device in ("cpu", "auto"), device
        assert not any("deploy" in svc for svc in services.values()), "a GPU reservation for a CPU-only torch"


def test_inpaint_takes_device_auto_cpu_or_cuda(monkeypatch):
    import torch

    from services.inpaint.inpainter import InpainterSettings, resolve_device
    from services.inpaint.stage import InpaintSettings

    assert InpaintSettings().device == "auto"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)   # a CPU-only torch build
    assert resolve_device("auto") == resolve_device("cpu") == InpainterSettings(device="auto").device == "cpu"
    with pytest.raises(ValueError, match="sees no CUDA device.*CUDA build of torch"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)    # a CUDA build on a GPU host
    assert (resolve_device("auto"), resolve_device("cuda"), resolve_device("cuda:1")) == ("cuda", "cuda", "cuda:1")
    for bad in ("tpu", "gpu"):
        with pytest.raises(ValueError, match="choose auto, cpu or cuda"):
            InpaintSettings(device=bad)


# --------------------------------------------------------------------------------------------- the loop


def goal_image(path: Path, seed: int) -> None:
    """A picture of the arm at a random reachable pose, markers off (what the run's camera would see there)."""
    with Scene(SceneSettings(profile=PROFILE, markers=False)) as scene:
        scene.set_q(sample_goal(scene, np.random.default_rng(seed)))
        cv2.imwrite(str(path), scene.render())


def service_argv(cmd: list[str], endpoint: str, runs: Path) -> list[str]:
    return [endpoint if t == ROUTER_EP else str(runs) + t[len("/runs"):] if t.startswith("/runs/") else t
            for t in cmd]


@pytest.fixture(scope="module")
def image_venv(tmp_path_factory):
    """The image's install steps in a clean venv: the wheel from the Dockerfile's build, installed as it installs it."""
    base = tmp_path_factory.mktemp("image")
    wheel, install_args = build_from_dockerfile(base)
    return install_wheel(wheel, base / "venv", pip_args=[a for a in install_args if a != "--no-cache-dir"])


def test_every_compose_command_runs_for_real_and_the_loop_converges(image_venv, tmp_path):
    services = {k: v for k, v in compose()["services"].items() if k != "router"}
    assert set(services) >= {"camera", "inpaint", "detect", "track", "servo", "robot_sim", "recorder"}
    for name, svc in services.items():
        cmd = svc["command"]
        assert cmd[:2] == ["keyservo", "run"] and cmd[2] in SERVICES and ROUTER_EP in cmd, (name, cmd)
    assert_isolated(image_venv, tmp_path)
    port = free_port()
    endpoint, runs = loopback(port), tmp_path / "runs"
    runs.mkdir()
    with Procs(tmp_path, image_venv.env()) as procs:
        procs.start("router", ["keyservo", "router", "--listen", endpoint])
        for name, svc in services.items():
            procs.start(name, service_argv(svc["command"], endpoint, runs))
        with open_session(ZenohSettings(connect=(endpoint,))) as session:
            tap = Tap(session, keys.DEFAULT_RIG, [keys.SERVO_STATUS])
            deadline, alive = time.monotonic() + START_TIMEOUT_S, set()   # a first start exports the networks
            while time.monotonic() < deadline and not set(services) <= alive:
                assert not procs.dead(), procs.dead()
                alive = {str(r.ok.key_expr).rsplit("/", 1)[-1]
                         for r in session.liveliness().get(keys.alive(keys.DEFAULT_RIG, "*"), timeout=1.0) if r.ok}
                time.sleep(0.3)
            assert set(services) <= alive, f"not alive: {sorted(set(services) - alive)}; {procs.dead()}"
            for seed in range(3):    # a goal whose control keypoints the chain finds (keyservo goal exits 1 if not)
                goal_image(tmp_path / "goal.png", seed)
                out = procs.run_once(["keyservo", "goal", "--image", str(tmp_path / "goal.png"), "--profile",
                                      PROFILE, "--connect", endpoint], timeout_s=40)
                if out.returncode == 0:
                    break
            assert out.returncode == 0, out.stdout + out.stderr
            t_goal = time.time_ns()
            deadline, phases = time.monotonic() + 60, []
            while time.monotonic() < deadline and "converged" not in phases:
                assert not procs.dead(), procs.dead()
                time.sleep(0.2)
                phases = [ServoStatus.decode(p).phase for t, p in tap.get(keys.SERVO_STATUS) if t > t_goal]
            took_s = (time.time_ns() - t_goal) / 1e9
            last = ServoStatus.decode(tap.get(keys.SERVO_STATUS)[-1][1]) if tap.count(keys.SERVO_STATUS) else None
        procs.stop()
    error = last.error_px if last else None
    print(f"phases {sorted(set(phases))} within {took_s:.1f} s of the goal (goal seed {seed}); last error {error} px")
    assert "converged" in phases, f"phases {sorted(set(phases))}, last error {error} px; {procs.log('servo')}"
    assert (runs / "session.mcap").stat().st_size > 0, procs.log("recorder")
