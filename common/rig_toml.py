"""The TOML layer of rig files: typed reads that name the field in their errors, and a writer.

:class:`RigTable` wraps one parsed table; each getter returns a checked value or raises
:class:`TomlError` with the field's dotted name (``camera.fovy``, ``keypoints[2].pos``) and what it must
be. :meth:`RigTable.finish` then rejects any key no getter asked for, so a typo is an error, not a
silently ignored line. :func:`dumps` writes the subset of TOML these tables use (strings, numbers,
lists, inline tables, tables and arrays of tables); ``tomllib`` reads it back to the same values
(floats as ``repr``, which round-trips exactly).
"""

from __future__ import annotations

import math
import re
from typing import Any

_MISSING: Any = object()
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


class TomlError(ValueError):
    """A field that is missing, of the wrong type, or unknown; the message names it."""


class RigTable:
    """One table of a parsed rig file; ``prefix`` is its dotted name in messages."""

    def __init__(self, data: dict[str, Any], prefix: str = "") -> None:
        self._data, self._prefix = data, prefix
        self._asked: set[str] = set()
        self._children: list[RigTable] = []

    def _name(self, key: str) -> str:
        return f"{self._prefix}.{key}" if self._prefix else key

    def _get(self, key: str, default: Any, kind: str) -> tuple[bool, Any]:
        self._asked.add(key)
        if key in self._data:
            return True, self._data[key]
        if default is _MISSING:
            raise TomlError(f"{self._name(key)} is missing; add it ({kind})")
        return False, default

    def _bad(self, key: str, kind: str, value: Any) -> TomlError:
        return TomlError(f"{self._name(key)} must be {kind}, got {value!r}")

    def keys(self) -> list[str]:
        """Every key of this table (all count as asked for)."""
        self._asked.update(self._data)
        return list(self._data)

    def string(self, key: str, default: Any = _MISSING) -> str:
        kind = "a non-empty string"
        found, v = self._get(key, default, kind)
        if found and not (isinstance(v, str) and v):
            raise self._bad(key, kind, v)
        return v

    def strings(self, key: str, default: Any = _MISSING) -> tuple[str, ...]:
        kind = "a list of non-empty strings"
        found, v = self._get(key, default, kind)
        if found and not (isinstance(v, list) and all(isinstance(s, str) and s for s in v)):
            raise self._bad(key, kind, v)
        return tuple(v)

    def string_map(self, key: str, default: Any = _MISSING) -> dict[str, str]:
        kind = 'a table of strings, e.g. { "from" = "to" } (keys non-empty)'
        found, v = self._get(key, default, kind)
        if found and not (isinstance(v, dict) and all(k and isinstance(s, str) for k, s in v.items())):
            raise self._bad(key, kind, v)
        return dict(v)

    def number(self, key: str, default: Any = _MISSING) -> float:
        kind = "a finite number"
        found, v = self._get(key, default, kind)
        if found and not _is_number(v):
            raise self._bad(key, kind, v)
        return float(v)

    def integer(self, key: str, default: Any = _MISSING) -> int:
        kind = "an integer"
        found, v = self._get(key, default, kind)
        if found and not (isinstance(v, int) and not isinstance(v, bool)):
            raise self._bad(key, kind, v)
        return int(v)

    def numbers(self, key: str, n: int | None, default: Any = _MISSING) -> tuple[float, ...]:
        """A list of ``n`` finite numbers (any non-zero count when ``n`` is None)."""
        kind = f"a list of {n if n else 'one or more'} finite numbers"
        found, v = self._get(key, default, kind)
        if found and not (isinstance(v, list) and all(map(_is_number, v)) and (len(v) == n if n else v)):
            raise self._bad(key, kind, v)
        return tuple(float(x) for x in v)

    def table(self, key: str) -> RigTable:
        found, v = self._get(key, _MISSING, f"the [{self._name(key)}] table")
        if not isinstance(v, dict):
            raise self._bad(key, "a table", v)
        return self._child(v, self._name(key))

    def tables(self, key: str) -> list[RigTable]:
        """An array of tables (``[[key]]``), at least one."""
        found, v = self._get(key, _MISSING, f"one or more [[{self._name(key)}]] tables")
        if not (isinstance(v, list) and v and all(isinstance(t, dict) for t in v)):
            raise self._bad(key, f"one or more [[{self._name(key)}]] tables", v)
        return [self._child(t, f"{self._name(key)}[{i}]") for i, t in enumerate(v)]

    def _child(self, data: dict[str, Any], prefix: str) -> RigTable:
        child = RigTable(data, prefix)
        self._children.append(child)
        return child

    def finish(self) -> None:
        """Raise for the first key that no getter asked for, here or in a table read from here."""
        for key in self._data:
            if key not in self._asked:
                known = ", ".join(sorted(self._asked))
                raise TomlError(f"{self._name(key)} is not a rig-file key; "
                                f"the keys{' of ' + self._prefix if self._prefix else ''} are {known}")
        for child in self._children:
            child.finish()


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# --------------------------------------------------------------------------------------------- writer


def dumps(doc: dict[str, Any], header: str = "") -> str:
    """TOML text of ``doc``: plain values first, then each dict as a ``[table]`` and each list of dicts as
    ``[[tables]]``; dicts inside those become inline tables. ``header`` lines become leading comments."""
    lines = [f"# {h}".rstrip() for h in header.splitlines()]
    tables = {k: v for k, v in doc.items() if isinstance(v, dict)}
    arrays = {k: v for k, v in doc.items() if isinstance(v, list) and v and all(isinstance(t, dict) for t in v)}
    lines += [f"{_key(k)} = {_value(v)}" for k, v in doc.items() if k not in tables and k not in arrays]
    for k, t in tables.items():
        lines += ["", f"[{_key(k)}]", *(f"{_key(a)} = {_value(b)}" for a, b in t.items())]
    for k, rows in arrays.items():
        for row in rows:
            lines += ["", f"[[{_key(k)}]]", *(f"{_key(a)} = {_value(b)}" for a, b in row.items())]
    return "\n".join(lines) + "\n"


def _key(k: str) -> str:
    return k if _BARE_KEY.fullmatch(k) else _string(k)


def _string(s: str) -> str:
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ch < " " or ch == "\x7f":
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(map(_value, v)) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(a)} = {_value(b)}" for a, b in v.items()) + " }" if v else "{}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")
