"""The numba kernels are compiled once per machine, not once per run.

A command's second run must not pay numba's compilation again (issue 10.2): every kernel
module's dispatchers are built with ``cache=True``. That a second process then loads the
kernels from the on-disk cache (no recompilation) is checked by ``benchmarks/bench_cli.py``
(part 3: two processes on a private ``NUMBA_CACHE_DIR``), since a cold compile takes tens
of seconds.
"""

from __future__ import annotations

import importlib
from pathlib import Path

SRC = Path(__file__).resolve().parents[2] / "src" / "opticnav"
KERNEL_MODULES = sorted(
    ".".join(("opticnav",) + p.relative_to(SRC).with_suffix("").parts)
    for p in SRC.rglob("_*_kernels.py"))



def test_every_kernel_module_caches_its_dispatchers():
    from numba.core.caching import NullCache
    from numba.core.registry import CPUDispatcher

    assert KERNEL_MODULES, "no kernel modules found"
    uncached = []
    for name in KERNEL_MODULES:
        module = importlib.import_module(name)
        for attr, f in vars(module).items():
            if isinstance(f, CPUDispatcher) and f.__module__ == name:
                if f._cache is None or isinstance(f._cache, NullCache):
                    uncached.append(f"{name}.{attr}")
    assert uncached == []
