"""``opticnav stream`` and ``LiveTracker``: rendered stereo videos -> OpenIGTLink on loopback."""

from __future__ import annotations

import csv
import json
import socket
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pyigtl
import pytest

from opticnav.cli.main import main
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.live import protocol as p
from opticnav.live.client import IgtlClient
from opticnav.live.stream import StreamOptions, run_stream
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


def render_frames(r: Rig, n: int = N_FRAMES, *, hide_marker3: frozenset = frozenset(),
                  ) -> dict[str, list[np.ndarray]]:
    """Grey frames per camera: marker 3 and the pointer's tags (marker 3 left out in the
    frames of ``hide_marker3``)."""
    out = {}
    for k, cam in enumerate(r.cameras):
        frames = []
        for i in range(n):
            m3, ptr = truth(i)
            quads = {} if i in hide_marker3 else {3: m3.apply(marker_model_mm(30.0))}
            quads.update({t: ptr.apply(c) for t, c in pointer_corners().items()})
            img = np.full((cam.height, cam.width), 255, np.uint8)
            for j, (mid, X) in enumerate(sorted(quads.items())):
                img = np.minimum(img, render_marker_image(cam.project(X), cam.size,
                                                          marker_id=mid, pad_px=8,
                                                          seed=100 * i + 10 * k + j))
            frames.append(img)
        out[cam.name] = frames
    return out


def write_video(path: Path, frames: list[np.ndarray], fps: float = 30.0) -> Path:
    h, w = frames[0].shape
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h), False)
    assert vw.isOpened()
    for img in frames:
        vw.write(img)
    vw.release()
    return path


def write_videos(folder: Path, r: Rig, n: int = N_FRAMES, *,
                 hide_marker3: frozenset = frozenset()) -> dict[str, Path]:
    frames = render_frames(r, n, hide_marker3=hide_marker3)
    return {name: write_video(folder / f"{name}.avi", imgs) for name, imgs in frames.items()}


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


# -- the live service: declared tools, faults, real time, bad input ------------------------

class Listener(threading.Thread):
    """An OpenIGTLink client that connects as soon as the server is up and keeps everything."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port, self.messages, self.stop = port, [], False
        self.connected = threading.Event()
        self.closed_by_server = False

    def run(self):
        deadline = time.monotonic() + 30
        while not self.stop and time.monotonic() < deadline:
            try:
                c = IgtlClient(port=self.port).connect(timeout_s=0.5)
                break
            except OSError:
                time.sleep(0.02)
        else:
            return
        self.connected.set()
        with c:
            while not self.stop and not c.closed:
                self.messages += c.receive(timeout_s=0.05)
            self.closed_by_server = c.closed


def frames_of(messages):
    """TRANSFORMs grouped by timestamp (one group per frame): [{device: (status, matrix)}]."""
    groups: dict[float, dict] = {}
    for m in messages:
        if m.type == "TRANSFORM":
            groups.setdefault(m.header.timestamp_s, {})[m.device] = (
                m.metadata.get("TransformStatus"), p.decode_transform(m.content))
    return [groups[t] for t in sorted(groups)]


@pytest.fixture(scope="module")
def hidden_scene(tmp_path_factory):
    """6 frames; marker 3 is hidden in frames 2 and 3."""
    d = tmp_path_factory.mktemp("hidden")
    r = rig()
    save_rig(r, d / "rig.yaml")
    videos = write_videos(d, r, 6, hide_marker3=frozenset({2, 3}))
    geom = write_geometry(d / "pointer.txt")
    (d / "tip.json").write_text(json.dumps({"tip_body_mm": TIP_BODY.tolist()}))
    return d, r, videos, geom


def test_declared_tools_in_every_frame_hidden_ones_invalid(hidden_scene, tmp_path, capsys):
    d, r, videos, geom = hidden_scene
    port = free_port()
    lis = Listener(port)
    lis.start()
    code = main(_args(d, videos, geom, "--igtl-port", str(port), "--marker-id", "3",
                      "--marker-id", "4", "--wait-for-client", str(TIMEOUT_S),
                      "--out", str(tmp_path)))
    lis.join(TIMEOUT_S)
    assert code == 0 and lis.closed_by_server
    frames = frames_of(lis.messages)
    assert len(frames) == 6
    for i, f in enumerate(frames):
        assert list(f)[:4] == ["Marker3", "Marker4", "Pointer", "PointerTip"]
        m3, ptr = truth(i)
        s3, M3 = f["Marker3"]
        if i in (2, 3):  # hidden: INVALID, identity, in every frame it is hidden
            assert s3 == "INVALID"
            np.testing.assert_array_equal(M3, np.eye(4))
        else:
            assert s3 == "OK" and np.linalg.norm(M3[:3, 3] - m3.t) < 0.5
        assert f["Marker4"][0] == "INVALID"  # declared, never seen
        assert f["Pointer"][0] == f["PointerTip"][0] == "OK"
        assert np.linalg.norm(f["Pointer"][1][:3, 3] - ptr.t) < 0.5
        assert f["Marker5"][0] == f["Marker6"][0] == "OK"  # undeclared, seen
    stats = json.loads((tmp_path / "stream.json").read_text())
    assert stats["tools"]["Marker3"] == {"ok": 4, "invalid": 2}
    assert stats["tools"]["Marker4"] == {"ok": 0, "invalid": 6}
    assert stats["declared_tools"] == ["Marker3", "Marker4", "Pointer", "PointerTip"]
    assert stats["frames_dropped"] == 0 and stats["faults"] == 0
    assert 0 < stats["latency_ms_p50"] <= stats["latency_ms_p95"] <= stats["latency_ms_p99"]
    assert stats["igtl_header_version"] == 2 and stats["igtl"]["connections"] == 1
    c = stats["igtl"]["clients"][0]
    assert c["produced"] == c["sent"] == len(lis.messages) and c["dropped"] == 0
    out = capsys.readouterr()
    assert "p50" in out.out and "p95" in out.out and "p99" in out.out
    assert "Traceback" not in out.err


def test_a_video_that_ends_early_sends_status_and_invalid(hidden_scene, tmp_path, capsys):
    d, r, videos, geom = hidden_scene
    short = write_video(tmp_path / "right_short.avi", render_frames(r, 3)["right"])
    port = free_port()
    lis = Listener(port)
    lis.start()
    code = main(["stream", "--rig", str(d / "rig.yaml"), "--camera", f"left={videos['left']}",
                 "--camera", f"right={short}", "--marker-length-mm", "30",
                 "--rigid-body", f"Pointer={geom}", "--igtl-port", str(port),
                 "--wait-for-client", str(TIMEOUT_S), "--out", str(tmp_path)])
    lis.join(TIMEOUT_S)
    assert code == 0
    status = [m for m in lis.messages if m.type == "STATUS"]
    assert len(status) == 1 and status[0].device == "right"
    st = p.decode_status(status[0].content)
    assert st.code == p.STATUS_NOT_PRESENT and st.error_name == "CameraFault"
    assert "video ended at frame 3" in st.text
    frames = frames_of(lis.messages)
    pointer = [f["Pointer"][0] for f in frames if "Pointer" in f]
    assert pointer[:3] == ["OK"] * 3 and set(pointer[3:]) == {"INVALID"} and len(pointer) >= 6
    stats = json.loads((tmp_path / "stream.json").read_text())
    assert stats["n_frames"] == 6 and stats["faults"] == 1
    assert stats["cameras"]["right"]["faults"] == 1
    assert [e["kind"] for e in stats["camera_events"]] == ["ended"]
    out = capsys.readouterr()
    assert "camera right: video ended at frame 3" in out.out and "1 camera faults" in out.out
    assert "Traceback" not in out.err


def test_an_unplugged_camera_is_reopened_and_the_server_keeps_running(scene, tmp_path):
    from _live_sources import FakeCapture, FakeSource, not_found

    d, r, videos, geom = scene
    frames = render_frames(r)
    period = 0.05
    size = r["left"].size
    left = FakeSource("left", [FakeCapture(size, n=4, period_s=period, frames=frames["left"]),
                               not_found("left"), not_found("left"),
                               FakeCapture(size, period_s=period, frames=frames["left"])],
                      live=True)
    right = FakeSource("right", [FakeCapture(size, period_s=period, frames=frames["right"])],
                       live=True)
    port = free_port()
    lis = Listener(port)
    lis.start()
    model = load_sksurgery_tag_geometry(geom, name="Pointer")
    # unplugged after 4 frames, away for 3 re-open attempts (>= 0.9 s)
    opts = StreamOptions(port=port, max_frames=40, wait_for_client_s=TIMEOUT_S,
                         reopen_initial_s=0.3, reopen_max_s=0.3, report_every_s=0)
    lines = []
    stats = run_stream(r, [left, right], tracking=TrackingOptions(marker_length_mm=30.0),
                       options=opts, bodies=[model], out=tmp_path, say=lines.append)
    lis.join(TIMEOUT_S)
    status = [(m.device, p.decode_status(m.content)) for m in lis.messages if m.type == "STATUS"]
    assert [(dev, s.code, s.error_name) for dev, s in status] == [
        ("left", p.STATUS_NOT_PRESENT, "CameraFault"), ("left", p.STATUS_OK, "OK")]
    # the Pointer: OK, then INVALID while the left camera is away, then OK again
    seq = [m.metadata["TransformStatus"] if m.type == "TRANSFORM" else "STATUS"
           for m in lis.messages if m.device in ("Pointer", "left")]
    i_lost, i_back = seq.index("STATUS"), len(seq) - 1 - seq[::-1].index("STATUS")
    assert seq[:i_lost] and set(seq[:i_lost]) == {"OK"}
    assert i_back > i_lost + 1 and set(seq[i_lost + 1:i_back]) == {"INVALID"}
    assert seq[i_back + 1:i_back + 3] == ["OK"] * 2  # (at the end the cameras stop apart)
    assert stats["faults"] == 1 and stats["recoveries"] == 1
    assert stats["cameras"]["left"]["recoveries"] == 1 and left.opened == 4
    assert stats["igtl"]["connections"] == 1 and lis.closed_by_server  # served to the end
    assert any("camera left: camera stopped delivering" in x for x in lines)


def test_realtime_timestamps_are_the_grab_times(scene, tmp_path):
    d, r, videos, geom = scene
    port = free_port()
    lis = Listener(port)
    lis.start()
    opts = StreamOptions(port=port, realtime=True, marker_ids=(3,), wait_for_client_s=TIMEOUT_S,
                         report_every_s=0)
    stats = run_stream(r, {n: str(v) for n, v in videos.items()},
                       tracking=TrackingOptions(marker_length_mm=30.0), options=opts,
                       say=lambda m: None)
    lis.join(TIMEOUT_S)
    stamps = sorted({m.header.timestamp_s for m in lis.messages if m.device == "Marker3"})
    assert len(stamps) == stats["n_frames"] >= 1 and stats["realtime"]
    # played at the recorded 30 fps: frame i was grabbed (due) at start + i / 30; a
    # tracker slower than that (a loaded machine) drops frames, counted
    k = (np.array(stamps) - stamps[0]) * 30
    np.testing.assert_allclose(k, np.round(k), atol=1e-4)
    assert stats["n_frames"] + stats["frames_dropped"] == N_FRAMES
    assert stats["wall_s"] >= (N_FRAMES - 1) / 30


def test_port_in_use_unknown_camera_and_header_version_exit_2(scene, capsys):
    d, r, videos, geom = scene
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        assert main(_args(d, videos, geom, "--igtl-port", str(port))) == 2
    err = capsys.readouterr().err
    assert f"field 'igtl-port': cannot open the OpenIGTLink server on port {port}" in err
    assert "Address already in use" in err and "Traceback" not in err
    assert main(_args(d, videos, geom, "--igtl-port", "0", "--camera", f"middle={videos['left']}")
                ) == 2
    err = capsys.readouterr().err
    assert "camera 'middle' is not in the rig (cameras: left, right)" in err
    with pytest.raises(SystemExit) as e:
        main(_args(d, videos, geom, "--igtl-header-version", "3"))
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--igtl-header-version: invalid choice: 3 (choose from 1, 2)" in err
    assert main(_args(d, videos, geom, "--igtl-port", "0", "--igtl-host", "no-such-if0")) == 2
    assert "neither an address nor a network interface" in capsys.readouterr().err
    assert main(_args(d, videos, geom, "--igtl-port", "0", "--min-cameras", "0")) == 2
    assert "field 'min-cameras': must be >= 1" in capsys.readouterr().err
