"""A loopback RTSP 1.0 server (RFC 2326) streaming a picture callback as RTP/JPEG: the mock camera's stream.

It answers what FFmpeg's RTSP demuxer (OpenCV's FFmpeg backend) sends: OPTIONS, DESCRIBE (an SDP with
one JPEG video track, RFC 2435), SETUP, PLAY, GET_PARAMETER (keep-alive) and TEARDOWN. RTP travels
interleaved on the RTSP connection (RTP over TCP, `$` frames): a SETUP that asks for UDP gets `461
Unsupported Transport`, which makes FFmpeg retry over TCP. With a password, every request but OPTIONS
needs HTTP Digest authentication (RFC 2617, as real cameras ask); a wrong one gets 401, counted in
`refused`.

    server = MockRtspServer(lambda: jpeg_bytes, user="admin", password="secret").start()
    cv2.VideoCapture(f"rtsp://admin:secret@127.0.0.1:{server.port}/main")

For tests: `stop()` cuts every connection and refuses new ones (the stream dies; `start()` brings it
back on the same port), `mute()` keeps the connections but sends no frames until `unmute()` (a hung
camera). stdlib only.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import re
import secrets
import socketserver
import threading
import time
from collections.abc import Callable
from typing import Any

from firmware_bridge.mock.loopback_server import KeepsConnections
from firmware_bridge.mock.rtp_jpeg import CLOCK_HZ, PAYLOAD_TYPE, packetize

log = logging.getLogger(__name__)

REALM = "eyevla-mock"
PUBLIC = "OPTIONS, DESCRIBE, SETUP, PLAY, GET_PARAMETER, TEARDOWN"


class MockRtspServer:
    """One stream at `rtsp://127.0.0.1:PORT{path}` of the JPEGs `frame()` returns, `fps` a second."""

    def __init__(self, frame: Callable[[], bytes], *, user: str = "admin", password: str | None = None,
                 port: int = 0, fps: float = 10.0, path: str = "/main") -> None:
        if fps <= 0:
            raise ValueError(f"fps = {fps} must be > 0")
        self.frame, self.user, self.password = frame, user, password
        self.port, self.fps, self.path = port, fps, path
        self.requests: list[str] = []  # RTSP methods received, in order: for tests
        self.refused = 0  # requests refused for authentication
        self.frames_sent = 0
        self._server: _Server | None = None
        self._lock = threading.Lock()
        self._sending = threading.Event()
        self._sending.set()

    @property
    def url(self) -> str:
        return f"rtsp://127.0.0.1:{self.port}{self.path}"

    @property
    def running(self) -> bool:
        return self._server is not None

    def start(self) -> MockRtspServer:
        """Listen on 127.0.0.1 (the same port as before after a `stop()`; a free one the first time)."""
        with self._lock:
            if self._server is None:
                handler = type("Handler", (_Session,), {"owner": self})
                self._server = _Server(("127.0.0.1", self.port), handler)
                self.port = self._server.server_address[1]
                threading.Thread(target=self._server.serve_forever, name=f"rtsp-mock-{self.port}",
                                 daemon=True).start()
        return self

    def stop(self) -> None:
        """Cut every connection (streams end at once) and refuse new ones until `start()`."""
        with self._lock:
            server, self._server = self._server, None
        if server is not None:
            server.shutdown()
            server.server_close()
            server.cut()

    close = stop

    def mute(self) -> None:
        """Send no frames (connections stay open) until `unmute()`."""
        self._sending.clear()

    def unmute(self) -> None:
        self._sending.set()

    def __enter__(self) -> MockRtspServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ---- what a session needs ----------------------------------------------------------------------
    def authorized(self, method: str, authorization: str, nonce: str) -> bool:
        """Whether a request's Authorization header passes Digest auth with the `nonce` its session was
        given (always, without a password)."""
        if self.password is None:
            return True
        scheme, _, rest = authorization.partition(" ")
        fields = {k: q or b for k, q, b in re.findall(r'(\w+)=(?:"([^"]*)"|([^\s,]*))', rest)}
        if scheme.lower() != "digest" or fields.get("username") != self.user or fields.get("realm") != REALM \
                or fields.get("nonce") != nonce:
            return False
        ha1 = _md5(f"{self.user}:{REALM}:{self.password}")
        ha2 = _md5(f"{method}:{fields.get('uri', '')}")
        if fields.get("qop"):  # RFC 2617 with qop=auth: the client's count and nonce go in too
            nonce = f"{nonce}:{fields.get('nc', '')}:{fields.get('cnonce', '')}:{fields['qop']}"
        expected = _md5(f"{ha1}:{nonce}:{ha2}")
        return hmac.compare_digest(expected, fields.get("response", ""))

    def sdp(self) -> str:
        return ("v=0\r\no=- 0 0 IN IP4 127.0.0.1\r\ns=eyevla mock camera\r\nc=IN IP4 0.0.0.0\r\nt=0 0\r\n"
                f"m=video 0 RTP/AVP {PAYLOAD_TYPE}\r\na=rtpmap:{PAYLOAD_TYPE} JPEG/{CLOCK_HZ}\r\n"
                f"a=framerate:{self.fps:g}\r\na=control:track1\r\n")

    def wait_to_send(self, stop: threading.Event) -> bool:
        """Block while muted; False once `stop` is set (the session ended)."""
        while not self._sending.wait(0.05):
            if stop.is_set():
                return False
        return not stop.is_set()


def _md5(text: str) -> str:
    return hashlib.md5(text.encode()).hexdigest()


class _Session(socketserver.StreamRequestHandler):
    """One RTSP connection: requests in, answers and (after PLAY) interleaved RTP out."""

    owner: MockRtspServer

    def setup(self) -> None:
        super().setup()
        self._write_lock = threading.Lock()  # the sender thread and the answers share the socket
        self._stop = threading.Event()
        self._session = secrets.token_hex(8)
        self._nonce = secrets.token_hex(16)
        self._channel: int | None = None
        self._sender: threading.Thread | None = None

    def handle(self) -> None:
        try:
            while True:
                first = self.rfile.read(1)
                if not first:
                    return
                if first == b"$":  # the client's RTCP on its interleaved channel: read past it
                    header = self.rfile.read(3)
                    if len(header) < 3:
                        return
                    self.rfile.read(int.from_bytes(header[1:], "big"))
                    continue
                request = self._read_request(first)
                if request is None or not self._answer(*request):
                    return
        except OSError:  # the connection was cut (stop()) or the client went away
            return
        finally:
            self._stop.set()

    def _read_request(self, first: bytes) -> tuple[str, str, dict[str, str]] | None:
        line = (first + self.rfile.readline()).decode("latin-1").strip()
        headers: dict[str, str] = {}
        while (header := self.rfile.readline().decode("latin-1").strip()):
            name, _, value = header.partition(":")
            headers[name.strip().lower()] = value.strip()
        self.rfile.read(int(headers.get("content-length") or 0))
        parts = line.split()
        if len(parts) != 3 or not parts[2].startswith("RTSP/"):
            return None
        return parts[0].upper(), parts[1], headers

    def _answer(self, method: str, uri: str, headers: dict[str, str]) -> bool:
        """Answer one request; False to close the connection."""
        owner = self.owner
        owner.requests.append(method)
        cseq = headers.get("cseq", "0")
        authorization = headers.get("authorization", "")
        if method != "OPTIONS" and not owner.authorized(method, authorization, self._nonce):
            owner.refused += 1
            self._reply(401, "Unauthorized", cseq, {"WWW-Authenticate": f'Digest realm="{REALM}", '
                                                                      f'nonce="{self._nonce}"'})
            return True
        if method == "OPTIONS":
            self._reply(200, "OK", cseq, {"Public": PUBLIC})
        elif not re.match(rf"rtsp://[^/]+{re.escape(owner.path)}(/|$)", uri):
            self._reply(404, "Not Found", cseq)
        elif method == "DESCRIBE":
            body = owner.sdp().encode()
            self._reply(200, "OK", cseq, {"Content-Base": f"{owner.url}/", "Content-Type": "application/sdp"},
                        body)
        elif method == "SETUP":
            return self._setup(cseq, headers.get("transport", ""))
        elif method == "PLAY":
            self._reply(200, "OK", cseq, {"Session": self._session, "Range": "npt=0.000-"})
            if self._sender is None and self._channel is not None:
                self._sender = threading.Thread(target=self._send_frames, daemon=True,
                                                name=f"rtsp-mock-sender-{owner.port}")
                self._sender.start()
        elif method == "TEARDOWN":
            self._reply(200, "OK", cseq, {"Session": self._session})
            return False
        elif method in ("GET_PARAMETER", "SET_PARAMETER"):
            self._reply(200, "OK", cseq, {"Session": self._session})
        else:
            self._reply(405, "Method Not Allowed", cseq, {"Allow": PUBLIC})
        return True

    def _setup(self, cseq: str, transport: str) -> bool:
        found = re.search(r"interleaved=(\d+)(?:-(\d+))?", transport)
        if "RTP/AVP/TCP" not in transport.upper() or not found:
            self._reply(461, "Unsupported Transport", cseq)  # FFmpeg then asks for TCP
            return True
        self._channel = int(found.group(1))
        rtcp = found.group(2) or str(self._channel + 1)
        self._reply(200, "OK", cseq, {"Transport": f"RTP/AVP/TCP;unicast;interleaved={self._channel}-{rtcp}",
                                      "Session": f"{self._session};timeout=60"})
        return True

    def _send_frames(self) -> None:
        """The sender thread: one frame every 1/fps s, as interleaved RTP packets, until the session ends."""
        owner, seq, ssrc = self.owner, 0, secrets.randbits(32)
        period = 1.0 / owner.fps
        due = time.monotonic()
        while owner.wait_to_send(self._stop):
            try:
                jpeg = owner.frame()
                packets = packetize(jpeg, seq, int(time.monotonic() * CLOCK_HZ), ssrc)
            except Exception as exc:  # a picture the payload cannot carry: say so, stream nothing
                log.warning("rtsp mock: no frame (%s: %s)", type(exc).__name__, exc)
                packets = []
            try:
                with self._write_lock:
                    for packet in packets:
                        self.wfile.write(b"$" + bytes([self._channel or 0]) + len(packet).to_bytes(2, "big")
                                         + packet)
                    self.wfile.flush()
            except OSError:
                return
            seq += len(packets)
            owner.frames_sent += bool(packets)
            due = max(due + period, time.monotonic() - period)
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return

    def _reply(self, code: int, reason: str, cseq: str, headers: dict[str, str] | None = None,
               body: bytes = b"") -> None:
        lines = [f"RTSP/1.0 {code} {reason}", f"CSeq: {cseq}", "Server: eyevla-mock"]
        lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
        if body:
            lines.append(f"Content-Length: {len(body)}")
        data = ("\r\n".join(lines) + "\r\n\r\n").encode() + body
        with self._write_lock:
            self.wfile.write(data)
            self.wfile.flush()


class _Server(KeepsConnections, socketserver.ThreadingMixIn, socketserver.TCPServer):
    """The RTSP listener; `cut()` ends the streaming connections too (`loopback_server`)."""
