"""OpenIGTLink (loopback) and SciKit-Surgery interop."""

from __future__ import annotations

import signal
import time

import numpy as np
import pyigtl
import pytest

from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.live.igtl import (
    IgtlSender,
    check_device_name,
    device_name,
    image_message,
    point_message,
)
from opticnav.live.sksurgery import (
    SksTracker,
    read_stereo_calibration,
    stereo_file_names,
    write_stereo_calibration,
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


# -- SciKit-Surgery calibration files --------------------------------------------------

def stereo_rig() -> Rig:
    Kl = np.array([[800.123456, 0, 320.5], [0, 801.25, 240.75], [0, 0, 1]])
    Kr = np.array([[790.0, 0, 310.0], [0, 791.0, 250.0], [0, 0, 1]])
    left = Camera("left", 640, 480, Kl, np.array([0.1, -0.05, 0.001, -0.002, 0.01]))
    r_from_l = Rigid3.from_rodrigues(np.array([0.01, -0.2, 0.005]), np.array([-110.0, 1.5, 8.0]))
    right = Camera("right", 640, 480, Kr, np.array([-0.1, 0.02, 0.0, 0.0, 0.0]), r_from_l)
    return Rig((left, right))


def test_stereo_calibration_round_trip(tmp_path):
    rig = stereo_rig()
    files = write_stereo_calibration(rig, tmp_path, fmt="%.18e")
    assert sorted(p.name for p in files.values()) == sorted(stereo_file_names().values())
    back = read_stereo_calibration(tmp_path, (640, 480))
    assert back.names == ["left", "right"]
    for name in ("left", "right"):
        np.testing.assert_allclose(back[name].K, rig[name].K, rtol=1e-15)
        np.testing.assert_allclose(back[name].dist, rig[name].dist, rtol=1e-15)
    np.testing.assert_allclose(back.b_from_a("left", "right").as_matrix(),
                               rig.b_from_a("left", "right").as_matrix(), atol=1e-12)
    assert back.baseline_mm("left", "right") == pytest.approx(rig.baseline_mm("left", "right"))


def test_stereo_files_as_sksurgery_writes_them(tmp_path):
    rig = stereo_rig()
    write_stereo_calibration(rig, tmp_path)
    text = (tmp_path / "calib.left.intrinsics.txt").read_text()
    assert text.splitlines()[0] == "800.12345600 0.00000000 320.50000000"
    dist = np.loadtxt(tmp_path / "calib.left.distortion.txt")
    assert dist.shape == (5,)  # one line of 5, as savetxt of a (1, 5) array
    l2r = np.loadtxt(tmp_path / "calib.l2r.txt")
    np.testing.assert_allclose(l2r, rig.b_from_a("left", "right").as_matrix(), atol=1e-8)
    # right_from_left: a point in the left frame maps to the right frame's coordinates
    x_left = np.array([5.0, -3.0, 400.0])
    x_world = x_left  # left is the world
    np.testing.assert_allclose(l2r[:3, :3] @ x_left + l2r[:3, 3],
                               rig["right"].world_to_cam(x_world[None])[0], atol=1e-5)
    # the essential and fundamental files satisfy the epipolar constraint
    F = np.loadtxt(tmp_path / "calib.fundamental.txt")
    ul = rig["left"].project(x_world[None])
    ur = rig["right"].project(x_world[None])
    # distortion moves pixels; compare undistorted ones
    ul = rig["left"].undistort_points(ul)[0]
    ur = rig["right"].undistort_points(ur)[0]
    assert abs(np.append(ur, 1) @ F @ np.append(ul, 1)) < 1e-3
    back = read_stereo_calibration(tmp_path, {"cam_l": (640, 480), "cam_r": (640, 480)},
                                   names=("cam_l", "cam_r"))
    assert back.names == ["cam_l", "cam_r"] and back["cam_l"].size == (640, 480)


def test_stereo_calibration_bad_files(tmp_path):
    write_stereo_calibration(stereo_rig(), tmp_path)
    (tmp_path / "calib.right.intrinsics.txt").write_text("1 2 3\n4 5 6\n")
    with pytest.raises(InputError, match=r"calib\.right\.intrinsics\.txt: expected 3x3 values"):
        read_stereo_calibration(tmp_path, (640, 480))
    (tmp_path / "calib.right.intrinsics.txt").unlink()
    with pytest.raises(InputError, match=r"calib\.right\.intrinsics\.txt: intrinsics file not"):
        read_stereo_calibration(tmp_path, (640, 480))
    (tmp_path / "calib.l2r.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 2 0\n0 0 0 1\n")
    with pytest.raises(InputError, match=r"calib\.l2r\.txt: not a rigid transform"):
        read_stereo_calibration(tmp_path, (640, 480))
    (tmp_path / "calib.l2r.txt").write_text("a b\n")
    with pytest.raises(InputError, match=r"calib\.l2r\.txt: not a numeric"):
        read_stereo_calibration(tmp_path, (640, 480))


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
