"""Fill a service's settings dataclass from the command line and an optional config file.

Every field of the dataclass becomes ``--field-name``; ``--config FILE`` (TOML or JSON) sets
fields by their Python names, and explicit flags win over the file. Unknown keys in the file
are an error that names the valid ones.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tomllib
import typing
from pathlib import Path
from typing import Any

_SCALARS = {int: int, float: float, str: str}


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line saying what to change."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def add_settings_args(parser: argparse.ArgumentParser, cls: type) -> None:
    g = parser.add_argument_group(f"{cls.__name__} (or set them in --config FILE)")
    g.add_argument("--config", default=None, metavar="FILE", help="TOML or JSON file of settings")
    types = _field_types(cls)
    for f in dataclasses.fields(cls):
        tp = types[f.name]
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        default = f.default if f.default is not dataclasses.MISSING else None
        helptext = f.metadata.get("help", "") + (f" (default {default})" if default not in (None, "") else "")
        if tp is bool:
            g.add_argument(_flag(f.name), dest=f.name, action=argparse.BooleanOptionalAction, default=None,
                           help=helptext)
        elif tp in _SCALARS:
            g.add_argument(_flag(f.name), dest=f.name, type=_SCALARS[tp], default=None, help=helptext)
        elif origin is tuple and args and args[0] in _SCALARS:
            g.add_argument(_flag(f.name), dest=f.name, type=_SCALARS[args[0]], nargs="+", default=None,
                           help=helptext)
        elif origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and args:
            base = next((a for a in args if a in _SCALARS), None)
            if base is not None:
                g.add_argument(_flag(f.name), dest=f.name, type=_SCALARS[base], default=None, help=helptext)


def load_config(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"--config {p}: no such file")
    text = p.read_text()
    try:
        return tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"--config {p}: cannot parse: {exc}") from None


def parse_settings(prog: str, description: str, cls: type, argv: list[str] | None) -> Any:
    """``cls`` from the command line (``--config FILE`` and one flag per field), or exit 2 with one line."""
    parser = ArgumentParser(prog=prog, description=description)
    add_settings_args(parser, cls)
    args = parser.parse_args(argv)
    try:
        return settings_from_namespace(args, cls)
    except ValueError as exc:
        parser.exit(2, f"{prog}: error: {exc}\n")


def settings_from_namespace(args: argparse.Namespace, cls: type) -> Any:
    names = [f.name for f in dataclasses.fields(cls)]
    values: dict[str, Any] = {}
    if getattr(args, "config", None):
        values = load_config(args.config)
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"--config: unknown setting(s) {unknown}; valid: {names}")
    for name in names:
        v = getattr(args, name, None)
        if v is not None:
            values[name] = tuple(v) if isinstance(v, list) else v
    return cls(**values)
