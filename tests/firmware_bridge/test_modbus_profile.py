"""The Modbus drive profile (register map as data) and the unit conversions: no server needed."""

from __future__ import annotations

import json

import pytest

from firmware_bridge.connect import open_modbus_mount
from firmware_bridge.errors import MountConfigError
from firmware_bridge.modbus.profile import (
    PR0_BLOCK,
    PROFILE_DIR,
    AxisDrive,
    Cmd,
    Reg,
    StatusBit,
    from_int32,
    load_profile,
    to_int32,
)

DEFAULT_FILE = PROFILE_DIR / "leadshine_pr.json"


def write_variant(tmp_path, edit):
    """A copy of the default profile with `edit(data)` applied; returns its path."""
    data = json.loads(DEFAULT_FILE.read_text())
    edit(data)
    path = tmp_path / "variant.json"
    path.write_text(json.dumps(data))
    return path


def test_default_profile_maps_every_name_and_the_manual_pr0_block():
    profile = load_profile()
    assert profile.name == "leadshine-pr"
    assert set(profile.registers) == set(Reg)
    assert set(profile.values) == set(Cmd)
    assert set(profile.status_bits) == set(StatusBit)
    # The motion block of the CS2RS manual: 0x6200..0x6207, trigger last, 0x10 starts PR0.
    assert [profile.address(r) for r in PR0_BLOCK] == list(range(0x6200, 0x6208))
    assert profile.value(Cmd.TRIGGER_PR0) == 0x10
    assert profile.registers[Reg.PR0_TRIGGER].confirmed
    # What no manual confirmed is marked as such, and the loader can list it.
    assert not profile.registers[Reg.MOTION_STATUS].confirmed
    assert "ALARM_CODE" in profile.unconfirmed()
    assert "PR0_MODE" not in profile.unconfirmed()


def test_profile_by_name_accepts_dash_or_underscore_and_names_the_shipped_ones():
    assert load_profile("leadshine_pr").name == load_profile("leadshine-pr").name
    with pytest.raises(MountConfigError, match=r"'nope' not found.*leadshine-pr"):
        load_profile("nope")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["registers"].pop("ALARM_CODE"), r"registers: missing \['ALARM_CODE'\]"),
        (
            lambda d: d["registers"].update(ALARM_COD={"address": "0x10"}),
            r"unknown name\(s\) \['ALARM_COD'\]",
        ),
        (lambda d: d["registers"]["ALARM_CODE"].update(address="0x1003"), r"share address 0x1003"),
        (lambda d: d["registers"]["PR0_DWELL"].update(address="0x6300"), r"PR0_DWELL must be at 0x6206"),
        (lambda d: d["registers"]["ALARM_CODE"].update(address="0x1000F"), r"0x1000f is outside"),
        (lambda d: d["registers"]["ALARM_CODE"].update(address="zz"), r"'zz' is not an integer"),
        (
            lambda d: d["registers"]["FEEDBACK_POSITION_LOW"].update(address="0x602E"),
            r"FEEDBACK_POSITION_LOW must follow FEEDBACK_POSITION_HIGH",
        ),
        (lambda d: d["status_bits"]["FAULT"].update(bit=16), r"status_bits.FAULT must be a bit number"),
        (lambda d: d["status_bits"]["FAULT"].update(bit=2), r"two names share a bit"),
        (lambda d: d["values"].pop("QUICK_STOP"), r"values: missing \['QUICK_STOP'\]"),
        (lambda d: d["axes"]["tilt"].update(slave_id=1), r"own slave_id"),
        (lambda d: d["axes"]["pan"].update(slave_id=300), r"axes.pan: .*slave_id=300 must be an integer"),
        (lambda d: d["axes"]["pan"].update(gear=3), r"axes.pan: unknown option\(s\) \['gear'\]"),
    ],
)
def test_bad_profiles_are_refused_with_the_file_and_key(tmp_path, edit, message):
    path = write_variant(tmp_path, edit)
    with pytest.raises(MountConfigError, match=message) as info:
        load_profile(path)
    assert str(path) in str(info.value)


def test_profile_that_is_not_json_names_the_file(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(MountConfigError, match="cannot read it as JSON") as info:
        load_profile(path)
    assert "broken.json" in str(info.value)


def test_status_bits_and_alarm_texts():
    p = load_profile()
    word = p.mask(StatusBit.FAULT, StatusBit.HOMING_DONE)
    assert p.has(word, StatusBit.FAULT) and p.has(word, StatusBit.HOMING_DONE)
    assert not p.has(word, StatusBit.RUNNING)
    assert p.alarm_text(0x0180).startswith("0x0180 position following error")
    assert "unknown alarm" in p.alarm_text(0x7777)


@pytest.mark.parametrize("value", [0, 1, -1, 10000, -10000, 2**31 - 1, -(2**31)])
def test_int32_round_trip_high_word_first(value):
    high, low = from_int32(value)
    assert 0 <= high <= 0xFFFF and 0 <= low <= 0xFFFF
    assert to_int32(high, low) == value


def test_int32_known_words_and_overflow():
    assert from_int32(-1) == (0xFFFF, 0xFFFF)
    assert from_int32(10000) == (0x0000, 0x2710)  # the manual's "distance 10000 p"
    with pytest.raises(MountConfigError, match="does not fit"):
        from_int32(2**31)


def test_axis_unit_conversion_is_one_place_and_invertible():
    pan = AxisDrive(slave_id=1, pulses_per_rev=10000, units_per_rev=72.0, home_units=-175.0)
    assert pan.pulses_per_unit == pytest.approx(10000 / 72)
    assert pan.units_to_pulses(-175.0) == 0
    assert pan.units_to_pulses(-175.0 + 72.0) == 10000  # one motor turn from the switch
    assert pan.pulses_to_units(pan.units_to_pulses(12.3)) == pytest.approx(12.3, abs=1 / pan.pulses_per_unit)
    assert pan.rpm_for(72.0) == 60  # one turn per second
    assert pan.rpm_for(0.001) == 1  # never 0 rpm (the drive would not move)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"slave_id": 0}, "slave_id=0"),
        ({"slave_id": 1, "units_per_rev": 0.0}, "units_per_rev"),
        ({"slave_id": 1, "max_rate_units_s": float("nan")}, "max_rate_units_s"),
        ({"slave_id": 1, "accel_ms": 70000}, "accel_ms"),
        ({"slave_id": 1, "units_per_rev": 360.0, "max_rate_units_s": 1e6}, "rpm range"),
    ],
)
def test_bad_axis_settings_are_refused(kwargs, message):
    with pytest.raises(MountConfigError, match=message):
        AxisDrive(**kwargs)


def test_open_refuses_unknown_options_and_bad_urls_before_any_io():
    with pytest.raises(MountConfigError, match=r"unknown Modbus option\(s\) \['baud'\]"):
        open_modbus_mount("tcp://127.0.0.1:1", baud=9600)
    with pytest.raises(MountConfigError, match="needs a host and a port"):
        open_modbus_mount("tcp://127.0.0.1")
    with pytest.raises(MountConfigError, match=r"axes.zoom: unknown option\(s\) \['speed'\]"):
        open_modbus_mount("tcp://127.0.0.1:1", axes={"zoom": {"speed": 3}})
    with pytest.raises(MountConfigError, match="own slave_id"):
        open_modbus_mount("tcp://127.0.0.1:1", axes={"zoom": {"slave_id": 1}})
    with pytest.raises(MountConfigError, match="unknown sim:// option 'warp'"):
        open_modbus_mount("sim://?warp=9")
    with pytest.raises(MountConfigError, match="transport='serial': use rtu or tcp"):
        open_modbus_mount("sim://?transport=serial")
    with pytest.raises(MountConfigError, match="delay='soon' must be a number"):
        open_modbus_mount("sim://?delay=soon")
