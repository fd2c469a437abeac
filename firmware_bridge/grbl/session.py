"""One exchange with Grbl at a time: reading lines, `ok`/`error` waits, status polls, alarm recovery.

`GrblSession` is the part of `GrblMount` that talks: it expects the attributes
`GrblMount.__init__` sets (`_link`, `_io`, `axes`, the timeouts and the state flags).
"""

from __future__ import annotations

import logging
import queue
import time

from firmware_bridge.deadlines import DEADLINE_FACTOR, DEADLINE_SLACK_S
from firmware_bridge.errors import (
    ConnectionLost,
    FirmwareAlarm,
    FirmwareError,
    HomingError,
    MountConfigError,
    MountError,
    MountTimeout,
)
from firmware_bridge.grbl.link import _LOST
from firmware_bridge.grbl.protocol import (
    CRITICAL_ALARMS,
    HOMING_ALARMS,
    LINE_BUFFER_SIZE,
    MSG_RESET_TO_CONTINUE,
    MSG_UNLOCK,
    RT_FEED_HOLD,
    RT_RESET,
    RT_STATUS,
    LineKind,
    StatusParseError,
    StatusReport,
    banner_version,
    classify_line,
    describe_alarm,
    describe_error,
    parse_status,
)
from firmware_bridge.mount import AXES, Pose

log = logging.getLogger(__name__)

# After an alarm, the wait for the banner before one more reset (the banner follows within ~50 ms)
RESET_RESEND_S = 0.5


class GrblSession:
    """Line handling, one exchange and the alarm recovery of a `GrblMount` (a mixin)."""

    # ---- reading lines -------------------------------------------------------------------------
    def _pump_one(self, deadline: float) -> LineKind | None:
        """Handle at most one received line (waiting until `deadline`); its kind, or None."""
        try:
            item = self._link.lines.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            return None
        if item is _LOST:
            self._on_lost()
        return self._handle(item)

    def _settle(self, seconds: float) -> None:
        """Handle whatever arrives in the next `seconds` (async messages)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self._pump_one(deadline)

    def _drain(self) -> None:
        while True:
            try:
                item = self._link.lines.get_nowait()
            except queue.Empty:
                return
            if item is _LOST:
                self._on_lost()
            self._handle(item)

    def _handle(self, text: str) -> LineKind:
        """Apply what one line says about the firmware's state; return its kind for the waiter."""
        self._last_text = text
        line = classify_line(text)
        kind = line.kind
        if kind is LineKind.STATUS:
            try:
                report = parse_status(text)
            except StatusParseError:
                kind = LineKind.UNKNOWN
            else:
                self._status = report
                if report.wco is not None:
                    self._wco = report.wco
                if report.state == "Alarm":
                    self._unhome()  # also when the ALARM/banner line that led here was lost
        elif kind is LineKind.ALARM:
            log.warning("%s: ALARM:%s (%s)", self.port, line.code, describe_alarm(line.code or 0))
            self._alarm_code = line.code
            self._alarm_count += 1
            self._needs_recovery = True
            self._reset_msg_seen = False
            self._awaiting_banner = True
            self._unhome()
        elif kind is LineKind.MESSAGE:
            if text == MSG_RESET_TO_CONTINUE:
                self._reset_msg_seen = True
            elif text == MSG_UNLOCK:
                self._unhome()
        elif kind is LineKind.BANNER:
            self._banner_seen = True
            version = banner_version(text)
            if version:
                self.firmware = f"Grbl {version}"
            if not (self._expect_reset or self._awaiting_banner):
                log.warning("%s: the firmware restarted unasked; axes are un-homed", self.port)
                self._unhome()
            self._expect_reset = self._awaiting_banner = False
            self._wco = None
        if kind is LineKind.UNKNOWN:
            self.garbled_lines += 1
            log.warning("%s: ignoring an unreadable line %r", self.port, text)
        return kind

    def _unhome(self) -> None:
        self._homed = dict.fromkeys(AXES, False)

    def _write_homing_proof(self) -> None:
        """Refresh the homing marker after a reset of ours (`HomingProof` in a `GrblMount`)."""

    def _on_lost(self) -> None:
        self._lost = self._link.lost or self._lost
        self._unhome()
        self._target = None
        raise ConnectionLost(
            f"lost the link to {self.port} ({self._lost}): the mount's position is unknown; "
            f"reconnect and home again",
            port=self.port,
        )

    def _write(self, data: bytes) -> None:
        try:
            self._link.write(data)
        except ConnectionLost:
            self._on_lost()

    def _check_link(self) -> None:
        if self._lost is not None or self._link.lost is not None:
            self._on_lost()

    def _catch_up(self) -> None:
        """Before an exchange: fail on a lost link, handle the lines that arrived unasked
        (alarms, restarts) and run the alarm recovery they call for."""
        self._check_link()
        self._drain()
        if self._needs_recovery:
            self._recover()

    # ---- one exchange ---------------------------------------------------------------------------
    def _command(self, line: str, timeout: float | None = None) -> list[str]:
        """Send one line and wait for its `ok`; return the messages/settings printed before it.

        Raises FirmwareError (error:N or a garbled reply), FirmwareAlarm (an alarm arrived; the
        recovery has run), MountTimeout, ConnectionLost.
        """
        if len(line) >= LINE_BUFFER_SIZE:
            raise MountConfigError(f"line too long for Grbl ({len(line)} >= {LINE_BUFFER_SIZE}): {line!r}")
        timeout = self.reply_timeout_s if timeout is None else timeout
        with self._io:
            self._catch_up()
            mark = self._alarm_count
            self._write(line.encode("ascii") + b"\n")
            deadline = time.monotonic() + timeout
            info: list[str] = []
            garbled = False
            while True:
                kind = self._pump_one(deadline)
                if self._alarm_count != mark:
                    raise self._alarm_error(f"while running {line!r}")
                if kind is None:
                    if garbled:
                        raise FirmwareError(
                            f"garbled reply from {self.port} to {line!r}: its outcome is unknown; "
                            f"check the cable and baud rate",
                            line=line,
                            port=self.port,
                        )
                    raise MountTimeout(
                        f"no reply from {self.port} to {line!r} within {timeout:g} s: is the firmware "
                        f"running? (Grbl answers nothing while in an alarm lock)",
                        port=self.port,
                    )
                if kind is LineKind.OK:
                    return info
                if kind is LineKind.ERROR:
                    code = int(self._last_error_code())
                    raise FirmwareError(
                        f"{self.port} refused {line!r}: error:{code} ({describe_error(code)})",
                        code=code,
                        line=line,
                        port=self.port,
                    )
                if kind is LineKind.UNKNOWN:
                    # maybe our reply, garbled: wait a moment for a real one, then give up
                    garbled = True
                    deadline = min(deadline, time.monotonic() + max(0.1, 4 * self.status_timeout_s))
                elif kind in (LineKind.MESSAGE, LineKind.SETTING):
                    info.append(self._last_text)
                elif kind is LineKind.BANNER and not self._expect_reset:
                    raise FirmwareAlarm(
                        f"{self.port} restarted while running {line!r}: axes are un-homed; home again",
                        port=self.port,
                    )

    _last_text = ""  # the last raw line handled (for error codes and info lines)

    def _last_error_code(self) -> int:
        return classify_line(self._last_text).code or 0

    def _read_status(self) -> StatusReport:
        """Ask `?` until a status report comes (bounded retries, doubling wait)."""
        with self._io:
            self._check_link()
            if self._needs_recovery and not self._recovering:
                # an alarm another exchange read (the watchdog's probe): a critical lock answers no
                # `?`, so polling it would only run out the retries; reset it first
                self._recover()
                assert self._status_after_recovery is not None
                return self._status_after_recovery
            waited = 0.0
            for attempt in range(self.retries):
                self._write(RT_STATUS)
                wait = self.status_timeout_s * (2**attempt)
                waited += wait
                deadline = time.monotonic() + wait
                while True:
                    kind = self._pump_one(deadline)
                    if kind is None:
                        break
                    if kind is LineKind.STATUS:
                        assert self._status is not None
                        return self._status
                    if self._needs_recovery and not self._recovering:
                        self._recover()  # an alarm lock answers no status until it is reset
                        return self._status_after_recovery
            raise MountTimeout(
                f"no status reply from {self.port} after {self.retries} tries ({waited:.2f} s): is the "
                f"firmware running and the cable in? (Grbl answers no status while homing or in an "
                f"alarm lock)",
                port=self.port,
            )

    def _recover(self) -> None:
        """After an alarm: reset when Grbl asks for it, wait for the banner, re-read the position.
        A recovery that fails leaves `_needs_recovery` set: the next exchange tries it again."""
        self._needs_recovery = False
        self._recovering = True
        try:
            self._status_after_recovery = self._reset_after_alarm()
        except FirmwareAlarm:
            self._needs_recovery = True
            raise
        finally:
            self._recovering = False

    _recovering = False
    _status_after_recovery: StatusReport | None = None

    def _reset_after_alarm(self) -> StatusReport:
        code = self._alarm_code
        deadline = time.monotonic() + self.reply_timeout_s
        resets = 0
        next_reset = deadline  # other alarms restart Grbl by themselves: a reset only if they do not
        if code in CRITICAL_ALARMS:
            # Grbl ignores a reset sent before it prints "[MSG:Reset to continue]" (it clears the
            # reset flag right after printing it), so wait for the message, then reset
            while not self._reset_msg_seen and self._pump_one(deadline) is not None:
                pass
            self._expect_reset = True
            self._write(RT_RESET)
            resets, next_reset = 1, time.monotonic() + RESET_RESEND_S
        give_up = max(deadline, time.monotonic()) + self.reply_timeout_s
        # A reset may still be lost: on the real-Grbl peer 7 of 35 sent 1-16 ms after the message
        # were (docs/guide.md, "After a hard limit"), and the lock then lasts until the next one.
        # The banner follows a reset within ~50 ms, so one more every RESET_RESEND_S.
        while True:
            while self._awaiting_banner and self._pump_one(min(next_reset, give_up)) is not None:
                pass
            if not self._awaiting_banner:
                break
            if time.monotonic() >= give_up:
                self._unhome()
                self._target = None
                raise FirmwareAlarm(
                    f"ALARM:{code} ({describe_alarm(code or 0)}) on {self.port}: the firmware did not "
                    f"restart after {resets} resets in {self.reply_timeout_s * 2:g} s and is still locked; "
                    f"all axes are un-homed: home again (the next command resets it again), or "
                    f"power-cycle the board",
                    code=code,
                    port=self.port,
                )
            self._expect_reset = True
            self._write(RT_RESET)
            resets, next_reset = resets + 1, time.monotonic() + RESET_RESEND_S
        if resets > 1:  # the one before may have been taken after all: its banner is ours too
            log.warning("%s: ALARM:%s: Grbl restarted after %d resets (the first were ignored)",
                        self.port, code, resets)
            self._expect_reset = True
            self._settle(RESET_RESEND_S)
            self._expect_reset = False
        self._settle(0.02)
        report = self._read_status()
        if code == 1:
            self._note_switch_trip(report.pins)  # which end a switch that stays pressed is at
        elif code in HOMING_ALARMS:
            self._note_aborted_cycle(report)  # an axis the cycle left on its homing switch
        self._unhome()
        self._target = None
        return report

    # ---- stopping: a feed hold that never outlives the stop ---------------------------------------
    def _halt(self) -> None:
        """`GrblMount.stop()` outside homing: leave Grbl Idle (or Alarm), never in a hold.

        Nothing moving and nothing sent: no byte at all, because real Grbl answers a `!` on an
        idle machine with Hold:0, where it ignores every line until a `~`. Otherwise: `!`, wait
        until the hold is complete (decelerated, position kept), then a soft reset, which in a
        completed hold keeps the position and drops every queued block, so a later `~` starts
        nothing (a reset mid-motion would cost the position: ALARM:3).
        """
        with self._io:
            self._catch_up()
            report = self._read_status()
            if report.state == "Alarm":  # the firmware has halted the motors itself
                self._target = None
                return
            if report.state == "Idle" and self._target is None:
                return
            if not _held(report):
                self._write(RT_FEED_HOLD)
            self._target = None
            self._reset_when_stopped("stop")

    def _clear_stray_hold(self, when: str) -> None:
        """Bring a firmware found in Hold or Door (another program's `!`, a stop from before) to a
        known state: wait for it to stand still, then reset; Grbl keeps its position and state."""
        report = self._read_status()
        if report.state not in ("Hold", "Door"):
            return
        detail = f"{report.state}:{report.substate}" if report.substate is not None else report.state
        log.warning("%s: found the firmware in %s %s: resetting it once it stands still, so no queued "
                    "move survives (the position is kept)", self.port, detail, when)  # fmt: skip
        self._target = None
        self._reset_when_stopped(when)

    def _stopping_time_s(self) -> float:
        """How long a feed hold may take to stand still: the slowest deceleration from full rate of
        any axis ($11x mm/min over $12x mm/s^2), with the deadline margin (a reset before then would
        be a reset in motion: ALARM:3, the position lost)."""
        worst = 0.0
        for i in range(len(AXES)):
            rate, accel = self.settings.get(110 + i, 0.0), self.settings.get(120 + i, 0.0)
            if rate > 0 and accel > 0:
                worst = max(worst, rate / 60.0 / accel)
        return DEADLINE_FACTOR * worst + DEADLINE_SLACK_S

    def _reset_when_stopped(self, why: str) -> StatusReport:
        """Wait for a completed hold (or Idle/Alarm), then soft-reset and re-read the status.

        Idle counts only when two reports in a row say so: Grbl answers a `?` sent with a `!`
        before it acts on the `!`. A hold that does not complete in time is reset anyway (the
        position is then lost: ALARM:3, un-homed) and reported."""
        deadline = time.monotonic() + max(self.reply_timeout_s, self._stopping_time_s())
        idle_seen = False
        while True:
            report = self._read_status()
            if report.state == "Alarm":
                return report
            if _held(report) or (report.state == "Idle" and idle_seen):
                break
            idle_seen = report.state == "Idle"
            if time.monotonic() > deadline:
                self._reset_and_wait()
                raise MountTimeout(
                    f"{self.port} did not come to a stop within the longest deceleration its settings "
                    f"allow ({max(self.reply_timeout_s, self._stopping_time_s()):.1f} s) during {why} "
                    f"(state {report.state}): reset it, which lost the position; home again",
                    port=self.port,
                )
            time.sleep(self.poll_s)
        report = self._reset_and_wait()
        if report.state == "Door":
            raise MountError(
                f"{self.port} is still in Door after a reset: the safety-door input is open "
                f"(Pn:{report.pins or '-'}); close the door or check that input's wiring",
                port=self.port,
            )
        return report

    def _reset_and_wait(self) -> StatusReport:
        """Soft reset (Ctrl-X), wait for the banner, handle an alarm it raised, re-read the status."""
        self._expect_reset = self._awaiting_banner = True
        self._write(RT_RESET)
        deadline = time.monotonic() + self.reply_timeout_s
        while self._awaiting_banner and self._pump_one(deadline) is not None:
            pass
        if self._awaiting_banner:
            raise MountTimeout(f"{self.port} did not restart after a reset", port=self.port)
        self._settle(0.02)  # "[MSG:Check Limits]" and the lock message follow the banner
        if self._needs_recovery:
            self._recover()
            assert self._status_after_recovery is not None
            return self._status_after_recovery
        report = self._read_status()
        if report.state == "Idle" and any(self._homed.values()):
            self._write_homing_proof()  # our reset kept the position but cleared the G92 marker
        return report

    def _alarm_error(self, during: str) -> FirmwareAlarm:
        if self._needs_recovery:
            self._recover()
        code = self._alarm_code or 0
        # a homing cycle zeroes Grbl's counter at each phase: what it reports then is no position
        where = ("position unknown (a homing cycle resets Grbl's count)" if code in HOMING_ALARMS
                 else self._pose_text())
        cls = HomingError if code in HOMING_ALARMS else FirmwareAlarm
        return cls(
            f"ALARM:{code} ({describe_alarm(code)}) on {self.port} {during}: motion stopped, Grbl reset, "
            f"{where}; all axes are un-homed: home again",
            code=code,
            port=self.port,
        )

    def _pose_text(self) -> str:
        pose = self._pose_from(self._status)
        if pose is None:
            return "position unknown"
        return (
            f"position re-read as pan {pose.pan_deg:.3f} deg, tilt {pose.tilt_deg:.3f} deg, "
            f"zoom {pose.zoom_units:.3f}"
        )

    def _pose_from(self, report: StatusReport | None) -> Pose | None:
        if report is None:
            return None
        machine = report.machine_position(self._wco)
        if machine is None:
            return None
        return Pose(*(self.axes[a].to_mount(machine[i]) for i, a in enumerate(AXES)))


def _held(report: StatusReport) -> bool:
    """A completed hold: Hold:0, or Door:0/1 (the door's hold is done, the axes stand still)."""
    if report.state == "Hold":
        return report.substate == 0
    return report.state == "Door" and report.substate in (0, 1)
