"""Unit tests of opticnav.capture.rois: inputs that raised other exceptions than InputError."""

from __future__ import annotations

import pytest

from opticnav.capture.rois import Roi, clip_box, load_rois
from opticnav.errors import InputError

SIZES = {"cam1": (64, 48)}


@pytest.mark.parametrize(("text", "reason"), [
    ("[" * 5000, "nested too deeply"),                              # was RecursionError
    ('{"cam1": [[' + "9" * 5000 + ", 0, 10, 10]]}", "not valid JSON"),  # was ValueError
    ('{"cam1": [[' + "9" * 400 + ", 0, 10, 10]]}", "4 finite numbers"),  # was OverflowError
    ('{"' + "c" * 100_000 + '": []}', "unknown camera"),
])
def test_bad_rois_are_input_errors(tmp_path, text, reason):
    path = tmp_path / "rois.json"
    path.write_text(text)
    with pytest.raises(InputError, match=reason) as info:
        load_rois(path, cameras=["cam1"], sizes=SIZES)
    assert info.value.path == str(path)
    assert len(str(info.value)) < 300 + len(str(path))  # the bad value quoted, not dumped


def test_box_whose_end_overflows_is_clipped(tmp_path):
    # x + w = inf: was OverflowError (cannot convert float infinity to integer)
    assert clip_box([1e308, 0, 1e308, 10], (64, 48)) is None
    assert clip_box([0, 0, 1e308, 1e308], (64, 48)) == Roi(0, 0, 64, 48)
    path = tmp_path / "rois.json"
    path.write_text('{"cam1": [[-1e308, -1e308, 1.5e308, 1.5e308], [10, 5, 1e308, 1e308]]}')
    assert load_rois(path, cameras=["cam1"], sizes=SIZES) == {
        "cam1": (Roi(0, 0, 64, 48), Roi(10, 5, 54, 43))}
    with pytest.raises(InputError, match="wholly outside") as info:
        path.write_text('{"cam1": [[1e308, 0, 1e308, 10]]}')
        load_rois(path, cameras=["cam1"], sizes=SIZES)
    assert info.value.field == "cam1[0]"
