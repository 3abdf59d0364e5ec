import subprocess
import sys
import threading

from opticnav import _kernel_loading as kl


def test_load_runs_once_per_key_on_another_thread_and_failures_are_dropped():
    calls = []

    def load():
        calls.append(threading.current_thread() is not threading.main_thread())

    kl.load_in_background("test-once", load)
    kl.load_in_background("test-once", load)  # the same key: not started again
    kl.wait_for("test-once")
    assert calls == [True]

    def fail():
        raise RuntimeError("boom")

    kl.load_in_background("test-fail", fail)
    kl.wait_for("test-fail")  # no error here: the real call reports it
    kl.wait_for("never-started")


def test_what_a_run_imports_before_decoding_does_not_import_numba():
    """A whole skin or markers run decodes its images while numba starts on a thread: the
    modules it imports first must not import numba themselves."""
    code = ("import sys\nimport opticnav.cli.skin, opticnav.cli.markers, opticnav.capture.reader\n"
            "import opticnav.skin.pipeline, opticnav.evaluation.skin_analysis\n"
            "import opticnav.evaluation.marker_tracking\n"
            "print('NUMBA', 'numba' in sys.modules, 'scipy' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "NUMBA False False" in r.stdout
