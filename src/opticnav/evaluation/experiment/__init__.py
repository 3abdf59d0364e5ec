"""The stereo-webcam ArUco thesis' evaluation, re-run on opticnav's markers phantom.

The thesis (two 1080p webcams 123 mm apart, 500-700 mm from the target, OpenCV
ArUco, colour masks by ``cv2.inRange`` in RGB / HSV / HLS, an XY positioning
platform moving the marker on a square with its diagonals, a robot arm moving it on
an inclined circle, 15-40 mm markers) is repeated here, cell by cell, on rendered
phantoms with exact ground truth, and its Tables 5.1-5.5 are rebuilt with
opticnav's values beside the thesis' published ones (``THESIS``; every other thesis
cell is ``n/a``: no number is made up).

**Renders.** One rig (the phantom's, drawn from ``seed``) films every cell, as one
physical rig would; it is calibrated once by opticnav (``opticnav calibrate``) from a
chessboard recording rendered by the same phantom seed. The renders are

* ``grey-square-m<S>-d<D>``: a grey card on the XY platform, every marker size S x
  every distance D (Table 5.4, error plots);
* ``colour-<trajectory>-m<S>-d<ref>``: a coloured card (and coloured clutter of the
  card's brightness) for every trajectory and marker size at the reference
  distance (Tables 5.1-5.3, 5.5).

**Image conditions** (``conditions``, default ``ideal`` and ``realistic``: the markers
phantom's presets, ``opticnav.phantom.markers_conditions``). Every render, the
calibration recording included, is made under each condition, with the same seed (the
same rig, paths and cards): ``realistic`` films them as a 1080p webcam pair does (MJPEG,
Bayer and demosaicing, auto-exposure and gain, fixed-focus defocus, a 10 ms
rolling-shutter readout) and prints the chessboard bent and off in scale, and the rig is
calibrated per condition from its own recording (board.json keeps the nominal board, as
a user's would). The sweep's exposure (``motion_blur_mm``) holds under both. Every table
has a ``conditions`` column, each realistic row next to its ideal one, and the
``conditions`` table puts the calibration (RMS, focal, principal point and baseline
errors) and the reference cell's tracking (RMSE with and without alignment, rotation
median) of the conditions side by side; the plots have a row of panels per condition.

**Sampling.** Frames sample one whole loop of the path. The square (A B C D A C D B
A, 100 mm side) is sampled every ``side / square_samples_per_side`` mm, so the four
corners A, B, C, D are frames (the thesis' homography uses them); the circle in
``circle_frames`` equal steps. The frame rate is 1 fps and the speed is the step per
frame; the exposure is set so the marker moves ``motion_blur_mm`` during it (0.2 mm
= the platform's 20 mm/s over a 10 ms exposure; at 25 mm steps: 25 mm/s, 8 ms).

**Tracking variants** of every render: corner refinement (OpenCV ``subpix`` as the
thesis, opticnav's ``edge`` fit) x rig (``true``: the phantom's; ``calibrated``:
opticnav's calibration) x colour mask (``none`` = the grey image; on a colour
render also each colour space). The pose method is opticnav's default
(``refine``). The inRange bounds of each colour space are chosen from the card's
pixels (the ring between the white paper and the card's edge, located by the true
marker corners) in ``threshold_frames`` frames spread evenly over the recording,
widened by ``threshold_margin`` (``hue_margin`` for hue) counts: the step the thesis
did by hand, done the same way for every space. (From frame 0 alone, RGB and HSV
lost the card where the inclined circle turns it away from the light: 30 % darker,
79-93 % detection.)

**Measures** (``opticnav.evaluation.poses``): detection percentage, position error
with no alignment, RMSE after the SVD (Kabsch) alignment, and on the square the
thesis' homography error. NB the homography maps the four corner frames exactly, so
those frames have zero error by construction (as in the thesis' method).

Outputs (atomic): ``OUT/tables.md``, ``tables.json``, ``tables.csv`` (one row per
table cell), ``OUT/plots/*.png``, ``OUT/records.json`` (every variant's
evaluation, with its ``conditions``), per render ``OUT/renders/<conditions>/<key>/``
(capture, gt, ``done.json``; the calibration recording is ``<conditions>/calib``) and
per variant ``OUT/tracks/<conditions>/<key>/<rig>-<refine>-<space>/{poses.csv,
evaluation.json}``, ``OUT/calibration/<conditions>/{rig.yaml,calibration_report.json}``.
Renders and the calibrations are reused when ``done.json`` says they were made with the
same settings (the conditions and every parameter of their preset included).
"""
