"""CSV readers of opticnav.io.tables: rows with line numbers, and errors naming file and line."""

from __future__ import annotations

import math

import pytest

from opticnav.errors import InputError
from opticnav.io.tables import parse_number, read_records


def test_read_records_rows_and_line_numbers(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text(" a ,b,c\n1,2,3\n\n , ,\n4,5,6,extra\n", encoding="utf-8")
    idx, rows = read_records(p, required=("a", "c"))
    assert idx == {"a": 0, "b": 1, "c": 2}
    assert rows == [(2, ["1", "2", "3"]), (5, ["4", "5", "6", "extra"])]  # blank lines skipped


@pytest.mark.parametrize("content, match", [
    ("", "empty file"),
    ("a,b\n1,2\n", r"missing column\(s\) c"),
    ("a,b,c\n1,2\n", "line 2: 2 fields, header has 3"),
])
def test_read_records_bad_content(tmp_path, content, match):
    p = tmp_path / "t.csv"
    p.write_text(content, encoding="utf-8")
    with pytest.raises(InputError, match=match) as e:
        read_records(p, required=("a", "c"))
    assert "t.csv" in str(e.value)


def test_read_records_missing_and_unreadable(tmp_path):
    with pytest.raises(InputError, match="poses file not found"):
        read_records(tmp_path / "nope.csv", required=(), what="poses file")
    p = tmp_path / "bin.csv"
    p.write_bytes(b"a,b\n\xff\xfe\x00\x81,2\n")
    with pytest.raises(InputError, match="not a readable CSV file"):
        read_records(p, required=())


def test_parse_number():
    assert parse_number(" 3 ", path="f", line=2, column="x", integer=True) == 3
    assert parse_number("2.5", path="f", line=2, column="x") == 2.5
    with pytest.raises(InputError, match="line 7: 'x1' is not a number"):
        parse_number("x1", path="f", line=7, column="x")
    with pytest.raises(InputError, match="line 7: not finite"):
        parse_number("nan", path="f", line=7, column="x")
    assert math.isnan(parse_number("nan", path="f", line=7, column="x", finite=False))


def test_read_table_names_the_file_line_after_blank_lines(tmp_path):
    from opticnav.io.tables import read_table

    p = tmp_path / "t.csv"
    p.write_text("a,b\n1,2\n\n\n3,x\n", encoding="utf-8")
    with pytest.raises(InputError, match="line 5: not a number: 'x'"):
        read_table(p, required=("a",), numeric=("a", "b"))
    p.write_text("a,b\n\n1\n", encoding="utf-8")
    with pytest.raises(InputError, match="line 3: 1 values for 2 columns"):
        read_table(p, required=("a",))
