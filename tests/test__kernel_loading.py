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

