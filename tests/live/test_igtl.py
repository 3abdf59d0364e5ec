"""Device names, matrices through the conventions, POINT / IMAGE messages served to pyigtl."""

from __future__ import annotations

import numpy as np
import pyigtl
import pytest

from opticnav.geometry.rigid import Rigid3
from opticnav.live.igtl import (
    check_device_name,
    device_name,
    image_message,
    point_message,
    pose_matrix,
)
from opticnav.live.server import IgtlServer, ServerOptions

TIMEOUT = 5.0


def pose(angle=0.3, t=(10.0, -20.0, 450.0)) -> Rigid3:
    return Rigid3.from_rodrigues(np.array([0.1, angle, -0.2]), np.array(t))


def test_points_and_image_reach_a_pyigtl_client():
    with IgtlServer(ServerOptions(port=0)) as srv:
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=srv.port)
        try:
            assert srv.wait_for_clients(1, TIMEOUT)
            pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0, 0], [4.0, 5.0, 6.0]])
            img = (np.arange(12 * 16) % 256).astype(np.uint8).reshape(12, 16)
            srv.broadcast([point_message("Fiducials", pts, labels=["a", "b", "c"]).pack(),
                           image_message("left", img).pack()])
            msg = client.wait_for_message("Fiducials", timeout=TIMEOUT)
            im = client.wait_for_message("left", timeout=TIMEOUT)
        finally:
            client.stop()
    assert msg is not None and im is not None
    np.testing.assert_allclose(np.asarray(msg.positions, float), pts[[0, 2]], atol=1e-5)
    assert list(msg.names) == ["a", "c"]
    np.testing.assert_array_equal(np.asarray(im.image).reshape(12, 16), img)


def test_names_and_bad_arguments():
    with pytest.raises(ValueError, match="at most 20"):
        check_device_name("x" * 21)
    with pytest.raises(ValueError, match="ASCII"):
        check_device_name("Marqueur-é")
    with pytest.raises(ValueError, match="non-empty"):
        check_device_name("")
    assert device_name(12) == "Marker12" and device_name("Tool") == "Tool"
    with pytest.raises(ValueError, match="integer id"):
        device_name(1.5)
    with pytest.raises(ValueError, match="image"):
        image_message("x", np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="labels"):
        point_message("p", np.zeros((2, 3)), labels=["a"])


def test_matrices_go_through_conventions(monkeypatch):
    from opticnav import conventions

    T = pose()
    # opticnav's world is LPS by default, OpenIGTLink carries LPS: unchanged
    np.testing.assert_allclose(pose_matrix(T), T.as_matrix())
    want = conventions.igtl_matrix(T, frames_space="RAS")
    np.testing.assert_allclose(pose_matrix(T, frames_space="RAS"), want)
    np.testing.assert_allclose(pose_matrix(T.as_matrix(), frames_space="RAS"), want)
    msg = point_message("P", np.array([[1.0, 2.0, 3.0]]), frames_space="RAS")
    np.testing.assert_allclose(msg.positions, [[-1.0, -2.0, 3.0]])
    calls = []
    monkeypatch.setattr(conventions, "igtl_matrix",
                        lambda M, **kw: calls.append(kw) or conventions._as_matrix(M))
    pose_matrix(T)
    assert calls == [{"frames_space": "LPS"}]  # the one place of the convention
