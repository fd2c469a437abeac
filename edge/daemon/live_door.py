"""`run --live`'s front door: one TCP port that serves both names of the Foxglove WebSocket subprotocol.

The foxglove SDK's server accepts only `foxglove.sdk.v1`; `@foxglove/ws-protocol`'s FoxgloveClient,
Lichtblick before late 2025 and most ws-protocol clients offer `foxglove.websocket.v1`, the same
protocol under its old name, and get HTTP 400. The door listens on the address the user gave, reads
each connection's HTTP upgrade request, and where the client offers only the old name it asks the
SDK's server (on a loopback port of its own) for the new one and hands the old name back in the
reply. Sec-WebSocket-Accept hangs on the client's key alone, so the handshake stays valid. After the
handshake it only moves bytes, both ways, one thread a direction; a viewer that stops reading stops
its own pump, and the SDK's bounded outbox for that viewer fills and drops as before.

Only the upgrade request is read; nothing after it is parsed. Standard library only.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterable

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
SUBPROTOCOLS = (SDK_SUBPROTOCOL, LEGACY_SUBPROTOCOL)
MAX_HEAD_BYTES = 64 * 1024  # an upgrade request is a few hundred bytes; more is not one
HANDSHAKE_TIMEOUT_S = 10.0
_HEADER = b"sec-websocket-protocol"


def offered_subprotocols(head: bytes) -> list[str]:
    """The names an HTTP head's Sec-WebSocket-Protocol header(s) list, in order."""
    names: list[str] = []
    for line in head.split(b"\r\n")[1:]:
        key, sep, value = line.partition(b":")
        if sep and key.strip().lower() == _HEADER:
            names += [name.strip().decode("latin-1") for name in value.split(b",") if name.strip()]
    return names


def _with_subprotocol(head: bytes, name: str) -> bytes:
    """The head with its Sec-WebSocket-Protocol header(s) replaced by one that says `name`."""
    lines = head.split(b"\r\n")
    kept = [lines[0]] + [line for line in lines[1:]
                         if line.partition(b":")[0].strip().lower() != _HEADER or not line.partition(b":")[1]]
    # the head ends in an empty line (b"...\r\n\r\n" splits into [..., b"", b""]): insert before it
    end = len(kept)
    while end > 1 and kept[end - 1] == b"":
        end -= 1
    kept.insert(end, b"Sec-WebSocket-Protocol: " + name.encode("latin-1"))
    return b"\r\n".join(kept)


def rewrite_request(head: bytes) -> tuple[bytes, str | None]:
    """A client's upgrade request -> (the request for the SDK, the name to give back in the reply or
    None to pass the reply on as it is). Only a request offering the old name and not the new one
    changes."""
    offered = offered_subprotocols(head)
    if SDK_SUBPROTOCOL in offered or LEGACY_SUBPROTOCOL not in offered:
        return head, None  # the SDK answers these itself (accepted, or its own 400)
    return _with_subprotocol(head, SDK_SUBPROTOCOL), LEGACY_SUBPROTOCOL


def rewrite_reply(head: bytes, name: str | None) -> bytes:
    """The SDK's reply to a rewritten request says the name the client offered."""
    if name is None or SDK_SUBPROTOCOL not in offered_subprotocols(head):
        return head
    return _with_subprotocol(head, name)


def _read_head(sock: socket.socket) -> tuple[bytes, bytes]:
    """(the HTTP head through its blank line, what came after it); ConnectionError if none came."""
    data = b""
    while b"\r\n\r\n" not in data:
        if len(data) > MAX_HEAD_BYTES:
            raise ConnectionError(f"no HTTP head in the first {MAX_HEAD_BYTES} bytes")
        chunk = sock.recv(4096)
        if not chunk:
            raise ConnectionError("closed before the HTTP head ended")
        data += chunk
    end = data.index(b"\r\n\r\n") + 4
    return data[:end], data[end:]


class SubprotocolDoor:
    """Listens on (host, port) and hands every connection to the WebSocket server on
    127.0.0.1:`backend_port`, serving both subprotocol names. OSError when the address cannot be bound."""

    def __init__(self, host: str, port: int, backend_port: int):
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._listener = socket.create_server((host, port), family=family)
        self._listener.settimeout(0.5)  # the accept loop looks at the stop flag this often
        self.host, self.port = host, int(self._listener.getsockname()[1])
        self.backend_port = int(backend_port)
        self.connections = 0
        self._open: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="eyevla-live-door", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop listening and cut every connection (both sides). Idempotent."""
        self._stop.set()
        self._thread.join(timeout=5)
        self._listener.close()
        with self._lock:
            socks, self._open = list(self._open), set()
        _shut(socks)

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.connections += 1
            threading.Thread(target=self._serve, args=(client,), name="eyevla-live-door-conn",
                             daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        backend = None
        try:
            client.settimeout(HANDSHAKE_TIMEOUT_S)
            backend = socket.create_connection(("127.0.0.1", self.backend_port), timeout=HANDSHAKE_TIMEOUT_S)
            with self._lock:
                if self._stop.is_set():
                    raise ConnectionError("the door is closing")
                self._open.update((client, backend))
            head, rest = _read_head(client)
            head, name = rewrite_request(head)
            backend.sendall(head + rest)
            reply, rest = _read_head(backend)
            client.sendall(rewrite_reply(reply, name) + rest)
        except OSError:  # ConnectionError and timeouts too: this connection only
            _shut([s for s in (client, backend) if s is not None])
            self._forget(client, backend)
            return
        client.settimeout(None)
        backend.settimeout(None)
        ends = [0]
        pumps = [threading.Thread(target=self._pump, args=(src, dst, ends, client, backend), daemon=True,
                                  name="eyevla-live-door-pump")
                 for src, dst in ((client, backend), (backend, client))]
        for pump in pumps:
            pump.start()

    def _pump(self, src: socket.socket, dst: socket.socket, ends: list[int], *pair: socket.socket) -> None:
        try:
            while True:
                chunk = src.recv(65536)
                if not chunk:
                    dst.shutdown(socket.SHUT_WR)  # pass the half-close on
                    break
                dst.sendall(chunk)
        except OSError:
            _shut(pair)  # a reset on one side ends both directions
        with self._lock:
            ends[0] += 1
            last = ends[0] == 2
        if last:
            _shut(pair)
            self._forget(*pair)

    def _forget(self, *socks: socket.socket | None) -> None:
        with self._lock:
            self._open.difference_update(s for s in socks if s is not None)


def _shut(socks: Iterable[socket.socket]) -> None:
    for sock in socks:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        sock.close()
