"""The render task: one markers phantom (reused when done.json matches) and its colour bounds."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from opticnav.evaluation.experiment.cache import done_file, read_done
from opticnav.evaluation.experiment.colour import card_ring_pixels, colour_bounds
from opticnav.evaluation.experiment.spec import (
    COLOUR_SPACES,
    ExperimentOptions,
    RenderSpec,
    phantom_fields,
)
from opticnav.io.atomic import write_json


def render_options(spec: RenderSpec, options: ExperimentOptions, calib_views: int):
    """The render's ``MarkersPhantomOptions``: its conditions preset, the sweep's fields."""
    from opticnav.phantom.markers_conditions import markers_options
    from opticnav.phantom.render import SensorOptions

    fields = phantom_fields(spec, options, calib_views=calib_views)
    ss = fields.pop("background_supersample")
    return markers_options(spec.conditions, sensor=SensorOptions(supersample=ss), workers=1,
                           **fields)


def render_identity(spec: RenderSpec, options: ExperimentOptions, calib_views: int) -> dict:
    """What the render is made from: a cached render is reused only when all of it (the
    conditions and every parameter of their preset included) is the same."""
    from opticnav.phantom.render import RENDERER_VERSION

    ident = {"seed": options.seed, "renderer": RENDERER_VERSION,
             "conditions": spec.conditions,
             "phantom": render_options(spec, options, calib_views).to_json(),
             "threshold_margin": options.threshold_margin, "hue_margin": options.hue_margin,
             "threshold_frames": options.threshold_frames,
             "colour_spaces": list(COLOUR_SPACES) if spec.colour else []}
    return json.loads(json.dumps(ident))  # as done.json reads back (tuples are lists)


def render_task(spec: RenderSpec, options: ExperimentOptions, out_dir: str,
                 calib_views: int) -> dict:
    """Render one phantom into out_dir (reused if done.json matches); returns done.json."""
    from opticnav.phantom.markers import make_markers_phantom

    d = Path(out_dir)
    ident = render_identity(spec, options, calib_views)
    done = read_done(d)
    if done is not None and done.get("identity") == ident:
        return {**done, "reused": True}
    if d.exists():
        shutil.rmtree(d)
    t0 = time.perf_counter()
    p = make_markers_phantom(d, seed=options.seed,
                             options=render_options(spec, options, calib_views))
    thresholds = {}
    if spec.colour:
        samples = []
        n = len(p.world_from_marker)
        frames = sorted({int(i * n / options.threshold_frames)
                         for i in range(min(options.threshold_frames, n))})
        for f in frames:
            for cam in p.rig.cameras:
                img = cv2.imread(str(d / "capture" / "frames" / f"{f:06d}" / f"{cam.name}.png"),
                                 cv2.IMREAD_COLOR)
                corners = cam.project(p.world_from_marker[f].apply(p.card.corners_mm()))
                samples.append(card_ring_pixels(img, corners, marker_mm=spec.marker_mm,
                                                paper_half_mm=p.card.paper_half_mm,
                                                card_half_mm=p.card.half_extent_mm[0]))
        samples = np.concatenate(samples)
        thresholds = {sp: colour_bounds(samples, sp, margin=options.threshold_margin,
                                        hue_margin=options.hue_margin)
                      for sp in COLOUR_SPACES}
    done = {"identity": ident, "spec": spec.to_json(), "thresholds": thresholds,
            "card_bgr": list(p.card.card_bgr), "render_s": time.perf_counter() - t0,
            "phantom_seconds": p.seconds}
    write_json(done_file(d), done)
    return {**done, "reused": False}

