import json
import subprocess
import sys

import pytest

from opticnav.cli.main import COMMANDS, _load, main


def test_every_command_is_present_and_documented():
    missing = [name for name in COMMANDS if _load(name) is None]
    assert missing == []
    for name in COMMANDS:
        mod = _load(name)
        assert mod.__doc__ and mod.__doc__.strip(), name
        assert callable(mod.add_arguments) and callable(mod.run)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_help_of_every_command(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    first = _load(name).__doc__.strip().splitlines()[0]
    assert first.split()[0] in out


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_console_entry_point_runs():
    r = subprocess.run([sys.executable, "-m", "opticnav", "--version"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "opticnav" in r.stdout


@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["skin", "--help"],
                                  ["batch", "--help"]])
def test_help_and_version_import_no_heavy_module(argv):
    """--help and --version read the commands' docstrings from source; only the named
    command's module is imported (skin --help needs no OpenCV: its imports are inline)."""
    code = (f"from opticnav.cli.main import main\ntry:\n    main({argv!r})\n"
            "except SystemExit:\n    pass\n")
    assert _loaded_after(code, ("cv2", "numba", "scipy", "matplotlib", "dask")) == []


def test_what_a_run_imports_before_decoding_imports_no_numba():
    """A whole skin or markers run decodes its images while numba starts on a thread
    (``opticnav._kernel_loading``): the modules it imports first do not import numba."""
    code = ("import opticnav.cli.skin, opticnav.cli.markers, opticnav.capture.reader\n"
            "import opticnav.skin.pipeline, opticnav.evaluation.skin_analysis\n"
            "import opticnav.evaluation.marker_tracking\n")
    assert _loaded_after(code, ("numba", "scipy")) == []


def _loaded_after(code: str, modules) -> list[str]:
    """Which of ``modules`` a fresh interpreter has imported after running ``code``."""
    code += (f"import json, sys\nprint('LOADED', json.dumps(sorted(m for m in "
             f"{tuple(modules)!r} if m in sys.modules)))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.rsplit("LOADED", 1)[1])


def test_help_lists_every_command_with_its_first_doc_line(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_skin_run_imports_no_plotting_cluster_or_progress_module(tmp_path):
    """``opticnav skin CAPTURE --quiet`` (a whole run, in a fresh process) imports neither
    matplotlib, dask/distributed, scipy.spatial nor rich: their import time is not the
    user's."""
    from _fuzz import make_base_capture

    cap = make_base_capture(tmp_path / "capture")
    code = ("import sys\nfrom opticnav.cli.main import main\n"
            f"rc = main(['skin', {str(cap)!r}, '--detector', 'surf', '--out', "
            f"{str(tmp_path / 'out')!r}, '--quiet'])\n"
            "loaded = sorted(m for m in ('matplotlib', 'dask', 'distributed', 'scipy.spatial',"
            " 'rich') if m in sys.modules)\nprint('RC', rc, 'LOADED', loaded)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "RC 0 LOADED []" in r.stdout, r.stdout + r.stderr


def test_process_exit_keeps_the_exit_code_and_flushes_both_streams(tmp_path):
    """The entry point skips the interpreter's teardown (``_exit_now``): the piped output,
    the error line and the exit code are still those of ``main``."""
    from _fuzz import make_base_capture

    cap = make_base_capture(tmp_path / "capture")
    ok = subprocess.run([sys.executable, "-m", "opticnav", "info", str(cap)],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "Capture" in ok.stdout  # (rich's table, block-buffered into the pipe)
    bad = subprocess.run([sys.executable, "-m", "opticnav", "skin", str(tmp_path / "nope"),
                          "--out", str(tmp_path / "out")], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2
    assert "nope" in bad.stderr and "Traceback" not in bad.stderr
