"""Runs the sweep: schedules the render, calibration and tracking tasks and writes the outputs
(the package docstring, ``opticnav.evaluation.experiment``, describes the sweep)."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.evaluation.engine import Engine, EngineOptions
from opticnav.evaluation.experiment.calibration_task import calibrate_task, calibration_summary
from opticnav.evaluation.experiment.plots import write_plots
from opticnav.evaluation.experiment.render_task import render_task
from opticnav.evaluation.experiment.spec import (
    THESIS,
    ExperimentOptions,
    TrackSpec,
    calibration_spec,
    plan_renders,
    plan_tracks,
)
from opticnav.evaluation.experiment.tables import build_tables, make_record, write_outputs
from opticnav.evaluation.experiment.tracking_task import track_task
from opticnav.io.atomic import write_json


@dataclass(frozen=True)
class ExperimentResult:
    out_dir: Path
    options: ExperimentOptions
    records: list
    tables: dict
    calibration: dict
    seconds: dict


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a directory", path=out)
    if out.is_dir() and any(out.iterdir()) and not (out / "experiment.json").is_file():
        raise InputError("is not empty and holds no experiment.json (not an experiment "
                         "folder); give a new or empty OUT", path=out)


def engine_options(options: ExperimentOptions, scheduler: str | None = None
                   ) -> EngineOptions:
    """The sweep's engine: ``scheduler``'s cluster if given, else ``options.jobs`` local
    worker processes (Dask), or inline in this process for one job."""
    if scheduler is not None:
        return EngineOptions(scheduler=scheduler)
    if options.jobs == 1:
        return EngineOptions(inline=True)
    return EngineOptions(workers=options.jobs)


def run_experiment(out_dir: str | Path, options: ExperimentOptions, *,
                   on_event: Callable[[str, int, int], None] | None = None,
                   scheduler: str | None = None) -> ExperimentResult:
    """Run the sweep into ``out_dir``; ``on_event(message, done, total)`` reports progress.

    The tasks run on ``evaluation.engine`` (``engine_options``); with ``scheduler``
    (``tcp://HOST:PORT``) on that cluster, whose workers must see ``out_dir`` at the same
    (absolute) path: they write the renders and tracks there."""
    out = Path(out_dir)
    if scheduler is not None:
        out = out.absolute()
    _check_out(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "experiment.json", {"kind": "markers", "options": options.to_json(),
                                         "thesis": THESIS})
    t_start = time.perf_counter()
    renders = plan_renders(options)
    by_key = {r.key: r for r in renders}
    tracks = {r.key: plan_tracks(r, options) for r in renders}
    calib = calibration_spec(options) if options.calibrate else None
    total = len(renders) + sum(len(t) for t in tracks.values()) + (2 if calib else 0)
    n_done = 0

    def event(msg):
        if on_event is not None:
            on_event(msg, n_done, total)

    engine = Engine(engine_options(options, scheduler))
    pending: dict[Future, tuple] = {}
    render_done: dict[str, dict] = {}
    calib_state: dict = {}
    records: list[dict] = []
    waiting_tracks: list[TrackSpec] = []
    timings = {"render_s": 0.0, "track_s": 0.0, "calibrate_s": 0.0}
    true_rig = None

    def submit_render(spec, calib_views):
        d = out / "renders" / spec.key
        f = engine.submit(render_task, spec, options, str(d), calib_views)
        pending[f] = ("render", spec)

    def submit_track(t: TrackSpec):
        spec = by_key[t.render]
        rig_path = (true_rig if t.rig == "true" else
                    str(out / "calibration" / "rig.yaml"))
        bounds = render_done[t.render]["thresholds"].get(t.colour_space)
        f = engine.submit(track_task, t, str(out / "renders" / t.render), rig_path,
                          spec.marker_mm, spec.trajectory, bounds,
                          str(out / "tracks" / t.render / t.key))
        pending[f] = ("track", t)

    def release_tracks():
        for t in list(waiting_tracks):
            if t.render not in render_done:
                continue
            if t.rig == "calibrated" and "rc" not in calib_state:
                continue
            waiting_tracks.remove(t)
            if t.rig == "calibrated" and calib_state["rc"] != 0:
                records.append(make_record(t, by_key[t.render], None,
                                       note="calibration failed"))
                continue
            submit_track(t)

    try:
        engine.open()
        if calib is not None:
            submit_render(calib, options.calib_views)
        for spec in renders:
            submit_render(spec, 0)
        while pending:
            done_set, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for f in done_set:
                kind, what = pending.pop(f)
                result = f.result().value  # a worker's exception ends the run
                n_done += 1
                if kind == "render":
                    timings["render_s"] += 0.0 if result["reused"] else result["render_s"]
                    rig_file = out / "renders" / what.key / "gt" / "rig_true.yaml"
                    if true_rig is None:
                        true_rig = str(rig_file)
                    _check_same_rig(rig_file, Path(true_rig))
                    if what.key == "calib":
                        ident = {"render": result["identity"], "corner_refine": "xfit"}
                        cf = engine.submit(calibrate_task, str(out / "renders" / "calib"),
                                           str(out / "calibration"), ident)
                        pending[cf] = ("calibrate", None)
                        event("rendered the calibration recording"
                              + (" (reused)" if result["reused"] else ""))
                        continue
                    render_done[what.key] = result
                    waiting_tracks.extend(tracks[what.key])
                    event(f"rendered {what.key}" + (" (reused)" if result["reused"] else ""))
                elif kind == "calibrate":
                    calib_state.update(result)
                    timings["calibrate_s"] += result.get("calibrate_s", 0.0)
                    event("calibrated the rig" if result["rc"] == 0 else
                          f"calibration failed: {result['stderr']}")
                else:
                    timings["track_s"] += result["track_s"]
                    records.append(make_record(what, by_key[what.render], result["evaluation"]))
                    event(f"tracked {what.render} {what.key}")
                release_tracks()
    finally:
        engine.close()  # cancels what is left after an exception

    records.sort(key=lambda r: (r["render"], r["rig"], r["refine"], r["colour_space"]))
    tables = build_tables(records, options)
    calibration = calibration_summary(calib_state, out)
    seconds = {**timings, "wall_s": time.perf_counter() - t_start}
    write_outputs(out, options, records, tables, calibration, seconds,
                  {k: v.get("thresholds", {}) for k, v in render_done.items()})
    write_plots(out, options, records)
    return ExperimentResult(out, options, records, tables, calibration, seconds)


def _check_same_rig(a: Path, b: Path) -> None:
    """Every render of one seed must have the same rig (the calibration relies on it)."""
    if a == b:
        return
    from opticnav.geometry.rig import load_rig

    ra, rb = load_rig(a), load_rig(b)
    for ca, cb in zip(ra.cameras, rb.cameras, strict=True):
        if not (ca.name == cb.name and np.allclose(ca.K, cb.K) and np.allclose(ca.dist, cb.dist)
                and np.allclose(ca.cam_from_world.R, cb.cam_from_world.R)
                and np.allclose(ca.cam_from_world.t, cb.cam_from_world.t)):
            raise RuntimeError(f"{a} and {b}: renders of one seed have different rigs")


def default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def progress_printer(stream=sys.stderr) -> Callable[[str, int, int], None]:
    """An ``on_event`` that prints one line per finished task (for logs)."""
    t0 = time.perf_counter()

    def on_event(msg, done, total):
        print(f"[{time.perf_counter() - t0:7.1f} s] {done}/{total} {msg}", file=stream,
              flush=True)
    return on_event

