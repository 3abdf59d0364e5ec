"""opticnav's OpenIGTLink server: several clients, one bounded queue each, never blocking.

``IgtlServer`` is a TCP server, as PLUS is: 3D Slicer (OpenIGTLinkIF, connector
type *client*) and other OpenIGTLink clients connect to it. The tracker hands it
packed messages (``live.protocol``) with ``broadcast``; one I/O thread (a
``selectors`` loop) writes them to every client and reads what clients send.

- **Clients.** Up to ``max_clients`` at once; a further connection is accepted,
  sent a ``STATUS`` (code ``BUSY``) and closed: refused cleanly, and counted.
- **Queues.** Each client has its own queue of at most ``queue_messages``
  messages. ``broadcast`` only appends to the queues (it never waits for a socket);
  a client that reads too slowly loses its *oldest* messages, counted as dropped
  for that client. Its socket send buffer is kept small (``send_buffer_bytes``) so
  that what a slow client reads is recent. Every message queued for a client is in
  the end either sent (written whole to its socket) or dropped (by the bound, or
  still queued when the client went away): ``produced == sent + dropped``.
- **Faults.** A client that disconnects, resets, or sends garbage (a header that is
  not OpenIGTLink, a body larger than ``max_body_bytes``) is closed alone, with the
  reason recorded (``stats()``) and reported through ``on_event``; no traceback.
- **Messages from clients.** Read and parsed (``MessageReader``): ``GET_STATUS`` is
  answered with a ``STATUS`` (OK), ``GET_CAPABIL`` with a ``CAPABILITY``; everything
  else (Slicer sends transforms, strings, ``STT_``/``STP_`` queries...) is counted
  and ignored. Messages with a bad CRC are counted and ignored.
- **Security.** It binds 127.0.0.1 unless ``host`` names another address (an IP,
  ``0.0.0.0`` for every interface, or on Linux an interface name such as ``eth0``).

Nothing is bound until ``start()`` (or ``with IgtlServer(...)``); ``start`` raises
``OSError`` when the port is taken. ``close()`` is idempotent. An unexpected error
in the I/O thread is kept and raised again by the next ``broadcast``.
"""

from __future__ import annotations

import errno
import selectors
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from opticnav.live import protocol
from opticnav.live.igtl import DEFAULT_PORT

CAPABILITIES = ("TRANSFORM", "STATUS", "CAPABILITY")
_WAKE = object()
_LISTEN = object()
_READ_CHUNK = 65536
_WRITE_BATCH = 64  # messages joined into one send() call


@dataclass(frozen=True)
class ServerOptions:
    """Server settings (validated; ``ValueError`` names the field)."""

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    max_clients: int = 4
    queue_messages: int = 256
    header_version: int = 2          # of the server's own replies and refusals
    max_body_bytes: int = protocol.MAX_BODY_BYTES
    send_buffer_bytes: int = 64 * 1024  # SO_SNDBUF of client sockets (0: system default)
    closed_history: int = 64         # closed clients kept in stats()

    def __post_init__(self):
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"host: expected an address or interface name, got {self.host!r}")
        if isinstance(self.port, bool) or not 0 <= int(self.port) <= 65535:
            raise ValueError(f"port: expected 0..65535 (0: any free port), got {self.port}")
        for name in ("max_clients", "queue_messages", "closed_history"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        protocol.check_header_version(self.header_version)
        if int(self.max_body_bytes) < protocol.EXTENDED_HEADER_SIZE:
            raise ValueError(f"max_body_bytes: too small ({self.max_body_bytes})")
        if int(self.send_buffer_bytes) < 0:
            raise ValueError(f"send_buffer_bytes: must be >= 0, got {self.send_buffer_bytes}")


@dataclass(frozen=True)
class ClientStats:
    """One client connection. Counts are messages; ``closed_reason`` is None while connected."""

    id: int
    peer: str
    connected_at_s: float
    produced: int
    sent: int
    dropped: int
    received: int
    ignored: int
    crc_errors: int
    closed_reason: str | None


@dataclass(frozen=True)
class ServerStats:
    port: int
    clients: tuple[ClientStats, ...]   # connected now
    closed: tuple[ClientStats, ...]    # the last ``closed_history`` closed ones
    connections: int                   # accepted, over the server's life
    refused: int                       # turned away (max_clients reached)
    closed_by_fault: int               # closed for garbage or a socket error
    produced: int                      # over every client, connected or closed
    sent: int
    dropped: int


class _Client:
    __slots__ = ("id", "sock", "peer", "connected_at_s", "queue", "reader", "produced", "sent",
                 "dropped", "received", "ignored", "crc_errors", "out", "out_pos", "out_ends",
                 "writing", "closed_reason")

    def __init__(self, cid: int, sock: socket.socket, peer: str, queue_messages: int,
                 max_body_bytes: int):
        self.id = cid
        self.sock = sock
        self.peer = peer
        self.connected_at_s = time.time()
        self.queue: deque[bytes] = deque(maxlen=queue_messages)
        self.reader = protocol.MessageReader(max_body_bytes=max_body_bytes)
        self.produced = self.sent = self.dropped = 0
        self.received = self.ignored = self.crc_errors = 0
        self.out: memoryview | None = None   # bytes being written (several messages)
        self.out_pos = 0
        self.out_ends: list[int] = []        # end offset of each message in ``out``
        self.writing = False                 # registered for EVENT_WRITE
        self.closed_reason: str | None = None

    def stats(self) -> ClientStats:
        return ClientStats(self.id, self.peer, self.connected_at_s, self.produced, self.sent,
                           self.dropped, self.received, self.ignored, self.crc_errors,
                           self.closed_reason)


def _interface_address(name: str) -> str | None:
    """IPv4 address of a network interface (Linux), or None."""
    if not sys.platform.startswith("linux"):
        return None
    import fcntl
    import struct

    try:
        socket.if_nametoindex(name)
    except OSError:
        return None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            packed = fcntl.ioctl(s.fileno(), 0x8915,  # SIOCGIFADDR
                                 struct.pack("256s", name.encode()[:15]))
        except OSError:
            return None
    return socket.inet_ntoa(packed[20:24])


def resolve_host(host: str) -> str:
    """The IPv4 address to bind for ``host`` (address, host name or interface name)."""
    try:
        return socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_STREAM)[0][4][0]
    except socket.gaierror:
        pass
    addr = _interface_address(host)
    if addr is None:
        raise ValueError(f"host: {host!r} is neither an address nor a network interface")
    return addr


def _socket_error(e: OSError) -> tuple[str, bool]:
    """(reason, is a fault) of a client socket error: a peer going away is no fault."""
    if e.errno in (errno.ECONNRESET, errno.EPIPE, errno.ECONNABORTED):
        return "reset by peer", False
    return f"connection error: {e.strerror or e}", True


class IgtlServer:
    """OpenIGTLink server for several clients (see the module docstring)."""

    def __init__(self, options: ServerOptions | None = None, *,
                 on_event: Callable[[str], None] | None = None):
        self.options = ServerOptions() if options is None else options
        self.on_event = on_event
        self._lock = threading.Lock()
        self._clients: dict[int, _Client] = {}
        self._closed: deque[ClientStats] = deque(maxlen=self.options.closed_history)
        self._next_id = 1
        self._connections = self._refused = self._faults = 0
        self._total_produced = self._total_sent = self._total_dropped = 0
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._wake_pending = False
        self._selector: selectors.BaseSelector | None = None
        self._thread: threading.Thread | None = None
        self._stop = False
        self._error: BaseException | None = None
        self._port = int(self.options.port)

    # -- life cycle ---------------------------------------------------------------------
    def start(self) -> IgtlServer:
        if self._thread is not None:
            return self
        addr = resolve_host(self.options.host)
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind((addr, int(self.options.port)))
            listener.listen(8)
            listener.setblocking(False)
        except OSError:
            listener.close()
            raise
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, _LISTEN)
        self._selector.register(self._wake_r, selectors.EVENT_READ, _WAKE)
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="opticnav-igtl-server",
                                        daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving: every client is closed (its queued messages count as dropped)."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop = True
        self._wake()
        thread.join(timeout=5.0)
        with self._lock:
            clients = list(self._clients.values())
        for c in clients:
            self._close_client(c, "server closed", False)
        for s in (self._listener, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        if self._selector is not None:
            self._selector.close()
        self._listener = self._wake_r = self._wake_w = self._selector = None

    def __enter__(self) -> IgtlServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state --------------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The bound port (the free one chosen when port 0 was asked for)."""
        return self._port

    @property
    def address(self) -> tuple[str, int] | None:
        """(address, port) the server listens on; None before ``start()``."""
        return None if self._listener is None else self._listener.getsockname()[:2]

    @property
    def running(self) -> bool:
        return self._thread is not None

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def wait_for_clients(self, n: int = 1, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.n_clients >= n:
                return True
            time.sleep(0.005)
        return self.n_clients >= n

    def stats(self) -> ServerStats:
        with self._lock:
            clients = tuple(c.stats() for c in self._clients.values())
            return ServerStats(self._port, clients, tuple(self._closed), self._connections,
                               self._refused, self._faults, self._total_produced,
                               self._total_sent, self._total_dropped)

    def flush(self, timeout_s: float = 1.0) -> bool:
        """Wait until every client's queue is written out (True) or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                busy = any(c.queue or c.out is not None for c in self._clients.values())
            if not busy:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)

    # -- sending ------------------------------------------------------------------------
    def broadcast(self, messages: Sequence[bytes]) -> int:
        """Queue packed messages for every connected client; returns how many clients.

        Never blocks on a socket. A full queue drops its oldest messages (counted).
        """
        if self._error is not None:
            raise RuntimeError("OpenIGTLink server thread failed") from self._error
        if self._thread is None:
            raise RuntimeError("IgtlServer: not started (use start() or a with block)")
        n = len(messages)
        if not n:
            return 0
        with self._lock:
            clients = list(self._clients.values())
            for c in clients:
                self._enqueue(c, messages)
        if clients:
            self._wake()
        return len(clients)

    def _enqueue(self, c: _Client, messages: Sequence[bytes]) -> None:
        """Append to a client's queue (lock held), counting what the bound pushes out."""
        over = len(c.queue) + len(messages) - c.queue.maxlen
        if over > 0:
            c.dropped += over
            self._total_dropped += over
        c.produced += len(messages)
        self._total_produced += len(messages)
        c.queue.extend(messages)

    def _wake(self) -> None:
        if self._wake_pending or self._wake_w is None:
            return
        self._wake_pending = True
        try:
            self._wake_w.send(b"\0")
        except (BlockingIOError, OSError):
            pass

    def _event(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)

    # -- the I/O thread ---------------------------------------------------------------
    def _run(self) -> None:
        try:
            while not self._stop:
                for key, mask in self._selector.select(timeout=0.5):
                    if key.data is _WAKE:
                        self._drain_wake()
                    elif key.data is _LISTEN:
                        self._accept()
                    else:
                        c: _Client = key.data
                        if mask & selectors.EVENT_READ and c.closed_reason is None:
                            self._read(c)
                        if mask & selectors.EVENT_WRITE and c.closed_reason is None:
                            self._write(c)
                with self._lock:
                    pending = [c for c in self._clients.values()
                               if (c.queue or c.out is not None) and not c.writing]
                for c in pending:
                    self._write(c)
        except BaseException as e:  # kept for broadcast() to raise in the tracker's thread
            self._error = e

    def _drain_wake(self) -> None:
        self._wake_pending = False
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def _accept(self) -> None:
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # e.g. EMFILE: keep serving the others
                self._event(f"accept failed: {e.strerror or e}")
                return
            peer = f"{addr[0]}:{addr[1]}"
            with self._lock:
                full = len(self._clients) >= self.options.max_clients
            if full:
                self._refuse(sock, peer)
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self.options.send_buffer_bytes:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF,
                                int(self.options.send_buffer_bytes))
            with self._lock:
                c = _Client(self._next_id, sock, peer, self.options.queue_messages,
                            self.options.max_body_bytes)
                self._next_id += 1
                self._connections += 1
                self._clients[c.id] = c
            self._selector.register(sock, selectors.EVENT_READ, c)
            self._event(f"client {c.id} connected from {peer}")

    def _refuse(self, sock: socket.socket, peer: str) -> None:
        with self._lock:
            self._refused += 1
        try:
            sock.setblocking(False)
            sock.send(protocol.status_message(
                "", protocol.STATUS_BUSY, timestamp_s=time.time(),
                header_version=self.options.header_version, error_name="Busy",
                text=f"opticnav: at most {self.options.max_clients} clients"))
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        finally:
            sock.close()
        self._event(f"refused {peer}: {self.options.max_clients} clients already connected")

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(_READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            self._close_client(c, *_socket_error(e))
            return
        if not data:
            self._close_client(c, "disconnected", False)
            return
        try:
            messages = c.reader.feed(data)
        except protocol.ProtocolError as e:
            self._close_client(c, f"garbage: {e}", True)
            return
        for m in messages:
            self._handle(c, m)

    def _handle(self, c: _Client, m: protocol.Message) -> None:
        c.received += 1
        if m.crc_ok is False:
            c.crc_errors += 1
            return
        now = time.time()
        v = self.options.header_version
        if m.type == "GET_STATUS":
            reply = protocol.status_message(m.device, protocol.STATUS_OK, timestamp_s=now,
                                            header_version=v, error_name="OK",
                                            text="opticnav tracking")
        elif m.type == "GET_CAPABIL":
            reply = protocol.capability_message(CAPABILITIES, timestamp_s=now,
                                                header_version=v, device=m.device)
        else:
            c.ignored += 1
            return
        with self._lock:
            self._enqueue(c, (reply,))

    def _write(self, c: _Client) -> None:
        while c.closed_reason is None:
            if c.out is None:
                with self._lock:
                    batch = [c.queue.popleft() for _ in range(min(len(c.queue), _WRITE_BATCH))]
                if not batch:
                    self._want_write(c, False)
                    return
                ends, total = [], 0
                for b in batch:
                    total += len(b)
                    ends.append(total)
                c.out, c.out_pos, c.out_ends = memoryview(b"".join(batch)), 0, ends
            try:
                n = c.sock.send(c.out[c.out_pos:])
            except (BlockingIOError, InterruptedError):
                self._want_write(c, True)
                return
            except OSError as e:
                self._close_client(c, *_socket_error(e))
                return
            c.out_pos += n
            done = 0
            while c.out_ends and c.out_ends[0] <= c.out_pos:
                c.out_ends.pop(0)
                done += 1
            if done:
                with self._lock:
                    c.sent += done
                    self._total_sent += done
            if not c.out_ends:
                c.out = None
            elif n == 0:
                self._want_write(c, True)
                return

    def _want_write(self, c: _Client, on: bool) -> None:
        if c.writing == on or c.closed_reason is not None:
            return
        c.writing = on
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if on else 0)
        try:
            self._selector.modify(c.sock, events, c)
        except (KeyError, ValueError, OSError):
            pass

    def _close_client(self, c: _Client, reason: str, fault: bool) -> None:
        with self._lock:
            if c.closed_reason is not None:
                return
            c.closed_reason = reason
            lost = len(c.queue) + len(c.out_ends)
            c.queue.clear()
            c.out, c.out_ends = None, []
            c.dropped += lost
            self._total_dropped += lost
            self._clients.pop(c.id, None)
            self._closed.append(c.stats())
            if fault:
                self._faults += 1
        try:
            if self._selector is not None:
                self._selector.unregister(c.sock)
        except (KeyError, ValueError, OSError):
            pass
        c.sock.close()
        self._event(f"client {c.id} ({c.peer}) closed: {reason}")
