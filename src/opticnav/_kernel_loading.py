"""numba's start-up on a thread: a whole run (``opticnav skin``, ``opticnav markers``) imports
numba, builds its compiler target and loads its kernels from the on-disk cache (~1 s of CPU
in all, which holds the GIL) while its main thread decodes images and runs OpenCV (which
release it).

``load_in_background(key, load)`` runs ``load()`` on a daemon thread once per process per
``key``; ``wait_for(key)`` joins it. A caller that runs parallel kernels joins first: numba's
workqueue threading layer does not allow two threads in parallel kernels at once. A failure
of ``load`` is dropped: the real call fails in place, with its real error.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

_THREADS: dict[str, threading.Thread] = {}
_LOCK = threading.Lock()


def load_in_background(key: str, load: Callable[[], None]) -> None:
    """Start ``load()`` on a thread, unless one was started for ``key`` in this process."""
    with _LOCK:
        if key not in _THREADS:
            t = threading.Thread(target=_quietly, args=(load,), name=f"opticnav-{key}",
                                 daemon=True)
            _THREADS[key] = t
            t.start()


def _quietly(load: Callable[[], None]) -> None:
    try:
        load()
    except Exception:  # noqa: BLE001 -- a real failure shows at the real call, in place
        pass


def wait_for(key: str) -> None:
    """Join the thread started for ``key``, if any."""
    t = _THREADS.get(key)
    if t is not None:
        t.join()
