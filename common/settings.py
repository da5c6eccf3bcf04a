"""Fill a service's settings dataclass from the command line and an optional config file.

Every field of the dataclass becomes ``--field-name``; ``--config FILE`` (TOML or JSON) sets
fields by their Python names, and explicit flags win over the file. Unknown keys in the file,
and values of the wrong type, are an error that names the valid ones.

A refused setting or command-line option is a :class:`SettingsError`, whichever check refuses it (the
dataclasses' ``__post_init__``, :mod:`common.checks`, the profile, scene and network checks, a service
stage that finds its option unusable). :func:`settings_errors` is the one place that turns it into what
the user sees: one line on stderr, ``PROG: error: MESSAGE``, and exit status 2, no traceback; argparse's
own errors take the same way (:func:`refuse`). :func:`settings_from_namespace` makes any ValueError a
settings dataclass raises a SettingsError and has it name the flag (``--gate-px``) where the message
names the field (``gate_px``), or the config file where the value came from one.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import re
import sys
import tomllib
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

_SCALARS = {int: int, float: float, str: str}
EXIT_REFUSED = 2   # argparse's status for a bad command line


class SettingsError(ValueError):
    """A setting or command-line option is refused; the message says in one line which one and what to change.

    Checks of specific settings subclass it (:class:`common.checks.InvalidTimestep`,
    :class:`common.profiles.ProfileError`, :class:`services.robot_sim.sim.SimError`, ...), so that a caller can
    catch one kind; it is a ValueError, as a bad value is.
    """


def refuse(prog: str, message: object) -> typing.NoReturn:
    """Print ``PROG: error: MESSAGE`` as one line on stderr and exit with status 2."""
    sys.stderr.write(f"{prog}: error: {' '.join(str(message).split())}\n")
    sys.stderr.flush()
    raise SystemExit(EXIT_REFUSED)


@contextlib.contextmanager
def settings_errors(prog: str) -> Iterator[None]:
    """Inside: a :class:`SettingsError` exits through :func:`refuse` (one line, status 2, no traceback)."""
    try:
        yield
    except SettingsError as exc:
        refuse(prog, exc)


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line saying what to change."""

    def error(self, message: str) -> typing.NoReturn:
        refuse(self.prog, f"{message} (see {self.prog} --help)")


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
        raise SettingsError(f"--config {p}: no such file")
    text = p.read_text()
    try:
        values = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise SettingsError(f"--config {p}: cannot parse: {exc}") from None
    if not isinstance(values, dict):
        raise SettingsError(f"--config {p}: must hold a table of settings (name = value), not {type(values).__name__}")
    return values


def parse_settings(prog: str, description: str, cls: type, argv: list[str] | None) -> Any:
    """``cls`` from the command line (``--config FILE`` and one flag per field), or exit 2 with one line."""
    parser = ArgumentParser(prog=prog, description=description)
    add_settings_args(parser, cls)
    args = parser.parse_args(argv)
    with settings_errors(prog):
        return settings_from_namespace(args, cls)


def _config_value(name: str, tp: Any, value: Any, where: str) -> Any:
    """A config file's ``value`` for a field of type ``tp``, checked as argparse checks a flag's (an int is a
    float too); a SettingsError naming the file and the setting otherwise. Other types pass unchecked."""
    def bad(want: str) -> SettingsError:
        return SettingsError(f"--config {where}: {name} = {value!r}: expected {want}")

    def scalar(t: type, v: Any) -> Any:
        if isinstance(v, bool) or not isinstance(v, (int, float) if t is float else t):
            raise bad({int: "an integer", float: "a number", str: "a string"}[t])
        return float(v) if t is float else v

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if tp in _SCALARS:
        return scalar(tp, value)
    if origin is tuple and args and args[0] in _SCALARS:
        if not isinstance(value, (list, tuple)):
            raise bad(f"a list of {args[0].__name__}")
        return tuple(scalar(args[0], v) for v in value)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and type(None) in args:
        base = next((a for a in args if a in _SCALARS), None)
        return value if value is None or base is None else scalar(base, value)
    return value


_LEADING_NAME = re.compile(r"(?:--)?([A-Za-z_][A-Za-z0-9_-]*)(?=[ :]|$)")


def _name_the_flag(message: str, names: list[str], from_config: set[str], where: str) -> str:
    """``message`` with a leading field name (``gate_px -1 must …``) or flag spelled as the user gave the value:
    ``--gate-px -1 must …``, or ``--config FILE: gate_px …`` when the value came from the file."""
    m = _LEADING_NAME.match(message)
    name = m.group(1).replace("-", "_") if m else ""
    if name not in names:
        return message
    rest = message[m.end():]
    return f"--config {where}: {name}{rest}" if name in from_config else f"{_flag(name)}{rest}"


def settings_from_namespace(args: argparse.Namespace, cls: type) -> Any:
    """``cls`` from parsed flags and ``--config``; any ValueError the dataclass raises comes out a
    :class:`SettingsError` that names the flag (or the config file) whose value it refuses."""
    names = [f.name for f in dataclasses.fields(cls)]
    types = _field_types(cls)
    values: dict[str, Any] = {}
    where = getattr(args, "config", None) or ""
    if where:
        loaded = load_config(where)
        unknown = sorted(set(loaded) - set(names))
        if unknown:
            raise SettingsError(f"--config {where}: unknown setting(s) {unknown}; valid: {names}")
        values = {k: _config_value(k, types[k], v, where) for k, v in loaded.items()}
    from_config = set(values)
    for name in names:
        v = getattr(args, name, None)
        if v is not None:
            values[name] = tuple(v) if isinstance(v, list) else v
            from_config.discard(name)
    try:
        return cls(**values)
    except ValueError as exc:
        raise SettingsError(_name_the_flag(str(exc), names, from_config, where)) from exc
