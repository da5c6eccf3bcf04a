"""The docs as a user meets them: runnable blocks run as written, figures come from results files, no history.

A ``sh`` block right under a ``<!-- runnable -->`` line in ``docs/`` runs here verbatim with ``bash -euo
pipefail`` in a fresh folder, with this venv's ``bin`` first on PATH, so a page cannot drift from the code.
(Blocks under ``<!-- runnable: services -->`` start long-running services; tests/test_docs_across_machines.py
runs those.)
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from keyservo.evaluate import results
from keyservo.rig.pipeline import REPO_ROOT

DOCS = REPO_ROOT / "docs"
README = REPO_ROOT / "README.md"
BLOCK = re.compile(r"^<!-- runnable -->\n```(?:sh|bash|console)\n(.*?)^```", re.S | re.M)
BLOCK_S = 120


def pages() -> list[Path]:
    return sorted(p for p in DOCS.rglob("*.md") if "_hooks" not in p.parts)


def runnable_blocks() -> list[tuple[str, str]]:
    found = []
    for page in pages():
        for i, m in enumerate(BLOCK.finditer(page.read_text())):
            found.append((f"{page.relative_to(DOCS)}#{i + 1}", m.group(1)))
    return found


def test_the_docs_have_runnable_blocks():
    assert len(runnable_blocks()) >= 5


@pytest.mark.parametrize("where, block", runnable_blocks(), ids=[w for w, _ in runnable_blocks()])
def test_runnable_block_runs_as_written(where, block, tmp_path):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    t0 = time.monotonic()
    proc = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=BLOCK_S)
    assert proc.returncode == 0, (f"{where} exited {proc.returncode} after {time.monotonic() - t0:.1f} s:\n{block}\n"
                                  f"--- stdout\n{proc.stdout[-2000:]}\n--- stderr\n{proc.stderr[-2000:]}")


def test_every_figure_line_names_a_results_file():
    names = {m.group(1) for p in pages() for m in results.FIGURE_LINE.finditer(p.read_text())}
    assert names, "no page shows a figure"
    for name in sorted(names):
        assert results.load(REPO_ROOT / results.RESULTS_DIR / f"{name}.json").rows, name


def test_the_readme_results_table_is_the_figures():
    """`keyservo figures readme` wrote it: the README shows exactly what the results files hold."""
    table = results.headline_table(results.load_headlines(DOCS / "headline.toml"), REPO_ROOT / results.RESULTS_DIR)
    text = README.read_text()
    assert results.rewrite_readme(text, table) == text, "run `keyservo figures readme` after a benchmark"


def test_the_readme_is_short():
    assert len(README.read_text().splitlines()) <= 150


HISTORY = [
    (re.compile(r"\b20\d\d-\d\d-\d\d\b"), "a date"),
    (re.compile(r"\b(a|one|two|the) (day|session)s? (later|before|after)\b", re.I), "a dated remark"),
    (re.compile(r"\bsessions?\b(?!\.mcap)", re.I), "'session'"),
    (re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b"), "a commit hash"),
    (re.compile(r"\b(former|previous|earlier|old) default\b|\bthe default (until|since|before)\b", re.I),
     "a past default"),
    (re.compile(r"slow(er)? phase", re.I), "the machine's phases"),
]
ALLOWED = re.compile(r"Zenoh sessions?|session\.mcap", re.I)


def test_no_history_in_the_readme_or_the_docs():
    """Figures carry their dates; pages carry none, nor work sessions, commit hashes or past defaults."""
    bad = []
    for path in [README, *pages()]:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            text = ALLOWED.sub("", line)
            bad += [f"{path.relative_to(REPO_ROOT)}:{n}: {what}: {line.strip()[:100]}"
                    for rx, what in HISTORY if rx.search(text)]
    assert not bad, "\n".join(bad)


OUTSIDE = re.compile(r"DESIGN\.md|STYLE\.md|\.\./shared|shared/seeds|\bseeds/000_")


def test_nothing_in_the_repo_cites_a_document_outside_it():
    tracked = subprocess.run(["git", "ls-files"], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    bad = []
    for name in tracked.stdout.splitlines():
        path = REPO_ROOT / name
        if path.suffix not in {".py", ".md", ".toml", ".yml", ".yaml", ".txt", ".cfg", ""} or not path.is_file():
            continue
        if path == Path(__file__):
            continue
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                bad.append(f"{name}:{n}: {line.strip()[:100]}")
    assert not bad, "\n".join(bad)
