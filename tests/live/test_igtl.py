"""OpenIGTLink messages and sender (loopback)."""

from __future__ import annotations

import signal
import time

import numpy as np
import pyigtl
import pytest

from opticnav.geometry.rigid import Rigid3
from opticnav.live.igtl import (
    IgtlSender,
    check_device_name,
    device_name,
    image_message,
    point_message,
)

TIMEOUT = 5.0


def pose(angle=0.3, t=(10.0, -20.0, 450.0)) -> Rigid3:
    return Rigid3.from_rodrigues(np.array([0.1, angle, -0.2]), np.array(t))


# -- OpenIGTLink ------------------------------------------------------------------------

@pytest.fixture
def link():
    """A started sender on a free loopback port and a connected pyigtl client."""
    sender = IgtlSender(port=0).start()
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=sender.port)
    try:
        assert sender.wait_for_client(TIMEOUT), "client did not connect"
        yield sender, client
    finally:
        client.stop()
        sender.close()


def test_transform_round_trip(link):
    sender, client = link
    T = pose()
    assert sender.send_poses({7: T, "Pointer": pose(0.5, (1, 2, 3))}, timestamp=1000.5) == 2
    msg = client.wait_for_message("Marker7", timeout=TIMEOUT)
    assert msg is not None, "no TRANSFORM received"
    assert msg.message_type == "TRANSFORM"
    np.testing.assert_allclose(msg.matrix, T.as_matrix(), atol=1e-4)
    assert msg.timestamp == pytest.approx(1000.5, abs=1e-6)
    msg2 = client.wait_for_message("Pointer", timeout=TIMEOUT)
    assert msg2 is not None
    np.testing.assert_allclose(msg2.matrix[:3, 3], [1, 2, 3], atol=1e-5)


def test_points_and_image(link):
    sender, client = link
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0, 0], [4.0, 5.0, 6.0]])
    assert sender.send_points("Fiducials", pts, labels=["a", "b", "c"])
    msg = client.wait_for_message("Fiducials", timeout=TIMEOUT)
    assert msg is not None
    np.testing.assert_allclose(np.asarray(msg.positions, float), pts[[0, 2]], atol=1e-5)
    assert list(msg.names) == ["a", "c"]
    img = (np.arange(12 * 16) % 256).astype(np.uint8).reshape(12, 16)
    assert sender.send_image("left", img)
    im = client.wait_for_message("left", timeout=TIMEOUT)
    assert im is not None
    np.testing.assert_array_equal(np.asarray(im.image).reshape(12, 16), img)


def test_sender_without_client_drops_and_never_blocks():
    with IgtlSender(port=0) as sender:
        assert sender.running and sender.port > 0
        t0 = time.monotonic()
        assert sender.send_pose(1, pose()) is False
        assert sender.wait_for_client(0.05) is False
        assert time.monotonic() - t0 < 2.0
    assert not sender.running
    sender.close()  # idempotent


def test_sender_restores_signal_handlers():
    before = signal.getsignal(signal.SIGINT)
    sender = IgtlSender(port=0).start()
    sender.close()
    assert signal.getsignal(signal.SIGINT) is before


def test_sender_not_started_and_bad_names():
    s = IgtlSender(port=0)
    with pytest.raises(RuntimeError, match="not started"):
        s.send_pose(1, pose())
    with pytest.raises(ValueError, match="at most 20"):
        check_device_name("x" * 21)
    with pytest.raises(ValueError, match="ASCII"):
        check_device_name("Marqueur-é")
    assert device_name(12) == "Marker12" and device_name("Tool") == "Tool"
    with pytest.raises(ValueError, match="port"):
        IgtlSender(port=70000)
    with pytest.raises(ValueError, match="image"):
        image_message("x", np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="labels"):
        point_message("p", np.zeros((2, 3)), labels=["a"])


def test_matrices_go_through_conventions(monkeypatch):
    from opticnav import conventions
    from opticnav.live.igtl import pose_matrix, transform_message

    T = pose()
    # opticnav's world is LPS by default, OpenIGTLink carries LPS: unchanged
    np.testing.assert_allclose(pose_matrix(T), T.as_matrix())
    want = conventions.igtl_matrix(T, frames_space="RAS")
    np.testing.assert_allclose(pose_matrix(T, frames_space="RAS"), want)
    np.testing.assert_allclose(transform_message("M", T.as_matrix(), frames_space="RAS").matrix,
                               want, atol=1e-4)
    msg = point_message("P", np.array([[1.0, 2.0, 3.0]]), frames_space="RAS")
    np.testing.assert_allclose(msg.positions, [[-1.0, -2.0, 3.0]])
    calls = []
    monkeypatch.setattr(conventions, "igtl_matrix",
                        lambda M, **kw: calls.append(kw) or conventions._as_matrix(M))
    pose_matrix(T)
    assert calls == [{"frames_space": "LPS"}]  # the one place of the convention


def test_ras_sender_round_trip():
    from opticnav import conventions

    T = pose()
    with IgtlSender(port=0, frames_space="RAS") as sender:
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=sender.port)
        try:
            assert sender.wait_for_client(TIMEOUT)
            assert sender.send_pose(4, T)
            msg = client.wait_for_message("Marker4", timeout=TIMEOUT)
        finally:
            client.stop()
    assert msg is not None
    np.testing.assert_allclose(msg.matrix, conventions.igtl_matrix(T, frames_space="RAS"),
                               atol=1e-4)
