"""Settings dataclasses ⇄ CLI flags and config files; one-line errors."""

import json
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
