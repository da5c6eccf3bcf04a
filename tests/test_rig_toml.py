"""common.rig_toml: typed reads that name the field, unknown keys rejected, and a writer tomllib reads back."""

from __future__ import annotations

import tomllib

import pytest

from common.rig_toml import RigTable, TomlError, dumps


def test_the_writer_round_trips_the_values_rig_files_use() -> None:
    doc = {"name": 'a "quoted" \\ name\t', "n": 3, "x": -3e-06, "big": 1e16, "tiny": 5e-324, "ok": True,
           "t": {"list": [0.1, 2.0], "map": {"robot:a_": "b_", "plain": "c", "drop": ""}, "empty": {}},
           "rows": [{"k": "v"}, {"k": "w"}]}
    text = dumps(doc, header="line one\nline two")
    assert text.startswith("# line one\n# line two\n") and tomllib.loads(text) == doc


def test_reads_return_checked_values_and_defaults() -> None:
    t = RigTable({"s": "a", "n": 2, "xs": [1, 2.5], "m": {"a": "b"}, "sub": {"k": 1}, "rows": [{"r": 1}]})
    assert (t.string("s"), t.number("n"), t.integer("n"), t.numbers("xs", 2), t.string_map("m")) == \
        ("a", 2.0, 2, (1.0, 2.5), {"a": "b"})
    assert t.numbers("xs", None) == (1.0, 2.5) and t.strings("absent", ()) == () and t.number("nope", 0.5) == 0.5
    assert t.table("sub").integer("k") == 1 and t.tables("rows")[0].integer("r") == 1
    t.finish()


@pytest.mark.parametrize("read, says", [
    (lambda t: t.string("n"), "sub.n must be a non-empty string, got 2"),
    (lambda t: t.number("flag"), "sub.flag must be a finite number, got True"),
    (lambda t: t.number("inf"), "sub.inf must be a finite number, got inf"),
    (lambda t: t.numbers("xs", 3), "sub.xs must be a list of 3 finite numbers, got [1, 2]"),
    (lambda t: t.strings("xs"), "sub.xs must be a list of non-empty strings, got [1, 2]"),
    (lambda t: t.integer("missing"), "sub.missing is missing; add it (an integer)"),
    (lambda t: t.tables("n"), "sub.n must be one or more [[sub.n]] tables, got 2"),
])
def test_a_bad_value_names_its_field(read, says: str) -> None:
    sub = RigTable({"sub": {"n": 2, "flag": True, "inf": float("inf"), "xs": [1, 2]}}).table("sub")
    with pytest.raises(TomlError) as err:
        read(sub)
    assert str(err.value) == says


def test_a_key_no_reader_asked_for_is_an_error() -> None:
    t = RigTable({"a": 1, "sub": {"k": 1, "typo": 2}})
    t.integer("a")
    t.table("sub").integer("k")
    with pytest.raises(TomlError, match=r"^sub\.typo is not a rig-file key; the keys of sub are k$"):
        t.finish()
