"""opticnav: low-cost optical tracking for surgical navigation.

Two methods, one geometry core:

* markerless skin-feature localization (MSER and SURF features, scan-line stereo
  matching over every camera pair, MSAC surface fit, skin area), and
* stereo webcam ArUco marker tracking (checkerboard calibration, 6-DoF poses,
  the thesis' evaluation).

Units are millimetres and pixels; conventions are in ``docs/conventions.md``.
"""

import os as _os

# numba's parallel kernels run on its built-in "workqueue" threading layer: GNU OpenMP
# (numba's default where present) does not survive fork(), which process pools use.
# opticnav never calls numba kernels from several Python threads at once.
_os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

__version__ = "0.1.0"
