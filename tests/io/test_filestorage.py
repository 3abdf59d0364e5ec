"""io.filestorage: FileStorage nodes read without cv2's asserting paths (against cv2 itself)."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from opticnav.errors import InputError
from opticnav.io.filestorage import read_storage


def _write(tmp_path, body: str, name="m.yaml"):
    path = tmp_path / name
    path.write_text("%YAML:1.0\n---\n" + body, encoding="utf-8")
    return path


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int32, np.uint8, np.int16,
                                   np.uint16, np.int8, np.float16])
@pytest.mark.parametrize("shape", [(3, 3), (1, 5), (3, 1)])
def test_matrix_equals_cv2_mat_on_files_cv2_wrote(tmp_path, dtype, shape):
    """Reference: for a valid file, Node.matrix gives what cv2.FileNode.mat() gives."""
    rng = np.random.default_rng(7)
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        m = rng.integers(info.min, info.max, shape, endpoint=True).astype(dtype)
    else:
        m = (rng.normal(0, 1e3, shape)).astype(dtype)
    path = tmp_path / "m.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("m", m)
    fs.release()
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    want = fs.getNode("m").mat().astype(np.float64)
    got = read_storage(path).get("m").matrix(shape)
    fs.release()
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, want)


def test_float_dt_rounds_like_cv2(tmp_path):
    path = _write(tmp_path, "m: !!opencv-matrix\n   rows: 1\n   cols: 3\n   dt: f\n"
                  "   data: [ 0.1, 1.0000001, 3.14159265358979 ]\n")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    want = fs.getNode("m").mat().astype(np.float64)
    fs.release()
    np.testing.assert_array_equal(read_storage(path).get("m").matrix((1, 3)), want)


def test_vector_accepts_either_orientation(tmp_path):
    path = _write(tmp_path, "t: !!opencv-matrix\n   rows: 1\n   cols: 3\n   dt: d\n"
                  "   data: [ 1., 2., 3. ]\n")
    np.testing.assert_array_equal(read_storage(path).get("t").matrix((3, 1)), [[1], [2], [3]])


# Every input here made cv2.FileNode.mat() / getNode() raise cv2.error (and a few of them,
# repeated in one process, aborted it with "double free or corruption").
@pytest.mark.parametrize(("body", "reason"), [
    ("rows: 3\n   cols: 3\n   dt: d\n   data: [ 1, 2, 3, 4, 5, 6, 7, 8 ]",
     "rows x cols = 3x3 but data has 8 values"),
    ("rows: 3\n   cols: 3\n   dt: d\n   data: [ 1, 2, 3, 4, 5, 6, 7, 8, 9, 10 ]",
     "rows x cols = 3x3 but data has 10 values"),
    ("cols: 3\n   dt: d\n   data: [ 1, 2, 3, 4, 5, 6, 7, 8, 9 ]", "missing 'rows'"),
    ("rows: 3\n   dt: d\n   data: [ 1, 2, 3, 4, 5, 6, 7, 8, 9 ]", "missing 'cols'"),
    ("rows: 3\n   cols: 3\n   data: [ 1, 2, 3, 4, 5, 6, 7, 8, 9 ]", "missing 'dt'"),
    ("rows: 3\n   cols: 3\n   dt: d", "missing 'data'"),
    ("rows: 3\n   cols: 3\n   dt: q\n   data: [ 1, 2, 3, 4, 5, 6, 7, 8, 9 ]", "dt 'q'"),
    ("rows: 3\n   cols: 3\n   dt: \"3d\"\n   data: [ 1, 2, 3, 4, 5, 6, 7, 8, 9 ]", "one channel"),
    ("rows: 3\n   cols: 3\n   dt: d\n   data: [ 1, 2, x, 4, 5, 6, 7, 8, 9 ]",
     "data[2] is 'x', not a number"),
    ("rows: 3\n   cols: 3\n   dt: d\n   data: [ [1, 2, 3], [4, 5, 6], [7, 8, 9] ]",
     "rows x cols = 3x3 but data has 3 values"),
    ("rows: -3\n   cols: 3\n   dt: d\n   data: [ 1 ]", "'rows' must be a positive integer"),
    ("rows: 3.5\n   cols: 3\n   dt: d\n   data: [ 1 ]", "'rows' must be a positive integer"),
    ("rows: abc\n   cols: 3\n   dt: d\n   data: [ 1 ]", "'rows' must be a positive integer"),
    ("rows: 300000000\n   cols: 300000000\n   dt: d\n   data: [ 1 ]",
     "rows x cols = 300000000x300000000 but data has 1 values"),
    ("rows: 3\n   cols: 3\n   dt: d\n   data: 5", "'data' is not a sequence"),
    ("rows: 3\n   cols: 3\n   dt: u\n   data: [ 1, 2, 3, 4, 5, 6, 7, 8, 900 ]",
     "data[8] = 900 does not fit dt 'u' (uint8)"),
    ("rows: 3\n   cols: 3\n   dt: d\n   data: [ 1, 2, 3, 4, .nan, 6, 7, 8, 9 ]", "NaN"),
    ("rows: 3\n   cols: 3\n   dt: f\n   data: [ 1, 2, 3, 4, 1e300, 6, 7, 8, 9 ]", "infinite"),
    ("rows: 2\n   cols: 2\n   dt: d\n   data: [ 1, 2, 3, 4 ]", "expected 3x3 values, got 2x2"),
])
def test_malformed_matrix_names_file_and_field(tmp_path, body, reason):
    path = _write(tmp_path, f"K: !!opencv-matrix\n   {body}\n")
    with pytest.raises(InputError) as info:
        read_storage(path).get("K").matrix((3, 3))
    assert info.value.path == str(path)
    assert info.value.field == "K"
    assert reason in str(info.value)


@pytest.mark.parametrize(("body", "reason"), [
    ("K: 5\n", "not an !!opencv-matrix"),
    ("other: 1\n", "missing or not an !!opencv-matrix"),
    ("K: [ 1, 2 ]\n", "not an !!opencv-matrix"),
])
def test_not_a_matrix(tmp_path, body, reason):
    path = _write(tmp_path, body)
    with pytest.raises(InputError, match=re.escape(reason)):
        read_storage(path).get("K").matrix((3, 3))


def test_child_of_a_scalar_or_element_of_a_map_is_an_input_error(tmp_path):
    # cv2: getNode on a non-map and at() on a non-sequence raise cv2.error (isMap(), isSeq())
    root = read_storage(_write(tmp_path, "a: hello\nb: { x: 1 }\n"))
    with pytest.raises(InputError, match="expected a map") as info:
        root.get("a").get("x")
    assert info.value.field == "a"
    with pytest.raises(InputError, match="expected a sequence") as info:
        root.get("b").items()
    assert info.value.field == "b"


def test_top_level_sequence(tmp_path):
    path = _write(tmp_path, "- a\n- b\n")
    with pytest.raises(InputError, match="top level is not a map") as info:
        read_storage(path)
    assert info.value.path == str(path)


def test_parse_error_gives_the_line(tmp_path):
    path = _write(tmp_path, "a: 1\nb:\n\t- x\n")
    with pytest.raises(InputError, match=r"line 5: Tabs are prohibited") as info:
        read_storage(path)
    assert info.value.path == str(path)


def test_text_that_is_not_utf8(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_bytes(b"%YAML:1.0\n---\nname: \xff\xfe\nK: !!opencv-matrix\n   rows: 1\n"
                     b"   cols: 1\n   dt: d\n   data: [ \"\xff\" ]\n")
    root = read_storage(path)
    with pytest.raises(InputError, match="not valid UTF-8") as info:
        root.get("name").string()
    assert info.value.field == "name"
    with pytest.raises(InputError, match="not valid UTF-8"):
        root.get("K").matrix((1, 1))


def test_integer_range_and_type(tmp_path):
    root = read_storage(_write(tmp_path, "a: 640\nb: 640.0\nc: 640.5\nd: 0\ne: x\n"
                               "f: 99999999999999999999\n"))
    assert root.get("a").integer(lo=1, hi=10**6) == 640
    assert root.get("b").integer(lo=1, hi=10**6) == 640
    for key, reason in [("c", "not an integer"), ("d", "out of range"), ("e", "not an integer"),
                        ("f", "out of range"), ("g", "missing")]:
        with pytest.raises(InputError, match=reason) as info:
            root.get(key).integer(lo=1, hi=2**31 - 1)
        assert info.value.field == key


def test_nodes_outlive_their_reader(tmp_path):
    """A cv2.FileNode read after its FileStorage is gone reads freed memory; a Node keeps it."""
    path = _write(tmp_path, "K: !!opencv-matrix\n   rows: 1\n   cols: 2\n   dt: d\n"
                  "   data: [ 1.5, 2.5 ]\n")
    node = read_storage(path).get("K")  # the root is dropped at once
    np.testing.assert_array_equal(node.matrix((1, 2)), [[1.5, 2.5]])
