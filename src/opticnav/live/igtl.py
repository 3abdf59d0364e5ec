"""OpenIGTLink output to 3D Slicer (OpenIGTLinkIF) with pyigtl.

``IgtlSender`` is a server, as PLUS is: Slicer connects to it as a client
(OpenIGTLinkIF: new connector, type client, host, port 18944). It sends one
``TRANSFORM`` message per marker / rigid body, device names ``Marker<id>`` (or the
rigid body's name), 4x4 matrices in mm, and optionally ``POINT`` (fiducials,
features) and ``IMAGE`` (camera frames) messages.

Poses are ``world_from_marker`` in opticnav's world (the rig's frame). Every axis
change goes through ``opticnav.conventions.igtl_matrix`` (the one home of the
convention): OpenIGTLink carries LPS and Slicer's OpenIGTLinkIF converts it to
its RAS scene, and opticnav's world frame is taken as LPS by default
(``frames_space="LPS"``: sent unchanged); ``frames_space="RAS"`` flips x and y.

Notes on pyigtl 0.3.4 (read from its source) that shape this module:

- ``OpenIGTLinkServer`` binds its port in its constructor and installs SIGINT /
  SIGTERM handlers, so it must be created in the main thread; ``IgtlSender`` does
  so only in ``start()`` (or ``with IgtlSender(...)``) and puts the previous
  handlers back in ``close()``.
- ``send_message(wait=True)`` blocks until a client has taken the message, i.e.
  forever without a client; the sender never waits, and by default drops
  messages while no client is connected (stale poses are worse than none).
- Port 0 picks a free port (read it back from ``IgtlSender.port``).
- ``local_server=True`` binds 127.0.0.1; any other ``host`` is passed to pyigtl
  as ``iface`` (a network interface name such as ``eth0`` on Linux).
- Device names are at most 20 bytes (the header field); longer names are an
  error here rather than silently cut.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Mapping, Sequence

import cv2
import numpy as np
import pyigtl

from opticnav import conventions
from opticnav._checks import as_array, as_points
from opticnav.conventions import Space
from opticnav.geometry.rigid import Rigid3

DEFAULT_PORT = 18944
MAX_NAME_BYTES = 20
LOOPBACK = ("127.0.0.1", "localhost")


def check_device_name(name: str) -> str:
    """A valid OpenIGTLink device name: 1..20 ASCII bytes (``ValueError`` otherwise)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"device name: expected a non-empty string, got {name!r}")
    try:
        n = len(name.encode("ascii"))
    except UnicodeEncodeError:
        raise ValueError(f"device name {name!r}: must be ASCII") from None
    if n > MAX_NAME_BYTES:
        raise ValueError(f"device name {name!r}: at most {MAX_NAME_BYTES} characters")
    return name


def device_name(marker: int | str, prefix: str = "Marker") -> str:
    """``7 -> "Marker7"``; a string (rigid body name) is used as it is."""
    if isinstance(marker, str):
        return check_device_name(marker)
    if isinstance(marker, bool) or int(marker) != marker:
        raise ValueError(f"marker: expected an integer id or a name, got {marker!r}")
    return check_device_name(f"{prefix}{int(marker)}")


def _as_rigid(pose) -> Rigid3:
    return pose if isinstance(pose, Rigid3) else Rigid3.from_matrix(pose)


def pose_matrix(world_from_marker: Rigid3 | np.ndarray, *,
                frames_space: Space = "LPS") -> np.ndarray:
    """4x4 float64 matrix (mm) to send for a pose: ``conventions.igtl_matrix``."""
    T = conventions.igtl_matrix(_as_rigid(world_from_marker), frames_space=frames_space)
    return as_array(T, (4, 4), "igtl_matrix")


def transform_message(name: str, world_from_marker: Rigid3 | np.ndarray, *,
                      frames_space: Space = "LPS",
                      timestamp: float | None = None) -> pyigtl.TransformMessage:
    """A ``TRANSFORM`` message for one pose."""
    return pyigtl.TransformMessage(pose_matrix(world_from_marker, frames_space=frames_space),
                                   timestamp=timestamp, device_name=check_device_name(name))


def point_message(name: str, points_mm, *, labels: Sequence[str] | None = None,
                  frames_space: Space = "LPS", timestamp: float | None = None,
                  diameter_mm: float = 2.0) -> pyigtl.PointMessage:
    """A ``POINT`` message for (N, 3) world points (mm); NaN rows are skipped."""
    p = as_points(points_mm, 3, "points_mm")
    keep = np.all(np.isfinite(p), axis=1)
    if labels is not None and len(labels) != len(p):
        raise ValueError(f"labels: expected {len(p)} labels, got {len(labels)}")
    idx = np.flatnonzero(keep)
    p = p[idx]
    # A point is the origin of a translated frame: convert it as that frame's pose.
    p = np.array([pose_matrix(Rigid3(np.eye(3), x), frames_space=frames_space)[:3, 3]
                  for x in p]).reshape(-1, 3)
    names = [labels[i] if labels is not None else str(i) for i in idx]
    return pyigtl.PointMessage(positions=p, names=names, diameters=[diameter_mm] * len(p),
                               timestamp=timestamp, device_name=check_device_name(name))


def image_message(name: str, image, *, pixel_mm: float = 1.0,
                  timestamp: float | None = None) -> pyigtl.ImageMessage:
    """An ``IMAGE`` message of a camera frame: grey (H, W) or BGR (H, W, 3) uint8.

    Sent as a single slice (1, H, W[, 3]); colour is reordered to RGB.
    """
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"image: expected uint8 (H, W) or (H, W, 3), got {img.dtype} "
                         f"{img.shape}")
    voxels = (cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img)[np.newaxis]
    ijk = np.diag([pixel_mm, pixel_mm, pixel_mm, 1.0])
    return pyigtl.ImageMessage(np.ascontiguousarray(voxels), ijk_to_world_matrix=ijk,
                               timestamp=timestamp, device_name=check_device_name(name))


class IgtlSender:
    """OpenIGTLink server streaming opticnav poses to Slicer.

    ``with IgtlSender(port=18944) as s: s.send_poses({7: world_from_marker})``.
    Nothing is bound until ``start()`` (called by ``with``); ``close()`` stops the
    server and is idempotent.
    """

    def __init__(self, port: int = DEFAULT_PORT, *, host: str = "127.0.0.1",
                 frames_space: Space = "LPS", device_prefix: str = "Marker",
                 drop_without_client: bool = True):
        if not (0 <= int(port) <= 65535):
            raise ValueError(f"port: expected 0..65535, got {port}")
        self.requested_port = int(port)
        self.host = host
        self.frames_space = frames_space
        self.device_prefix = device_prefix
        self.drop_without_client = drop_without_client
        self._server: pyigtl.OpenIGTLinkServer | None = None
        self._previous_handlers: dict[int, object] = {}

    # -- life cycle --
    def start(self) -> IgtlSender:
        if self._server is not None:
            return self
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("IgtlSender.start: call from the main thread (pyigtl installs "
                               "signal handlers)")
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        if self.host in LOOPBACK:
            server = pyigtl.OpenIGTLinkServer(port=self.requested_port, local_server=True)
        else:
            server = pyigtl.OpenIGTLinkServer(port=self.requested_port, local_server=False,
                                              iface=self.host)
        self._server = server
        self._previous_handlers = previous
        return self

    def close(self) -> None:
        server, self._server = self._server, None
        if server is None:
            return
        server.stop()
        if threading.current_thread() is threading.main_thread():
            for s, h in self._previous_handlers.items():
                signal.signal(s, h)  # type: ignore[arg-type]

    def __enter__(self) -> IgtlSender:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state --
    @property
    def running(self) -> bool:
        return self._server is not None

    @property
    def port(self) -> int:
        """The bound port (the free port chosen when 0 was asked for)."""
        if self._server is None:
            return self.requested_port
        return int(self._server.server_address[1])

    def is_connected(self) -> bool:
        return self._server is not None and bool(self._server.is_connected())

    def wait_for_client(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a client (Slicer) to connect."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.is_connected():
                return True
            time.sleep(0.01)
        return self.is_connected()

    # -- sending --
    def send(self, message: pyigtl.MessageBase) -> bool:
        """Queue a message (never blocks); False if dropped for want of a client."""
        if self._server is None:
            raise RuntimeError("IgtlSender: not started (use start() or a with block)")
        if self.drop_without_client and not self._server.is_connected():
            return False
        return bool(self._server.send_message(message, wait=False))

    def send_pose(self, marker: int | str, world_from_marker: Rigid3 | np.ndarray, *,
                  timestamp: float | None = None) -> bool:
        name = device_name(marker, self.device_prefix)
        return self.send(transform_message(name, world_from_marker, frames_space=self.frames_space,
                                           timestamp=timestamp))

    def send_poses(self, poses: Mapping[int | str, Rigid3 | np.ndarray], *,
                   timestamp: float | None = None) -> int:
        """One ``TRANSFORM`` per marker / rigid body; returns how many were queued."""
        ts = time.time() if timestamp is None else timestamp
        return sum(self.send_pose(m, T, timestamp=ts) for m, T in poses.items())

    def send_points(self, name: str, points_mm, *, labels: Sequence[str] | None = None,
                    timestamp: float | None = None) -> bool:
        return self.send(point_message(name, points_mm, labels=labels,
                                       frames_space=self.frames_space, timestamp=timestamp))

    def send_image(self, name: str, image, *, timestamp: float | None = None) -> bool:
        return self.send(image_message(name, image, timestamp=timestamp))
