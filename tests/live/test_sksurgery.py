"""SciKit-Surgery's tracker interface over opticnav poses (opticnav.live.sksurgery)."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.geometry.rigid import Rigid3
from opticnav.live.sksurgery import SksTracker


def pose(angle=0.3, t=(10.0, -20.0, 450.0)) -> Rigid3:
    return Rigid3.from_rodrigues(np.array([0.1, angle, -0.2]), np.array(t))


# -- SciKit-Surgery tracker -------------------------------------------------------------

def test_tracker_from_iterable():
    T = pose()
    frames = [{3: T}, {}, {3: T.as_matrix(), 9: pose(0.1)}]
    tr = SksTracker(frames, tools=[3], clock=lambda: 42.0)
    with pytest.raises(ValueError, match="not tracking"):
        tr.get_frame()
    tr.start_tracking()
    handles, stamps, numbers, tracking, quality = tr.get_frame()
    assert handles == ["3"] and stamps == [42.0] and numbers == [0] and quality == [1.0]
    np.testing.assert_allclose(tracking[0], T.as_matrix())
    handles, _, numbers, tracking, quality = tr.get_frame()
    assert handles == ["3"] and numbers == [1] and quality == [0.0]
    assert np.all(np.isnan(tracking[0])) and tracking[0].shape == (4, 4)
    handles, _, _, tracking, quality = tr.get_frame()
    assert handles == ["3", "9"] and quality == [1.0, 1.0]
    assert not tr.exhausted
    handles, _, _, _, quality = tr.get_frame()  # past the end
    assert tr.exhausted and handles == ["3"] and quality == [0.0]
    tr.stop_tracking()
    with pytest.raises(ValueError, match="not tracking"):
        tr.stop_tracking()
    assert tr.get_tool_descriptions()[0] == ["3"]
    tr.close()
    with pytest.raises(ValueError, match="not ready"):
        tr.start_tracking()


def test_tracker_from_callable_with_quaternions():
    T = pose()
    tr = SksTracker(lambda: {"Pointer": T}, use_quaternions=True,
                    port_handle=lambda m: f"opticnav:{m}")
    tr.start_tracking()
    handles, _, _, tracking, _ = tr.get_frame()
    assert handles == ["opticnav:Pointer"]
    assert tracking[0].shape == (1, 7)
    np.testing.assert_allclose(tracking[0][0, :4], T.quaternion)
    np.testing.assert_allclose(tracking[0][0, 4:], T.t)
