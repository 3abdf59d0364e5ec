"""OpenIGTLink wire format against the spec's check values and pyigtl's independent codec."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from pyigtl.messages import CRC64 as PYIGTL_CRC64  # crcmod, an independent CRC-64 code
from pyigtl.messages import MessageBase, TransformMessage

from opticnav.geometry.rigid import Rigid3
from opticnav.live import protocol as p

T_EXACT = 1_700_000_000.25  # a timestamp whose fraction both codecs encode exactly


def random_pose(rng) -> np.ndarray:
    return Rigid3.from_rodrigues(rng.normal(size=3), rng.uniform(-500, 500, 3)).as_matrix()


def pyigtl_decode(data: bytes):
    h = MessageBase.parse_header(data[:p.HEADER_SIZE])
    m = MessageBase.create_message(h["message_type"])
    m.unpack(h, data[p.HEADER_SIZE:p.HEADER_SIZE + h["body_size"]])
    return h, m


def test_crc64_check_value_and_reference():
    # CRC-64/ECMA-182 catalogue check value, then crcmod on random data.
    assert p.crc64(b"123456789") == 0x6C40DF5F0B497347
    assert p.crc64(b"") == 0
    rng = np.random.default_rng(1)
    for n in (1, 7, 48, 1000):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert p.crc64(data) == PYIGTL_CRC64(data)
        # incremental = whole
        assert p.crc64(data[n // 2:], p.crc64(data[:n // 2])) == p.crc64(data)


def test_timestamps_are_32_32_fixed_point():
    assert p.encode_timestamp(12345.75) == (12345 << 32) | 0xC0000000
    assert p.decode_timestamp((7 << 32) | 0x80000000) == 7.5
    for t in (0.0, 1.0 - 2**-40, 1_797_000_000.123456, 4294967295.5):
        assert abs(p.decode_timestamp(p.encode_timestamp(t)) - t) <= 2**-32
    for bad in (-1.0, float("nan"), 2.0**32):
        with pytest.raises(ValueError, match="timestamp_s"):
            p.encode_timestamp(bad)


@pytest.mark.parametrize("version", [1, 2])
def test_transform_is_byte_identical_to_pyigtl(version):
    rng = np.random.default_rng(2)
    M = random_pose(rng)
    ours = p.transform_message("Marker7", M, timestamp_s=T_EXACT, header_version=version)
    ref = TransformMessage(M, timestamp=T_EXACT, device_name="Marker7")
    ref.header_version = version
    if version == 2:
        ref.metadata = {"TransformStatus": "OK"}
    assert ours == ref.pack()


@pytest.mark.parametrize("version", [1, 2])
def test_pyigtl_decodes_ours(version):
    rng = np.random.default_rng(3)
    M = random_pose(rng)
    t = 1_797_511_055.123456
    h, m = pyigtl_decode(p.transform_message("Pointer", M, timestamp_s=t,
                                             header_version=version))
    assert (h["header_version"], h["message_type"], h["device_name"]) == (version, "TRANSFORM",
                                                                          "Pointer")
    assert abs(h["timestamp"] - t) < 1e-6
    np.testing.assert_allclose(m.matrix, M.astype(np.float32), rtol=0, atol=1e-4)
    assert m.metadata == ({"TransformStatus": "OK"} if version == 2 else {})


def test_invalid_tool_is_identity_with_status():
    rng = np.random.default_rng(4)
    ok = p.transform_message("Marker3", random_pose(rng), timestamp_s=T_EXACT)
    bad = p.transform_message("Marker3", None, timestamp_s=T_EXACT)
    (m_ok,) = p.MessageReader().feed(ok)
    (m_bad,) = p.MessageReader().feed(bad)
    assert m_ok.metadata == {"TransformStatus": "OK"}
    assert m_bad.metadata == {"TransformStatus": "INVALID"}
    np.testing.assert_array_equal(p.decode_transform(m_bad.content), np.eye(4))
    # header version 1: no metadata, identity only
    (m1,) = p.MessageReader().feed(p.transform_message("Marker3", None, timestamp_s=T_EXACT,
                                                       header_version=1))
    assert m1.header.version == 1 and m1.metadata == {}
    np.testing.assert_array_equal(p.decode_transform(m1.content), np.eye(4))


def test_reader_parses_pyigtl_messages_and_any_split():
    rng = np.random.default_rng(5)
    refs, stream = [], b""
    for i in range(6):
        M = random_pose(rng)
        msg = TransformMessage(M, timestamp=T_EXACT + i, device_name=f"Tool{i}")
        msg.header_version = 1 + i % 2
        if msg.header_version == 2:
            msg.metadata = {"TransformStatus": "OK", "Zeta": "z" * i, "Alpha": "a"}
        refs.append((msg, M))
        stream += msg.pack()
    for chunk in (1, 7, 58, 1000):
        r = p.MessageReader()
        got = [m for k in range(0, len(stream), chunk) for m in r.feed(stream[k:k + chunk])]
        assert len(got) == len(refs) and r.pending_bytes == 0
        for m, (msg, M) in zip(got, refs):
            assert m.crc_ok and m.device == msg.device_name
            assert m.header.version == msg.header_version
            assert m.header.timestamp_s == msg.timestamp
            assert m.metadata == msg.metadata
            np.testing.assert_allclose(p.decode_transform(m.content), M, atol=1e-4)


def test_metadata_keys_sorted_and_round_trip():
    meta = {"b": "2", "TransformStatus": "OK", "a": "ünï"}
    data = p.pack_message("TRANSFORM", "x", p.transform_content(np.eye(4)), timestamp_s=1.0,
                          metadata=meta)
    (m,) = p.MessageReader().feed(data)
    assert m.metadata == meta
    h, ref = pyigtl_decode(data)
    assert ref.metadata == meta


def test_status_and_capability_round_trip():
    data = p.status_message("left", p.STATUS_NOT_PRESENT, timestamp_s=5.5, error_name="CameraFault",
                            text="video ended at frame 12", subcode=-3)
    (m,) = p.MessageReader().feed(data)
    assert m.type == "STATUS" and m.device == "left"
    s = p.decode_status(m.content)
    assert (s.code, s.subcode, s.error_name, s.text) == (16, -3, "CameraFault",
                                                         "video ended at frame 12")
    assert m.content.endswith(b"\0")  # NUL-terminated, as the reference library writes it
    (c,) = p.MessageReader().feed(p.capability_message(["TRANSFORM", "STATUS"], timestamp_s=1))
    assert p.decode_capability(c.content) == ["TRANSFORM", "STATUS"]


def _header(version=1, type_name=b"TRANSFORM", device=b"X", body_size=48):
    return struct.pack(">H12s20sQQQ", version, type_name, device, 0, body_size, 0)


@pytest.mark.parametrize("header, match", [
    (_header(version=7), "unknown header version 7"),
    (_header(version=0), "unknown header version 0"),
    (_header(type_name=b"\x01\x02garbage"), "message type is not printable"),
    (_header(type_name=b""), "message type is not printable"),
    (_header(device=b"\xff\xfe"), "device name is not printable"),
    (_header(body_size=2**63), "body of 9223372036854775808 bytes"),
    (_header(version=2, body_size=4), "no extended header"),
])
def test_garbage_headers_raise(header, match):
    with pytest.raises(p.ProtocolError, match=match):
        p.MessageReader().feed(header)


def test_inconsistent_extended_header_raises():
    body = struct.pack(">HHII", 12, 1000, 0, 0) + bytes(48)
    data = struct.pack(">H12s20sQQQ", 2, b"TRANSFORM", b"X", 0, len(body), p.crc64(body)) + body
    with pytest.raises(p.ProtocolError, match="does not fit"):
        p.MessageReader().feed(data)


def test_bad_crc_is_flagged_not_raised():
    data = bytearray(p.transform_message("M", np.eye(4), timestamp_s=1.0, header_version=1))
    data[-1] ^= 0x01
    (m,) = p.MessageReader().feed(bytes(data))
    assert m.crc_ok is False


def test_big_bodies_are_skipped_without_buffering():
    big = p.pack_message("IMAGE", "cam", bytes(300_000), timestamp_s=1.0, header_version=1)
    small = p.transform_message("M", np.eye(4), timestamp_s=1.0)
    r = p.MessageReader(keep_body_bytes=1000)
    got, peak = [], 0
    stream = big + small
    for k in range(0, len(stream), 4096):
        got += r.feed(stream[k:k + 4096])
        peak = max(peak, r.pending_bytes)
    assert [m.type for m in got] == ["IMAGE", "TRANSFORM"]
    assert got[0].crc_ok is None and got[0].content == b""
    assert got[1].crc_ok
    assert peak < 4096 + p.HEADER_SIZE + 1000


@pytest.mark.parametrize("kwargs, match", [
    ({"device": "A" * 21}, "at most 20"),
    ({"device": "Mårker"}, "ASCII"),
    ({"header_version": 3}, "header_version"),
    ({"matrix": np.ones((4, 4))}, "last row"),
    ({"matrix": np.full((4, 4), np.nan)}, "matrix"),
])
def test_bad_arguments_name_the_field(kwargs, match):
    args = {"device": "Marker1", "matrix": np.eye(4), "header_version": 2}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        p.transform_message(args["device"], args["matrix"], timestamp_s=1.0,
                            header_version=args["header_version"])


def test_metadata_needs_header_version_2():
    with pytest.raises(ValueError, match="metadata"):
        p.pack_message("TRANSFORM", "X", bytes(48), timestamp_s=1.0, header_version=1,
                       metadata={"TransformStatus": "OK"})
