"""Re-run a thesis' evaluation on opticnav's phantoms and tabulate it beside the thesis.

  opticnav experiment markers OUT [--quick] [--seed N] [--jobs 2 | --scheduler ADDRESS]

markers: the stereo-webcam ArUco thesis (two 1080p webcams 123 mm apart, OpenCV
ArUco, RGB/HSV/HLS inRange masks, XY platform square, robot arm circle). Sweeps
marker size x distance (grey card, XY platform) and colour space x marker size
(colour card, square and circle) x corner refinement (OpenCV subpix as the
thesis, opticnav's edge fit) x rig (true, calibrated by opticnav from the
phantom's chessboard views); renders are reused when OUT already holds them.

Writes OUT/tables.md, tables.json, tables.csv (the thesis' Tables 5.1-5.5, opticnav
beside the thesis' published figures, 'n/a' where the thesis gives none),
OUT/plots/*.png, OUT/records.json, and the renders and tracks of every cell.
--quick: one size and distance, few frames (about 2 minutes on 2 cores). The full
run takes about 15-30 minutes on 2 cores. The tasks run on Dask (as `opticnav batch`):
--jobs N local worker processes (1: in this process), or --scheduler tcp://HOST:PORT on an
existing cluster whose workers have opticnav and see OUT at the same absolute path.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from opticnav.errors import InputError


def _numbers(text: str, field: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"expected numbers a,b,..., got {text!r}", field=field) from None
    if not vals:
        raise InputError(f"expected numbers a,b,..., got {text!r}", field=field)
    return vals


def _names(text: str) -> tuple[str, ...]:
    return tuple(x.strip().lower() for x in text.split(",") if x.strip())


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    m = sub.add_parser("markers", help="the stereo-webcam ArUco thesis (Tables 5.1-5.5)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    m.add_argument("out", type=Path, metavar="OUT", help="output folder (new, empty or ours)")
    m.add_argument("--quick", action="store_true",
                   help="small sweep: 30 mm at 600 mm, few frames (< 2 min)")
    m.add_argument("--seed", type=int, default=0, help="phantom seed (the rig; default 0)")
    where = m.add_mutually_exclusive_group()
    where.add_argument("--jobs", type=int, default=None,
                       help="local worker processes (default: min(2, CPUs); 1: inline)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run the tasks on an existing Dask cluster (tcp://HOST:PORT)")
    m.add_argument("--sizes", metavar="MM,...",
                   help="marker sizes, mm, in [15, 40] (default 15,20,30,40)")
    m.add_argument("--distances", metavar="MM,...",
                   help="distances, mm, in [500, 700] (default 500,600,700)")
    m.add_argument("--trajectories", metavar="NAME,...", help="square,circle (default both)")
    m.add_argument("--colour-spaces", metavar="NAME,...",
                   help="rgb,hsv,hls (default all; 'none': no colour renders)")
    m.add_argument("--refinements", metavar="NAME,...", help="subpix,edge (default both)")
    m.add_argument("--square-samples-per-side", type=int, metavar="K",
                   help="square frames every side / K mm (default 4; quick 1)")
    m.add_argument("--circle-frames", type=int, metavar="N",
                   help="frames round the circle (default 24; quick 6)")
    m.add_argument("--calib-views", type=int, metavar="N",
                   help="chessboard views of the calibration (default 16; quick 10)")
    m.add_argument("--no-calibrate", action="store_true",
                   help="track with the true rig only")
    m.add_argument("--render-scale", type=float, metavar="S",
                   help="render a scaled-down rig (tests; default 1 = 1080p)")
    m.add_argument("--no-progress", action="store_true", help="no progress bar / log lines")


def options_from_args(args):
    """``ExperimentOptions`` from the parsed arguments (``InputError`` on bad values)."""
    from opticnav.evaluation.experiment.runner import default_jobs
    from opticnav.evaluation.experiment.spec import ExperimentOptions

    fields: dict = {"seed": args.seed,
                    "jobs": default_jobs() if args.jobs is None else args.jobs,
                    "calibrate": not args.no_calibrate}
    if args.sizes is not None:
        fields["marker_sizes_mm"] = _numbers(args.sizes, "sizes")
    if args.distances is not None:
        fields["distances_mm"] = _numbers(args.distances, "distances")
    if args.trajectories is not None:
        fields["trajectories"] = _names(args.trajectories)
    if args.colour_spaces is not None:
        sp = _names(args.colour_spaces)
        fields["colour_spaces"] = () if sp == ("none",) else sp
    if args.refinements is not None:
        fields["refinements"] = _names(args.refinements)
    for name in ("square_samples_per_side", "circle_frames", "calib_views", "render_scale"):
        if getattr(args, name) is not None:
            fields[name] = getattr(args, name)
    try:
        return ExperimentOptions.quick(**fields) if args.quick else ExperimentOptions(**fields)
    except ValueError as e:
        msg = str(e)
        name = msg.split(":")[0].removeprefix("ExperimentOptions.")
        raise InputError(msg.partition(": ")[2] or msg,
                         field=name.replace("_", "-")) from None


def run(args) -> int:
    from opticnav.evaluation.experiment.runner import progress_printer, run_experiment

    options = options_from_args(args)
    on_event = None
    progress = None
    if not args.no_progress:
        if sys.stderr.isatty():
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                TextColumn("{task.completed}/{task.total}"),
                                TimeElapsedColumn(), transient=True)
            progress.start()
            task = progress.add_task("markers experiment", total=None)

            def on_event(msg, done, total):
                progress.update(task, completed=done, total=total,
                                description=msg[:60])
        else:
            on_event = progress_printer()
    if args.scheduler is not None:
        from opticnav.evaluation.engine import EngineOptions

        try:
            EngineOptions(scheduler=args.scheduler)
        except ValueError as e:
            raise InputError(str(e).partition(": ")[2], field="--scheduler") from None
    try:
        result = run_experiment(args.out, options, on_event=on_event,
                                scheduler=args.scheduler)
    finally:
        if progress is not None:
            progress.stop()
    print((Path(args.out) / "tables.md").read_text(encoding="utf-8"))
    print(f"wrote {Path(args.out) / 'tables.md'}, tables.json, tables.csv and "
          f"{len(list((Path(args.out) / 'plots').glob('*.png')))} plots "
          f"({result.seconds['wall_s']:.0f} s)")
    return 0
