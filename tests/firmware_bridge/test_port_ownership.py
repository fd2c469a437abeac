"""One owner per serial port, no board reset on reconnect, and the homed state taken from the firmware
(issue 12, "Safety and data loss"), against the Grbl mock on a real pty."""

from __future__ import annotations

import subprocess
import sys
import termios

import pytest
from click.testing import CliRunner

from edge.cli.main import main
from firmware_bridge import ConnectionLost, MountState, NotHomedError, PortBusy, open_mount
from firmware_bridge.ports import busy_message, port_holders

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)

HOLD_PORT = (
    "import sys, time\n"
    "from firmware_bridge import open_mount\n"
    "m = open_mount(sys.argv[1], status_timeout_s=0.05)\n"
    "print('open', flush=True)\n"
    "time.sleep(60)\n"
)
HOLD_SERIAL = (
    "import sys, time, serial\n"
    "port = serial.Serial(sys.argv[1], exclusive=True)\n"
    "print('open', flush=True)\n"
    "time.sleep(60)\n"
)


@pytest.fixture
def holder(sim, request):
    """A second process holding the mock's port through GrblMount; extra argv words go in its
    command line (so it can look like the daemon)."""
    extra = getattr(request, "param", [])
    proc = subprocess.Popen([sys.executable, "-c", HOLD_PORT, sim.path, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "open", proc.stderr.read()
        yield proc
    finally:
        proc.kill()
        proc.wait(timeout=5)


def test_a_second_client_is_refused_naming_the_process_that_holds_the_port(sim, holder):
    with pytest.raises(PortBusy, match=rf"{sim.path} is held by pid {holder.pid} \(.*python"):
        open_mount(sim.path, **FAST)
    assert (holder.pid, port_holders(sim.path)[0][1]) == port_holders(sim.path)[0]


@pytest.mark.parametrize("holder", [["eyevla-edge", "run", "--port", "x", "--listen", "127.0.0.1:9123"]],
                         indirect=True)
def test_when_the_daemon_holds_the_port_the_mount_cli_points_at_its_api(sim, holder):
    result = CliRunner().invoke(main, ["status", "--port", sim.path])
    assert result.exit_code != 0
    assert f"held by pid {holder.pid}" in result.output
    assert "daemon owns the mount" in result.output and "/v1/move" in result.output
    assert "http://127.0.0.1:9123" in result.output and "8765" not in result.output  # its real address


def test_the_daemons_address_comes_from_its_command_line_or_its_config(tmp_path):
    from firmware_bridge.ports import DEFAULT_LISTEN, daemon_listen_address

    config = tmp_path / "edge.toml"
    config.write_text('listen = "unix:/run/eyevla/api.sock"\n')
    assert daemon_listen_address("eyevla-edge run --listen 0.0.0.0:9000") == "0.0.0.0:9000"
    assert daemon_listen_address(f"eyevla-edge run --config {config}") == "unix:/run/eyevla/api.sock"
    assert daemon_listen_address(f"eyevla-edge run --config {tmp_path / 'missing.toml'}") == DEFAULT_LISTEN


def test_a_modbus_rtu_port_held_by_another_process_is_refused_naming_it(tmp_path):
    from firmware_bridge.mock import DriveSimulator

    with DriveSimulator() as drives:
        path = drives.start("rtu")
        proc = subprocess.Popen([sys.executable, "-c", HOLD_SERIAL, path], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "open"
            with pytest.raises(PortBusy, match=rf"cannot open Modbus link: {path} is held by pid {proc.pid}"):
                open_mount(path, bridge="modbus", timeout_s=0.5, retries=0)
        finally:
            proc.kill()
            proc.wait(timeout=5)


def test_the_port_is_free_again_once_the_holder_closed_it(sim):
    with open_mount(sim.path, **FAST):
        pass
    with open_mount(sim.path, **FAST) as again:
        assert again.status().state is MountState.ALARM


def test_busy_message_without_a_visible_holder_still_gives_the_fix(tmp_path):
    assert busy_message(str(tmp_path / "nothing")) == (
        f"{tmp_path / 'nothing'} is held by another program: close that program first "
        f"(two programs on one port eat each other's replies)"
    )


def test_closing_the_port_does_not_drop_dtr(sim):
    """HUPCL is cleared, so a reconnect raises no DTR edge (an Arduino would reset and lose homing)."""
    with open_mount(sim.path, **FAST) as mount:
        attrs = termios.tcgetattr(mount._link._port.fileno())
        assert not attrs[2] & termios.HUPCL


def test_homing_survives_a_reconnect_because_the_firmware_says_so(sim):
    with open_mount(sim.path, **FAST) as mount:
        mount.home(timeout=5)
    with open_mount(sim.path, **FAST) as mount:
        assert mount.status().all_homed
        assert mount.move_to(pan=10, timeout=5).pose.pan_deg == pytest.approx(10.0)


def test_a_power_cycle_between_connections_locks_grbl_and_the_next_client_must_home(sim):
    with open_mount(sim.path, **FAST) as mount:
        mount.home(timeout=5)
    sim.power_cycle()  # Grbl boots into its alarm lock ($22=1) and has forgotten its position
    with open_mount(sim.path, **FAST) as mount:
        assert not any(mount.homed.values())
        with pytest.raises(NotHomedError, match=r"home first \(`eyevla-edge home --port"):
            mount.move_to(pan=10, timeout=5)


def test_home_then_jog_in_two_cli_calls_does_not_home_twice(sim):
    runner = CliRunner()
    assert runner.invoke(main, ["home", "--port", sim.path]).exit_code == 0
    homing_lines = sum(line.startswith("$H") for line in sim.lines_received)
    result = runner.invoke(main, ["jog", "--port", sim.path, "--pan", "-1"])
    assert result.exit_code == 0, result.output
    assert sum(line.startswith("$H") for line in sim.lines_received) == homing_lines


def test_a_port_the_user_may_not_open_names_its_group_and_the_fix(sim, monkeypatch):
    """As root (CI) no file mode refuses an open, so pyserial's EACCES is raised by hand here."""
    import serial

    def denied(path, **kwargs):
        raise serial.SerialException(13, f"could not open port {path}: [Errno 13] Permission denied")

    monkeypatch.setattr(serial, "serial_for_url", denied)
    expected = r"permission denied opening .*: it belongs to group '\w+'.*usermod -aG"
    with pytest.raises(ConnectionLost, match=expected):
        open_mount(sim.path, **FAST)


def test_a_bad_option_releases_the_port_and_its_reader_thread(sim):
    import threading

    from firmware_bridge import MountConfigError

    with pytest.raises(MountConfigError, match="retries"):
        open_mount(sim.path, retries=0)
    assert not [t for t in threading.enumerate() if t.name == f"grbl-reader {sim.path}" and t.is_alive()]
    with open_mount(sim.path, **FAST):  # not left locked by the failed open
        pass
