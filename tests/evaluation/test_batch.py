"""``opticnav batch`` (evaluation.batch) on small skin phantoms, on a LocalCluster, inline, and
on a real external Dask cluster (a ``dask scheduler`` and two ``dask worker`` processes).

The reference for every result file is the single-capture command run on the same capture
(``opticnav skin``, ``fiducials``, ``compare``); the files must be identical but for the
per-run timing fields named in ``TIMING_FIELDS`` (and compare.json's ``estimates``, the path
of the estimates file, which names the output folder).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from opticnav.cli.main import main
from opticnav.evaluation.batch.runner import BatchOptions, run_batch
from opticnav.evaluation.engine import EngineOptions
from opticnav.evaluation.stats import describe
from opticnav.skin.pipeline import SkinOptions
from opticnav.skin.results_io import read_features

FAST = ["--surface", "plane", "--quiet"]  # the plane model keeps MSAC cheap on tiny images
OPTIONS = BatchOptions(skin=SkinOptions(surface="plane"))
#: per-run timing fields, the only differences allowed between batch and single-capture runs
TIMING_FIELDS = {
    "summary.json": ["timings_s", "detectors.*.timings_s"],
    "fiducials_summary.json": ["timings_s", "total_s", "frames.*.timings_s"],
}
SAME_BYTES = ("features.csv", "fiducials.csv", "fiducials_all.csv")


def _phantom(out: Path, seed: int) -> Path:
    rc = main(["phantom", "skin", str(out), "--seed", str(seed), "--frames", "2",
               "--set", "image_scale=0.2", "--set", "supersample=1"])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def phantoms(tmp_path_factory):
    root = tmp_path_factory.mktemp("phantoms")
    return [_phantom(root / f"ph{s}", s) for s in (21, 22)]


def _study(path: Path, rows) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["patient", "capture", "gt", "region"])
        w.writerows(rows)
    return path


def _drop(doc, dotted: str):
    head, _, rest = dotted.partition(".")
    if not rest:
        doc.pop(head, None)
        return
    items = doc.values() if head == "*" and isinstance(doc, dict) else (
        doc if head == "*" else [doc.get(head, {})])
    for it in items:
        _drop(it, rest)


def _json_without(path: Path, fields) -> dict:
    doc = json.loads(path.read_text())
    for f in fields:
        _drop(doc, f)
    return doc


def assert_same_results(batch_dir: Path, ref_dir: Path) -> None:
    for name in SAME_BYTES:
        assert (batch_dir / name).read_bytes() == (ref_dir / name).read_bytes(), name
    for name, fields in TIMING_FIELDS.items():
        a, b = _json_without(batch_dir / name, fields), _json_without(ref_dir / name, fields)
        assert a == b, name
    a = _json_without(batch_dir / "compare.json", ["estimates"])
    b = _json_without(ref_dir / "compare.json", ["estimates"])
    assert a == b
    assert a["n_estimates"] > 0


@pytest.fixture(scope="module")
def local_run(phantoms, tmp_path_factory):
    """The study of both phantoms on a LocalCluster of 2 workers."""
    root = tmp_path_factory.mktemp("local")
    study = _study(root / "study.csv", [
        [f"P{k + 1}", str(p / "capture"), str(p / "gt"), "back"]
        for k, p in enumerate(phantoms)])
    out = root / "out"
    rc = main(["batch", str(study), "--out", str(out), "--workers", "2", *FAST])
    return study, out, rc


def test_batch_results_are_those_of_the_single_capture_commands(local_run, phantoms, tmp_path):
    study, out, rc = local_run
    assert rc == 0
    cap, gt, ref = phantoms[0] / "capture", phantoms[0] / "gt", tmp_path / "ref"
    assert main(["skin", str(cap), "--out", str(ref), *FAST]) == 0
    assert main(["fiducials", str(cap), "--out", str(ref), "--quiet"]) == 0
    assert main(["compare", str(ref / "fiducials.csv"), str(gt / "fiducials.csv"),
                 "--out", str(ref)]) == 0
    assert_same_results(out / "P1" / "capture", ref)


def test_batch_records_one_task_per_capture_frame_and_kind(local_run):
    _, out, _ = local_run
    workers = set()
    for p in ("P1", "P2"):
        rec = json.loads((out / p / "capture" / "batch.json").read_text())
        kinds = sorted((t["frame"], t["kind"]) for t in rec["tasks"])
        assert kinds == [(0, "fiducials"), (0, "skin"), (1, "fiducials"), (1, "skin")]
        assert rec["engine"]["mode"] == "local"
        workers |= {t["worker"] for t in rec["tasks"]}
    assert 1 <= len(workers) <= 2 and all(w.startswith("tcp://127.0.0.1:") for w in workers)
    errors = list(csv.reader(open(out / "errors.csv")))
    assert errors == [["patient", "capture", "file", "message"]]


def test_study_tables_have_a_row_per_patient_and_detector(local_run):
    _, out, _ = local_run
    with open(out / "study_tables.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    keys = [(r["patient"], r["detector"]) for r in rows]
    assert keys == [("P1", "surf"), ("P1", "mser"), ("P2", "surf"), ("P2", "mser"),
                    ("total", "surf"), ("total", "mser")]
    feats = {p: read_features(out / p / "capture" / "features.csv") for p in ("P1", "P2")}
    errs = {}
    for r in rows:
        if r["patient"] == "total":
            v = np.concatenate([errs[(p, r["detector"])] for p in ("P1", "P2")])
        else:
            ft = feats[r["patient"]]
            v = ft.triangulation_error_mm[(ft.detector == r["detector"]) & ft.inlier]
            errs[(r["patient"], r["detector"])] = v
            assert r["region"] == "back"
        ref = describe(v)
        assert int(r["triangulation_error_mm_n"]) == ref["n"] > 0
        for k in ("mean", "std", "rms", "min", "q1", "median", "q3", "max"):
            assert float(r[f"triangulation_error_mm_{k}"]) == pytest.approx(ref[k], rel=1e-12)
        assert float(r["area_cm2"]) > 0 and float(r["features_per_cm2"]) > 0
    with open(out / "study_tests.csv", newline="") as f:
        tests = {(t["patient"], t["quantity"]): t for t in csv.DictReader(f)}
    t = tests[("total", "triangulation_error_mm")]
    ref = sps.ttest_ind(np.concatenate([errs[("P1", "mser")], errs[("P2", "mser")]]),
                        np.concatenate([errs[("P1", "surf")], errs[("P2", "surf")]]),
                        equal_var=False)
    assert float(t["welch_t"]) == pytest.approx(ref.statistic, rel=1e-10)
    assert float(t["welch_p"]) == pytest.approx(ref.pvalue, rel=1e-8)
    html = (out / "report.html").read_text()
    assert html.count("<img ") == 3 and "Time per patient and stage" in html


def test_rerun_does_no_work_and_a_changed_input_redoes_only_its_capture(local_run, phantoms):
    study, out, _ = local_run
    watched = [out / p / "capture" / f for p in ("P1", "P2") for f in ("features.csv",
                                                                         "batch.json")]
    watched += [out / "report.html", out / "study_tables.json"]
    before = {p: p.stat().st_mtime_ns for p in watched}
    # a local cluster would be started only if some capture needed work
    r = run_batch(study, out, options=OPTIONS, engine=EngineOptions(workers=2))
    assert (r.tasks_run, r.done, len(r.skipped), r.tables) == (0, (), 2, None)
    assert r.seconds["engine_start_s"] == 0.0 and r.workers == {}
    assert {p: p.stat().st_mtime_ns for p in watched} == before
    # touch one image of P2: only P2 is redone (inline engine), with the same results
    img = phantoms[1] / "capture" / "frames" / "000001" / "cam3.png"
    features = (out / "P2" / "capture" / "features.csv").read_bytes()
    os.utime(img, ns=(time.time_ns(), time.time_ns()))
    r = run_batch(study, out, options=OPTIONS, engine=EngineOptions(inline=True))
    assert r.done == (("P2", "capture"),) and r.skipped == (("P1", "capture"),)
    assert r.tasks_run == 4 and r.tables is not None
    assert (out / "P2" / "capture" / "features.csv").read_bytes() == features
    assert (out / "P1" / "capture" / "batch.json").stat().st_mtime_ns == before[
        out / "P1" / "capture" / "batch.json"]
    # --force redoes an up-to-date capture (a study of P1 alone, into the same OUT)
    one = _study(study.parent / "one.csv", [["P1", str(phantoms[0] / "capture"),
                                             str(phantoms[0] / "gt"), "back"]])
    assert run_batch(one, out, options=OPTIONS, engine=EngineOptions(inline=True)).tasks_run == 0
    r = run_batch(one, out, options=BatchOptions(skin=SkinOptions(surface="plane"), force=True),
                  engine=EngineOptions(inline=True))
    assert r.tasks_run == 4 and r.done == (("P1", "capture"),)


# -- an external cluster -------------------------------------------------------------------

def _start(cmd, log: Path):
    return subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


@pytest.fixture
def cluster(tmp_path):
    """A `dask scheduler` and two `dask worker` processes (ext-a, ext-b) on 127.0.0.1."""
    dask = str(Path(sys.executable).parent / "dask")
    sched_file = tmp_path / "scheduler.json"
    procs = [_start([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                     "--no-dashboard", "--scheduler-file", str(sched_file)],
                    tmp_path / "scheduler.log")]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert sched_file.is_file(), (tmp_path / "scheduler.log").read_text()
        for name in ("ext-a", "ext-b"):
            procs.append(_start([dask, "worker", "--scheduler-file", str(sched_file),
                                 "--nthreads", "1", "--name", name, "--no-dashboard"],
                                tmp_path / f"{name}.log"))
        address = json.loads(sched_file.read_text())["address"]
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=90)
            workers = {a: w["name"] for a, w in client.scheduler_info()["workers"].items()}
        yield address, workers
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_external_cluster_runs_the_tasks_and_isolates_a_corrupt_capture(phantoms, tmp_path,
                                                                        cluster):
    address, workers = cluster
    assert sorted(workers.values()) == ["ext-a", "ext-b"]
    bad = tmp_path / "bad"
    shutil.copytree(phantoms[0], bad)
    broken = bad / "capture" / "frames" / "000001" / "cam2.png"
    broken.write_bytes(broken.read_bytes()[:200])  # the header is fine, the data truncated
    study = _study(tmp_path / "study.csv", [
        ["P1", str(phantoms[0] / "capture"), str(phantoms[0] / "gt"), ""],
        ["P2", "bad/capture", "bad/gt", ""],  # relative to the study file
        ["P3", str(phantoms[1] / "capture"), "", ""],
    ])
    out = tmp_path / "out"
    rc = main(["batch", str(study), "--out", str(out), "--scheduler", address, *FAST])
    assert rc == 1
    with open(out / "errors.csv", newline="") as f:
        errors = list(csv.DictReader(f))
    assert len(errors) == 1
    assert (errors[0]["patient"], errors[0]["capture"]) == ("P2", "capture")
    assert errors[0]["file"] == str(broken) and "corrupt PNG" in errors[0]["message"]
    assert not (out / "P2").exists()
    used = set()
    for p, kinds in (("P1", {"skin", "fiducials"}), ("P3", {"skin"})):
        rec = json.loads((out / p / "capture" / "batch.json").read_text())
        assert {t["kind"] for t in rec["tasks"]} == kinds  # P3 has no gt: no fiducials
        assert len(rec["tasks"]) == 2 * len(kinds)
        assert rec["engine"] == {"mode": "scheduler", "scheduler": address}
        for t in rec["tasks"]:
            assert workers[t["worker"]] == t["worker_name"]  # one of the external workers
            used.add(t["worker_name"])
        assert (out / p / "capture" / "features.csv").is_file()
    assert used <= {"ext-a", "ext-b"} and used
    with open(out / "study_tables.csv", newline="") as f:
        assert [r["patient"] for r in csv.DictReader(f)] == ["P1", "P1", "P3", "P3",
                                                             "total", "total"]
