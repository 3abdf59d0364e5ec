"""The live service end to end: the OpenIGTLink reference library's example clients,
pyigtl's client, and a short soak (benchmarks/bench_stream_soak.py runs 10 minutes).

The C++ clients are built from Debian's ``openigtlink-examples`` against
``libopenigtlink-dev`` (OpenIGTLink 1.11: header version 1) with g++; the tests skip
where those are absent (``.ci/run`` installs them). pyigtl's client checks header
version 2 with PLUS's ``TransformStatus`` metadata.
"""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pyigtl
import pytest
from benchmarks.bench_stream_soak import MAX_RSS_GROWTH_MB, TOOLS, run_soak

from opticnav.geometry.rigid import Rigid3
from opticnav.live import protocol as p
from opticnav.live.server import IgtlServer, ServerOptions

EXAMPLES = Path("/usr/share/doc/openigtlink-examples/examples")
INCLUDE = Path("/usr/include/openigtlink")
CLIENTS = {"ReceiveClient": EXAMPLES / "Receiver" / "ReceiveClient.cxx",
           "TrackerClient": EXAMPLES / "Tracker" / "TrackerClient.cxx"}


@pytest.fixture(scope="session")
def reference_clients(tmp_path_factory) -> dict[str, Path]:
    """The example clients compiled with g++ (both at once)."""
    gxx = shutil.which("g++")
    if gxx is None:
        pytest.skip("g++ not installed")
    if not (INCLUDE / "igtlTransformMessage.h").is_file():
        pytest.skip("libopenigtlink-dev not installed (apt-get install libopenigtlink-dev)")
    missing = [str(s) for s in CLIENTS.values() if not s.is_file()]
    if missing:
        pytest.skip(f"openigtlink-examples not installed (no {missing[0]})")
    out = tmp_path_factory.mktemp("igtl-examples")
    procs = {name: subprocess.Popen([gxx, "-O1", "-o", str(out / name), f"-I{INCLUDE}", str(src),
                                     "-lOpenIGTLink"], stderr=subprocess.PIPE, text=True)
             for name, src in CLIENTS.items()}
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=120)
        if proc.returncode != 0:
            pytest.fail(f"building {name} failed:\n{err}")
    return {name: out / name for name in CLIENTS}


def _poses(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        M = Rigid3.from_rodrigues(rng.normal(size=3), np.zeros(3)).as_matrix()
        M[:3, 3] = np.round(rng.uniform(-400, 700, 3), 2)  # printed exactly at 6 digits
        out.append(M)
    return out


def _printed_matrices(stdout: str) -> list[np.ndarray]:
    """igtl::PrintMatrix blocks: '=============' then 4 rows of 4 comma-separated numbers."""
    blocks = re.findall(r"=============\n((?:[^\n=]+\n){4})=============", stdout)
    return [np.array([[float(v) for v in row.split(",")] for row in b.strip().splitlines()])
            for b in blocks]


def test_reference_receive_client_gets_every_frame_right(reference_clients):
    """ReceiveClient checks the CRC (Unpack(1)) and prints every TRANSFORM it accepts."""
    n_frames = 12
    poses = _poses(n_frames, seed=11)
    t0 = 1_797_000_000.0
    sent_transforms, stamps = [], []
    with IgtlServer(ServerOptions(port=0, header_version=1)) as srv:
        proc = subprocess.Popen([str(reference_clients["ReceiveClient"]), "127.0.0.1",
                                 str(srv.port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            assert srv.wait_for_clients(1, 10.0), "the reference client did not connect"
            for i, M in enumerate(poses):
                t = t0 + i / 30 + 0.000123
                frame = [p.transform_message("Marker7", M, timestamp_s=t, header_version=1),
                         p.transform_message("Marker3", None, timestamp_s=t, header_version=1)]
                sent_transforms += [M, np.eye(4)]
                stamps += [t, t]
                if i == 5:  # a corrupted message: the reference client must reject it
                    bad = bytearray(p.transform_message("Marker9", M, timestamp_s=t,
                                                        header_version=1))
                    bad[-5] ^= 0x40
                    frame.append(bytes(bad))
                    stamps.append(t)
                    frame.append(p.status_message("left", p.STATUS_NOT_PRESENT, timestamp_s=t,
                                                  header_version=1, error_name="CameraFault",
                                                  text="camera left: video ended"))
                    stamps.append(t)
                srv.broadcast(frame)
            assert srv.flush(5.0)
            time.sleep(0.3)
        finally:
            srv.close()  # the client exits when the server closes the connection
            out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    got = _printed_matrices(out)
    assert err.count("Receiving TRANSFORM data type.") == 2 * n_frames + 1
    assert len(got) == len(sent_transforms) == 2 * n_frames  # the corrupted one was rejected
    for M_got, M in zip(got, sent_transforms):
        np.testing.assert_allclose(M_got[:3, :3], M[:3, :3], rtol=0, atol=2e-6)
        np.testing.assert_allclose(M_got[:3, 3], M[:3, 3], rtol=0, atol=1e-4)
        np.testing.assert_array_equal(M_got[3], [0, 0, 0, 1])
    ts = [float(x) for x in re.findall(r"Time stamp: (\d+\.\d{9})", err)]
    assert len(ts) == len(stamps)
    np.testing.assert_allclose(ts, stamps, rtol=0, atol=1e-6)  # float64 input: ~0.2 us
    assert re.search(r"Code\s*: 16\n\s*SubCode\s*: 0\n\s*Error Name: CameraFault\n"
                     r"\s*Status\s*: camera left: video ended", err)


def test_reference_tracker_client_is_parsed_and_ignored(reference_clients):
    """TrackerClient sends TRANSFORMs: opticnav's reader agrees with what it printed
    (CRC included), and the server reads and ignores them while it keeps serving."""
    lsock = socket.create_server(("127.0.0.1", 0))
    proc = subprocess.Popen([str(reference_clients["TrackerClient"]), "127.0.0.1",
                             str(lsock.getsockname()[1]), "100"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        lsock.settimeout(10.0)
        conn, _ = lsock.accept()
        conn.settimeout(0.1)
        reader, got = p.MessageReader(), []
        deadline = time.monotonic() + 0.6
        while time.monotonic() < deadline:
            try:
                got += reader.feed(conn.recv(65536))
            except TimeoutError:
                pass
        conn.close()
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
        lsock.close()
    printed = _printed_matrices(out)
    assert len(got) >= 10 and len(printed) >= len(got)
    assert all(m.crc_ok and m.type == "TRANSFORM" and m.device == "Tracker" for m in got)
    for m, M in zip(got, printed):  # it prints each matrix before sending it
        np.testing.assert_allclose(p.decode_transform(m.content), M, rtol=1e-5, atol=1e-4)

    with IgtlServer(ServerOptions(port=0)) as srv:
        proc = subprocess.Popen([str(reference_clients["TrackerClient"]), "127.0.0.1",
                                 str(srv.port), "100"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        try:
            assert srv.wait_for_clients(1, 10.0)
            time.sleep(0.3)
            srv.broadcast([p.transform_message("Marker1", np.eye(4), timestamp_s=1.0)])
            assert srv.flush(2.0)
            (c,) = srv.stats().clients
        finally:
            proc.terminate()
            proc.communicate(timeout=10)
    assert c.received >= 5 and c.ignored == c.received and c.crc_errors == 0
    assert c.sent == 1 and c.closed_reason is None


def test_pyigtl_client_gets_header_v2_with_transform_status():
    M = _poses(1, seed=12)[0]
    with IgtlServer(ServerOptions(port=0, header_version=2)) as srv:
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", srv.port)
        try:
            assert srv.wait_for_clients(1, 10.0)
            t = time.time()
            srv.broadcast([p.transform_message("Marker7", M, timestamp_s=t),
                           p.transform_message("Marker3", None, timestamp_s=t)])
            ok = client.wait_for_message("Marker7", timeout=5)
            lost = client.wait_for_message("Marker3", timeout=5)
            assert ok is not None and lost is not None
            assert ok.header_version == lost.header_version == 2
            assert ok.metadata == {"TransformStatus": "OK"}
            assert lost.metadata == {"TransformStatus": "INVALID"}
            np.testing.assert_allclose(ok.matrix, M, rtol=0, atol=1e-4)
            np.testing.assert_array_equal(lost.matrix, np.eye(4))
            assert abs(ok.timestamp - t) < 1e-6
            # the next frame: Marker7 hidden -> INVALID, never its last pose
            srv.broadcast([p.transform_message("Marker7", None, timestamp_s=t + 1 / 30)])
            hidden = client.wait_for_message("Marker7", timeout=5)
            assert hidden.metadata == {"TransformStatus": "INVALID"}
            np.testing.assert_array_equal(hidden.matrix, np.eye(4))
        finally:
            client.stop()


@pytest.mark.slow
def test_short_soak_three_clients():
    r = run_soak(15.0)
    assert r["errors"] == []
    assert r["balance_ok"]  # sent + dropped = produced, every connection
    assert r["stays"]["produced"] == r["stays"]["sent"] == r["stays"]["received"] \
        == r["produced_total"] == len(TOOLS) * r["frames"]
    assert r["stays"]["dropped"] == 0
    assert r["slow"]["dropped"] > 0 and r["slow"]["received"] == r["slow"]["sent"]
    assert r["rejoins"]["sessions"] >= 5 and r["rejoins"]["matched"] == r["rejoins"]["sessions"]
    assert r["rss_growth_mb"] <= MAX_RSS_GROWTH_MB
    assert r["ok"]
