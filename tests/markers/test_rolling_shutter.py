"""Rolling-shutter compensation: exact on analytic motions, through the Tracker's poses."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues
from opticnav.markers.aruco import MarkerDetection
from opticnav.markers.rolling_shutter import corner_times_s, corners_at_time, worst_mode
from opticnav.markers.tracking import (
    FrameDetections,
    Tracker,
    TrackingOptions,
    marker_model_mm,
)

FPS = 30.0
LINE_S = 10e-3 / 1080  # a 10 ms readout over 1080 rows


def test_quadratic_motion_is_recovered_exactly():
    # corner k moves on p(t) = a + b t + c t^2; observed at t_j + v(t) * line
    a = np.array([[100.0, 200.0], [300.0, 700.0]])
    b = np.array([[40.0, -30.0], [10.0, 25.0]])
    c = np.array([[5.0, 8.0], [-6.0, 3.0]])

    def observed(t0):
        tau = np.full(2, t0)
        for _ in range(60):  # the row depends on where the corner is: fixed point
            p = a + b * tau[:, None] + c * tau[:, None] ** 2
            tau = t0 + p[:, 1] * LINE_S
        return p

    samples = [(t, observed(t)) for t in (0.0, 1 / FPS, 2 / FPS)]
    truth = a + b / FPS + c / FPS ** 2
    np.testing.assert_allclose(corners_at_time(samples, LINE_S, 1 / FPS), truth, atol=1e-9)
    # two samples: a line through them, off by the curvature only
    two = corners_at_time(samples[:2], LINE_S, 1 / FPS)
    assert np.abs(two - truth).max() < 0.02 and np.abs(samples[1][1] - truth).max() > 0.1
    np.testing.assert_array_equal(corners_at_time(samples[1:2], LINE_S, 0.5), samples[1][1])
    np.testing.assert_allclose(corner_times_s(samples[1][1], 2.0, LINE_S),
                               2.0 + samples[1][1][:, 1] * LINE_S)
    with pytest.raises(ValueError, match="1 to 3"):
        corners_at_time([], LINE_S, 0.0)


def test_worst_mode():
    assert worst_mode(["global", "interpolated"]) == "interpolated"
    assert worst_mode(["extrapolated", "uncompensated", "global"]) == "uncompensated"
    assert worst_mode([]) == "global"


# -- through the tracker: exact projections of a marker moving under a rolling shutter -----

def _rig(line_us=LINE_S * 1e6) -> Rig:
    K = np.array([[1400.0, 0, 960.0], [0, 1400.0, 540.0], [0, 0, 1]])
    left = Camera("left", 1920, 1080, K, np.array([0.05, -0.1, 0, 0, 0]))
    R = matrix_from_rodrigues(np.array([0.0, -0.05, 0.0]))
    right = Camera("right", 1920, 1080, K, np.array([0.04, -0.08, 0, 0, 0]),
                   Rigid3(R, -R @ np.array([123.0, 0, 0])))
    return Rig((left, right), {"left": line_us, "right": line_us})


def _pose_at(t):
    """A marker at 600 mm on a circle of 60 mm radius at 80 mm/s, rocking."""
    phi = 80.0 / 60.0 * t
    centre = np.array([60.0 + 60 * np.cos(phi), 40 * np.sin(phi), 600 + 45 * np.sin(phi)])
    R = matrix_from_rodrigues(np.array([np.pi + 0.3 * np.sin(phi), 0.25 * np.cos(phi), 0.1]))
    return Rigid3(R, centre)


def _observed(cam, line_s, t0):
    """Raw corners of the marker in ``cam`` in the frame of time t0: each corner where the
    marker was when its row was exposed."""
    model = marker_model_mm(30.0)
    tau = np.full(4, t0)
    for _ in range(60):
        px = np.array([cam.project(_pose_at(t).apply(model[k:k + 1]))[0]
                       for k, t in enumerate(tau)])
        tau = t0 + px[:, 1] * line_s
    return px


def _frame(rig, k):
    dets = {c.name: {0: MarkerDetection(0, _observed(c, rig.line_time_us(c.name) * 1e-6,
                                                     k / FPS))}
            for c in rig.cameras}
    return FrameDetections(k, k / FPS, dets, {c: True for c in rig.names},
                           {"preprocess": 0.0, "detect": 0.0, "pose": 0.0})


def _err_mm(result, k):
    return float(np.linalg.norm(result.markers[0].world_from_marker.t - _pose_at(k / FPS).t))


def test_tracker_gives_the_pose_at_the_frames_time():
    rig = _rig()
    tr = Tracker(rig, TrackingOptions(frame_rate_hz=FPS))
    frames = [_frame(rig, k) for k in range(4)]
    inner = tr.estimate(frames[1], neighbours=[frames[0], frames[2]])
    assert inner.markers[0].shutter == "interpolated"
    assert _err_mm(inner, 1) < 2e-3
    live = tr.estimate(frames[2], neighbours=[frames[0], frames[1]])  # earlier frames only
    assert live.markers[0].shutter == "extrapolated" and _err_mm(live, 2) < 0.02
    alone = tr.estimate(frames[3])
    assert alone.markers[0].shutter == "uncompensated"
    # what the compensation removes: the marker moved 0.4 mm during the readout
    assert _err_mm(alone, 3) > 0.2
    # a global shutter rig leaves the corners as they are
    g = Tracker(Rig(rig.cameras), TrackingOptions(frame_rate_hz=FPS)).estimate(
        frames[1], neighbours=[frames[0], frames[2]])
    assert g.markers[0].shutter == "global"
    np.testing.assert_array_equal(g.markers[0].corners_px["left"],
                                  frames[1].detections["left"][0].corners_px)


def test_without_frame_times_the_pose_says_uncompensated():
    rig = _rig()
    tr = Tracker(rig, TrackingOptions())  # no frame rate
    f = [_frame(rig, k) for k in range(3)]
    f = [FrameDetections(x.frame, None, x.detections, x.full_frame, x.timing_s) for x in f]
    assert tr.estimate(f[1], neighbours=[f[0], f[2]]).markers[0].shutter == "uncompensated"


def test_offline_push_and_flush_use_the_next_frame(monkeypatch):
    rig = _rig()
    tr = Tracker(rig, TrackingOptions(frame_rate_hz=FPS))
    frames = {k: _frame(rig, k) for k in range(4)}
    monkeypatch.setattr(tr, "detect", lambda k, images, time_s=None: frames[k])
    out = [r for k in range(4) for r in tr.push(k, {})] + tr.flush()
    assert [r.frame for r in out] == [0, 1, 2, 3]
    assert [r.markers[0].shutter for r in out] == ["extrapolated", "interpolated",
                                                    "interpolated", "extrapolated"]
    assert max(_err_mm(r, r.frame) for r in out[1:3]) < 2e-3
    assert tr.flush() == []


def test_frames_too_far_apart_do_not_move_the_corners():
    rig = _rig()
    tr = Tracker(rig, TrackingOptions(frame_rate_hz=1.0))  # a capture sampled at 1 fps
    f = [_frame(rig, k) for k in range(3)]
    f = [FrameDetections(x.frame, float(x.frame), x.detections, x.full_frame, x.timing_s)
         for x in f]
    assert tr.estimate(f[1], neighbours=[f[0], f[2]]).markers[0].shutter == "uncompensated"
