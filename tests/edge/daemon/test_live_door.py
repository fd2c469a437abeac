"""The live view's front door (edge.daemon.live_door): the upgrade request and reply rewritten for a
client that offers only `foxglove.websocket.v1`, left alone otherwise; a real socket pair through it."""

from __future__ import annotations

import socket
import threading

from edge.daemon.live_door import (
    LEGACY_SUBPROTOCOL,
    SDK_SUBPROTOCOL,
    SubprotocolDoor,
    offered_subprotocols,
    rewrite_reply,
    rewrite_request,
)


def request(*protocol_lines: str) -> bytes:
    lines = ["GET / HTTP/1.1", "Host: 127.0.0.1:8766", "Upgrade: websocket", "Connection: Upgrade",
             "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13",
             *[f"Sec-WebSocket-Protocol: {p}" for p in protocol_lines]]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


REPLY = (b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
         b"Sec-WebSocket-Accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo=\r\n"
         b"sec-websocket-protocol: foxglove.sdk.v1\r\n\r\n")


def test_only_the_old_name_alone_is_rewritten_and_answered_in_kind():
    head, name = rewrite_request(request("foxglove.websocket.v1"))
    assert name == LEGACY_SUBPROTOCOL and offered_subprotocols(head) == [SDK_SUBPROTOCOL]
    assert head.endswith(b"\r\n\r\n") and b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==" in head
    reply = rewrite_reply(REPLY, name)
    assert offered_subprotocols(reply) == [LEGACY_SUBPROTOCOL] and reply.endswith(b"\r\n\r\n")
    assert b"Sec-WebSocket-Accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo=" in reply  # the key's answer, untouched
    # both names (one header, or two): the SDK picks the new one itself; nothing changes
    for both in (request("foxglove.websocket.v1, foxglove.sdk.v1"),
                 request("foxglove.websocket.v1", "foxglove.sdk.v1")):
        assert rewrite_request(both) == (both, None)
    for other in (request(), request("something.else")):  # the SDK's own 400 answers these
        assert rewrite_request(other) == (other, None)
    assert rewrite_reply(REPLY, None) == REPLY
    refusal = b"HTTP/1.1 400 Bad Request\r\ncontent-length: 0\r\n\r\n"
    assert rewrite_reply(refusal, LEGACY_SUBPROTOCOL) == refusal


def test_bytes_pass_both_ways_after_the_handshake():
    backend = socket.create_server(("127.0.0.1", 0))
    seen: dict[str, bytes] = {}

    def serve():
        conn, _ = backend.accept()
        with conn:
            data = b""
            while b"\r\n\r\n" not in data:
                data += conn.recv(4096)
            seen["request"] = data
            conn.sendall(REPLY + b"\x81\x05hello")  # the first frame in the reply's segment
            seen["frame"] = conn.recv(4096)
            conn.sendall(b"bye")

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    door = SubprotocolDoor("127.0.0.1", 0, backend_port=backend.getsockname()[1])
    try:
        with socket.create_connection(("127.0.0.1", door.port), timeout=10) as client:
            client.sendall(request("foxglove.websocket.v1"))
            got = b""
            while not got.endswith(b"hello"):
                got += client.recv(4096)
            head, frame = got.split(b"\r\n\r\n", 1)
            assert offered_subprotocols(head + b"\r\n\r\n") == [LEGACY_SUBPROTOCOL]
            assert frame == b"\x81\x05hello"
            client.sendall(b"\x82\x02hi")
            assert client.recv(4096) == b"bye"
            server.join(10)
        assert offered_subprotocols(seen["request"]) == [SDK_SUBPROTOCOL] and seen["frame"] == b"\x82\x02hi"
        assert door.connections == 1
    finally:
        door.close()
        backend.close()
    with socket.socket() as late:  # closed: nothing listens there any more
        assert late.connect_ex(("127.0.0.1", door.port)) != 0
