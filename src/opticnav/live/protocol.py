"""OpenIGTLink wire format: packing and parsing messages, header versions 1 and 2.

The specification is the OpenIGTLink protocol (openigtlink.org, ``Documents/Protocol``:
``header.md``, ``transform.md``, ``status.md``, ``capability.md``). Every number is
big-endian.

Header, 58 bytes, both versions::

    uint16 version | char[12] type | char[20] device name | uint64 timestamp
    | uint64 body size | uint64 CRC

- timestamp: the upper 32 bits are seconds since 1970-01-01 UTC, the lower 32 bits
  the fraction of a second in units of 2**-32 s;
- CRC: CRC-64/ECMA-182 of the whole body (polynomial 0x42F0E1EBA9EA3693, most
  significant bit first, initial value 0, no final xor).

Header version 2 (OpenIGTLink 3; what 3D Slicer and PLUS send) wraps the content::

    extended header: uint16 its size (12) | uint16 metadata header size
                     | uint32 metadata size | uint32 message id
    content
    metadata header: uint16 count, then per entry uint16 key size,
                     uint16 value encoding (IANA MIBenum, 3 = US-ASCII), uint32 value size
    metadata:        key 0, value 0, key 1, value 1, ...

The metadata header size counts its 2-byte count. Keys are written sorted: the
reference library writes its entries in insertion order but the key/value bytes
in sorted (``std::map``) order, so sorted keys are read the same way by both.

Contents packed here:

- ``TRANSFORM``: 12 float32, the upper 3x4 of the matrix column by column
  (R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ), mm. ``transform_message`` sends
  PLUS's convention: metadata ``TransformStatus`` = ``OK`` with the pose, or
  ``INVALID`` with the identity matrix (a tool not seen: never a stale pose). With
  header version 1 there is no metadata, so an invalid tool arrives as identity.
- ``STATUS``: uint16 code, int64 sub-code, char[20] error name, NUL-terminated text.
- ``CAPABILITY``: n x char[12] message type names.

``MessageReader`` parses a byte stream incrementally; a stream that is not
OpenIGTLink (unknown header version, a type name that is not printable ASCII, a
body larger than ``max_body_bytes``, an extended header that does not fit its
body) raises ``ProtocolError``. Bodies larger than ``keep_body_bytes`` are skipped
without being buffered.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from opticnav._checks import as_array

HEADER_SIZE = 58
EXTENDED_HEADER_SIZE = 12
HEADER_VERSIONS = (1, 2)
TYPE_BYTES = 12
NAME_BYTES = 20
MAX_BODY_BYTES = 256 * 2**20   # larger bodies are taken as garbage
KEEP_BODY_BYTES = 64 * 2**10   # larger bodies are skipped unread
ENCODING_US_ASCII = 3
ENCODING_UTF8 = 106

TRANSFORM_STATUS_KEY = "TransformStatus"
STATUS_OK_TEXT = "OK"
STATUS_INVALID_TEXT = "INVALID"

# STATUS codes (igtlStatusMessage.h)
STATUS_OK = 1
STATUS_UNKNOWN_ERROR = 2
STATUS_NOT_FOUND = 4
STATUS_BUSY = 6
STATUS_TIME_OUT = 7
STATUS_UNKNOWN_INSTRUCTION = 12
STATUS_NOT_READY = 13
STATUS_NOT_PRESENT = 16
STATUS_SHUT_DOWN = 19

_HEADER = struct.Struct(">H12s20sQQQ")
_EXTENDED = struct.Struct(">HHII")
_META_COUNT = struct.Struct(">H")
_META_ENTRY = struct.Struct(">HHI")
_TRANSFORM = struct.Struct(">12f")
_STATUS = struct.Struct(">Hq20s")
_TRANSFORM_ORDER = (0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11)  # row-major 3x4 -> column by column

CRC64_POLY = 0x42F0E1EBA9EA3693
_MASK64 = (1 << 64) - 1


class ProtocolError(ValueError):
    """Bytes that are not an OpenIGTLink message (bad header, absurd size, ...)."""


# -- CRC-64/ECMA-182 ---------------------------------------------------------------

def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i << 56
        for _ in range(8):
            c = ((c << 1) ^ CRC64_POLY) if c & (1 << 63) else (c << 1)
        table.append(c & _MASK64)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc64(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-64/ECMA-182 (OpenIGTLink's): ``crc64(b"123456789") == 0x6C40DF5F0B497347``."""
    table = _CRC_TABLE
    for b in bytes(data):
        crc = ((crc << 8) & _MASK64) ^ table[(crc >> 56) ^ b]
    return crc


# -- timestamps --------------------------------------------------------------------

def encode_timestamp(t_s: float) -> int:
    """Seconds since 1970 (UTC) -> the header's 64-bit timestamp (32.32 fixed point)."""
    t = float(t_s)
    if not math.isfinite(t) or not 0 <= t < 2**32:
        raise ValueError(f"timestamp_s: expected seconds in [0, 2**32), got {t_s!r}")
    sec = int(t)
    frac = int(round((t - sec) * 2**32))
    if frac >= 2**32:
        sec, frac = sec + 1, 0
    return (sec << 32) | frac


def decode_timestamp(ts: int) -> float:
    """The header's 64-bit timestamp -> seconds since 1970 (UTC)."""
    return (ts >> 32) + (ts & 0xFFFFFFFF) / 2**32


# -- packing -----------------------------------------------------------------------

def check_device_name(name: str) -> str:
    """A valid device name: 1..20 ASCII characters (``ValueError`` otherwise)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"device name: expected a non-empty string, got {name!r}")
    try:
        n = len(name.encode("ascii"))
    except UnicodeEncodeError:
        raise ValueError(f"device name {name!r}: must be ASCII") from None
    if n > NAME_BYTES:
        raise ValueError(f"device name {name!r}: at most {NAME_BYTES} characters")
    return name


def _ascii_field(text: str, size: int, what: str, *, allow_empty: bool) -> bytes:
    try:
        b = text.encode("ascii")
    except (UnicodeEncodeError, AttributeError):
        raise ValueError(f"{what}: expected an ASCII string, got {text!r}") from None
    if len(b) > size or (not b and not allow_empty) or not all(0x20 <= c < 0x7F for c in b):
        raise ValueError(f"{what}: expected {'0' if allow_empty else '1'}..{size} printable "
                         f"ASCII characters, got {text!r}")
    return b


def check_header_version(version: int) -> int:
    if isinstance(version, bool) or version not in HEADER_VERSIONS:
        raise ValueError(f"header_version: expected 1 or 2, got {version!r}")
    return int(version)


def _metadata_bytes(metadata: Mapping[str, str]) -> tuple[bytes, bytes]:
    entries = [_META_COUNT.pack(len(metadata))]
    values = []
    for key in sorted(metadata):
        k = key.encode("utf-8")
        value = metadata[key]
        try:
            v, enc = value.encode("ascii"), ENCODING_US_ASCII
        except UnicodeEncodeError:
            v, enc = value.encode("utf-8"), ENCODING_UTF8
        if not k or len(k) > 0xFFFF:
            raise ValueError(f"metadata key {key!r}: expected 1..65535 bytes")
        entries.append(_META_ENTRY.pack(len(k), enc, len(v)))
        values += [k, v]
    return b"".join(entries), b"".join(values)


def pack_message(type_name: str, device: str, content: bytes, *, timestamp_s: float,
                 header_version: int = 2, metadata: Mapping[str, str] | None = None,
                 message_id: int = 0) -> bytes:
    """One complete message (header + body) as bytes.

    ``metadata`` needs header version 2 (``ValueError`` with version 1, rather than
    losing it silently). ``device`` may be empty (replies to queries without one).
    """
    version = check_header_version(header_version)
    t = _ascii_field(type_name, TYPE_BYTES, "type_name", allow_empty=False)
    d = _ascii_field(device, NAME_BYTES, "device", allow_empty=True)
    ts = encode_timestamp(timestamp_s)
    if version == 1:
        if metadata:
            raise ValueError("metadata: needs header version 2")
        body = bytes(content)
    else:
        meta_header, meta = _metadata_bytes(metadata or {})
        body = b"".join((_EXTENDED.pack(EXTENDED_HEADER_SIZE, len(meta_header), len(meta),
                                        int(message_id)), content, meta_header, meta))
    return _HEADER.pack(version, t, d, ts, len(body), crc64(body)) + body


def transform_content(matrix) -> bytes:
    """The 48-byte TRANSFORM content of a 4x4 matrix (mm)."""
    M = as_array(matrix, (4, 4), "matrix")
    if not np.allclose(M[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"matrix: the last row must be [0 0 0 1], got {M[3]}")
    flat = M[:3, :].ravel()
    return _TRANSFORM.pack(*(float(flat[i]) for i in _TRANSFORM_ORDER))


_IDENTITY_CONTENT = transform_content(np.eye(4))


def transform_message(device: str, matrix, *, timestamp_s: float,
                      header_version: int = 2) -> bytes:
    """A TRANSFORM as PLUS sends it: ``matrix`` (4x4, mm) is ``OK``; ``None`` is ``INVALID``.

    ``INVALID`` carries the identity matrix, never a pose. With header version 1
    the status cannot be sent (no metadata): only the identity says it.
    """
    name = check_device_name(device)
    if matrix is None:
        content, status = _IDENTITY_CONTENT, STATUS_INVALID_TEXT
    else:
        content, status = transform_content(matrix), STATUS_OK_TEXT
    meta = {TRANSFORM_STATUS_KEY: status} if header_version == 2 else None
    return pack_message("TRANSFORM", name, content, timestamp_s=timestamp_s,
                        header_version=header_version, metadata=meta)


def status_content(code: int, *, error_name: str = "", text: str = "", subcode: int = 0) -> bytes:
    if not 0 <= int(code) <= 0xFFFF:
        raise ValueError(f"code: expected 0..65535, got {code}")
    name = _ascii_field(error_name, NAME_BYTES, "error_name", allow_empty=True)
    return _STATUS.pack(int(code), int(subcode), name) + text.encode("utf-8") + b"\0"


def status_message(device: str, code: int, *, timestamp_s: float, header_version: int = 2,
                   error_name: str = "", text: str = "", subcode: int = 0) -> bytes:
    """A STATUS message (``code``: ``STATUS_OK``, ``STATUS_NOT_PRESENT``, ...)."""
    return pack_message("STATUS", device, status_content(code, error_name=error_name, text=text,
                                                          subcode=subcode),
                        timestamp_s=timestamp_s, header_version=header_version)


def capability_message(types: Iterable[str], *, timestamp_s: float, header_version: int = 2,
                       device: str = "") -> bytes:
    """A CAPABILITY message listing the message types this end sends."""
    content = b"".join(struct.pack("12s", _ascii_field(t, TYPE_BYTES, "types", allow_empty=False))
                       for t in types)
    return pack_message("CAPABILITY", device, content, timestamp_s=timestamp_s,
                        header_version=header_version)


# -- parsing -----------------------------------------------------------------------

@dataclass(frozen=True)
class Header:
    version: int
    type: str
    device: str
    timestamp_s: float
    body_size: int
    crc: int


@dataclass(frozen=True, eq=False)
class Message:
    """A parsed message. ``content`` is the body without the extended header and
    metadata; ``crc_ok`` is None (and ``content`` empty) when the body was skipped."""

    header: Header
    content: bytes
    metadata: dict[str, str] = field(default_factory=dict)
    message_id: int = 0
    crc_ok: bool | None = True

    @property
    def type(self) -> str:
        return self.header.type

    @property
    def device(self) -> str:
        return self.header.device


def _text_field(raw: bytes, what: str, *, allow_empty: bool) -> str:
    text = raw.split(b"\0", 1)[0]
    if (not text and not allow_empty) or not all(0x20 <= c < 0x7F for c in text):
        raise ProtocolError(f"{what} is not printable ASCII: {raw!r}")
    return text.decode("ascii")


def parse_header(data: bytes, *, max_body_bytes: int = MAX_BODY_BYTES) -> Header:
    """The 58-byte header; ``ProtocolError`` if it is not an OpenIGTLink header."""
    if len(data) != HEADER_SIZE:
        raise ProtocolError(f"header: expected {HEADER_SIZE} bytes, got {len(data)}")
    version, t, d, ts, size, crc = _HEADER.unpack(data)
    if version not in HEADER_VERSIONS:
        raise ProtocolError(f"unknown header version {version}")
    type_name = _text_field(t, "message type", allow_empty=False)
    device = _text_field(d, "device name", allow_empty=True)
    if size > max_body_bytes:
        raise ProtocolError(f"body of {size} bytes (more than {max_body_bytes})")
    if version == 2 and size < EXTENDED_HEADER_SIZE:
        raise ProtocolError(f"header version 2 with a body of {size} bytes (no extended header)")
    return Header(version, type_name, device, decode_timestamp(ts), size, crc)


def _parse_metadata(header_bytes: bytes, meta: bytes) -> dict[str, str]:
    if len(header_bytes) < _META_COUNT.size:
        return {}
    (count,) = _META_COUNT.unpack_from(header_bytes)
    if len(header_bytes) != _META_COUNT.size + count * _META_ENTRY.size:
        raise ProtocolError(f"metadata header of {len(header_bytes)} bytes for {count} entries")
    out: dict[str, str] = {}
    pos = 0
    for i in range(count):
        ksize, enc, vsize = _META_ENTRY.unpack_from(header_bytes, 2 + i * _META_ENTRY.size)
        if pos + ksize + vsize > len(meta):
            raise ProtocolError("metadata entries overrun the metadata")
        key = meta[pos:pos + ksize].decode("utf-8", "replace")
        value = meta[pos + ksize:pos + ksize + vsize]
        pos += ksize + vsize
        out[key] = value.decode("ascii" if enc == ENCODING_US_ASCII else "utf-8", "replace")
    return out


def parse_body(header: Header, body: bytes) -> Message:
    """A message from its header and body (CRC checked, extended header and metadata read)."""
    if len(body) != header.body_size:
        raise ProtocolError(f"body: expected {header.body_size} bytes, got {len(body)}")
    crc_ok = crc64(body) == header.crc
    if header.version == 1:
        return Message(header, bytes(body), {}, 0, crc_ok)
    ext_size, meta_header_size, meta_size, message_id = _EXTENDED.unpack_from(body)
    if ext_size < EXTENDED_HEADER_SIZE or ext_size + meta_header_size + meta_size > len(body):
        raise ProtocolError(f"extended header ({ext_size}, {meta_header_size}, {meta_size}) "
                            f"does not fit a body of {len(body)} bytes")
    end = len(body) - meta_header_size - meta_size
    content = bytes(body[ext_size:end])
    metadata = (_parse_metadata(bytes(body[end:end + meta_header_size]),
                                bytes(body[end + meta_header_size:])) if crc_ok else {})
    return Message(header, content, metadata, message_id, crc_ok)


class MessageReader:
    """Parse a byte stream into ``Message`` objects as the bytes arrive (``feed``)."""

    def __init__(self, *, max_body_bytes: int = MAX_BODY_BYTES,
                 keep_body_bytes: int = KEEP_BODY_BYTES):
        self.max_body_bytes = int(max_body_bytes)
        self.keep_body_bytes = int(keep_body_bytes)
        self._buf = bytearray()
        self._header: Header | None = None
        self._skip = 0

    @property
    def pending_bytes(self) -> int:
        """Bytes of an incomplete message held (bounded by ``keep_body_bytes`` + 58)."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Message]:
        """The messages completed by ``data`` (``ProtocolError`` on garbage)."""
        out: list[Message] = []
        buf = self._buf
        buf += data
        pos = 0
        try:
            while True:
                if self._skip:
                    n = min(self._skip, len(buf) - pos)
                    self._skip -= n
                    pos += n
                    if self._skip:
                        break
                    out.append(Message(self._header, b"", {}, 0, None))
                    self._header = None
                    continue
                if self._header is None:
                    if len(buf) - pos < HEADER_SIZE:
                        break
                    h = parse_header(bytes(buf[pos:pos + HEADER_SIZE]),
                                     max_body_bytes=self.max_body_bytes)
                    pos += HEADER_SIZE
                    self._header = h
                    if h.body_size > self.keep_body_bytes:
                        self._skip = h.body_size
                        continue
                h = self._header
                if len(buf) - pos < h.body_size:
                    break
                out.append(parse_body(h, bytes(buf[pos:pos + h.body_size])))
                pos += h.body_size
                self._header = None
        finally:
            del buf[:pos]
        return out


# -- decoding contents ---------------------------------------------------------------

def decode_transform(content: bytes) -> np.ndarray:
    """4x4 float64 matrix of a TRANSFORM content."""
    if len(content) != _TRANSFORM.size:
        raise ProtocolError(f"TRANSFORM content: expected 48 bytes, got {len(content)}")
    v = _TRANSFORM.unpack(content)
    M = np.eye(4)
    M[:3, :] = np.array(v).reshape(4, 3).T
    return M


@dataclass(frozen=True)
class Status:
    code: int
    subcode: int
    error_name: str
    text: str


def decode_status(content: bytes) -> Status:
    if len(content) < _STATUS.size:
        raise ProtocolError(f"STATUS content: expected >= {_STATUS.size} bytes, got {len(content)}")
    code, sub, name = _STATUS.unpack_from(content)
    text = content[_STATUS.size:].split(b"\0", 1)[0].decode("utf-8", "replace")
    return Status(code, sub, name.split(b"\0", 1)[0].decode("ascii", "replace"), text)


def decode_capability(content: bytes) -> list[str]:
    if len(content) % TYPE_BYTES:
        raise ProtocolError(f"CAPABILITY content of {len(content)} bytes")
    return [content[i:i + TYPE_BYTES].split(b"\0", 1)[0].decode("ascii", "replace")
            for i in range(0, len(content), TYPE_BYTES)]
