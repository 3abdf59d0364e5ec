"""``opticnav stream`` and ``LiveTracker``: rendered stereo videos -> OpenIGTLink on loopback."""

from __future__ import annotations

import csv
import json
import socket
from pathlib import Path

import cv2
import numpy as np
import pyigtl
import pytest

from opticnav.cli.main import main
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.live.tracker import LiveTracker
from opticnav.markers.aruco import render_marker_image
from opticnav.markers.rigid_body import load_sksurgery_tag_geometry
from opticnav.markers.tracking import TrackingOptions, marker_model_mm

TIMEOUT_S = 5.0
SIZE = (640, 360)
N_FRAMES = 4
TIP_BODY = np.array([0.0, -80.0, 0.0])
TAG_MM = 20.0


def _yrot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rig() -> Rig:
    K = np.array([[900.0, 0, 320], [0, 900, 180], [0, 0, 1]])
    left = Camera("left", *SIZE, K, np.zeros(5), Rigid3(_yrot(0.08), np.zeros(3)))
    R = _yrot(-0.08)
    right = Camera("right", *SIZE, K, np.zeros(5), Rigid3(R, -R @ np.array([80.0, 0, 0])))
    return Rig((left, right))


def pointer_corners() -> dict[int, np.ndarray]:
    """Two 20 mm tags side by side on a flat pointer (body frame: z out of the face)."""
    s = TAG_MM / 2
    return {i: np.array([[ox - s, s, 0], [ox + s, s, 0], [ox + s, -s, 0], [ox - s, -s, 0]])
            for i, ox in ((5, -15.0), (6, 15.0))}


def write_geometry(path: Path) -> Path:
    rows = [[i, *c.mean(0), *c.ravel()] for i, c in pointer_corners().items()]
    np.savetxt(path, np.array(rows), fmt="%.6f")
    return path


def truth(i: int) -> tuple[Rigid3, Rigid3]:
    """(world_from_marker3, world_from_pointer) in frame i."""
    flip = Rigid3.from_rodrigues(np.array([np.pi, 0, 0]), np.zeros(3)).R
    tilt = Rigid3.from_rodrigues(np.array([0.15, 0.2, 0.05]), np.zeros(3)).R
    m3 = Rigid3(flip @ tilt, np.array([-10.0 + i, -30.0, 420.0]))
    ptr = Rigid3(flip @ tilt.T, np.array([75.0 - i, 25.0, 400.0 + 2 * i]))
    return m3, ptr


def write_videos(folder: Path, r: Rig) -> dict[str, Path]:
    paths = {}
    for k, cam in enumerate(r.cameras):
        p = folder / f"{cam.name}.avi"
        w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"FFV1"), 30, cam.size, False)
        assert w.isOpened()
        for i in range(N_FRAMES):
            m3, ptr = truth(i)
            quads = {3: m3.apply(marker_model_mm(30.0))}
            quads.update({t: ptr.apply(c) for t, c in pointer_corners().items()})
            img = np.full((cam.height, cam.width), 255, np.uint8)
            for j, (mid, X) in enumerate(sorted(quads.items())):
                img = np.minimum(img, render_marker_image(cam.project(X), cam.size,
                                                          marker_id=mid, pad_px=8,
                                                          seed=100 * i + 10 * k + j))
            w.write(img)
        w.release()
        paths[cam.name] = p
    return paths


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream")
    r = rig()
    save_rig(r, d / "rig.yaml")
    videos = write_videos(d, r)
    geom = write_geometry(d / "pointer.txt")
    (d / "tip.json").write_text(json.dumps({"tip_body_mm": TIP_BODY.tolist()}))
    return d, r, videos, geom


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _args(d: Path, videos, geom, *extra) -> list[str]:
    return ["stream", "--rig", str(d / "rig.yaml"),
            *[a for n, p in videos.items() for a in ("--camera", f"{n}={p}")],
            "--marker-length-mm", "30", "--rigid-body", f"Pointer={geom}",
            "--tip", f"Pointer={d / 'tip.json'}", *extra]


def test_stream_sends_markers_bodies_and_tips_to_a_client(scene, tmp_path, capsys):
    d, r, videos, geom = scene
    port = free_port()
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)  # retries until the server is up
    try:
        code = main(_args(d, videos, geom, "--igtl-port", str(port), "--wait-for-client",
                          str(TIMEOUT_S), "--linger-s", "0.5", "--out", str(tmp_path)))
        assert code == 0
        msgs = {n: client.wait_for_message(n, timeout=TIMEOUT_S)
                for n in ("Marker3", "Pointer", "PointerTip")}
    finally:
        client.stop()
    out = capsys.readouterr().out
    assert "client connected" in out and "fps" in out and "latency" in out
    m3, ptr = truth(N_FRAMES - 1)  # the client keeps the latest message of each device
    for name, T in (("Marker3", m3), ("Pointer", ptr)):
        assert msgs[name] is not None, f"no TRANSFORM {name} received"
        M = msgs[name].matrix
        assert np.linalg.norm(M[:3, 3] - T.t) < 0.5, (name, M[:3, 3], T.t)
        assert np.linalg.norm(cv2.Rodrigues(M[:3, :3].T @ T.R)[0]) < 0.01
    tip = msgs["PointerTip"]
    assert tip is not None
    np.testing.assert_allclose(tip.matrix[:3, 3], ptr.apply(TIP_BODY[None])[0], atol=1.0)
    stats = json.loads((tmp_path / "stream.json").read_text())
    assert stats["n_frames"] == N_FRAMES and stats["fps"] > 0
    assert stats["devices"] == ["Marker3", "Marker5", "Marker6", "Pointer", "PointerTip"]
    assert stats["messages_sent"] == 5 * N_FRAMES and stats["igtl_port"] == port
    with open(tmp_path / "bodies.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(x["frame"]) for x in rows] == list(range(N_FRAMES))
    assert all(x["body"] == "Pointer" and x["n_tags"] == "2" and x["cameras"] == "left|right"
               for x in rows)
    last = np.array([float(rows[-1][c]) for c in ("tip_x_mm", "tip_y_mm", "tip_z_mm")])
    assert np.linalg.norm(last - ptr.apply(TIP_BODY[None])[0]) < 1.0
    assert (tmp_path / "poses.csv").is_file()


def test_stream_without_client_and_bodies_only(scene, tmp_path, capsys):
    d, r, videos, geom = scene
    assert main(_args(d, videos, geom, "--igtl-port", "0", "--bodies-only", "--max-frames", "2",
                      "--out", str(tmp_path))) == 0
    stats = json.loads((tmp_path / "stream.json").read_text())
    assert stats["n_frames"] == 2 and stats["messages_sent"] == 0  # dropped: no client
    assert stats["devices"] == ["Pointer", "PointerTip"]


@pytest.mark.parametrize("extra, match", [
    (["--camera", "left=0"], "given twice"),
    (["--tip", "Nope=x.json"], "not a --rigid-body"),
    (["--rigid-body", "AVeryLongRigidBodyName=x.txt"], "at most 20"),
    (["--max-frames", "0"], "must be positive"),
    (["--dictionary", "DICT_NOPE"], "unknown ArUco dictionary"),
])
def test_stream_bad_input_exits_2(scene, capsys, extra, match):
    d, r, videos, geom = scene
    assert main(_args(d, videos, geom, "--igtl-port", "0", *extra)) == 2
    assert match in capsys.readouterr().err


def test_stream_missing_camera_exits_2(scene, capsys):
    d, r, videos, geom = scene
    assert main(["stream", "--rig", str(d / "rig.yaml"), "--camera",
                 f"left={videos['left']}", "--igtl-port", "0"]) == 2
    assert "no --camera for rig camera(s) right" in capsys.readouterr().err


def test_live_tracker_sksurgery_interface(scene):
    d, r, videos, geom = scene
    model = load_sksurgery_tag_geometry(geom, name="Pointer")
    live = LiveTracker.from_sources(r, {n: str(p) for n, p in videos.items()},
                                    tracking=TrackingOptions(marker_length_mm=30.0),
                                    bodies=[model], tips={"Pointer": TIP_BODY},
                                    sks_clock=lambda: 123.0)
    with pytest.raises(ValueError, match="when not tracking"):
        live.get_frame()
    assert live.get_tool_descriptions()[0] == ["Pointer", "PointerTip"]
    live.start_tracking()
    handles, stamps, numbers, tracking, quality = live.get_frame()
    assert handles == ["Pointer", "PointerTip", "3", "5", "6"]
    assert stamps == [123.0] * 5 and numbers == [0] * 5 and quality == [1.0] * 5
    _, ptr = truth(0)
    assert np.linalg.norm(tracking[0][:3, 3] - ptr.t) < 0.5
    np.testing.assert_allclose(tracking[1][:3, :3], tracking[0][:3, :3])
    for _ in range(N_FRAMES - 1):
        live.get_frame()
    assert not live.exhausted
    handles, _, numbers, tracking, quality = live.get_frame()  # past the end of the videos
    assert live.exhausted and handles == ["Pointer", "PointerTip"] and quality == [0.0, 0.0]
    assert np.all(np.isnan(tracking[0])) and numbers == [N_FRAMES] * 2
    live.stop_tracking()
    live.close()
    assert live.frames_processed == N_FRAMES
