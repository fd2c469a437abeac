"""The Grbl simulator's constants and value types: banner, planner size, fast settings, `Faults`."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from firmware_bridge.errors import MountConfigError

AXES = ("pan", "tilt", "zoom")
VERSION = "1.1h"
BANNER = f"Grbl {VERSION} ['$' for help]"
PLANNER_BLOCKS = 15
HOMING_SEARCH_SCALAR = 1.5  # Grbl searches 1.5 x max travel for the switch
HOMING_LOCATE_SCALAR = 5.0  # and 5 x pull-off when locating it slowly
HARD_STOP_MM = 2.0  # the mechanism's end stop lies this far beyond each switch
# Real-time bytes and the request each raises; Grbl acts on them between passes of its main loop
REALTIME_BYTES: dict[int, str] = {ord("?"): "status", ord("!"): "hold", ord("~"): "cycle_start",
                                  0x85: "jog_cancel"}  # fmt: skip
# States in which Grbl's main loop is suspended: it reads and executes no line (no `ok`) until a
# cycle start `~` or a reset; status requests are still answered
SUSPENDED_STATES = frozenset({"Hold", "Door", "Sleep"})
# Alarm timing seen on the real firmware, in seconds (the simulator multiplies them by its
# `event_scale`: 1 by default, FAST_EVENT_SCALE with fast=True, so CI keeps the order, not the wait)
RESET_TO_CONTINUE_DELAY_S = {1: 0.5, 2: 0.5}  # ALARM:N, then "[MSG:Reset to continue]"; a reset
# sent in between is ignored
# a reset that raised ALARM:N, then the banner; bytes in between are lost. 6 (a reset inside `$H`):
# Grbl 1.1h on the peer printed its banner 2.4 s after the alarm line (4.6 s after the reset)
BANNER_DELAY_S = {3: 0.5, 6: 2.4}
FAST_EVENT_SCALE = 0.1
FAST_SETTINGS: dict[int, float] = {  # sim://?fast=1 : moves and homing in milliseconds (tests)
    110: 120000.0, 111: 120000.0, 112: 240000.0,
    120: 100000.0, 121: 100000.0, 122: 200000.0,
    24: 30000.0, 25: 240000.0,
}  # fmt: skip


@dataclass
class Faults:
    """Fault injection; change fields at any time (the simulator reads them under its lock)."""

    reply_delay_s: float = 0.0  # every reply leaves this much later
    drop_output_bytes: int = 0  # drop the next N bytes the firmware writes
    garble_output_bytes: int = 0  # corrupt the next N bytes the firmware writes
    drop_input_bytes: int = 0  # drop the next N bytes the firmware receives
    mute: bool = False  # read everything, answer nothing
    switch_missing: set[str] = field(default_factory=set)  # axes whose limit switch never triggers
    stalled: set[str] = field(default_factory=set)  # axes whose motor misses every step
    # the next N resets sent in a critical lock after its "[MSG:Reset to continue]" are lost, as 7 of
    # 35 sent right behind the message were on the real-Grbl peer (grbl-sim, a loaded host)
    lost_critical_resets: int = 0


@dataclass
class _Block:
    kind: str  # "G0", "G1", "jog"
    target: list[float]
    feed_mm_min: float | None = None


_WORD_RE = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))?")


def _index(axis: str) -> int:
    try:
        return AXES.index(axis)
    except ValueError:
        raise MountConfigError(f"unknown axis {axis!r}: use one of {', '.join(AXES)}") from None
