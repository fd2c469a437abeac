"""Presets and continuous moves are the mount layer's, so the Modbus drives get them too (on the
simulated drives; the Grbl mock and the ONVIF camera are driven through the daemon elsewhere)."""

from __future__ import annotations

import pytest

from firmware_bridge import MountConfigError, open_mount
from firmware_bridge.presets import PresetStore, goto_preset, save_preset


@pytest.fixture
def modbus(tmp_path):
    with open_mount("sim://", bridge="modbus") as m:
        m.state_dir = tmp_path
        m.home()
        yield m


def test_modbus_presets_round_trip_through_the_state_directory(modbus, tmp_path):
    modbus.move_to(15.0, -4.0, 120.0)
    save_preset(modbus, "shelf")
    modbus.move_to(0.0, 0.0, 0.0)
    assert PresetStore(modbus.port, tmp_path).get("shelf").pan_deg == pytest.approx(15.0, abs=0.01)
    goto_preset(modbus, "shelf")
    assert modbus.position().tilt_deg == pytest.approx(-4.0, abs=0.01)


def test_a_modbus_continuous_move_ends_by_its_dead_man_inside_the_limits(modbus):
    modbus.continuous(pan=-0.5, timeout_s=0.2)
    assert modbus.continuous_active
    pose = modbus.wait_idle(30.0)  # the dead-man's stop ends the motion
    assert not modbus.continuous_active
    assert modbus.limits.pan.min <= pose.pan_deg < 0.0


def test_a_preset_outside_the_soft_limits_is_refused(modbus, tmp_path):
    from firmware_bridge import AxisLimits, LimitError, SoftLimits

    modbus.move_to(pan=30.0)
    modbus.set_limits(SoftLimits(pan=AxisLimits(-10, 10)))
    with pytest.raises(LimitError):
        save_preset(modbus, "outside")
    with pytest.raises(MountConfigError, match="preset name"):
        save_preset(modbus, "no spaces")


def test_a_corrupt_presets_file_is_an_error_that_names_it(tmp_path):
    (tmp_path / "presets.json").write_text("{not json")
    with pytest.raises(MountConfigError, match=r"presets file .* cannot be read"):
        PresetStore("x", tmp_path).all()
