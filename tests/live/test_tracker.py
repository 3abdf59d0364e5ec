"""LiveTracker.process and warm_up (the SciKit-Surgery interface: tests/live/test_stream.py)."""

from __future__ import annotations

import numpy as np

from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.live.tracker import LiveTracker
from opticnav.markers import tracking
from opticnav.markers.rigid_body import RigidBodyModel
from opticnav.markers.tracking import ColourMask, TrackingOptions, marker_model_mm


def rig() -> Rig:
    K = np.array([[900.0, 0, 320], [0, 900, 240], [0, 0, 1]])
    return Rig((Camera("a", 640, 480, K, np.zeros(5), Rigid3.identity()),
                Camera("b", 640, 480, K, np.zeros(5),
                       Rigid3(np.eye(3), np.array([-60.0, 0, 0])))))


def test_warm_up_detects_a_synthetic_scene_and_leaves_no_state(monkeypatch):
    seen = []
    orig = tracking.Tracker.track

    def spy(self, frame, images):
        r = orig(self, frame, images)
        seen.append((self, sorted(r.markers)))
        return r

    monkeypatch.setattr(tracking.Tracker, "track", spy)
    body = RigidBodyModel("Dice", {4: marker_model_mm(20.0), 9: marker_model_mm(20.0) + [25, 0, 0]})
    for bodies in ([], [body]):
        live = LiveTracker(rig(), (), tracking=TrackingOptions(marker_length_mm=30.0),
                           bodies=bodies)
        seen.clear()
        live.warm_up()
        ((tracker, found),) = seen
        assert tracker is not live.tracker  # a throw-away tracker: no ROI history is kept
        assert found == ([0] if not bodies else [4, 9])
        assert live.frames_processed == 0 and all(not h for h in live.tracker._history.values())
    # a colour mask wants colour images: the warm-up gives it some (and does not fail)
    masked = TrackingOptions(colour_mask=ColourMask("hsv", (0, 0, 0), (10, 255, 255)))
    LiveTracker(rig(), (), tracking=masked).warm_up()
