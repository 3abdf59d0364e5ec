"""io.atomic: the column writer writes exactly the bytes of the row writer."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.io.atomic import csv_text, write_csv, write_csv_columns, write_csv_text


def _both(tmp_path, header, columns):
    rows = [[c[i].item() if isinstance(c, np.ndarray) else c[i] for c in columns]
            for i in range(len(columns[0]))]
    write_csv(tmp_path / "rows.csv", header, rows)
    n = write_csv_columns(tmp_path / "cols.csv", header, columns)
    return n, (tmp_path / "rows.csv").read_bytes(), (tmp_path / "cols.csv").read_bytes()


@pytest.mark.parametrize("seed", [0, 1])
def test_columns_give_the_bytes_of_rows(tmp_path, seed):
    rng = np.random.default_rng(seed)
    n = 500
    floats = rng.normal(scale=10.0 ** rng.uniform(-8, 8, n), size=n)
    floats[:3] = [0.1, -0.0, 1e300]
    cols = [rng.integers(-5, 10**6, n), [f"cam{k % 4}-cam{k % 3}" for k in range(n)],
            floats, (rng.random(n) > 0.5).astype(np.int64), rng.random(n).astype(np.float32)]
    header = ["frame", "pair", "x_mm", "inlier", "u"]
    k, rows, columns = _both(tmp_path, header, cols)
    assert k == n and rows == columns
    assert np.array_equal(np.loadtxt(tmp_path / "cols.csv", delimiter=",", skiprows=1,
                                     usecols=2), floats)  # repr: round-trip exact


def test_text_that_needs_quoting_is_quoted_as_the_csv_module_does(tmp_path):
    cols = [np.arange(3), ["a,b", 'say "x"', "plain"], np.array([1.5, 2.5, 3.5])]
    k, rows, columns = _both(tmp_path, ["i", "name", "v"], cols)
    assert k == 3 and rows == columns and b'"a,b"' in columns


@pytest.mark.parametrize("names", [["a", "b", "c", "d", "e"], ["a,b", 'say "x"', "c", "d", "e"]])
def test_texts_of_consecutive_parts_joined_give_the_bytes_of_rows(tmp_path, names):
    # a batch formats each frame's rows on a worker and the client joins them
    rng = np.random.default_rng(2)
    cols = [np.arange(5), names, rng.normal(size=5)]
    header = ["i", "name", "v"]
    _, rows, _ = _both(tmp_path, header, cols)
    cuts = [(0, 2), (2, 2), (2, 5)]  # an empty part too
    texts = [csv_text(header, [c[a:b] for c in cols]) for a, b in cuts]
    assert [n for n, _ in texts] == [2, 0, 3]
    write_csv_text(tmp_path / "parts.csv", header, [t for _, t in texts])
    assert (tmp_path / "parts.csv").read_bytes() == rows


def test_empty_columns_write_the_header_only(tmp_path):
    k, rows, columns = _both(tmp_path, ["i", "v"], [np.zeros(0, int), np.zeros(0)])
    assert k == 0 and rows == columns == b"i,v\r\n"


def test_bad_columns_name_the_column(tmp_path):
    with pytest.raises(ValueError, match="'v' has 2 rows"):
        write_csv_columns(tmp_path / "x.csv", ["i", "v"], [np.arange(3), np.zeros(2)])
    with pytest.raises(ValueError, match=r"'v' has shape \(2, 2\)"):
        write_csv_columns(tmp_path / "x.csv", ["i", "v"], [np.arange(2), np.zeros((2, 2))])
    with pytest.raises(ValueError, match="3 columns for 2 names"):
        write_csv_columns(tmp_path / "x.csv", ["i", "v"], [[], [], []])
    assert not (tmp_path / "x.csv").exists()
