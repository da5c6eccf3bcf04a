"""Figure files: rows replaced by key and kept otherwise, one-line errors, the rendered table and README block."""

from __future__ import annotations

import json

import pytest

from keyservo.evaluate import results
from keyservo.evaluate.results import FigureError, Headline

COLUMNS = [("chain", "chain"), ("ms", "p50 ms")]


def test_a_rerun_replaces_its_own_row_and_keeps_the_others(tmp_path):
    path = tmp_path / "latency.json"
    results.record(path, name="latency", title="Latency", columns=COLUMNS,
                   rows=[("off", {"chain": "off", "ms": 7.9})], command="keyservo bench --inpaint off")
    results.record(path, name="latency", title="Latency", columns=COLUMNS,
                   rows=[("on", {"chain": "on", "ms": 29.0})], command="keyservo bench --inpaint on")
    results.record(path, name="latency", title="Latency", columns=COLUMNS,
                   rows=[("off", {"chain": "off", "ms": 8.1})], command="keyservo bench --inpaint off")
    fig = results.load(path)
    assert [r.key for r in fig.rows] == ["off", "on"]          # first-written order kept
    assert fig.row("off").cells["ms"] == 8.1 and fig.row("on").cells["ms"] == 29.0
    assert fig.row("on").command == "keyservo bench --inpaint on"
    assert len(fig.row("off").date) == 10 and fig.row("off").machine


def test_a_cell_outside_the_columns_is_refused(tmp_path):
    with pytest.raises(FigureError, match="not columns"):
        results.record(tmp_path / "x.json", name="x", title="X", columns=COLUMNS,
                       rows=[("a", {"chain": "a", "fps": 3})], command="c")


@pytest.mark.parametrize("content, match", [(None, "no such results file"), ("{", "not a figure file"),
                                            ('{"schema": "other"}', "schema must be"),
                                            ('{"schema": "keyservo.Figure/1"}', "bad field")])
def test_a_file_that_is_not_a_figure_is_one_line(tmp_path, content, match):
    path = tmp_path / "f.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(FigureError, match=match) as err:
        results.load(path)
    assert "\n" not in str(err.value)


def test_the_table_names_each_command_with_its_date_and_machine(tmp_path):
    path = tmp_path / "f.json"
    results.record(path, name="f", title="Speed", columns=COLUMNS, rows=[("a", {"chain": "a", "ms": 1.234})],
                   command="keyservo bench A")
    results.record(path, name="f", title="Speed", columns=COLUMNS, rows=[("b", {"chain": "b", "ms": None})],
                   command="keyservo bench B")
    md = results.to_markdown(results.load(path))
    assert "| a | 1.23 |" in md and "| b | – |" in md
    row = results.load(path).row("a")
    assert f"*Measured on {row.date}, {row.machine}, with:*" in md
    assert "- a: `keyservo bench A`" in md and "- b: `keyservo bench B`" in md
    results.record(path, name="f", title="Speed", columns=COLUMNS, rows=[("b", {"chain": "b", "ms": 2.0})],
                   command="keyservo bench A")
    once = results.to_markdown(results.load(path))
    assert f"*Measured with `keyservo bench A` on {row.date}, {row.machine}.*" in once


def test_figure_lines_are_rendered_and_a_missing_one_stops(tmp_path):
    results.record(tmp_path / "f.json", name="f", title="T", columns=COLUMNS, rows=[("a", {"chain": "a", "ms": 2})],
                   command="c")
    out = results.render_figures("before\n\n<!-- figure: f -->\n\nafter\n", tmp_path)
    assert "**T**" in out and "| a | 2 |" in out and "<!-- figure" not in out
    with pytest.raises(FigureError, match="missing.json: no such results file"):
        results.render_figures("<!-- figure: missing -->\n", tmp_path)


def test_the_readme_block_is_rewritten_from_the_headlines(tmp_path):
    results.record(tmp_path / "acc.json", name="acc", title="T", columns=[("mean_px", "mean"), ("w5", "w5")],
                   rows=[("p", {"mean_px": 0.5, "w5": 100.0})], command="keyservo eval detector")
    heads = [Headline("Accuracy", "acc", "p", "{mean_px} px, {w5} % within 5 px", ("mean_px", "w5"))]
    table = results.headline_table(heads, tmp_path)
    assert "| Accuracy | 0.50 px, 100.00 % within 5 px | `keyservo eval detector` |\n" in table
    assert table.endswith(f"Measured on {results.load(tmp_path / 'acc.json').rows[0].machine}.\n")
    readme = f"# x\n{results.README_BEGIN}\nold\n{results.README_END}\nend\n"
    assert results.rewrite_readme(readme, table) == f"# x\n{results.README_BEGIN}\n{table}{results.README_END}\nend\n"
    with pytest.raises(FigureError, match="no cells"):
        results.headline_table([Headline("A", "acc", "p", "{x}", ("x",))], tmp_path)
    with pytest.raises(FigureError, match="has no row 'q'"):
        results.headline_table([Headline("A", "acc", "q", "{w5}", ("w5",))], tmp_path)


def test_the_command_line_is_what_a_user_types():
    assert results.command_line(["/x/.venv/bin/keyservo", "bench", "--frames", "200"]) == "keyservo bench --frames 200"
    assert results.command_line(["bench/control_matrix.py", "--up-args", "--inpaint on"]) == \
        "python bench/control_matrix.py --up-args '--inpaint on'"


def test_committed_figures_load():
    from keyservo.rig.pipeline import REPO_ROOT

    files = sorted((REPO_ROOT / results.RESULTS_DIR).glob("*.json"))
    assert files, "bench/results/ holds no figure"
    for f in files:
        fig = results.load(f)
        assert fig.name == f.stem and fig.rows, f
        json.loads(f.read_text())
