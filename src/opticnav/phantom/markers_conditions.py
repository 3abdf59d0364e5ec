"""Named image conditions of the markers phantom: ``ideal`` and ``realistic``.

``markers_options("realistic", n_frames=...)`` gives the ``MarkersPhantomOptions`` of a
preset with fields over it; ``options_with_overrides`` also switches single webcam
conditions (what ``opticnav phantom markers`` offers as options). Every parameter of
the preset used is written to ``gt/phantom.json`` by the phantom.
"""

from __future__ import annotations

import dataclasses

from opticnav.phantom.auto_exposure import AutoExposure
from opticnav.phantom.defocus import ThinLens
from opticnav.phantom.markers import CONDITIONS, FULL_SIZE, MarkersPhantomOptions
from opticnav.phantom.webcam import WebcamOptions


def markers_options(conditions: str, **fields) -> MarkersPhantomOptions:
    """The options of the named preset (``conditions_preset``), then ``fields`` over them."""
    return MarkersPhantomOptions(**{**conditions_preset(conditions), **fields})


def options_with_overrides(conditions: str, *, jpeg_quality: int | None = None,
                           bayer: str | None = None, focus_mm: float | None = None,
                           auto_exposure: bool = True, **fields) -> MarkersPhantomOptions:
    """The preset ``conditions``, then single webcam conditions and fields over it.

    ``jpeg_quality`` 0 turns MJPEG off, ``bayer`` ``"none"`` the colour filter,
    ``focus_mm`` 0 the defocus (another value keeps the preset's lens, or the default
    ``ThinLens``, focused there); ``auto_exposure=False`` fixes exposure and gain. None
    keeps the preset's.
    """
    base = markers_options(conditions)
    webcam = base.webcam
    if jpeg_quality is not None:
        webcam = dataclasses.replace(webcam, jpeg_quality=jpeg_quality)
    if bayer is not None:
        webcam = dataclasses.replace(webcam, bayer=None if bayer == "none" else bayer)
    if focus_mm is not None:
        lens = None if focus_mm == 0 else dataclasses.replace(webcam.lens or ThinLens(),
                                                               focus_mm=focus_mm)
        webcam = dataclasses.replace(webcam, lens=lens)
    if not auto_exposure:
        webcam = dataclasses.replace(webcam, auto_exposure=None)
    return dataclasses.replace(base, webcam=webcam, **fields)


def conditions_preset(name: str) -> dict:
    """Fields of ``MarkersPhantomOptions`` for the named conditions.

    ``ideal``: the defaults (global shutter, no compression, grey sensor without colour
    filter, everything in focus, fixed exposure, a flat board printed at scale).

    ``realistic``: a 1080p30 USB webcam pair indoors, filming a printed board:

    * MJPEG at quality 80, 4:2:0 (the real MJPEG webcam clip in ``../shared/data``,
      SciKit-Surgery's ``output.avi``, streams 4:2:0 with quantizers as coarse as IJG
      quality 79's, ``compression.estimate_jpeg_quality``);
    * an RGGB Bayer sensor (B and R 0.55 and 0.7 of G's sensitivity), 10-bit ADC,
      edge-aware demosaicing, white balance and a 2.2 tone curve (sRGB-like);
    * auto-exposure under a room light varying by +-15 % over 2-10 s: the exposure
      pinned at 16 ms (the motion-blur budget), analog gain about 2.5 (x 2.5 shot
      noise variance at the ideal's brightness), cameras' gains 8 % apart;
    * a fixed-focus lens, f = 3.7 mm at f/2.0, focused at 650 mm (circle of
      confusion 1.2 px at 450 mm, 0.5 px at 800 mm for f_px = 1400);
    * a rolling shutter of 10 ms readout (9.26 us per row of 1080);
    * the board bent into a 0.5 mm bowl (at its outer inner corners), cockled by 0.12
      mm RMS (``board_waviness_mm``: paper glued on card) and printed 0.1 % large
      (25.025 mm squares; board.json keeps 25 mm);
    * the printer's in-plane placement error of the pattern (``board_print_jitter_mm``
      0.065 mm RMS per axis, x errors along x, y errors along y, correlation length
      below a square; ``Chessboard``): a corner-level error that only the calibration's
      in-plane print model (``opticnav.calib.warp``) absorbs.

    Why the placement error. opticnav's calibration estimates the cockle
    (``opticnav.calib.warp``, one height per corner), which with the scale, bowl and
    cockle alone left the realistic calibration RMS at the image conditions' ~0.025 px,
    far below opticnav's calibrations of the real sets in ``../shared/data`` (0.131-0.184
    px, ``benchmarks/bench_conditions.py``; there the cockle model lowers the RMS by
    0.005 px only). A laser print's pattern is not where the file put it: a 600 dpi
    engine snaps every edge to its 42.3 um dot grid (+-21 um, 12 um RMS per axis) and
    the drum's and the paper feed's speed fluctuations move whole print lines
    (banding: Chen, Chiu and Allebach, J. Imaging Sci. Technol. 47:209, 2003; You,
    J. Imaging Sci. Technol. 49:635, 2005); desktop engines are specified to 2 % in
    scale and two prints of one page differ by 0.5 % (comp.laser-printers, 1988-90;
    Apple TIL TA42267), so the feed is not uniform to a fraction of that either. The
    amplitude was chosen on exact projections (+ 0.025 px noise) of seeds 1001-1004
    (rig RMS 0.143-0.181 px; with the first, 2-D version of the field, whose curved edges
    the X-junction fit averaged, 0.06 mm gave 0.135-0.149 px) to put the calibration RMS
    in the real range; on seeds 1005-1008 and 3105 it gives 0.106-0.167 px (two of five
    below the range: the error has 9 column and 6 row values only, so it varies from
    seed to seed). 0.065 mm is at the high end of what that basis supports (a
    0.02-0.03 mm error is what the dot grid and a good feed give), and with it the
    board's fixed pattern biases a calibration without a model of it (principal point by
    0.6-2.8 px, triangulation RMS at 600 mm 0.3-1.5 mm, nearly as much with 60 views or 60-degree
    tilts; per-view corner noise of the same RMS does as much with 20 views), see
    ``benchmarks/bench_conditions.py``. opticnav's calibration now estimates it
    (``CalibrationOptions.estimate_print``): its RMS then falls to the image conditions'
    ~0.025 px, below the real range again, and so does the real stereo sample's (0.155 ->
    0.087 px, a print error of 0.069 mm RMS found there: the size chosen here).
    """
    if name == "ideal":
        return {"conditions": "ideal"}
    if name == "realistic":
        webcam = WebcamOptions(
            bayer="RGGB", sensitivity_bgr=(0.55, 1.0, 0.7), demosaic="ea", adc_bits=10,
            gamma=2.2, jpeg_quality=80, jpeg_chroma="420",
            lens=ThinLens(focus_mm=650.0, f_number=2.0, focal_length_mm=3.7),
            auto_exposure=AutoExposure(light_variation=0.15, light_period_s=(2.0, 10.0),
                                       time_constant_s=0.25, gain_nominal=2.5,
                                       gain_max=16.0, camera_spread=0.08))
        return {"conditions": "realistic", "webcam": webcam, "exposure_ms": 16.0,
                "line_time_us": 10000.0 / FULL_SIZE[1], "board_warp_mm": 0.5,
                "board_print_scale": 1.001, "board_waviness_mm": 0.12,
                "board_print_jitter_mm": 0.065}
    raise ValueError(f"conditions: one of {CONDITIONS}, got {name!r}")
