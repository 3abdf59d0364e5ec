"""evaluation.engine: options, the inline engine, and the errors of an unusable scheduler.
(The local and external clusters run in tests/evaluation/test_batch.py and test_experiment.py.)"""

from __future__ import annotations

import os
import socket

import pytest

from opticnav.errors import InputError
from opticnav.evaluation.engine import Engine, EngineOptions, machine_workers


def _square(x):
    return x * x


def _boom():
    raise InputError("bad frame", path="/x.png")


@pytest.mark.parametrize("kw, field", [
    ({"workers": 0}, "workers"), ({"workers": True}, "workers"),
    ({"scheduler": "localhost:8786"}, "scheduler"),
    ({"scheduler": "tcp://127.0.0.1:8786", "workers": 2}, "workers"),
    ({"scheduler": "tcp://127.0.0.1:8786", "inline": True}, "inline"),
    ({"connect_timeout_s": 0}, "connect_timeout_s"),
])
def test_options_are_validated(kw, field):
    with pytest.raises(ValueError, match=f"EngineOptions.{field}"):
        EngineOptions(**kw)


def test_modes_and_machine_size():
    assert EngineOptions().mode == "local"
    assert EngineOptions(inline=True).mode == "inline"
    assert EngineOptions(scheduler="tcp://10.0.0.1:8786").mode == "scheduler"
    n = machine_workers()
    assert 1 <= n <= (os.cpu_count() or 1)


def test_inline_engine_runs_at_submit_and_records_the_task():
    with Engine(EngineOptions(inline=True)) as eng:
        f = eng.submit(_square, 7)
        assert f.done()
        done = f.result()
        assert done.value == 49
        assert (done.info.worker, done.info.pid) == ("inline", os.getpid())
        assert done.info.compute_s >= 0
        err = eng.submit(_boom).exception()
        assert isinstance(err, InputError) and err.path == "/x.png"
        assert eng.workers() == {"inline": "inline"}


def test_unreachable_scheduler_is_an_input_error_naming_the_option():
    with socket.socket() as s:  # a port with nothing listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    eng = Engine(EngineOptions(scheduler=f"tcp://127.0.0.1:{port}", connect_timeout_s=2))
    with pytest.raises(InputError) as e:
        eng.open()
    assert e.value.field == "--scheduler" and f"127.0.0.1:{port}" in str(e.value)
