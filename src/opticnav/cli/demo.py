"""Run opticnav end to end on freshly rendered phantoms and print the results.

  opticnav demo [--out DIR] [--seed N] [--quick]

1. skin: renders a 4-camera 2592x1920 skin phantom (moles, pigment spots, adhesive
   markers), runs the markerless pipeline (MSER and SURF), localizes the skin
   markers, compares them with the ground truth and writes the HTML report;
2. markers: renders a stereo-webcam phantom (ArUco marker on the XY-platform
   square, checkerboard views), calibrates the rig from the checkerboard views,
   tracks the marker with that calibration and evaluates against the truth.

Everything goes to DIR (default ``demo_out``), which is replaced.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (replaced)")
    p.add_argument("--seed", type=int, default=2026, help="phantom seed")
    p.add_argument("--quick", action="store_true",
                   help="smaller images and fewer frames (for a smoke run)")


def _step(con, title: str, argv: list[str]) -> float:
    from opticnav.cli.main import main
    from opticnav.errors import InputError

    con.rule(f"[bold]{title}")
    con.print("$ opticnav " + " ".join(argv), style="dim")
    t0 = time.perf_counter()
    rc = main(argv)
    dt = time.perf_counter() - t0
    if rc != 0:
        raise InputError(f"step '{title}' failed with exit code {rc}")
    con.print(f"[green]{title}: {dt:.1f} s")
    return dt


def run(args) -> int:
    from rich.console import Console

    con = Console()
    out: Path = args.out
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    s = str(args.seed)
    skin, mk = out / "skin_phantom", out / "markers_phantom"
    skin_res, mk_res = out / "skin_results", out / "markers_results"
    quick_skin = ["--set", "image_scale=0.5"] if args.quick else []
    # the XY platform's whole square with its diagonals (683 mm at 20 mm/s), sampled at 1 fps
    # so that frames fall on the four corners (the homography of the thesis needs them)
    quick_mk = ["--fps", "1", "--frames", "36",
                "--calib-views", "12" if args.quick else "20"]
    times = {}
    times["skin phantom"] = _step(con, "render the skin phantom",
                                  ["phantom", "skin", str(skin), "--seed", s, "--set", "workers=2",
                                   *quick_skin])
    times["skin pipeline"] = _step(con, "markerless skin features (MSER + SURF)",
                                   ["skin", str(skin / "capture"), "--out", str(skin_res),
                                    "--jobs", "2"])
    times["fiducials"] = _step(con, "optical skin markers",
                               ["fiducials", str(skin / "capture"), "--out", str(skin_res)])
    times["compare"] = _step(con, "skin markers against ground truth (Table 4)",
                             ["compare", str(skin_res / "fiducials.csv"),
                              str(skin / "gt" / "fiducials.csv")])
    times["report"] = _step(con, "HTML report",
                            ["report", str(skin_res), "--gt", str(skin / "gt"),
                             "--capture", str(skin / "capture")])
    times["markers phantom"] = _step(con, "render the stereo webcam phantom",
                                     ["phantom", "markers", str(mk), "--seed", s,
                                      "--trajectory", "square", "--workers", "2", *quick_mk])
    times["calibrate"] = _step(con, "stereo calibration from the checkerboard views",
                               ["calibrate", "--board", "chessboard:9x6:25", str(mk / "calib"),
                                "--out", str(mk_res / "rig.yaml")])
    times["track"] = _step(con, "ArUco tracking with opticnav's calibration",
                           ["markers", str(mk / "capture"), "--rig", str(mk_res / "rig.yaml"),
                            "--dictionary", "DICT_4X4_50", "--marker-length-mm", "30",
                            "--out", str(mk_res)])
    times["evaluate"] = _step(con, "tracking against ground truth",
                              ["evaluate", str(mk_res / "poses.csv"), str(mk / "gt" / "poses.csv"),
                               "--xy-platform", "--out", str(mk_res)])
    con.rule("[bold]done")
    for k, v in times.items():
        con.print(f"{k:>18}: {v:7.1f} s")
    con.print(f"report: {skin_res / 'report.html'}")
    return 0
