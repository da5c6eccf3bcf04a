"""Figures: each benchmark's latest measurement as data, which the docs and the README render.

A figure is one table in ``bench/results/<name>.json``. Each of its rows comes from one command: a
benchmark run with ``--results FILE`` writes its rows there, keyed by the condition they measured, with
the command line as typed, the UTC date and the machine. A rerun replaces the rows of its keys and keeps
the others, so a table can gather rows from several commands (``keyservo bench --inpaint off`` and
``--inpaint on``). Pages never carry a measured number themselves: the docs' build hook renders a
``<!-- figure: NAME -->`` line from the file, and ``keyservo figures readme`` rewrites the README's
results block from ``docs/headline.toml``, which names the figure cell behind each headline number.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import re
import shlex
import sys
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

SCHEMA = "keyservo.Figure/1"
RESULTS_DIR = Path("bench") / "results"
FIGURE_LINE = re.compile(r"^<!-- figure: ([a-z0-9_]+) -->$", re.M)
README_BEGIN, README_END = "<!-- results:begin -->", "<!-- results:end -->"

Cell = str | int | float | bool | None


class FigureError(ValueError):
    """A results file that is missing, is not a figure, or lacks a row or cell that a page asks for."""


@dataclass(frozen=True)
class Row:
    """One measured condition: its cells by column key, and how, when and where they were measured."""

    key: str
    cells: Mapping[str, Cell]
    command: str
    date: str                    # YYYY-MM-DD, UTC
    machine: str


@dataclass(frozen=True)
class Figure:
    """A titled table: ``columns`` are (key, label) pairs, rows in the order they were first written."""

    name: str
    title: str
    columns: tuple[tuple[str, str], ...]
    rows: tuple[Row, ...] = ()
    note: str = ""

    def row(self, key: str) -> Row:
        for r in self.rows:
            if r.key == key:
                return r
        raise FigureError(f"figure {self.name!r} has no row {key!r}; its rows are "
                          f"{', '.join(r.key for r in self.rows) or 'none'}")


def machine_description() -> str:
    """The CPU model, its logical cores, memory and GPU as one line: ``2-core AMD EPYC 7B13, 24 GiB, no GPU``."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    model = re.sub(r"\s+\d+-Core Processor$", "", model)
    flags = _cpu_flags()
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else ""
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
        mem = f", {mem_gib:.0f} GiB"
    except (ValueError, OSError):
        mem = ""
    gpu = "a CUDA GPU" if _has_cuda() else "no GPU"
    return f"{os.cpu_count()}-core {model}{f' ({isa})' if isa else ''}{mem}, {gpu}"


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _has_cuda() -> bool:
    torch = sys.modules.get("torch")         # never import torch just to describe the machine
    return bool(torch is not None and torch.cuda.is_available())


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command as a user types it: ``keyservo bench …`` for the CLI, ``python bench/x.py …`` for a script."""
    argv = list(sys.argv if argv is None else argv)
    prog = Path(argv[0]).name if argv else "keyservo"
    if prog in ("keyservo", "cli.py", "__main__.py"):
        head = ["keyservo"]
    else:
        head = ["python", os.path.relpath(argv[0]) if os.path.isabs(argv[0]) else argv[0]]
    return shlex.join(head + argv[1:])


def record(path: str | os.PathLike, *, name: str, title: str, columns: Iterable[tuple[str, str]],
           rows: Iterable[tuple[str, Mapping[str, Cell]]], note: str = "", command: str | None = None) -> Figure:
    """Write ``rows`` (key, cells) into the figure at ``path``: replace the rows of the same keys, keep the rest.

    ``command`` defaults to this process's own command line; the date and machine are taken now.
    """
    path = Path(path)
    columns = tuple((str(k), str(label)) for k, label in columns)
    stamp = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d")
    new = [Row(key, dict(cells), command or command_line(), stamp, machine_description()) for key, cells in rows]
    known = {k for k, _ in columns}
    for r in new:
        extra = set(r.cells) - known
        if extra:
            raise FigureError(f"row {r.key!r} has cells {sorted(extra)} that are not columns of {name!r}")
    old = load(path).rows if path.exists() else ()
    fresh = {r.key: r for r in new}
    kept = [fresh.pop(r.key, r) for r in old]
    fig = Figure(name, title, columns, tuple(kept + list(fresh.values())), note)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"schema": SCHEMA, **asdict(fig)}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
    tmp.replace(path)
    return fig


def load(path: str | os.PathLike) -> Figure:
    """The figure in ``path``; :class:`FigureError` in one line when the file is missing or not a figure."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise FigureError(f"{path}: no such results file; run the benchmark that writes it") from None
    except (OSError, ValueError) as exc:
        raise FigureError(f"{path}: not a figure file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise FigureError(f"{path}: not a figure file (schema must be {SCHEMA!r})")
    try:
        rows = tuple(Row(r["key"], dict(r["cells"]), r["command"], r["date"], r["machine"]) for r in doc["rows"])
        return Figure(doc["name"], doc["title"], tuple((k, label) for k, label in doc["columns"]), rows,
                      doc.get("note", ""))
    except (KeyError, TypeError, ValueError) as exc:
        raise FigureError(f"{path}: a figure file with a bad field ({exc!r})") from None


def format_cell(value: Cell) -> str:
    """Floats with two decimals, booleans as yes/no, None as a dash."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def to_markdown(fig: Figure) -> str:
    """The table, then where its rows come from: each distinct command once, with its date and machine."""
    head = [label for _, label in fig.columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(format_cell(r.cells.get(k)) for k, _ in fig.columns) + " |" for r in fig.rows]
    lines.append("")
    if fig.note:
        lines += [fig.note, ""]
    dates = ", ".join(sorted({r.date for r in fig.rows}))
    machines = "; ".join(sorted({r.machine for r in fig.rows}))
    commands = list(dict.fromkeys(r.command for r in fig.rows))
    if len(commands) == 1:
        lines.append(f"*Measured with `{commands[0]}` on {dates}, {machines}.*")
    else:
        lines += [f"*Measured on {dates}, {machines}, with:*", ""]
        lines += [f"- {', '.join(r.key for r in fig.rows if r.command == c)}: `{c}`" for c in commands]
    return f"**{fig.title}**\n\n" + "\n".join(lines).rstrip() + "\n"


def render_figures(markdown: str, results_dir: str | os.PathLike) -> str:
    """Every ``<!-- figure: NAME -->`` line of ``markdown`` replaced by that figure's table."""
    return FIGURE_LINE.sub(lambda m: to_markdown(load(Path(results_dir) / f"{m.group(1)}.json")), markdown)


@dataclass(frozen=True)
class Headline:
    """One README results row: ``text`` formatted from ``cells`` of ``figure``'s row ``key``."""

    what: str
    figure: str
    key: str
    text: str
    cells: tuple[str, ...] = field(default=())


def load_headlines(path: str | os.PathLike) -> list[Headline]:
    try:
        doc = tomllib.loads(Path(path).read_text())
        return [Headline(h["what"], h["figure"], h["key"], h["text"], tuple(h.get("cells", ())))
                for h in doc["headline"]]
    except (OSError, tomllib.TOMLDecodeError, KeyError, TypeError) as exc:
        raise FigureError(f"{path}: not a headline file ({exc!r})") from None


def headline_table(headlines: Sequence[Headline], results_dir: str | os.PathLike) -> str:
    """The README's results table: each headline's numbers from its figure, with its command; the machine once
    under the table when every row ran on one (else a column)."""
    rows = []
    for h in headlines:
        row = load(Path(results_dir) / f"{h.figure}.json").row(h.key)
        missing = [c for c in h.cells if c not in row.cells]
        if missing:
            raise FigureError(f"figure {h.figure!r} row {h.key!r} has no cells {missing}")
        rows.append((h, row, h.text.format(**{c: format_cell(row.cells[c]) for c in h.cells})))
    machines = {row.machine for _, row, _ in rows}
    one = len(machines) == 1
    lines = ["| what | result | command |" + ("" if one else " machine |"), "|---|---|---|" + ("" if one else "---|")]
    lines += [f"| {h.what} | {text} | `{row.command}` |" + ("" if one else f" {row.machine} |")
              for h, row, text in rows]
    if one:
        lines += ["", f"Measured on {machines.pop()}."]
    return "\n".join(lines) + "\n"


def rewrite_readme(readme: str, table: str) -> str:
    """``readme`` with the text between the results markers replaced by ``table``."""
    start, end = readme.find(README_BEGIN), readme.find(README_END)
    if start < 0 or end < start:
        raise FigureError(f"README has no {README_BEGIN} … {README_END} block")
    return readme[:start + len(README_BEGIN)] + "\n" + table + readme[end:]


def main(argv: Sequence[str] | None = None) -> int:
    """``keyservo figures readme [--check]`` and ``keyservo figures show NAME``, from the checkout's folder."""
    import argparse

    p = argparse.ArgumentParser(prog="keyservo figures", description="the docs' figures, from bench/results")
    sub = p.add_subparsers(dest="what", required=True)
    rd = sub.add_parser("readme", help="rewrite README.md's results table from docs/headline.toml")
    rd.add_argument("--check", action="store_true", help="only say whether README.md is up to date (exit 1 if not)")
    sh = sub.add_parser("show", help="print one figure as Markdown")
    sh.add_argument("name", help="a file name under bench/results/, without .json")
    args = p.parse_args(argv)
    try:
        if args.what == "show":
            print(to_markdown(load(RESULTS_DIR / f"{args.name}.json")), end="")
            return 0
        readme = Path("README.md")
        if not readme.is_file():
            raise FigureError("README.md: not found; run this from the checkout's top folder")
        text = readme.read_text()
        new = rewrite_readme(text, headline_table(load_headlines(Path("docs") / "headline.toml"), RESULTS_DIR))
    except FigureError as exc:
        print(f"keyservo figures: error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        print("README.md's results table is up to date" if new == text else "README.md's results table is stale")
        return 0 if new == text else 1
    if new != text:
        readme.write_text(new)
    print("README.md's results table rewritten" if new != text else "README.md's results table was up to date")
    return 0
