"""The keyservo command: bad arguments get one line that says what to change."""

import subprocess
import sys

import pytest

from keyservo.rig.pipeline import REPO_ROOT, child_env


def run(*args):
    return subprocess.run([sys.executable, "-m", "keyservo.cli", *args], env=child_env(), cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("args, hint", [
    (["up", "--profile", "nope"], "choose one of"),
    (["up", "--detector", "sift"], "aruco"),
    (["up", "--duration", "-1"], "--duration"),
    (["run", "teleport"], "camera"),
    (["run", "camera", "--rate-hz", "-3"], "--rate-hz"),
    (["run", "camera", "--backend", "video"], "--source"),
    (["run", "servo", "--gain", "0"], "gain"),
    (["run", "track", "--gate-px", "-1"], "gate"),
    (["run", "detect", "--connect", "localhost"], "tcp/"),
    (["run", "detect", "--backend", "aruco", "--input", "inpaint"], "removes the markers"),
    (["up", "--converge-px", "0"], "--converge-px"),
    (["up", "--driver", "no_such.driver"], "nor a Python module"),
    (["up", "--driver", "franky", "--driver-args", "--host 'unclosed"], "--driver-args"),
    (["run", "driver"], "franky"),
    (["run", "driver", "ur5"], "name a driver: franky"),
    (["run", "driver", "franky"], "--host is required"),
    (["run", "driver", "franky", "--host", "h", "--profile", "planar3"], "a Franka has 7"),
    (["run", "driver", "franky", "--host", "h", "--dynamics", "1.5"], "--dynamics"),
    (["score", "/no/such/file.mcap"], "file"),
    (["replay", "/no/such/file.mcap"], "no such file"),
    (["frobnicate"], "choose one of"),
    (["keep-awake", "--cpus", "4096"], "may run on CPUs"),
])
def test_bad_arguments_get_one_line(args, hint):
    out = run(*args)
    assert out.returncode == 2, out.stdout + out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stderr
    assert hint in lines[0]


def test_help_lists_every_command():
    out = run("--help")
    assert out.returncode == 0
    for cmd in ("up", "demo", "run", "router", "record", "replay", "score", "report", "goal", "bench", "keep-awake"):
        assert cmd in out.stdout


def test_up_on_a_busy_endpoint_says_how_to_pick_another(tmp_path):
    from common.zenoh_session import ZenohSettings, free_port, loopback, open_session

    ep = loopback(free_port())
    with open_session(ZenohSettings(listen=(ep,))):
        out = run("up", "--profile", "planar3", "--listen", ep, "--out", str(tmp_path / "run"), "--quiet")
    assert out.returncode == 2, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--listen" in lines[0]


def test_run_driver_franky_without_the_extra_says_what_to_install(tmp_path):
    """Without franky (here: a franky that fails to import, first on the path) one line names the extra."""
    (tmp_path / "franky.py").write_text("raise ImportError('no franky here', name='franky')\n")
    env = {**child_env(), "PYTHONPATH": f"{tmp_path}:{child_env().get('PYTHONPATH', '')}"}
    out = subprocess.run([sys.executable, "-m", "keyservo.cli", "run", "driver", "franky", "--host", "127.0.0.1"],
                         env=env, cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 1 and len(lines) == 1, out.stderr
    assert "pip install 'keyservo[franka]'" in lines[0] and lines[0].startswith("keyservo run driver franky:")
