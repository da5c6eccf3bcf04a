"""MkDocs hooks: render figures from bench/results, publish the model cards and the changelog as pages.

* ``<!-- figure: NAME -->`` on a line of its own becomes the table of ``bench/results/NAME.json`` with the
  command, date and machine that made it (keyservo.evaluate.results); ``<!-- headline -->`` becomes the
  README's results table. A missing figure stops the build.
* Every ``models/**/*.md`` model card is a page at the same path under ``models/``, listed in the navigation
  under "Model cards"; ``CHANGELOG.md`` is the page ``changelog.md``.
"""

from __future__ import annotations

from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File

from keyservo.evaluate.results import FigureError, headline_table, load_headlines, render_figures

ROOT = Path(__file__).resolve().parents[2]          # the checkout: mkdocs.yml's folder
RESULTS = ROOT / "bench" / "results"
HEADLINES = ROOT / "docs" / "headline.toml"


def _cards() -> list[Path]:
    return sorted(p.relative_to(ROOT) for p in (ROOT / "models").rglob("*.md"))


def on_config(config):
    nav = config["nav"]
    cards = [{str(p.with_suffix("")).removeprefix("models/"): str(p)} for p in _cards()]
    for i, item in enumerate(nav):
        if isinstance(item, dict) and "Guides" in item:
            nav.insert(i + 1, {"Model cards": cards})
            break
    return config


def on_files(files, config):
    for card in _cards():
        files.append(File.generated(config, str(card), content=(ROOT / card).read_text()))
    files.append(File.generated(config, "changelog.md", content=(ROOT / "CHANGELOG.md").read_text()))
    return files


def on_page_markdown(markdown, page, config, files):
    try:
        if "<!-- headline -->" in markdown:
            markdown = markdown.replace("<!-- headline -->", headline_table(load_headlines(HEADLINES), RESULTS))
        return render_figures(markdown, RESULTS)
    except FigureError as exc:
        raise PluginError(f"{page.file.src_uri}: {exc}") from None
