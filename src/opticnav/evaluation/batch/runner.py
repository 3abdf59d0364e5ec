"""Runs a study: one task per (capture, frame) on the engine, each capture's results gathered
into the files of ``opticnav skin`` (and ``fiducials``, ``compare``), then the study tables.

Per capture ``OUT/<patient>/<capture folder name>/``:

* ``features.csv``, ``summary.json``: ``skin_analysis.write_results`` of the frames'
  ``FrameResult`` (the content of ``opticnav skin CAPTURE``; only the timings differ);
* where the row has a ``gt`` whose ``fiducials.csv`` lists markers: ``fiducials.csv``,
  ``fiducials_all.csv``, ``fiducials_summary.json`` (``fiducial_results.write_fiducial_files``:
  the content of ``opticnav fiducials CAPTURE``; ``total_s`` is the sum of the tasks'
  compute times) and ``compare.json`` (``fiducial_compare.compare_files`` against
  ``gt/fiducials.csv``, as ``opticnav compare ... --out``);
* ``batch.json`` (``resume``): the fingerprint, the options, and per task its frame, kind,
  worker (address and name), host, process and compute time. Written last.

The folder is written atomically (``io.atomic.atomic_dir``) once all its frames are done; a
capture that fails (missing, corrupt image, bad rig, a task that raised) gets no folder (an
older one is left as it was), is reported through ``on_error`` and listed in
``OUT/errors.csv`` (patient, capture, file, message); its remaining tasks are cancelled and
the rest of the study goes on.
"""

from __future__ import annotations

import concurrent.futures as cf
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from opticnav.capture.reader import open_capture
from opticnav.errors import InputError
from opticnav.evaluation.batch.resume import fingerprint, is_up_to_date, write_record
from opticnav.evaluation.batch.study import Study, StudyRow, read_study
from opticnav.evaluation.batch.study_tables import write_study_outputs
from opticnav.evaluation.batch.tasks import fiducial_frame, skin_frame
from opticnav.evaluation.engine import Engine, EngineOptions
from opticnav.evaluation.fiducial_compare import (
    CompareOptions,
    compare_files,
    read_ground_truth,
)
from opticnav.evaluation.skin_analysis import FEATURES_FILE, SUMMARY_FILE, check_out_dir
from opticnav.evaluation.skin_analysis import write_results as write_skin_results
from opticnav.evaluation.skin_summary import options_json
from opticnav.evaluation.skin_tables import TableOptions
from opticnav.io.atomic import atomic_dir, write_csv
from opticnav.skin.fiducial_results import write_fiducial_files
from opticnav.skin.fiducials import FiducialOptions
from opticnav.skin.pipeline import SkinOptions

__all__ = ["BatchOptions", "CaptureError", "BatchResult", "run_batch", "ERRORS_FILE",
           "ERROR_COLUMNS"]

ERRORS_FILE = "errors.csv"
ERROR_COLUMNS = ("patient", "capture", "file", "message")
FIDUCIAL_FILES = ("fiducials.csv", "fiducials_all.csv", "fiducials_summary.json",
                  "compare.json")


@dataclass(frozen=True)
class BatchOptions:
    """skin: the pipeline's options; seed: MSAC seed (as ``opticnav skin --seed``);
    use_rois: apply the captures' rois.json; fiducials / compare: the marker analysis where
    a gt lists markers; tables: the study tables' options; force: redo up-to-date captures."""

    skin: SkinOptions = field(default_factory=SkinOptions)
    seed: int = 0
    use_rois: bool = True
    fiducials: FiducialOptions = field(default_factory=FiducialOptions)
    compare: CompareOptions = field(default_factory=CompareOptions)
    tables: TableOptions = field(default_factory=TableOptions)
    force: bool = False

    def __post_init__(self):
        for name, t in (("skin", SkinOptions), ("fiducials", FiducialOptions),
                        ("compare", CompareOptions), ("tables", TableOptions)):
            if not isinstance(getattr(self, name), t):
                raise ValueError(f"BatchOptions.{name}: expected {t.__name__}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"BatchOptions.seed: expected an integer, got {self.seed!r}")
        for name in ("use_rois", "force"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"BatchOptions.{name}: expected a bool")

    def fingerprint_json(self, with_fiducials: bool) -> dict:
        """The options a capture's results depend on (its fingerprint's)."""
        doc = {"skin": options_json(self.skin), "seed": self.seed, "use_rois": self.use_rois}
        if with_fiducials:
            doc["fiducials"] = options_json(self.fiducials)
            doc["compare"] = options_json(self.compare)
        return doc


@dataclass(frozen=True)
class CaptureError:
    """A capture that failed: patient, capture (folder name), the file at fault (or the
    capture folder), the message; ``line`` of the study file."""

    patient: str
    capture: str
    file: str
    message: str
    line: int = 0

    def __str__(self) -> str:
        return f"{self.patient}/{self.capture}: {self.file}: {self.message}"


@dataclass(frozen=True)
class BatchResult:
    """What a run did. ``done``/``skipped``: (patient, capture) computed now / up to date;
    ``tasks_run``: tasks that ran (0: the run did no work); ``task_s``: their compute times
    summed (wall time in the workers), ``task_cpu_s``: their CPU times summed; ``workers``:
    the engine's {address: name}; ``tables``: the study tables if they were (re)written,
    else None; ``seconds``: wall times (plan, engine start, tasks, tables, total)."""

    out_dir: Path
    study: Study
    done: tuple[tuple[str, str], ...]
    skipped: tuple[tuple[str, str], ...]
    errors: tuple[CaptureError, ...]
    tasks_run: int
    task_s: float
    workers: dict
    tables: dict | None
    seconds: dict
    task_cpu_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.errors


@dataclass
class _Job:
    row: StudyRow
    out: Path
    key: str
    frames: tuple[int, ...]
    fiducials: bool
    skin: dict = field(default_factory=dict)  # frame -> tasks.SkinFrame
    fid: dict = field(default_factory=dict)  # frame -> FrameFiducials
    tasks: list = field(default_factory=list)  # task records for batch.json
    pending: set = field(default_factory=set)

    @property
    def n_tasks(self) -> int:
        return len(self.frames) * (2 if self.fiducials else 1)


def _error(row: StudyRow, e: BaseException) -> CaptureError:
    if isinstance(e, InputError):
        msg = e.reason if e.field is None else f"field '{e.field}': {e.reason}"
        return CaptureError(row.patient, row.name, e.path or str(row.capture), msg, row.line)
    return CaptureError(row.patient, row.name, str(row.capture),
                        f"{type(e).__name__}: {e}", row.line)


def _has_markers(gt: Path) -> bool:
    """gt/fiducials.csv exists and lists at least one marker (InputError if malformed)."""
    path = gt / "fiducials.csv"
    return path.is_file() and len(read_ground_truth(path)["frame"]) > 0


def _plan(row: StudyRow, out: Path, options: BatchOptions) -> _Job | None:
    """The capture's job, or None if it is up to date (InputError: it cannot run)."""
    cap = open_capture(row.capture)
    if not cap.frame_ids:
        raise InputError("the capture has no frames", path=row.capture)
    if row.gt is not None and not row.gt.is_dir():
        raise InputError("gt folder not found", path=row.gt, field="gt")
    fid = row.gt is not None and _has_markers(row.gt)
    key = fingerprint(row.capture, row.gt, options.fingerprint_json(fid))
    folder = out / row.patient / row.name
    if not options.force and is_up_to_date(folder, key):
        return None
    return _Job(row, folder, key, tuple(cap.frame_ids), fid)


def _write(job: _Job, options: BatchOptions, engine: Engine) -> None:
    frames = job.frames
    skin = [job.skin[f].result for f in frames]
    files = [FEATURES_FILE, SUMMARY_FILE]
    with atomic_dir(job.out, replace=True) as tmp:
        write_skin_results(tmp, skin, options=options.skin, capture=job.row.capture,
                           feature_texts=[job.skin[f].features for f in frames])
        if job.fiducials:
            fid_s = sum(t["compute_s"] for t in job.tasks if t["kind"] == "fiducials")
            write_fiducial_files(tmp, [job.fid[f] for f in frames], options=options.fiducials,
                                 capture_root=job.row.capture, total_s=fid_s)
    if job.fiducials:
        # after the folder is in place: compare.json records the estimates' final path
        compare_files(job.out / "fiducials.csv", job.row.gt / "fiducials.csv",
                      options.compare, out_dir=job.out)
        files += list(FIDUCIAL_FILES)
    job.tasks.sort(key=lambda t: (t["frame"], t["kind"]))
    write_record(job.out, {
        "fingerprint": job.key, "patient": job.row.patient, "capture": str(job.row.capture),
        "gt": None if job.row.gt is None else str(job.row.gt), "study_line": job.row.line,
        "options": options.fingerprint_json(job.fiducials), "files": files,
        "engine": {"mode": engine.options.mode, "scheduler": engine.address},
        "tasks": job.tasks})


def run_batch(study_file: str | Path, out_dir: str | Path, *,
              options: BatchOptions = BatchOptions(),
              engine: EngineOptions | Engine | None = None,
              progress: Callable[[int, int], None] | None = None,
              on_error: Callable[[CaptureError], None] | None = None) -> BatchResult:
    """Run the study into ``out_dir`` (module docstring). ``engine``: options of the engine
    to start (only if some capture needs work), or an open ``Engine`` to use.
    ``progress(done, total)`` after each task; ``on_error`` for each failed capture.
    ``InputError`` only for a malformed study file or a bad OUT (nothing is then written), or
    a scheduler that cannot be used."""
    t_start = time.perf_counter()
    study = read_study(study_file)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError("--out exists and is not a folder", path=out, field="--out")
    for row in study.rows:
        check_out_dir(out, row.capture)
    errors: list[CaptureError] = []

    def fail(row: StudyRow, e: BaseException) -> None:
        err = _error(row, e)
        errors.append(err)
        if on_error is not None:
            on_error(err)

    jobs: list[_Job] = []
    skipped: list[tuple[str, str]] = []
    for row in study.rows:
        try:
            job = _plan(row, out, options)
        except Exception as e:  # noqa: BLE001 - a capture that cannot be planned fails alone
            fail(row, e)
            continue
        if job is None:
            skipped.append((row.patient, row.name))
        else:
            jobs.append(job)
    seconds = {"plan_s": time.perf_counter() - t_start, "engine_start_s": 0.0, "tasks_s": 0.0}
    done: list[tuple[str, str]] = []
    tasks_run, task_s, task_cpu_s, workers = 0, 0.0, 0.0, {}
    if jobs:
        own = not isinstance(engine, Engine)
        eng = Engine(engine or EngineOptions()) if own else engine
        try:
            if own:
                eng.open()
                seconds["engine_start_s"] = eng.start_s
            workers = eng.workers()
            t0 = time.perf_counter()
            tasks_run, task_s, task_cpu_s = _run_jobs(eng, jobs, options, progress, fail,
                                                      done)
            seconds["tasks_s"] = time.perf_counter() - t0
        finally:
            if own:
                eng.close()
    out.mkdir(parents=True, exist_ok=True)
    errors.sort(key=lambda e: e.line)
    write_csv(out / ERRORS_FILE, ERROR_COLUMNS,
              [(e.patient, e.capture, e.file, e.message) for e in errors])
    t0 = time.perf_counter()
    failed = {(e.patient, e.capture) for e in errors}
    ok_rows = [r for r in study.rows if (r.patient, r.name) not in failed]
    tables = write_study_outputs(out, study, ok_rows, errors, options=options.tables,
                                         force=options.force)
    seconds["tables_s"] = time.perf_counter() - t0
    seconds["total_s"] = time.perf_counter() - t_start
    return BatchResult(out, study, tuple(done), tuple(skipped), tuple(errors), tasks_run,
                       task_s, workers, tables, seconds, task_cpu_s)


def _run_jobs(engine: Engine, jobs: list[_Job], options: BatchOptions, progress, fail,
              done: list) -> tuple[int, float, float]:
    """Submit every task, gather results per capture, write each capture when complete."""
    owner: dict[cf.Future, tuple[_Job, str, int]] = {}
    total = sum(j.n_tasks for j in jobs)
    n_done = 0
    # capture by capture, in the order the scheduler hands them out (a worker gets its next
    # task when it is free): each capture's write overlaps the next captures' tasks
    for job in jobs:
        root = str(job.row.capture)
        for f in job.frames:
            fut = engine.submit(skin_frame, root, job.key, f, options.skin, options.use_rois,
                                options.seed)
            owner[fut] = (job, "skin", f)
            job.pending.add(fut)
            if job.fiducials:
                fut = engine.submit(fiducial_frame, root, job.key, f, options.fiducials)
                owner[fut] = (job, "fiducials", f)
                job.pending.add(fut)
    pending = set(owner)
    failed: set[int] = set()
    tasks_run, task_s, task_cpu_s = 0, 0.0, 0.0
    if progress is not None:
        progress(0, total)
    while pending:
        finished, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
        for fut in finished:
            pending.discard(fut)
            if fut not in owner:  # a task of a capture that failed earlier in this round
                continue
            job, kind, frame = owner.pop(fut)
            job.pending.discard(fut)
            n_done += 1
            if id(job) in failed:
                continue
            try:
                res = fut.result()
            except Exception as e:  # noqa: BLE001 - any failure of a task fails its capture
                failed.add(id(job))
                fail(job.row, e)
                for other in job.pending:  # the capture's other tasks: not needed any more
                    other.cancel()
                    pending.discard(other)
                    owner.pop(other, None)
                    n_done += 1
                job.pending.clear()
                continue
            tasks_run += 1
            task_s += res.info.compute_s
            task_cpu_s += res.info.cpu_s
            (job.skin if kind == "skin" else job.fid)[frame] = res.value
            job.tasks.append({"frame": frame, "kind": kind, **res.info.to_json()})
            if not job.pending:
                try:
                    _write(job, options, engine)
                    done.append((job.row.patient, job.row.name))
                except Exception as e:  # noqa: BLE001 - e.g. a full disk: this capture fails
                    failed.add(id(job))
                    fail(job.row, e)
                job.skin.clear()
                job.fid.clear()
        if progress is not None:
            progress(n_done, total)
    return tasks_run, task_s, task_cpu_s

