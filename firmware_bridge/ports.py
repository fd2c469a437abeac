"""Finding serial ports: what is plugged in, with stable `/dev/serial/by-id/...` names.

Used by `eyevla-edge find-port`. Opening a port by URL is `open_mount(url)` (see connect.py); when
another program holds a port, `port_holders` / `busy_message` say which.
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass


@dataclass(frozen=True)
class PortInfo:
    """One serial port: the device node, a stable path to it (by-id link when there is one),
    the USB description and serial number (empty when unknown)."""

    device: str
    stable_path: str
    description: str
    serial_number: str
    hwid: str


def _by_id_links() -> dict[str, str]:
    """realpath of a device -> its /dev/serial/by-id link (stable across reboots and re-plugging)."""
    links: dict[str, str] = {}
    for link in sorted(glob.glob("/dev/serial/by-id/*")):
        links.setdefault(os.path.realpath(link), link)
    return links


def list_ports() -> list[PortInfo]:
    """Every serial port pyserial can see, sorted by device."""
    from serial.tools import list_ports as lp

    by_id = _by_id_links()
    out = []
    for p in sorted(lp.comports(), key=lambda p: p.device):
        out.append(
            PortInfo(
                device=p.device,
                stable_path=by_id.get(os.path.realpath(p.device), p.device),
                description=p.description if p.description and p.description != "n/a" else "",
                serial_number=p.serial_number or "",
                hwid=p.hwid if p.hwid and p.hwid != "n/a" else "",
            )
        )
    return out


def describe_ports(ports: list[PortInfo]) -> str:
    """A table: device, description, serial number, stable path."""
    rows = [("device", "description", "serial", "stable path")]
    rows += [(p.device, p.description or "-", p.serial_number or "-", p.stable_path) for p in ports]
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    return "\n".join(
        "  ".join(cell.ljust(widths[i]) if i < 3 else cell for i, cell in enumerate(r)).rstrip() for r in rows
    )


def port_holders(path: str) -> list[tuple[int, str]]:
    """(pid, command line) of every process with `path` open, from /proc (Linux; only the processes
    this user may inspect: run as root or as the service user to see the daemon)."""
    try:
        target = os.path.realpath(path)
    except (OSError, ValueError):
        return []
    holders = []
    for fd_dir in glob.glob("/proc/[0-9]*/fd"):
        pid = int(fd_dir.split("/")[2])
        if pid == os.getpid():
            continue
        try:
            fds = os.listdir(fd_dir)
        except OSError:
            continue
        for fd in fds:
            try:
                if os.path.realpath(os.path.join(fd_dir, fd)) == target:
                    holders.append((pid, _cmdline(pid)))
                    break
            except OSError:
                continue
    return sorted(holders)


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode("utf-8", "replace").strip() or "?"
    except OSError:
        return "?"


DEFAULT_LISTEN = "127.0.0.1:8765"  # the daemon's default (edge.daemon.config)


def daemon_listen_address(cmdline: str) -> str:
    """Where an `eyevla-edge run` process listens, from its command line: `--listen X`, else the
    `listen` key of its `--config` file (or /etc/eyevla/edge.toml when it gave none), else the default."""
    words = cmdline.split()
    for i, word in enumerate(words):
        if word == "--listen" and i + 1 < len(words):
            return words[i + 1]
        if word.startswith("--listen="):
            return word.split("=", 1)[1]
    config = next((words[i + 1] for i, w in enumerate(words) if w == "--config" and i + 1 < len(words)),
                  "/etc/eyevla/edge.toml")
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        with open(config, "rb") as f:
            listen = tomllib.load(f).get("listen")
    except (OSError, ValueError):
        listen = None
    return str(listen) if listen else DEFAULT_LISTEN


def busy_message(path: str) -> str:
    """Why `path` cannot be opened exclusively, naming the holders and the fix (for the daemon, the
    address it really listens on)."""
    holders = port_holders(path)
    daemon = next(((pid, cmd) for pid, cmd in holders if "eyevla-edge run" in cmd or "edge.cli run" in cmd),
                  None)
    if daemon is not None:
        address = daemon_listen_address(daemon[1])
        api = f"unix socket {address[5:]}" if address.startswith("unix:") else f"http://{address}"
        others = [f"pid {pid} ({cmd[:80]})" for pid, cmd in holders if (pid, cmd) != daemon]
        also = f" (also open in {', '.join(others)})" if others else ""
        return (f"{path} is held by pid {daemon[0]} (the eyevla-edge daemon){also}: the daemon owns the "
                f"mount: drive it through its API at {api} (eyevla-edge look --api {address}, POST /v1/move "
                f"...) or stop it first (sudo systemctl stop eyevla-edge)")
    who = ", ".join(f"pid {pid} ({cmd[:80]})" for pid, cmd in holders) or "another program"
    return (f"{path} is held by {who}: close that program first (two programs on one port eat each "
            f"other's replies)")


def permission_hint(path: str, user: str | None = None) -> str:
    """Why opening `path` gave EACCES, naming the group that owns the device node and the fix.

    For the serial open's PermissionError: the node's group (`dialout` on Ubuntu, `uucp` elsewhere,
    whatever `stat` says), `usermod -aG` for a login user, SupplementaryGroups= for the service.
    """
    import grp
    import pwd

    try:
        gid = os.stat(path).st_gid
    except OSError:
        return f"permission denied opening {path}"
    try:
        group = grp.getgrgid(gid).gr_name
    except KeyError:
        group = str(gid)
    if user is None:
        try:
            user = pwd.getpwuid(os.geteuid()).pw_name
        except KeyError:
            user = "$USER"
    return (f"permission denied opening {path}: it belongs to group {group!r}; add {user} to it "
            f"(sudo usermod -aG {group} {user}, then log in again) or, for the service, "
            f"SupplementaryGroups={group} in its unit")
