"""Soft limits: the data type, the checks before anything is sent, and the property that no
sequence of move requests makes the mock firmware leave the limits."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_bridge import AxisLimits, LimitError, MountConfigError, SoftLimits, open_mount

LIMITS = SoftLimits(pan=AxisLimits(-30.0, 30.0), tilt=AxisLimits(-20.0, 25.0), zoom=AxisLimits(0.0, 300.0))
TOL = 1e-3  # Grbl reports 3 decimals


def test_soft_limits_round_trip_and_defaults():
    assert SoftLimits.from_dict(LIMITS.to_dict()) == LIMITS
    assert SoftLimits.from_dict({"tilt": {"min": -10, "max": 10}}).pan == SoftLimits().pan
    assert SoftLimits().to_dict() == {
        "pan": {"min": -170.0, "max": 170.0},
        "tilt": {"min": -45.0, "max": 45.0},
        "zoom": {"min": 0.0, "max": 900.0},
    }


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"pan": {"min": 10, "max": -10}}, "soft_limits.pan: soft limit min must be below max"),
        ({"roll": {"min": 0, "max": 1}}, r"unknown axis \['roll'\]"),
        ({"zoom": {"min": 0}}, r"soft_limits.zoom must be \{'min': number, 'max': number\}"),
        ({"tilt": {"min": "low", "max": 1}}, "soft_limits.tilt"),
        ({"pan": {"min": float("nan"), "max": 1}}, "finite"),
        ([1, 2], "must be a mapping"),
    ],
)
def test_bad_soft_limits_name_the_key(data, message):
    with pytest.raises(MountConfigError, match=message):
        SoftLimits.from_dict(data)


@pytest.fixture(scope="module")
def mount():
    url = "sim://?fast=1&rate=2000000&accel=20000000"
    with open_mount(url, limits=LIMITS, status_timeout_s=0.05, poll_s=0.001) as m:
        m.home(timeout=5)
        m.move_to(0.0, 0.0, 10.0, timeout=5)
        m.simulator.reset_extremes()  # from the homed pose (outside these limits) into range
        yield m


value = st.floats(min_value=-120.0, max_value=120.0, allow_nan=False)
zoom = st.floats(min_value=-400.0, max_value=800.0, allow_nan=False)
request = st.one_of(
    st.tuples(st.just("by"), value, value, zoom, st.booleans()),
    st.tuples(st.just("to"), st.none() | value, st.none() | value, st.none() | zoom, st.booleans()),
)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(requests=st.lists(request, min_size=40, max_size=40))
def test_random_move_requests_never_leave_the_soft_limits(mount, requests):
    sim = mount.simulator
    for kind, pan, tilt, z, clamp in requests:
        sent_before = len(sim.lines_received)
        try:
            if kind == "by":
                result = mount.move_by(pan / 4, tilt / 4, z / 4, clamp=clamp, timeout=5)
            else:
                result = mount.move_to(pan, tilt, z, clamp=clamp, timeout=5)
        except LimitError as exc:
            assert not clamp
            lo, hi = exc.allowed
            assert not lo <= exc.requested <= hi
            assert len(sim.lines_received) == sent_before  # refused before anything was sent
            continue
        assert LIMITS.contains(result.target)
        assert mount.position() == result.pose
    for axis, (lo, hi) in sim.extremes_mount().items():
        allowed = LIMITS.axis(axis)
        assert lo >= allowed.min - TOL and hi <= allowed.max + TOL, (axis, lo, hi)
    assert LIMITS.contains(mount.position())
    assert sim.rx_overflows == 0


@given(
    lo=st.floats(-1e3, 1e3), width=st.floats(1e-3, 1e3), v=st.floats(-1e4, 1e4, allow_nan=False)
)
def test_clamp_always_lands_inside(lo, width, v):
    lim = AxisLimits(lo, lo + width)
    assert lim.contains(lim.clamp(v))
    assert lim.clamp(v) == v or not lim.contains(v)
