"""Grbl 1.1 message parsing: status reports, line kinds, settings."""

from __future__ import annotations

import pytest

from firmware_bridge.grbl.protocol import (
    LineKind,
    StatusParseError,
    banner_version,
    classify_line,
    default_origins,
    format_number,
    format_setting,
    parse_setting,
    parse_status,
)


def test_status_with_fields_in_any_order():
    r = parse_status("<Hold:1|Ov:100,90,100|MPos:-1.500,2.000,-300.250|Bf:15,128|FS:1200,0|Pn:XZ>")
    assert (r.state, r.substate) == ("Hold", 1)
    assert r.mpos == (-1.5, 2.0, -300.25)
    assert r.buffer == (15, 128)
    assert (r.feed, r.spindle) == (1200.0, 0.0)
    assert r.pins == "XZ"
    assert r.overrides == (100, 90, 100)
    assert r.machine_position(None) == (-1.5, 2.0, -300.25)


def test_wpos_needs_a_wco_from_this_or_an_earlier_report():
    with_wco = parse_status("<Idle|WPos:1.000,2.000,3.000|FS:0,0|WCO:10.000,0.000,-1.000>")
    assert with_wco.machine_position(None) == (11.0, 2.0, 2.0)
    without = parse_status("<Run|WPos:1.000,2.000,3.000|F:500>")
    assert without.feed == 500.0
    assert without.machine_position(None) is None
    assert without.machine_position((1.0, 1.0, 1.0)) == (2.0, 3.0, 4.0)


@pytest.mark.parametrize(
    "state", ["Idle", "Run", "Jog", "Hold:0", "Home", "Alarm", "Door:2", "Check", "Sleep"]
)
def test_every_grbl_state_parses(state):
    r = parse_status(f"<{state}|MPos:0.000,0.000,0.000|FS:0,0>")
    assert r.state == state.split(":")[0]


@pytest.mark.parametrize(
    "text",
    [
        "<Idle|MPos:0.000,0.000|FS:0,0>",  # two axes
        "<Walking|MPos:0.000,0.000,0.000>",  # unknown state
        "<Idle|FS:0,0>",  # no position
        "<Idle|MPos:0.0x0,0.000,0.000>",  # bad number
        "<Hold:x|MPos:0.000,0.000,0.000>",
        "Idle|MPos:0.000,0.000,0.000",
    ],
)
def test_malformed_status_reports_are_rejected(text):
    with pytest.raises(StatusParseError):
        parse_status(text)


@pytest.mark.parametrize(
    ("text", "kind", "code"),
    [
        ("ok", LineKind.OK, None),
        ("error:15", LineKind.ERROR, 15),
        ("ALARM:9", LineKind.ALARM, 9),
        ("<Idle|MPos:0.000,0.000,0.000|FS:0,0>", LineKind.STATUS, None),
        ("Grbl 1.1h ['$' for help]", LineKind.BANNER, None),
        ("[MSG:Reset to continue]", LineKind.MESSAGE, None),
        ("[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]", LineKind.MESSAGE, None),
        ("$110=3000.000", LineKind.SETTING, None),
        ("o&", LineKind.UNKNOWN, None),
        ("error:x", LineKind.UNKNOWN, None),
    ],
)
def test_line_kinds(text, kind, code):
    line = classify_line(text)
    assert (line.kind, line.code) == (kind, code)


def test_banner_versions_and_settings_format():
    assert banner_version("Grbl 1.1h ['$' for help]") == "1.1h"
    assert banner_version("Grbl 0.9j ['$' for help]") == "0.9j"
    assert banner_version("Marlin 2.0") is None
    assert format_setting(0, 10) == "$0=10"
    assert format_setting(110, 3000) == "$110=3000.000"
    assert parse_setting("$27=1.000") == (27, 1.0)
    assert format_number(-0.0001) == "0.000"
    assert format_number(12.3456) == "12.346"


def test_origin_convention_keeps_zoom_zero_off_the_switch():
    # machine -360..0 -> pan -180..180; machine -1000..0 -> zoom -1..999 with a 1 mm pull-off
    assert default_origins((360.0, 180.0, 1000.0), 1.0) == (180.0, 90.0, 999.0)
