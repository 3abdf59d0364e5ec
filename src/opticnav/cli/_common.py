"""Command-line arguments that several sub-commands share (one definition each)."""

from __future__ import annotations

import argparse


def add_marker_arguments(parser: argparse.ArgumentParser, *, method: bool = True) -> None:
    """--dictionary, --marker-length-mm, --refine (and --method): the ArUco detector."""
    from opticnav.markers.aruco import REFINE_METHODS
    from opticnav.markers.tracking import METHODS

    parser.add_argument("--dictionary", default="DICT_4X4_50",
                        help="ArUco dictionary name (default DICT_4X4_50)")
    parser.add_argument("--marker-length-mm", type=float, default=30.0,
                        help="side of the marker's black square, mm (default 30)")
    parser.add_argument("--refine", default="edge", choices=REFINE_METHODS,
                        help="corner refinement (default edge)")
    if method:
        parser.add_argument("--method", default="refine", choices=METHODS,
                            help="pose method (default refine)")
