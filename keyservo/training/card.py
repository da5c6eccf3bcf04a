"""Model cards: the pieces the three trainers' cards share (used as ``card.table(...)``, ``card.write(...)``, ...).

A card is ``<weights stem>.md`` beside the weights: the exact command that made them (:func:`command`,
from :func:`command_line` with :func:`reproducing_argv`), the data recipe (:func:`read_meta`,
:func:`datagen_command`), the wall time and host (:func:`host`) and the measured figures (:func:`table`).
"""

from __future__ import annotations

import json
import platform
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def reproducing_argv(argv: Sequence[str]) -> list[str]:
    """``argv`` without ``--resume`` and ``--stop-after N``: resuming is bit-for-bit, so one run reproduces it."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--stop-after":
            skip = True
        elif a != "--resume" and not a.startswith("--stop-after="):
            out.append(a)
    return out


def command_line(prog: str, argv: Sequence[str]) -> str:
    """``PROG ARG …`` with shell quoting."""
    return f"{prog} {shlex.join(argv)}"


def command(line: str) -> list[str]:
    """The ``## Command`` section: the command, indented as a code block."""
    return ["## Command", "", f"    {line}", ""]


def path(weights: Path) -> Path:
    """Where the card of ``weights`` lives: ``<stem>.md`` beside it."""
    return weights.with_suffix(".md")


def write(weights: Path, lines: Sequence[str]) -> Path:
    """Write the card of ``weights``, one line each; returns its path."""
    out = path(weights)
    out.write_text("\n".join(lines) + "\n")
    return out


def table(header: Sequence[str], rows: Sequence[Sequence[str]], align: str = "---") -> list[str]:
    """A Markdown table: the header row, the ``align`` rule under each column, one line per row."""
    return ["| " + " | ".join(header) + " |", "|" + "|".join([align] * len(header)) + "|",
            *["| " + " | ".join(r) + " |" for r in rows]]


def fmt(v: float | None, spec: str) -> str:
    """``format(v, spec)``, ``-`` for None."""
    return "-" if v is None else format(v, spec)


def read_meta(folder: Path) -> dict[str, Any]:
    """``folder/meta.json``, or {} when there is none."""
    meta = folder / "meta.json"
    return json.loads(meta.read_text()) if meta.is_file() else {}


def datagen_command(meta: dict[str, Any], folder: Path) -> str:
    """The ``keyservo datagen`` line that makes a folder like ``folder`` (from its meta.json)."""
    if not {"profile", "frames", "seed", "markers", "traversal"} <= meta.keys():
        why = f": {meta['note']}" if meta.get("note") else ""
        return f"{folder} (not made by keyservo datagen{why})"
    occlusion = " --occlusion on" if meta.get("occlusion") == "on" else ""
    return (f"keyservo datagen --profile {meta['profile']} --frames {meta['frames']} --seed {meta['seed']} "
            f"--markers {meta['markers']}{occlusion} --out {folder}")


def host() -> str:
    """The CPU the card was written on."""
    return platform.processor() or platform.machine()
