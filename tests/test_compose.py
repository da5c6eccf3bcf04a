"""Every compose service runs a real CLI subcommand with arguments that parse."""

import importlib
from pathlib import Path

import yaml

from common.service import parse_service_args
from keyservo.cli import HANDLERS, SERVICES

ROOT = Path(__file__).resolve().parent.parent


def test_every_compose_service_runs_a_real_subcommand():
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    services = {k: v for k, v in compose["services"].items() if k != "router"}
    assert set(services) >= {"camera", "inpaint", "detect", "track", "servo", "robot_sim"}
    for name, svc in services.items():
        cmd = svc["command"]
        assert cmd[0] == "keyservo" and cmd[1] in HANDLERS, name
        assert cmd[1] == "run" and cmd[2] in SERVICES, name
        assert "tcp/router:7447" in cmd, name
        spec = importlib.import_module(f"services.{cmd[2]}.__main__").SPEC
        options, settings = parse_service_args(spec, cmd[3:])
        assert options.zenoh.connect == ("tcp/router:7447",)
        assert settings is not None


def test_inpaint_asks_for_a_gpu_and_the_router_is_zenohs_image():
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    devices = compose["services"]["inpaint"]["deploy"]["resources"]["reservations"]["devices"]
    assert any("gpu" in d["capabilities"] for d in devices)
    assert compose["services"]["router"]["image"].startswith("eclipse/zenoh")
