"""What the mock servers (ONVIF SOAP, RTSP) share: a threading TCP server that keeps its connections.

A real device that loses power answers nothing more, not even on a connection a client opened before;
`cut()` gives a mock that: it shuts every open connection down, keep-alive and streaming ones included.

    class _Server(KeepsConnections, socketserver.ThreadingMixIn, http.server.HTTPServer): ...
"""

from __future__ import annotations

import socket
import threading
from typing import Any


class KeepsConnections:
    """A mixin for a `socketserver` TCP server (before ThreadingMixIn): tracks its open connections and
    `cut()`s them."""

    daemon_threads = True
    allow_reuse_address = True  # a restart binds the same port while old connections linger in TIME_WAIT
    block_on_close = False

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._open: set[socket.socket] = set()
        self._open_lock = threading.Lock()

    def process_request(self, request: Any, client_address: Any) -> None:
        with self._open_lock:
            self._open.add(request)
        super().process_request(request, client_address)  # type: ignore[misc]

    def shutdown_request(self, request: Any) -> None:
        with self._open_lock:
            self._open.discard(request)
        super().shutdown_request(request)  # type: ignore[misc]

    def cut(self) -> None:
        """Shut every open connection down (the server itself is shut down by its owner)."""
        with self._open_lock:
            sockets, self._open = list(self._open), set()
        for sock in sockets:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
