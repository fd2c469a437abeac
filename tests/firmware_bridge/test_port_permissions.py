"""The EACCES hint for a serial port (it names the group that owns the device node and the fix); the
Modbus simulator's command line."""

from __future__ import annotations

import grp
import os

import pytest

from firmware_bridge.ports import permission_hint


def _some_group() -> grp.struct_group:
    for name in ("dialout", "uucp", "video", "tty"):
        try:
            return grp.getgrnam(name)
        except KeyError:
            continue
    pytest.skip("no dialout/uucp/video/tty group on this machine")


def test_the_hint_names_the_owning_group_and_both_fixes(tmp_path):
    group = _some_group()
    node = tmp_path / "ttyUSB0"
    node.write_text("")
    try:
        os.chown(node, -1, group.gr_gid)
    except PermissionError:
        pytest.skip("cannot chown here (not root and not in the group)")
    hint = permission_hint(str(node), user="eyevla")
    assert f"permission denied opening {node}" in hint and f"group '{group.gr_name}'" in hint
    assert f"sudo usermod -aG {group.gr_name} eyevla" in hint
    assert f"SupplementaryGroups={group.gr_name}" in hint


def test_the_hint_for_a_node_that_is_gone_says_only_what_failed(tmp_path):
    assert permission_hint(str(tmp_path / "missing")) == f"permission denied opening {tmp_path / 'missing'}"


def test_modbus_sim_help_and_a_bad_mode_without_a_traceback():
    import subprocess
    import sys

    for args, code in ((["--help"], 0), (["bogus"], 2)):
        done = subprocess.run([sys.executable, "-m", "firmware_bridge.modbus_sim", *args],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == code and "Traceback" not in done.stderr, done.stderr
        assert "rtu" in done.stdout + done.stderr and "bench" in done.stdout + done.stderr
