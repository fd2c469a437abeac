"""Homing when an axis rests on a limit switch (`SwitchRelease`, a mixin over `GrblSession`).

Grbl wires both switches of an axis to one input, so it cannot tell which one is pressed. An axis
left on its far switch (a move that tripped it, calibration's switch probe) makes `$H` fail at once
with ALARM:8: the cycle takes the pressed pin for its homing switch, pulls off further into the far
one and finds the pin still active. The one recovery that works on the real firmware: unlock (`$X`,
the only place this bridge sends it), turn soft and hard limits off (`$20=0`, `$21=0`: a hard limit
also fires when a switch *releases*), jog a short way off the switch, restore both settings (in a
`finally`, so also when the jog fails), then `$H` again. Every settings change is logged.

Before any `$H` the limit pins are read: a `$H` with the far switch pressed pulls the axis another `$27`
into it, so it is never sent while a pin is pressed at an end this bridge cannot name. The end comes from
the motion that tripped the switch, kept in the motion journal (`motion_journal`) so that another
process (a second command, a restarted daemon) knows it too; after `MAX_REFUSALS` failed attempts in a
row with a switch pressed, homing refuses at once, sending nothing, until the axis is freed, and says
what the last attempt tried and how to free the axis by hand.

Every `$H` is journalled before it goes out, with the pins pressed then (`MotionJournal.note_homing`).
A cycle moves its axes only towards their homing switches and a pull-off back, so after a cycle that
ended in ALARM:6 (a reset inside it: a process killed, a deadline run out), ALARM:8 or ALARM:9 an axis
of the cycle pressed now and not at its start rests on its *homing* switch, even when another process
sent the `$H`. It may rest deeper on it than a finished cycle's slow locate leaves it (a reset stops
the seek wherever it is), so it is backed off too, towards its travel (away from the homing end that
$23 names), before the next `$H`.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator

from firmware_bridge.errors import FirmwareError, HomingError, MountError
from firmware_bridge.grbl.motion_journal import MAX_REFUSALS, MotionJournal
from firmware_bridge.grbl.protocol import format_number, format_setting
from firmware_bridge.grbl.state_file import default_state_dir
from firmware_bridge.grbl.timing import homing_cycle_estimate
from firmware_bridge.mount import AXES

log = logging.getLogger(__name__)

LIMIT_SETTINGS = {20: 0.0, 21: 0.0}  # soft limits, hard limits: off while backing off a switch


class SwitchRelease:
    """`$H` with the limit-switch recovery, and the bookkeeping of which end a switch trip was at."""

    _motion_dirs: dict[str, int]  # axis -> +1/-1: the direction of the last motion we sent
    _switch_end: dict[str, int]  # axis -> +1 (machine 0 end) / -1 (-$13x end) it rests on a switch at
    _homed_once = False  # the firmware's position count is from a homing cycle we saw

    # ---- bookkeeping ------------------------------------------------------------------------------
    @property
    def _journal(self) -> MotionJournal:
        journal = getattr(self, "_journal_obj", None)
        if journal is None:
            journal = self._journal_obj = MotionJournal(self.state_dir or default_state_dir(), self.port)
        return journal

    def _note_motion(self, machine_targets: dict[str, float]) -> None:
        """Remember (and journal, before it is sent) the direction of each axis of a move or jog."""
        here = self._status.machine_position(self._wco) if self._status is not None else None
        dirs, moves = {}, {}
        for axis, target in machine_targets.items():
            if here is not None and target != here[AXES.index(axis)]:
                start = here[AXES.index(axis)]
                dirs[axis] = 1 if target > start else -1
                moves[axis] = (dirs[axis], start, target)
        self._motion_dirs = dirs
        self._journal.note_motion(moves)

    def _note_switch_trip(self, pins: str) -> None:
        """After ALARM:1: an axis whose limit pin is still active rests on the switch it was moving
        towards (the end is unknown when we did not send that motion)."""
        ends = dict(getattr(self, "_switch_end", {}))
        for axis, direction in getattr(self, "_motion_dirs", {}).items():
            if self.axes[axis].letter in pins:
                ends[axis] = direction
        self._switch_end = ends
        self._motion_dirs = {}
        here = self._status.machine_position(self._wco) if self._status is not None else None
        if here is not None:
            self._journal.note_switch_ends({a: (e, here[AXES.index(a)]) for a, e in ends.items()})

    def _note_aborted_cycle(self, report) -> None:
        """After a homing alarm (6, 8, 9; `report`: the status after its reset): the journalled `$H`
        (this process's or a killed one's) moved its axes only towards their homing switches and a
        pull-off back, so an axis of it pressed now that was not pressed when it was sent rests on its
        homing switch. An end this process already knows for an axis (a trip it saw) is kept. Before
        `$$` is read (a recovery inside the connect) it does nothing: the connect calls it again."""
        if not self.axes:
            return
        cycle = self._journal.homing_started()
        self._journal.homing_over()
        if cycle is None:
            return
        age_s, bound_s = time.time() - float(cycle.get("started", 0)), float(cycle.get("bound_s", 0))
        if age_s > 2 * bound_s + 60:
            return  # too old to be the cycle that just ended: its pins say nothing of a later `$H`
        known = getattr(self, "_switch_end", {})
        ends = {a: self._homing_end(a) for a in cycle["axes"] if a in AXES and a not in known
                and self.axes[a].letter in report.pins and self.axes[a].letter not in cycle["pins"]}
        if not ends:
            return
        log.warning("%s: the homing cycle ended in ALARM:%s with %s resting on its homing switch (Pn:%s; not "
                    "pressed when the cycle began): it is backed off towards its travel before homing again",
                    self.port, self._alarm_code, ", ".join(ends), report.pins)  # fmt: skip
        self._switch_end = {**known, **ends}
        here = report.machine_position(self._wco)
        if here is not None:
            self._journal.note_switch_ends({a: (e, here[AXES.index(a)]) for a, e in self._switch_end.items()})

    # ---- homing ------------------------------------------------------------------------------------
    def _home_line(self, line: str, axes: list[str], timeout: float) -> None:
        """Send `$H…` and wait for it; an axis resting on its far switch is backed off first (and
        once more on an ALARM:8 the status had not shown)."""
        self._restore_pending_settings()
        report = self._read_status()
        pressed = [a for a in axes if self.axes[a].letter in report.pins]
        if pressed:
            self._free_switches(pressed, report, None)
            report = self._read_status()
        self._note_homing(axes, report.pins)
        try:
            self._command(line, timeout=timeout)
        except HomingError as exc:
            if exc.code != 8:
                raise  # the recovery has noted an axis the cycle left on its switch
            report = self._read_status()
            pressed = [a for a in axes if self.axes[a].letter in report.pins]
            if not pressed:
                raise HomingError(
                    f"{exc}; no limit pin is active now, so the pull-off ($27={self.settings.get(27, 0):g}) "
                    f"did not clear the homing switch: raise $27, or check the switch wiring",
                    code=8,
                    port=self.port,
                ) from exc
            self._free_switches(pressed, report, exc)
            log.info("%s: homing again after backing off the limit switch", self.port)
            self._note_homing(axes, self._read_status().pins)
            self._command(line, timeout=timeout)
        except FirmwareError as exc:
            if exc.code is not None:  # refused (error:N): no cycle ran
                self._journal.homing_over()
            raise
        self._homed_once = True
        self._switch_end = {}
        self._journal.homed()

    def _note_homing(self, axes: list[str], pins: str) -> None:
        """Journal the `$H` about to go out (see `MotionJournal.note_homing`), with its worst case."""
        try:
            estimate = homing_cycle_estimate(self.settings, axes)
        except KeyError:  # settings not read: no bound to give a process that finds the board silent
            return
        self._journal.note_homing(axes, pins, estimate.deadline_s, estimate.basis)

    def _free_switches(self, pressed: list[str], report, failure: HomingError | None) -> None:
        """Back the axes resting on a limit switch off it ($X, limits off, a short jog, limits
        restored): off the far switch towards the homing end, off the homing switch (a cycle cut
        short) towards the travel. After an ALARM:8 of our own cycle (`failure`), an axis on its homing
        switch is not jogged: the pull-off ($27) is too short, and the message says so."""
        where = f"{failure}; " if failure is not None else f"homing on {self.port}: "
        pins = report.pins or "-"
        refused = self._journal.refusals()
        if refused >= MAX_REFUSALS:
            last = self._journal.refusal_reason()
            raise HomingError(
                f"{where}{', '.join(pressed)} is on a limit switch (Pn:{pins}) and the last {refused} homing "
                f"attempts could not free it{f' (the last: {last})' if last else ''}; nothing was sent this "
                f"time, so no retry pushes it further: {self._by_hand(pressed, report)}",
                code=8,
                port=self.port,
            ) from failure
        try:
            ends = {axis: self._switch_end_of(axis, report, where) for axis in pressed}
        except HomingError:
            self._journal.note_refusal(f"could not tell which end {', '.join(pressed)} rests at (no motion "
                                       f"this bridge saw led there), so nothing was sent")
            raise
        homing_end = [a for a, end in ends.items() if end == self._homing_end(a)]
        if failure is not None and homing_end:
            raise HomingError(
                f"{where}{', '.join(homing_end)} rests on its homing switch and the pull-off "
                f"($27={self.settings.get(27, 0):g}) does not clear it: raise $27",
                code=8,
                port=self.port,
            ) from failure
        plan = {axis: -end for axis, end in ends.items()}  # away from the switch it rests on
        where_each = ", ".join(f"{a} at its {self._end_name(a, -d)} end" for a, d in plan.items())
        log.warning("%s: %s on a limit switch (Pn:%s): unlocking ($X) to back off it before homing",
                    self.port, where_each, pins)  # fmt: skip
        if report.state == "Alarm" or failure is not None:
            self._command("$X")
        tried = ", ".join(f"jogging {a} {d * self._jog_distance():+g} off its {self._end_name(a, -d)} switch "
                          f"with $20/$21 off" for a, d in plan.items())
        try:
            with self._limits_off():
                for axis, direction in plan.items():
                    self._jog_off(axis, direction)
                    getattr(self, "_switch_end", {}).pop(axis, None)  # it rests on no switch now
        except BaseException as exc:
            self._homed = dict.fromkeys(AXES, False)  # unlocked, unreferenced: never taken for homed
            self._journal.note_refusal(f"{tried}: {exc}")
            raise

    def _by_hand(self, pressed: list[str], report) -> str:
        """What a person does about axes the bridge could not free: which way each goes, by hand or
        from a serial terminal, then home."""
        known = getattr(self, "_switch_end", {})
        machine = report.machine_position(self._wco)
        steps = []
        for axis in pressed:
            end = known.get(axis)
            if end is None and machine is not None:
                here = machine[AXES.index(axis)]
                end = self._journal.switch_end(axis, here) or self._journal.last_direction(axis, here)
            if end is None:
                steps.append(f"move {axis} off the switch it rests on")
                continue
            letter, jog = self.axes[axis].letter, -end * self._jog_distance()
            steps.append(f"move {axis} towards {'+' if jog > 0 else '-'}{letter}, away from its "
                         f"{self._end_name(axis, end)} switch (from a serial terminal: $X, $21=0, "
                         f"$J=G91 {letter}{jog:g} F{float(self.settings.get(24, 100.0)):g}, $21=1)")
        return (f"{'; '.join(steps)}; or power the board off and turn the axis by hand; check that the "
                f"switch is not stuck or miswired; then home again (eyevla-edge home, or POST /v1/home)")

    def _jog_distance(self) -> float:
        """How far a back-off jog goes: 3x the pull-off $27, at least 2 (mm: deg or zoom units)."""
        return max(3 * float(self.settings.get(27, 1.0)), 2.0)

    def _end_name(self, axis: str, end: int) -> str:
        return "homing" if end == self._homing_end(axis) else "far"

    def _homing_end(self, axis: str) -> int:
        """+1 when `axis` homes to machine 0 (Grbl's default), -1 when $23 inverts it."""
        return -1 if int(self.settings.get(23, 0)) & (1 << AXES.index(axis)) else 1

    def _switch_end_of(self, axis: str, report, where: str) -> int:
        """Which end (+1: machine 0, -1: -$13x) the pressed switch of `axis` is at; refuse when
        unknown. From the motion that tripped it (this process's, else the journal's: the trip or the
        last motion another process sent), else from a position counted since a homing we saw."""
        end = getattr(self, "_switch_end", {}).get(axis)
        machine = report.machine_position(self._wco)
        if end is None and machine is not None:
            here = machine[AXES.index(axis)]
            end = self._journal.switch_end(axis, here) or self._journal.last_direction(axis, here)
        if end is None and self._homed_once and machine is not None:
            end = 1 if machine[AXES.index(axis)] > -self.axes[axis].travel / 2 else -1  # the nearer end
        if end is None:
            raise HomingError(
                f"{where}{axis} rests on a limit switch (Pn:{report.pins}) and this bridge cannot "
                f"tell which end (Grbl shares one input for both switches, and no motion of this bridge "
                f"led there); nothing was sent: move {axis} off its switch by hand, then home again",
                code=8,
                port=self.port,
            )
        return end

    def _restore_pending_settings(self) -> None:
        """Settings another process changed to back off a switch and died before restoring (the
        journal's `restore`): put them back, each a warning."""
        pending = self._journal.pending_settings()
        for number, old in pending.items():
            if float(self.settings.get(number, old)) != old:
                log.warning("%s: restoring $%d=%g, left changed by a process that stopped while backing an "
                            "axis off its limit switch", self.port, number, old)  # fmt: skip
                self._command(format_setting(number, old))
                self.settings[number] = old
        if pending:
            self._journal.note_pending_settings({})

    @contextlib.contextmanager
    def _limits_off(self) -> Iterator[None]:
        """$20=0 and $21=0 for the body; each one restored afterwards, also when the body fails (and
        by the next process, from the journal, when this one dies in between)."""
        changed: dict[int, float] = {}
        to_change = {n: float(self.settings.get(n, 0.0)) for n, v in LIMIT_SETTINGS.items()
                     if float(self.settings.get(n, 0.0)) != v}
        if to_change:
            self._journal.note_pending_settings(to_change)
        try:
            for number, value in LIMIT_SETTINGS.items():
                old = float(self.settings.get(number, 0.0))
                if old == value:
                    continue
                log.warning("%s: setting $%d=%g temporarily (was %g) to back an axis off its limit "
                            "switch", self.port, number, value, old)  # fmt: skip
                changed[number] = old  # first: a garbled `ok` may follow a setting already stored
                self._command(format_setting(number, value))
                self.settings[number] = value
            yield
        finally:
            failed = []
            for number, old in reversed(changed.items()):
                try:
                    self._command(format_setting(number, old))
                except MountError as exc:
                    log.error("%s: could not restore $%d=%g: %s", self.port, number, old, exc)
                    failed.append(f"${number}={old:g}")
                    continue
                self.settings[number] = old
                log.warning("%s: restored $%d=%g", self.port, number, old)
            if not failed and to_change:
                self._journal.note_pending_settings({})
            if failed:
                raise MountError(
                    f"{self.port}: could not restore {', '.join(failed)} after backing off a limit "
                    f"switch: set it by hand (the firmware keeps settings in EEPROM)",
                    port=self.port,
                )

    def _jog_off(self, axis: str, direction: int) -> None:
        """Jog `axis` a short way in `direction` at the homing feed; the limit pin must clear."""
        i = AXES.index(axis)
        amap = self.axes[axis]
        distance = self._jog_distance()
        feed = float(self.settings.get(24, 100.0)) or 100.0
        here = self._read_status().machine_position(self._wco)
        if here is None:
            raise HomingError(f"{self.port} reported no position to jog {axis} from", port=self.port)
        target = here[i] + direction * distance
        log.warning("%s: jogging %s %+g off its limit switch (hard and soft limits off)", self.port, axis,
                    direction * distance)  # fmt: skip
        self._command(f"$J=G53 {amap.letter}{format_number(target)} F{format_number(feed)}")
        deadline = time.monotonic() + 2 * distance / feed * 60 + self.reply_timeout_s
        while True:
            report = self._read_status()
            if report.state == "Idle":
                break
            if report.state != "Jog" or time.monotonic() > deadline:
                self._cancel_jog()
                raise HomingError(
                    f"backing {axis} off its limit switch on {self.port} stopped in state "
                    f"{report.state}: free it by hand, then home again",
                    port=self.port,
                )
            time.sleep(self.poll_s)
        if amap.letter in report.pins:
            # still on the same switch (the pin says so), at a new count: keep its end for the next try
            here = report.machine_position(self._wco)
            ends = {**getattr(self, "_switch_end", {}), axis: -direction}
            self._switch_end = ends
            if here is not None:
                self._journal.note_switch_ends({a: (e, here[AXES.index(a)]) for a, e in ends.items()})
            raise HomingError(
                f"{axis} is still on its limit switch after backing off {distance:g} on {self.port}: "
                f"free it by hand (or check the switch), then home again",
                port=self.port,
            )
