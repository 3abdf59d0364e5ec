"""Seeded fuzz of the rig reader, the capture reader and the commands that read captures.

Mutations of a good capture (tests/_fuzz.py): every case must end in success or in an
InputError / exit 2 whose message names a file of the capture; never another exception,
a traceback, or output left behind by a command that failed. The bigger run (5000 cases,
each worker in its own process so that aborts are caught too) is ``tests/_fuzz.py``'s
command line.
"""

from __future__ import annotations

from collections import Counter

import pytest

from _fuzz import FAILURES, make_base_capture, run_case
from opticnav.cli.main import main

SEED = 20260  # the mutator was written on other seeds (1, 100-106)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return make_base_capture(tmp_path_factory.mktemp("fuzz") / "capture")


def _report(results) -> str:
    lines = []
    for r in results:
        for check in r.failed:
            lines.append(f"case {r.case} {r.mutations}: {check} -> {r.outcomes[check]}: "
                         f"{r.details[check][-1500:]}")
    return "\n".join(lines[:10])


def _run(base, tmp_path, cases, **kw):
    results = [run_case(base, tmp_path, SEED, c, **kw) for c in cases]
    counts = Counter(o for r in results for o in r.outcomes.values())
    return results, counts


def test_base_capture_is_good(base, tmp_path, capsys):
    """The fuzz starts from a capture every command accepts (else it would test nothing)."""
    assert main(["info", str(base)]) == 0
    assert main(["skin", str(base), "--out", str(tmp_path / "skin"), "--quiet"]) == 0
    assert main(["markers", str(base), "--out", str(tmp_path / "markers"),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "markers found in 100.0% of them" in out  # the tracker gets to work too


@pytest.mark.parametrize("block", range(4))
def test_fuzz_rig_reader(base, tmp_path, block):
    """100 cases per block, rig.yaml mutated only: lines, numbers, sizes, bytes, rotations."""
    results, counts = _run(base, tmp_path, range(block * 100, block * 100 + 100),
                           commands=("rig",), rig_only=True)
    assert not any(r.failed for r in results), _report(results)
    # both outcomes occur: the mutations are neither all harmless nor all fatal
    assert counts["ok"] >= 10 and counts["input_error"] >= 30, counts
    assert not set(counts) & set(FAILURES)


@pytest.mark.parametrize("block", range(3))
def test_fuzz_capture_reader_and_info(base, tmp_path, block):
    """60 cases per block: rig, images, frames, rois.json; open_capture/validate/frames, info."""
    results, counts = _run(base, tmp_path, range(10_000 + block * 60, 10_000 + block * 60 + 60),
                           commands=("rig", "library", "info"))
    assert not any(r.failed for r in results), _report(results)
    assert counts["ok"] >= 10 and counts["input_error"] >= 30, counts
    kinds = " ".join(m for r in results for m in r.mutations)
    for what in ("rig:", ".png", "frame", "rois.json"):
        assert what in kinds


def test_fuzz_skin_and_markers(base, tmp_path):
    """The commands that go on to compute: skin (mser/surf/both) and markers, 30 cases."""
    results, counts = _run(base, tmp_path, range(20_000, 20_030),
                           commands=("info", "skin", "markers"))
    assert not any(r.failed for r in results), _report(results)
    assert counts["ok"] >= 6 and counts["input_error"] >= 6, counts
