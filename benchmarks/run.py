"""Run every benchmark (``benchmarks/bench_*.py``): ``make bench``.

Speed is measured as ratios against a baseline run side by side in the same
process (OpenCV SIFT, plain ArucoDetector), so the figures hold on any machine.
``python -m benchmarks.run [NAME ...]`` runs only the named ones (e.g. ``surf``).
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    here = Path(__file__).parent
    names = sorted(m.name for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))
    if argv:
        names = [n for n in names if n.removeprefix("bench_") in argv or n in argv]
    failed = []
    for name in names:
        print(f"\n=== {name} " + "=" * (60 - len(name)), flush=True)
        t0 = time.perf_counter()
        mod = importlib.import_module(f"benchmarks.{name}")
        rc = mod.main()
        print(f"--- {name}: {time.perf_counter() - t0:.1f} s", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print(f"benchmarks whose targets were missed: {failed}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
