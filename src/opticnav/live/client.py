"""A small blocking OpenIGTLink client (checks, tests and benchmarks of the server).

``with IgtlClient(port=18944) as c: messages = c.receive(10, timeout_s=2)`` connects
(in ``connect()`` or ``with``, never in the constructor) and parses what arrives
with ``live.protocol.MessageReader``. ``receive`` returns what came before the
timeout; ``closed`` turns True when the server closes the connection.
"""

from __future__ import annotations

import socket
import time

from opticnav.live import protocol
from opticnav.live.server import DEFAULT_PORT


class IgtlClient:
    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 recv_buffer_bytes: int = 0):
        self.host = host
        self.port = int(port)
        self.recv_buffer_bytes = int(recv_buffer_bytes)
        self.reader = protocol.MessageReader()
        self.sock: socket.socket | None = None
        self.closed = False
        self.bytes_received = 0

    def connect(self, timeout_s: float = 5.0) -> IgtlClient:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if self.recv_buffer_bytes:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.recv_buffer_bytes)
        sock.settimeout(timeout_s)
        try:
            sock.connect((self.host, self.port))
        except OSError:
            sock.close()
            raise
        self.sock = sock
        self.closed = False
        return self

    def __enter__(self) -> IgtlClient:
        return self.connect() if self.sock is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def receive(self, n: int | None = None, *, timeout_s: float = 1.0,
                max_bytes: int = 65536) -> list[protocol.Message]:
        """Messages received until ``n`` have come (None: until ``timeout_s`` passes)."""
        out: list[protocol.Message] = []
        deadline = time.monotonic() + timeout_s
        while not self.closed and (n is None or len(out) < n):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(max_bytes)
            except TimeoutError:
                break
            except ConnectionResetError:
                self.closed = True
                break
            if not data:
                self.closed = True
                break
            self.bytes_received += len(data)
            out += self.reader.feed(data)
        return out
