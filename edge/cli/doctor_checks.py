"""The checks of `eyevla-edge doctor`: each one looks at one part of a device install and says
ok / warn / fail, what it saw, and the fix.

Each check is a function returning `Check`s; none of them moves the mount or writes anything. They
run on the device side only (no torch), so a broken device install can still be diagnosed.
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import shutil
import stat
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

OK, WARN, FAIL = "ok", "warn", "fail"
PACKAGE = "eyevla-edge"
RUNTIME = ("numpy", "onnxruntime", "opencv-python-headless", "tokenizers", "pyserial", "pymodbus", "click")
UNIT = "eyevla-edge.service"
# Builds that install the same module under another distribution name: the GPU / OpenVINO wheels a
# device installs in place of onnxruntime, the other OpenCV wheels. A vendor build outside the tested
# range is a warning, not a failure (the unit's ExecStartPre runs these checks: a failure stops it).
ALTERNATIVES = {
    "onnxruntime": ("onnxruntime-gpu", "onnxruntime-openvino", "onnxruntime-directml", "onnxruntime-qnn"),
    "opencv-python-headless": ("opencv-python", "opencv-contrib-python", "opencv-contrib-python-headless"),
}
# A module the distribution's packages provide without pip metadata (JetPack's system OpenCV, seen
# through a --system-site-packages venv): its own version string stands in.
MODULES = {"opencv-python-headless": "cv2"}


@dataclass(frozen=True)
class Check:
    """One line of the report."""

    level: str  # OK, WARN or FAIL
    name: str
    detail: str
    fix: str = ""

    def line(self) -> str:
        text = f"{self.level:4s}  {self.name}: {self.detail}"
        return text + (f"\n      fix: {self.fix}" if self.fix and self.level != OK else "")


# ---------------------------------------------------------------------------- Python and packages
def check_python() -> list[Check]:
    version = ".".join(map(str, sys.version_info[:3]))  # pip refuses < 3.10 (requires-python)
    return [Check(OK, "python", f"{version} at {sys.executable}")]


def read_lock(path: Path) -> dict[str, str]:
    """name -> version for the lock's entries whose markers fit this Python (constraints/device.txt)."""
    pins: dict[str, str] = {}
    this = f"{sys.version_info[0]}.{sys.version_info[1]}"
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.split("#", 1)[0].strip()
        match = re.match(r"([A-Za-z0-9_.\-]+)==([^\s;]+)\s*(?:;\s*(.*))?$", line)
        if not match:
            continue
        name, version, marker = match.groups()
        if marker and not _marker_fits(marker, this):
            continue
        pins[_canonical(name)] = version
    return pins


def _marker_fits(marker: str, python: str) -> bool:
    """The python_full_version / sys_platform / platform_machine parts of a uv marker, for this machine."""
    import platform

    env = {"python_full_version": python + ".0", "python_version": python, "sys_platform": sys.platform,
           "platform_machine": platform.machine(), "platform_system": platform.system(),
           "implementation_name": sys.implementation.name}

    def term(m: re.Match) -> str:
        key, op, value = m.group(1), m.group(2), m.group(3)
        have = env.get(key)
        if have is None:
            return "True"
        if key.startswith("python"):
            a, b = _version_tuple(have), _version_tuple(value.replace(".*", ""))
            if value.endswith(".*"):
                a = a[:len(b)]
            result = {"==": a == b, "!=": a != b, "<": a < b, "<=": a <= b, ">": a > b, ">=": a >= b}[op]
        else:
            result = (have == value) if op == "==" else (have != value)
        return str(result)
    expr = re.sub(r"(\w+)\s*(==|!=|<=|>=|<|>)\s*'([^']*)'", term, marker)
    try:
        # only True/False, and/or and parentheses are left
        return bool(eval(expr, {"__builtins__": {}}, {"True": True, "False": False}))
    except SyntaxError:
        return True


def _version_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", text)[:3])


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_ranges() -> dict[str, str]:
    """name -> version specifier of this package's runtime requirements (its installed metadata)."""
    try:
        requires = importlib.metadata.requires(PACKAGE) or []
    except importlib.metadata.PackageNotFoundError:
        return {}
    out = {}
    for req in requires:
        if "extra ==" in req:
            continue
        match = re.match(r"([A-Za-z0-9_.\-]+)\s*([^;]*)", req)
        if match:
            out[_canonical(match.group(1))] = match.group(2).strip()
    return out


def _in_range(version: str, spec: str) -> bool:
    have = _version_tuple(version)
    for part in filter(None, (p.strip() for p in spec.split(","))):
        match = re.match(r"(==|!=|<=|>=|<|>|~=)\s*(.+)", part)
        if not match:
            continue
        op, bound = match.group(1), _version_tuple(match.group(2))
        a = have[:len(bound)]
        ok = {"==": a == bound, "!=": a != bound, "<": a < bound, "<=": a <= bound, ">": a > bound,
              ">=": a >= bound, "~=": a >= bound}[op]
        if not ok:
            return False
    return True


def check_dependencies(lock: Path | None) -> list[Check]:
    """Each runtime dependency: installed, inside pyproject's tested range, and (with a lock) the
    locked version."""
    pins = read_lock(lock) if lock is not None and lock.is_file() else {}
    ranges = _requirement_ranges()
    out = []
    for name in RUNTIME:
        key = _canonical(name)
        found = installed_as(name)
        if found is None:
            out.append(Check(FAIL, name, "not installed", f"pip install -c constraints/device.txt {PACKAGE}"))
            continue
        dist, version = found
        spec = ranges.get(key, "")
        if dist != name:
            # The lock pins the stock wheel; a vendor build is judged against the range only.
            level = WARN if spec and not _in_range(version, spec) else OK
            span = (f"outside the tested range {spec}" if level == WARN
                    else f"in range {spec}" if spec else "installed")
            out.append(Check(level, name, f"{version} as {dist} ({span})",
                             f"run the tests on {dist} {version}, or install one in {spec}"))
        elif spec and not _in_range(version, spec):
            out.append(Check(FAIL, name, f"{version} is outside the tested range {spec}",
                             f"pip install -c constraints/device.txt '{name}{spec}'"))
        elif key in pins and pins[key] != version:
            out.append(Check(WARN, name, f"{version} (the tested lock has {pins[key]})",
                             f"pip install -c {lock} {name}=={pins[key]}, or run the tests on {version}"))
        else:
            where = "as locked" if key in pins else ("in range " + spec if spec else "installed")
            out.append(Check(OK, name, f"{version} ({where})"))
    if lock is not None and not lock.is_file():
        out.append(Check(WARN, "lock", f"{lock} not found: versions checked against the ranges only",
                         "pass --lock constraints/device.txt from the source checkout"))
    return out


def installed_as(name: str) -> tuple[str, str] | None:
    """(distribution, version) that provides `name`'s module: `name` itself, one of its ALTERNATIVES,
    or (MODULES) a system package seen only as an importable module; None when nothing does."""
    for dist in (name, *ALTERNATIVES.get(name, ())):
        try:
            return dist, importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    module = MODULES.get(name)
    if module is not None:
        try:
            imported = importlib.import_module(module)
        except ImportError:
            return None
        return f"{module} (system package)", str(getattr(imported, "__version__", "unknown"))
    return None


# ---------------------------------------------------------------------------- runtime and CPU
def check_onnxruntime() -> list[Check]:
    try:
        import onnxruntime as ort
    except ImportError as exc:
        return [Check(FAIL, "onnxruntime", f"cannot be imported ({exc})", "pip install onnxruntime")]
    providers = ort.get_available_providers()
    return [Check(OK, "providers", f"onnxruntime {ort.__version__}: {', '.join(providers)}")]


def check_cpu() -> list[Check]:
    from edge.inference.cpu import detect

    isa = detect()
    if isa.int8_dot:
        formats = "int8 (7- and 8-bit weights), nbits8 and nbits4 are all exact here; int8 is the fastest"
    else:
        formats = ("int8 with 7-bit weights (the default), nbits8 and nbits4 are accurate here; int8 bundles "
                   "with full-range 8-bit weights saturate (no VNNI)")
    return [Check(OK, "cpu", f"{isa.summary()}; {os.cpu_count()} logical CPUs; {formats}")]


def check_bundle(bundle_dir: str | None, quick: bool) -> list[Check]:
    from edge.inference.bundle import Bundle, BundleError
    from edge.inference.cpu import detect, weight_format_advice, weight_format_speed
    from edge.inference.reference import ReferenceBundleMissing, resolve_bundle

    try:
        path = resolve_bundle(bundle_dir)
        bundle = Bundle.load(path, verify_hashes=not quick)
    except (BundleError, ReferenceBundleMissing, OSError, ValueError) as exc:
        return [Check(FAIL, "bundle", str(exc), "rebuild it with `eyevla-export build`, or copy it again "
                                                "from where it was built")]
    manifest = bundle.manifest
    level, advice = weight_format_advice(manifest, detect())
    hashes = "files present (hashes not checked: --quick)" if quick else "every sha256 matches"
    target = manifest.get("target", "cpu")
    out = [Check(OK, "bundle", f"{path}: {manifest.get('model_id', '?')}, target {target}, {hashes}")]
    out.append(Check(level, "bundle format", advice,
                     "eyevla-export build --model CHECKPOINT --out BUNDLE (7-bit int8 weights by default)"))
    speed = weight_format_speed(manifest, detect()) if target == "cpu" else None
    if speed is not None:
        out.append(Check(WARN, "bundle speed", speed[1],
                         "eyevla-export build --model CHECKPOINT --out BUNDLE --target cpu"))
    return out


# ---------------------------------------------------------------------------- camera
def check_camera(spec: str | None) -> list[Check]:
    from edge.camera.gstreamer import INSTALL_HINT, opencv_has_gstreamer
    from edge.frames import CameraError

    out = []
    cv_gst = opencv_has_gstreamer()
    gi = _gst_bindings_load()
    if cv_gst or gi:
        how = "OpenCV's GStreamer backend" if cv_gst else "GStreamer's Python bindings (OpenCV has none)"
        out.append(Check(OK, "gstreamer", f"pipelines run through {how}"))
    else:
        out.append(Check(WARN, "gstreamer", "neither this OpenCV nor Python bindings for GStreamer: "
                                            "pipeline camera specs cannot open", INSTALL_HINT))
    if spec is None:
        return out
    from edge.camera.open import open_camera

    try:
        with open_camera(spec) as camera:
            frame = camera.read_fresh(timeout_s=5.0)
    except (CameraError, ValueError, OSError) as exc:
        return [*out, Check(FAIL, "camera", f"{spec!r}: {exc}",
                            "check the camera spec (docs/guide.md, Camera specs)")]
    h, w = frame.image.shape[:2]
    return [*out, Check(OK, "camera", f"{spec!r} opens and gives {w}x{h} frames")]


def _gst_bindings_load() -> bool:
    """Whether GStreamer's Python bindings load here, tried in a child interpreter so this process
    stays free of libgstreamer (which must not share a process with some native libraries, e.g. torch)."""
    code = "from edge.camera.gstreamer import import_gst; import_gst()"
    try:
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=30,
                              cwd=str(Path(__file__).resolve().parents[2]))
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


# ---------------------------------------------------------------------------- serial port
def may_open(st: os.stat_result, uid: int, gids: set[int]) -> bool:
    """Whether a user (uid, groups) may read and write a node with this stat (root may always)."""
    mode = st.st_mode
    if uid == 0:
        return True
    if st.st_uid == uid:
        return bool(mode & stat.S_IRUSR and mode & stat.S_IWUSR)
    if st.st_gid in gids:
        return bool(mode & stat.S_IRGRP and mode & stat.S_IWGRP)
    return bool(mode & stat.S_IROTH and mode & stat.S_IWOTH)


def user_ids(user: str | None) -> tuple[str, int, set[int]]:
    """(name, uid, group ids) of `user` (None: the user running this)."""
    import grp
    import pwd

    entry = pwd.getpwuid(os.geteuid()) if user is None else pwd.getpwnam(user)
    gids = {entry.pw_gid} | {g.gr_gid for g in grp.getgrall() if entry.pw_name in g.gr_mem}
    if user is None:
        gids |= set(os.getgroups())
    return entry.pw_name, entry.pw_uid, gids


def check_port(port: str | None, user: str | None) -> list[Check]:
    import grp
    import pwd

    from firmware_bridge.ports import port_holders

    if port is None:
        return [Check(WARN, "port", "no mount port given",
                      "pass --port /dev/ttyUSB0 (or set port in the config)")]
    if "://" in port:
        return [Check(OK, "port", f"{port}: a {port.split('://')[0]} URL (no device node to check)")]
    try:
        name, uid, gids = user_ids(user)
    except KeyError:
        return [Check(FAIL, "port", f"user {user!r} does not exist", "create it or pass --user NAME")]
    try:
        st = os.stat(port)
    except FileNotFoundError:
        return [Check(FAIL, "port", f"{port} does not exist",
                      "plug the mount in; `eyevla-edge find-port --list` lists serial ports; check the udev "
                      "rule (systemd/99-eyevla.rules) for /dev/eyevla-mount")]
    except OSError as exc:
        return [Check(FAIL, "port", f"{port}: {exc.strerror}")]
    try:
        group = grp.getgrgid(st.st_gid).gr_name
    except KeyError:
        group = str(st.st_gid)
    try:
        owner = pwd.getpwuid(st.st_uid).pw_name
    except KeyError:
        owner = str(st.st_uid)
    where = f"{port} ({owner}:{group}, mode {stat.filemode(st.st_mode)})"
    if not may_open(st, uid, gids):
        if st.st_mode & 0o060 != 0o060:  # the group may not read and write it: joining it would not help
            return [Check(FAIL, "port", f"{where}: user {name} may not open it, and its group may not either",
                          "give the node a group and mode with a udev rule (systemd/99-eyevla.rules: "
                          "GROUP=\"dialout\", MODE=\"0660\"), then add the user to that group")]
        return [Check(FAIL, "port", f"{where}: user {name} may not open it",
                      f"sudo usermod -aG {group} {name} (then log in again); for the service: "
                      f"SupplementaryGroups={group} in its unit")]
    holders = port_holders(port)
    mocks = [(pid, cmd) for pid, cmd in holders if _is_mock(cmd)]
    if mocks and len(mocks) == len(holders):  # the mock keeps its own pty open: that is how it serves it
        who = ", ".join(f"pid {pid}" for pid, _ in mocks)
        return [Check(OK, "port", f"{where}: user {name} may open it; it is the mock firmware's pty "
                                  f"(eyevla-edge mock, {who}), which keeps it open to serve it")]
    holders = [(pid, cmd) for pid, cmd in holders if not _is_mock(cmd)]
    if holders:
        who = ", ".join(f"pid {pid} ({cmd[:60]})" for pid, cmd in holders)
        level = OK if any("eyevla-edge run" in cmd for _, cmd in holders) else WARN
        return [Check(level, "port", f"{where}: user {name} may open it; held by {who}",
                      "close that program: two programs on one port eat each other's replies")]
    return [Check(OK, "port", f"{where}: user {name} may open it")]


def _is_mock(cmdline: str) -> bool:
    """A holder that is our own mock firmware (eyevla-edge mock, or its modules run directly)."""
    import re

    return bool(re.search(r"(eyevla-edge|edge\.cli)\s+mock\b|firmware_bridge\.(mock|modbus_sim)\b", cmdline))


# ---------------------------------------------------------------------------- config and systemd
def unknown_from_config(path: Path, what: str, option: str) -> Check:
    """What doctor says instead of checking `what` (bundle, camera, port) when the config that names it
    did not parse: checking a default instead would answer a question nobody asked."""
    return Check(WARN, what, f"not checked: {path} did not parse, so its {what} is unknown",
                 f"fix the config (above), or name one with {option}")


def check_config(path: Path | None) -> tuple[list[Check], dict[str, Any] | None]:
    """The config file's validity, and its values (for the other checks); None for a config that did
    not parse."""
    from edge.daemon.config import ConfigError, load_config, read_config_file

    if path is None:
        return [Check(OK, "config", "no config file (defaults and options only)")], {}
    try:
        values = read_config_file(path)
        load_config(path)
    except ConfigError as exc:
        return [Check(FAIL, "config", str(exc), f"edit {path}; systemd/edge.toml lists every key")], None
    return [Check(OK, "config", f"{path}: valid ({len(values)} keys set)")], values


def check_systemd() -> list[Check]:
    systemctl = shutil.which("systemctl")
    if systemctl is None:
        return [Check(WARN, "systemd", "systemctl not found: the service cannot be checked",
                      "the unit is systemd/eyevla-edge.service (docs/guide.md, Running as a service)")]

    def ask(verb: str) -> str:
        try:
            done = subprocess.run([systemctl, verb, UNIT], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return "unknown"
        lines = (done.stdout.strip() or done.stderr.strip()).splitlines()
        return lines[0] if lines else "unknown"
    enabled, active = ask("is-enabled"), ask("is-active")
    if active == "active":
        return [Check(OK, "systemd", f"{UNIT}: {active}, {enabled}")]
    if enabled in ("enabled", "disabled", "static"):
        return [Check(WARN, "systemd", f"{UNIT}: {active}, {enabled}",
                      f"sudo systemctl start {UNIT}; journalctl -u {UNIT} -n 50 says why it stopped")]
    return [Check(WARN, "systemd", f"{UNIT} is not installed ({enabled})",
                  "install it: docs/guide.md, Running as a service")]
