"""`sim://?options` for the Grbl simulator: the query's keys as `GrblSimulator` arguments."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from typing import Any

from firmware_bridge.errors import MountConfigError
from firmware_bridge.mock.grbl_model import AXES
from firmware_bridge.mock.grbl_sim import GrblSimulator

__all__ = ["SIM_OPTIONS", "simulator_from_query"]

SIM_OPTIONS = {
    "rate": "rate_mm_min",
    "accel": "accel_mm_s2",
    "seek": "seek_mm_min",
    "feed": "feed_mm_min",
    "pulloff": "pulloff_mm",
}


def simulator_from_query(query: Mapping[str, Iterable[str]] | Mapping[str, str]) -> GrblSimulator:
    """Build a simulator from `sim://?...` options: fast=1, rate, accel, seek, feed, pulloff,
    backlash (all axes) or backlash_pan/_tilt/_zoom, switch_travel_pan/_tilt/_zoom (distance
    between an axis's switches, default $13x), delay (reply delay s), homing=0|1 ($22),
    init_lock=0|1 (built with HOMING_INIT_LOCK, default 1), and `sN=value` for any Grbl setting $N."""
    kwargs: dict[str, Any] = {}
    settings: dict[int, float] = {}
    backlash: dict[str, float] = {}
    switch_travel: dict[str, float] = {}
    delay = 0.0
    for key, raw in query.items():
        value = raw if isinstance(raw, str) else list(raw)[-1]
        try:
            number = float(value)
        except ValueError:
            raise MountConfigError(f"sim:// option {key}={value!r} must be a number") from None
        if key == "fast":
            kwargs["fast"] = bool(number)
        elif key in SIM_OPTIONS:
            kwargs[SIM_OPTIONS[key]] = number
        elif key == "backlash":
            backlash.update(dict.fromkeys(AXES, number))
        elif key.startswith("backlash_") and key[len("backlash_") :] in AXES:
            backlash[key[len("backlash_") :]] = number
        elif key.startswith("switch_travel_") and key[len("switch_travel_") :] in AXES:
            switch_travel[key[len("switch_travel_") :]] = number
        elif key == "delay":
            delay = number
        elif key == "homing":
            settings[22] = number
        elif key == "init_lock":
            kwargs["homing_init_lock"] = bool(number)
        elif re.fullmatch(r"s\d+", key):
            settings[int(key[1:])] = number
        else:
            raise MountConfigError(
                f"unknown sim:// option {key!r}: use fast, rate, accel, seek, feed, pulloff, backlash, "
                f"backlash_<axis>, switch_travel_<axis>, delay, homing, init_lock or s<N> (a Grbl setting)"
            )
    sim = GrblSimulator(settings=settings, backlash=backlash, switch_travel=switch_travel, **kwargs)
    sim.faults.reply_delay_s = delay
    return sim
