"""Re-analyse a whole study on Dask: the skin analysis of every capture, the study tables.

  opticnav batch STUDY.csv --out OUT [--scheduler tcp://HOST:PORT | --workers N]
                 [--detector surf|mser|both] [--force] [skin options as `opticnav skin`]

STUDY.csv: one row per capture, columns patient,capture (optional: region, gt = a phantom's
gt folder, further columns carried into the tables); paths relative to the study file or
absolute. One task per (capture, frame), run by a Dask LocalCluster sized to this machine
(--workers N: N worker processes) or by the workers of an existing cluster (--scheduler;
they need opticnav installed and the captures at the same paths).

Writes, per capture, OUT/<patient>/<capture folder name>/: features.csv and summary.json
(what `opticnav skin CAPTURE` writes), where the gt lists markers fiducials.csv,
fiducials_all.csv, fiducials_summary.json and compare.json (`opticnav fiducials`,
`opticnav compare`), and batch.json (fingerprint of inputs and options, the worker of every
task). At the top of OUT: study_tables.csv/.json (per patient and detector: n, mean, std,
rms, min, q1, median, q3, max of the triangulation error, inliers, area, features/cm²),
study_tests.csv (MSER vs SURF Welch t-test and F-test), report.html (box plots per patient,
time per patient and stage) and errors.csv (patient, capture, file, message).

A re-run skips the captures whose results were made with the same inputs and options
(--force redoes them). A missing or corrupt capture is printed and listed in errors.csv;
the others complete. Exit code 0: all captures done; 1: some failed; 2: malformed study
file or arguments.
"""

from __future__ import annotations

import argparse
import sys

from opticnav.cli.skin import add_pipeline_arguments, pipeline_options
from opticnav.errors import InputError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("study", metavar="STUDY.csv", help="the study file")
    parser.add_argument("--out", required=True, metavar="OUT", help="output folder")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on an existing Dask cluster (tcp://HOST:PORT)")
    where.add_argument("--workers", type=int, metavar="N",
                       help="local worker processes (default: one per CPU)")
    parser.add_argument("--force", action="store_true",
                        help="redo captures whose results are up to date")
    add_pipeline_arguments(parser)
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bar, no tables printed")


def run(args: argparse.Namespace) -> int:
    from opticnav.evaluation.batch.runner import BatchOptions, run_batch
    from opticnav.evaluation.engine import EngineOptions

    try:
        engine = EngineOptions(scheduler=args.scheduler, workers=args.workers)
        options = BatchOptions(skin=pipeline_options(args), seed=args.seed,
                               use_rois=not args.no_rois, force=args.force)
    except ValueError as e:
        name = str(e).split(":")[0].rsplit(".", 1)[-1]
        raise InputError(str(e).partition(": ")[2] or str(e),
                         field=f"--{name.replace('_', '-')}") from None

    prog = None

    def on_error(err):
        msg = f"opticnav batch: failed: {err}"
        if prog is None:
            print(msg, file=sys.stderr, flush=True)
        else:  # above the progress bar
            prog.console.print(msg, style="red", highlight=False, markup=False)

    if args.quiet:
        result = run_batch(args.study, args.out, options=options, engine=engine,
                           on_error=on_error)
    else:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        with Progress("[progress.description]{task.description}", BarColumn(),
                      MofNCompleteColumn(), TimeRemainingColumn(), transient=True,
                      console=Console(stderr=True)) as prog:
            bar = prog.add_task("batch: tasks", total=None)
            result = run_batch(
                args.study, args.out, options=options, engine=engine, on_error=on_error,
                progress=lambda done, total: prog.update(bar, completed=done, total=total))
        prog = None
    if not args.quiet and result.tables is not None:
        from opticnav.cli.report import print_tables

        print_tables(result.tables, label="patient")
    s = result.seconds
    workers = len(result.workers)
    print(f"{len(result.study.rows)} capture(s): {len(result.done)} done, "
          f"{len(result.skipped)} up to date, {len(result.errors)} failed; "
          f"{result.tasks_run} task(s) on {workers} worker(s) in {s['tasks_s']:.1f} s "
          f"(engine start {s['engine_start_s']:.1f} s, total {s['total_s']:.1f} s) -> "
          f"{result.out_dir}")
    return 0 if result.ok else 1
