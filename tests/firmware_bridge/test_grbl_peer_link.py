"""Issue 32 on the real Grbl 1.1h peer (../shared/peers/grbl), mount layer: a pulled cable is seen without
a request, and a board still running another program's move is waited for at open. Skipped, saying
why, when socat or the built peer is missing (CI runs the same scenarios on the mock:
test_link_watchdog.py); bench/grbl_peer_link.py runs the daemon-level scenarios and the soak."""

from __future__ import annotations

import importlib.util
import os
import shutil
import time
from pathlib import Path

import pytest

from firmware_bridge.grbl.mount import GrblMount

ROOT = Path(__file__).resolve().parents[2]
EXE = os.environ.get("GRBL_PEER_EXE", "/tmp/grblpeer/grbl/grbl/sim/grbl_sim.exe")

pytestmark = pytest.mark.skipif(
    not os.access(EXE, os.X_OK) or shutil.which("socat") is None,
    reason=f"needs socat and the real-Grbl peer built at {EXE} (../shared/peers/grbl/build.sh; "
           f"GRBL_PEER_EXE names another path)")


def _bench():
    spec = importlib.util.spec_from_file_location("grbl_peer_link", ROOT / "bench" / "grbl_peer_link.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def peer(tmp_path):
    bench = _bench()
    p = bench.Peer(EXE, tmp_path)
    p.power_on()
    p.plug()
    time.sleep(3.0)  # a fresh EEPROM's first boot restores the defaults ($22=0: Idle, moves allowed)
    try:
        yield p, bench
    finally:
        p.close()


def test_a_pulled_cable_is_seen_on_the_real_firmware(peer):
    p, _ = peer
    with GrblMount.open(p.port, connect_timeout_s=5.0) as mount:
        assert mount.check_link() is None
        p.unplug()
        end, reason = time.monotonic() + 10, None
        while reason is None and time.monotonic() < end:
            reason = mount.check_link()
            time.sleep(0.05)
        assert reason is not None and p.port in reason


def test_open_waits_for_a_move_running_on_the_real_firmware(peer):
    p, bench = peer
    bench.raw_lines(p.port, ["G53 G0 X-30"])  # another program's 30-unit move (~4 s at the factory rate)
    with GrblMount.open(p.port, connect_timeout_s=5.0) as mount:
        assert len(mount.busy_waits) == 1 and "Run" in mount.busy_waits[0][0]
        assert mount.status().state.value == "Idle"
