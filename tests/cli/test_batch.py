"""``opticnav batch`` command line: a malformed study file or bad arguments exit 2 with one
line naming the file, the line and the field, and write nothing."""

from __future__ import annotations

import pytest

from opticnav.cli.main import main


@pytest.mark.parametrize("text, line, field", [
    ("patient,region\nP1,back\n", None, "capture"),
    ("capture,patient\n", None, None),  # a header only: no captures
    ("patient,capture\nP1,a\n,b\n", 3, "patient"),
    ("patient,capture\nP1,a\nP2,\n", 3, "capture"),
    ("patient,capture\nP1,x/capture\nP1,y/capture\n", 3, "capture"),  # same results folder
    ("patient,capture\n../up,a\n", 2, "patient"),
    ("patient,capture\nreport.html,a\n", 2, "patient"),
    ("patient,capture,gt\nP1,a\n", 2, None),  # too few fields
])
def test_malformed_study_exits_2_naming_file_line_and_field(tmp_path, capsys, text, line,
                                                             field):
    study = tmp_path / "study.csv"
    study.write_text(text)
    out = tmp_path / "out"
    assert main(["batch", str(study), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert str(study) in err
    if line is not None:
        assert f"line {line}" in err
    if field is not None:
        assert f"field '{field}'" in err
    assert not out.exists()


def test_missing_study_and_bad_engine_arguments_exit_2(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["batch", str(tmp_path / "none.csv"), "--out", str(out)]) == 2
    assert "study file not found" in capsys.readouterr().err
    study = tmp_path / "study.csv"
    study.write_text("patient,capture\nP1,a\n")
    assert main(["batch", str(study), "--out", str(out), "--workers", "0"]) == 2
    assert "field '--workers'" in capsys.readouterr().err
    assert main(["batch", str(study), "--out", str(out), "--scheduler", "nowhere"]) == 2
    assert "field '--scheduler'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # argparse: the two exclude each other
        main(["batch", str(study), "--out", str(out), "--workers", "2", "--scheduler",
              "tcp://127.0.0.1:8786"])
    assert e.value.code == 2
    assert not out.exists()

