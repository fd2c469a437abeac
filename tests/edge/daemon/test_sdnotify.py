"""The notify protocol against a real Unix datagram socket owned by the test."""

from __future__ import annotations

import os
import socket
import uuid

import pytest

from edge.daemon.sdnotify import Notifier


def _fields(datagram: bytes) -> dict[str, str]:
    text = datagram.decode()
    assert text.endswith("\n")
    return dict(line.split("=", 1) for line in text.splitlines())


@pytest.fixture
def path_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2)
    yield path, sock
    sock.close()


def test_ready_status_stopping_reach_a_path_socket(path_socket):
    path, sock = path_socket
    n = Notifier(env={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("serving on 127.0.0.1:8765")
    got = _fields(sock.recv(4096))
    assert got == {"READY": "1", "STATUS": "serving on 127.0.0.1:8765", "MAINPID": str(os.getpid())}
    n.status("homing")
    assert _fields(sock.recv(4096)) == {"STATUS": "homing"}
    n.stopping("parking")
    assert _fields(sock.recv(4096)) == {"STOPPING": "1", "STATUS": "parking"}
    n.close()


def test_abstract_namespace_name():
    name = f"eyevla-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(2)
    try:
        n = Notifier(env={"NOTIFY_SOCKET": "@" + name})
        n.status("hello")
        assert _fields(sock.recv(4096)) == {"STATUS": "hello"}
    finally:
        sock.close()


def test_newline_in_a_value_cannot_forge_a_field(path_socket):
    path, sock = path_socket
    Notifier(env={"NOTIFY_SOCKET": path}).status("bad\nREADY=1")
    assert _fields(sock.recv(4096)) == {"STATUS": "bad READY=1"}


def test_no_socket_is_a_noop():
    n = Notifier(env={})
    assert not n.enabled
    assert n.ready() is False
    assert n.watchdog_if_due() is False


def test_relative_socket_path_is_refused():
    with pytest.raises(ValueError, match="NOTIFY_SOCKET"):
        Notifier(env={"NOTIFY_SOCKET": "relative.sock"}).status("x")


def test_watchdog_every_half_interval(path_socket):
    path, sock = path_socket
    now = [1000.0]
    n = Notifier(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000"}, clock=lambda: now[0])
    assert n.watchdog_interval_s == 2.0
    assert n.watchdog_if_due()  # the first is due at once
    assert _fields(sock.recv(4096)) == {"WATCHDOG": "1"}
    now[0] += 1.9
    assert not n.watchdog_if_due()
    now[0] += 0.2
    assert n.watchdog_if_due()
    assert _fields(sock.recv(4096)) == {"WATCHDOG": "1"}
    sock.settimeout(0.05)
    with pytest.raises(TimeoutError):
        sock.recv(4096)  # exactly two pings went out


@pytest.mark.parametrize("env", [
    {"WATCHDOG_USEC": "0"},
    {"WATCHDOG_USEC": "nonsense"},
    {"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"},  # meant for another process
])
def test_watchdog_not_asked_for(env):
    assert Notifier(env={"NOTIFY_SOCKET": "/nonexistent", **env}).watchdog_interval_s is None


def test_watchdog_pid_of_this_process():
    env = {"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())}
    assert Notifier(env=env).watchdog_interval_s == 0.5


def test_a_socket_that_is_gone_does_not_raise(tmp_path):
    n = Notifier(env={"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.status("still here") is False
    assert "gone.sock" in n.last_error
