"""Show a capture's cameras, camera pairs, frames, ROIs and problems.

  opticnav info CAPTURE          a capture folder (or a calibration recording)
  opticnav info path/rig.yaml    a bare rig file

Prints every camera (image size, fx, fy, cx, cy, distortion k1 k2 p1 p2 k3), every
pair's baseline (mm) and convergence angle (deg), the frame count and the ROIs.
Every image is checked (8-bit PNG, decodable, size as in rig.yaml, named after
a rig camera); problems are listed on stderr and the exit code is then 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from opticnav.capture.reader import RIG_FILE, Capture, open_capture, validate
from opticnav.geometry.rig import Rig, load_rig

BOARD_FILE = "board.json"  # marks a calibration recording (no rig.yaml)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", metavar="CAPTURE", help="capture folder or rig.yaml file")
    parser.add_argument("--quick", action="store_true",
                        help="check PNG headers only (size, bit depth), do not decode images")
    parser.add_argument("--max-problems", type=int, default=50, metavar="N",
                        help="list at most N problems (default 50)")


def _console() -> Console:
    out = sys.stdout
    return Console(file=out, width=None if out.isatty() else 120, soft_wrap=False,
                   highlight=False)


def camera_table(rig: Rig) -> Table:
    t = Table(title="Cameras")
    for col in ("camera", "size (px)", "fx", "fy", "cx", "cy", "distortion k1 k2 p1 p2 k3"):
        t.add_column(col, justify="left" if col in ("camera", "size (px)") else "right",
                     overflow="fold")
    for c in rig.cameras:
        K = c.K
        dist = " ".join(f"{v:.4g}" for v in c.dist)
        t.add_row(c.name, f"{c.width}x{c.height}", f"{K[0, 0]:.2f}", f"{K[1, 1]:.2f}",
                  f"{K[0, 2]:.2f}", f"{K[1, 2]:.2f}", dist)
    return t


def pair_table(rig: Rig) -> Table:
    t = Table(title="Camera pairs")
    t.add_column("pair")
    t.add_column("baseline (mm)", justify="right")
    t.add_column("convergence (deg)", justify="right")
    for a, b in rig.pairs():
        t.add_row(f"{a}|{b}", f"{rig.baseline_mm(a, b):.2f}", f"{rig.convergence_deg(a, b):.2f}")
    return t


def capture_table(cap: Capture) -> Table:
    t = Table(title="Capture", show_header=False)
    t.add_column("key")
    t.add_column("value", overflow="fold")
    t.add_row("folder", str(cap.root))
    t.add_row("layout", "frames/ (PNG)" if cap.layout == "frames" else "one video per camera")
    t.add_row("rig", str(cap.root / RIG_FILE) if cap.rig is not None else "none")
    t.add_row("cameras", ", ".join(cap.cameras))
    ids = cap.frame_ids
    span = f" (frames {ids[0]}..{ids[-1]})" if ids else ""
    t.add_row("frame count", f"{len(cap)}{span}")
    return t


def roi_table(cap: Capture) -> Table:
    t = Table(title="ROIs [x, y, w, h] px")
    t.add_column("camera")
    t.add_column("boxes", overflow="fold")
    for cam in cap.cameras:
        boxes = cap.rois.get(cam)
        t.add_row(cam, "; ".join(str(r.as_list()) for r in boxes) if boxes else "whole image")
    return t


def _report_problems(problems: list[str], max_problems: int) -> int:
    if not problems:
        return 0
    for p in problems[:max(0, max_problems)]:
        print(f"opticnav info: problem: {p}", file=sys.stderr)
    more = len(problems) - max(0, max_problems)
    if more > 0:
        print(f"opticnav info: ... and {more} more", file=sys.stderr)
    print(f"opticnav info: error: {len(problems)} problem(s) found", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    path = Path(args.path)
    console = _console()
    if path.is_file():
        rig = load_rig(path)
        console.print(camera_table(rig))
        if len(rig) > 1:
            console.print(pair_table(rig))
        return 0

    problems: list[str] = []
    has_rig = (path / RIG_FILE).is_file()
    if path.is_dir() and not has_rig and not (path / BOARD_FILE).is_file():
        problems.append(f"{path / RIG_FILE}: rig file not found (and no {BOARD_FILE}: "
                        "not a calibration recording)")
    cap = open_capture(path, require_rig=has_rig or not path.is_dir())
    console.print(capture_table(cap))
    if cap.rig is not None:
        console.print(camera_table(cap.rig))
        if len(cap.rig) > 1:
            console.print(pair_table(cap.rig))
    elif (path / BOARD_FILE).is_file():
        console.print(f"calibration recording ({BOARD_FILE}, no {RIG_FILE})")
    console.print(roi_table(cap))
    problems += validate(cap, decode=not args.quick)
    if not problems:
        console.print("no problems found")
    return _report_problems(problems, args.max_problems)
