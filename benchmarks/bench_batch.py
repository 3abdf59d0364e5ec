"""Benchmark: ``opticnav batch`` on 1 and 2 local Dask workers, and a projection of a study.

``python -m benchmarks.bench_batch [--frames 4] [--scale 0.5] [--rounds 2] [--no-full-frame]``.
A small study (2 skin phantoms x ``--frames`` frames at ``--scale`` image size, both
detectors, default pipeline options) runs on a LocalCluster of 1 worker and one of 2
workers, alternating, ``--rounds`` times each after a warm-up run on each cluster (numba
kernels loaded in every worker); ``--force`` every time, so every run does all the tasks.

* speedup = median wall time of the tasks on 1 worker / on 2 workers (target >= 1.8x);
* scheduling overhead per task, on 1 worker: (wall time of the tasks - sum of the tasks'
  compute times) / tasks, relative to the mean compute time of a task (target <= 5 %);
  it holds everything that is not the task's own work: scheduling, transfer of the
  results, gathering and writing each capture's files on the client.

"Wall time of the tasks" is ``run_batch``'s ``tasks_s``: from the first task submitted to
the last capture's folder written (it includes that write, which nothing overlaps; not the
study's plan, the engine's start, nor the study tables and report.html, which are timed
apart and printed). A task's compute time is its wall time inside the worker (the frame's
pipeline and the formatting of its rows of features.csv).

Load-robust figures are printed too, from the CPU time of the thread that ran each task: the
mean task CPU time on 1 and on 2 workers (their ratio is how much two workers slow each
other down: shared memory bandwidth and caches, the client and scheduler on the same cores)
and the speedup these CPU times would allow on 2 idle cores, 2 x CPU(1 worker) / CPU(2
workers), which bounds what a quiet run can show.

Then (unless ``--no-full-frame``) the time of one task at full resolution (4 x 2592 x 1920,
one numba thread as in a worker; wall and CPU time, best of 3) and the projected wall time of
an 8-patient x 100-frame study on N workers: ceil(800 / N) x task CPU time x slow-down of
workers side by side (the 2-worker CPU ratio above; N > 1) x (1 + overhead) + engine start. The CPU
time stands for the wall time of the task on a core of its own, which a loaded machine does
not show; the serial end of a study (the last capture's write, the study tables and report)
is left out: seconds against minutes.
The load average of the machine is printed: the figures mean little on a busy machine.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from opticnav.evaluation.batch.runner import BatchOptions, run_batch
from opticnav.evaluation.engine import Engine, EngineOptions
from opticnav.phantom.skin import SkinPhantomOptions, make_skin_phantom

TARGET_SPEEDUP = 1.8
TARGET_OVERHEAD = 0.05
STUDY_PATIENTS, STUDY_FRAMES = 8, 100


def _load() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg()) + \
        f" on {os.cpu_count()} CPUs"


def _study(root: Path, frames: int, scale: float) -> Path:
    rows = []
    for k, seed in enumerate((31, 32)):
        ph = root / f"ph{seed}"
        make_skin_phantom(ph, seed=seed, options=SkinPhantomOptions(
            n_frames=frames, image_scale=scale, supersample=1, workers=2))
        rows.append(f"P{k + 1},{ph / 'capture'}")
    study = root / "study.csv"
    study.write_text("patient,capture\n" + "\n".join(rows) + "\n")
    return study


def _full_frame_task_s(root: Path) -> tuple[float, float]:
    """One full-resolution frame through the skin pipeline as a worker runs it (one numba
    and OpenCV thread; best of 3, the first one loading the kernels): (wall, CPU) s."""
    import cv2
    import numba

    from opticnav.evaluation.batch.tasks import skin_frame
    from opticnav.skin.pipeline import SkinOptions

    ph = root / "full"
    t0 = time.perf_counter()
    make_skin_phantom(ph, seed=33, options=SkinPhantomOptions(supersample=1, workers=2))
    print(f"rendered a full-size frame in {time.perf_counter() - t0:.1f} s")
    cv_threads = cv2.getNumThreads()
    numba.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        best, best_cpu = math.inf, math.inf
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.thread_time()
            skin_frame(str(ph / "capture"), "bench", 0, SkinOptions(), True, 0)
            best = min(best, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.thread_time() - c0)
    finally:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        cv2.setNumThreads(cv_threads)
    return best, best_cpu


def run(frames: int, scale: float, rounds: int, full_frame: bool) -> int:
    print(_load())
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        study = _study(root, frames, scale)
        print(f"study: 2 captures x {frames} frames at scale {scale} "
              f"({time.perf_counter() - t0:.1f} s to render)")
        options = BatchOptions(force=True)
        walls: dict[int, list[float]] = {1: [], 2: []}
        computes: dict[int, list[float]] = {1: [], 2: []}
        cpus: dict[int, list[float]] = {1: [], 2: []}
        tables: dict[int, list[float]] = {1: [], 2: []}
        starts = {}
        with Engine(EngineOptions(workers=1)) as e1, Engine(EngineOptions(workers=2)) as e2:
            engines = {1: e1, 2: e2}
            starts = {n: e.start_s for n, e in engines.items()}
            for n, e in engines.items():  # warm-up: numba kernels loaded in every worker
                run_batch(study, root / f"out{n}", options=options, engine=e)
            n_tasks = 0
            for _ in range(rounds):
                for n, e in engines.items():
                    r = run_batch(study, root / f"out{n}", options=options, engine=e)
                    assert r.ok and r.tasks_run == 2 * frames, r.errors
                    n_tasks = r.tasks_run
                    walls[n].append(r.seconds["tasks_s"])
                    computes[n].append(r.task_s)
                    cpus[n].append(r.task_cpu_s)
                    tables[n].append(r.seconds["tables_s"])
                    print(f"  {n} worker(s): {r.seconds['tasks_s']:.2f} s wall for "
                          f"{r.tasks_run} tasks, {r.task_s:.2f} s of compute "
                          f"({r.task_cpu_s:.2f} s CPU); tables and report "
                          f"{r.seconds['tables_s']:.2f} s", flush=True)
        w1, w2 = statistics.median(walls[1]), statistics.median(walls[2])
        c1 = statistics.median(computes[1])
        task_s = c1 / n_tasks
        speedup = w1 / w2
        overhead = (w1 - c1) / n_tasks
        ratio = overhead / task_s
        over2 = (2 * w2 - statistics.median(computes[2])) / n_tasks
        failed = 0
        ok = speedup >= TARGET_SPEEDUP
        failed += not ok
        print(f"\nspeedup 1 -> 2 workers: {speedup:.2f}x (target >= {TARGET_SPEEDUP}x: "
              f"{'PASS' if ok else 'MISSED'})")
        ok = ratio <= TARGET_OVERHEAD
        failed += not ok
        print(f"overhead per task on 1 worker: {overhead * 1000:.0f} ms = {100 * ratio:.1f} % "
              f"of the mean task time {task_s:.2f} s (target <= {100 * TARGET_OVERHEAD:.0f} "
              f"%: {'PASS' if ok else 'MISSED'})")
        print(f"idle + overhead per task on 2 workers: {over2 * 1000:.0f} ms "
              f"({100 * over2 / task_s:.1f} %)")
        cpu1, cpu2 = (statistics.median(cpus[n]) / n_tasks for n in (1, 2))
        print(f"task CPU time: {cpu1:.3f} s on 1 worker, {cpu2:.3f} s on 2 workers "
              f"(x{cpu2 / cpu1:.3f}); speedup these allow on 2 idle cores: "
              f"{2 * cpu1 / cpu2:.2f}x")
        print(f"engine start: {starts[1]:.1f} s (1 worker), {starts[2]:.1f} s (2 workers); "
              f"study tables and report.html (not in the wall time above): "
              f"{statistics.median(tables[1] + tables[2]):.2f} s")
        if full_frame:
            t_wall, t_cpu = _full_frame_task_s(root)
            slow = max(1.0, cpu2 / cpu1)
            t_full = t_cpu * slow
            n = STUDY_PATIENTS * STUDY_FRAMES
            print(f"\none full-resolution frame task: {t_wall:.2f} s wall, {t_cpu:.2f} s CPU "
                  f"(one numba and OpenCV thread); x{slow:.3f} side by side: {t_full:.2f} s")
            print(f"projected wall time of a {STUDY_PATIENTS}-patient x {STUDY_FRAMES}-frame "
                  f"study ({n} tasks, both detectors, no fiducials):")
            for workers in (1, 2, 4, 8, 16, 32, 64):
                t = t_full if workers > 1 else t_cpu
                wall = math.ceil(n / workers) * t * (1 + ratio) + starts[2]
                print(f"  {workers:3d} workers: {wall / 60:7.1f} min")
        print(_load())
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-full-frame", action="store_true")
    a = ap.parse_args([] if argv is None else argv)
    return run(a.frames, a.scale, a.rounds, not a.no_full_frame)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
