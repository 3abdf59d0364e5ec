"""opticnav demo: its argument checks (the demo itself is run by `make demo`, not here)."""

from __future__ import annotations

import pytest

from opticnav.cli.demo import _conditions
from opticnav.cli.main import main
from opticnav.errors import InputError


def test_conditions_in_the_presets_order():
    assert _conditions("realistic,ideal") == ("ideal", "realistic")
    assert _conditions(" realistic ") == ("realistic",)
    for bad in ("foggy", "ideal,ideal", ""):
        with pytest.raises(InputError, match="--conditions"):
            _conditions(bad)


def test_bad_conditions_exit_2_and_leave_out_alone(tmp_path, capsys):
    out = tmp_path / "demo_out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert main(["demo", "--out", str(out), "--conditions", "foggy"]) == 2
    assert "--conditions" in capsys.readouterr().err
    assert (out / "keep.txt").is_file()
