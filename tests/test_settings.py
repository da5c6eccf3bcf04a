"""Settings dataclasses ⇄ CLI flags and config files; one-line errors."""

import json
import subprocess
import sys
from dataclasses import dataclass

import pytest

from common.settings import ArgumentParser, add_settings_args, settings_from_namespace


@dataclass
class Demo:
    rate_hz: float = 10.0
    name: str = "x"
    count: int = 3
    markers: bool = True
    gains: tuple[float, ...] = (1.0, 2.0)


def parse(argv):
    p = ArgumentParser(prog="t")
    add_settings_args(p, Demo)
    return settings_from_namespace(p.parse_args(argv), Demo)


def test_defaults_and_flags():
    assert parse([]) == Demo()
    s = parse(["--rate-hz", "20", "--no-markers", "--gains", "3", "4", "5", "--count", "7"])
    assert s == Demo(rate_hz=20.0, markers=False, gains=(3.0, 4.0, 5.0), count=7)


def test_config_file_then_flags_win(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"rate_hz": 5.0, "name": "cfg"}))
    assert parse(["--config", str(cfg), "--name", "flag"]) == Demo(rate_hz=5.0, name="flag")
    toml = tmp_path / "c.toml"
    toml.write_text('count = 9\n')
    assert parse(["--config", str(toml)]).count == 9


def test_unknown_config_key_names_the_valid_ones(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"rate": 5.0}))
    with pytest.raises(ValueError, match="rate_hz"):
        parse(["--config", str(cfg)])


def test_bad_flag_is_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        parse(["--rate-hz", "fast"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--rate-hz" in err


# ------------------------------------------------------------------ a refused setting, as the user meets it


def run_service(name, *args):
    """``python -m services.NAME ARGS`` as a real process, from the checkout."""
    from keyservo.rig.pipeline import REPO_ROOT, child_env

    return subprocess.run([sys.executable, "-m", f"services.{name}", *args], env=child_env(), cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=120)


def assert_refused(out, *words):
    """Exit status 2, no traceback, and one line on stderr that holds every word (the flag, what to change)."""
    assert "Traceback" not in out.stderr, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 2 and len(lines) == 1, f"rc={out.returncode}: {out.stderr}"
    for word in words:
        assert word in lines[0], lines[0]


@pytest.mark.parametrize("service, args, flag", [
    ("servo", ["--gain", "-1"], "--gain"),                 # refused by the servo's own settings (services.servo.ibvs)
    ("track", ["--gate-px", "-1"], "--gate-px"),           # ... the filter's (services.track.filters)
    ("robot_sim", ["--physics-hz", "10"], "--physics-hz"),  # ... the physics' (services.robot_sim.sim)
    ("camera", ["--rate-hz", "0"], "--rate-hz"),           # ... the service's settings dataclass
])
def test_a_refused_option_is_one_line_that_names_its_flag(service, args, flag):
    assert_refused(run_service(service, *args), flag, f"keyservo run {service}: error:")


def test_a_config_value_of_the_wrong_type_is_one_line_that_names_the_file_and_the_setting(tmp_path):
    cfg = tmp_path / "camera.toml"
    cfg.write_text('rate_hz = "fast"\n')
    assert_refused(run_service("camera", "--config", str(cfg)), "rate_hz", str(cfg))


def test_every_refusal_is_one_type():
    """One error type for a refused setting, whichever check refuses it; each is still a ValueError."""
    from common.checks import InvalidTimestep
    from common.profiles import ProfileError
    from common.settings import SettingsError
    from services.robot_sim.sim import SimError
    from services.servo.stage import ServoServiceSettings
    from sim.scene_options import BackgroundError, CameraOffsetError

    for cls in (InvalidTimestep, ProfileError, BackgroundError, CameraOffsetError, SimError):
        assert issubclass(cls, SettingsError) and issubclass(cls, ValueError), cls
    p = ArgumentParser(prog="t")
    add_settings_args(p, ServoServiceSettings)
    with pytest.raises(SettingsError, match="^--gain -1.0 must be a positive number"):
        settings_from_namespace(p.parse_args(["--gain", "-1"]), ServoServiceSettings)
