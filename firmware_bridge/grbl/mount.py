"""The Grbl 1.1 `Mount` (`GrblMount`): connect, `$$` vs soft limits, homing, moves, status, stop.

Axis mapping: X = pan, Y = tilt, Z = zoom; one Grbl "mm" is one degree (or one zoom unit), set
with $100-$102. After homing Grbl's machine travel runs from -$13x to 0; `AxisMap` turns mount
coordinates into machine coordinates (mount = machine + origin), in this one place.

This module is the `Mount` implementation; the layers under it are listed in `firmware_bridge.grbl`.
Moves are `G53 G0` lines to absolute machine targets, so `!` (feed hold) and `~` (resume) work and
a repeated line is harmless.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import serial

from firmware_bridge.deadlines import describe_timeout
from firmware_bridge.errors import (
    ConnectionLost,
    FirmwareAlarm,
    FirmwareError,
    HomingError,
    MountConfigError,
    MountError,
    MountTimeout,
    NoResponse,
    NotHomedError,
    PortBusy,
)
from firmware_bridge.grbl.axes import AxisMap
from firmware_bridge.grbl.busy_wait import BusyWait
from firmware_bridge.grbl.homing_proof import HomingProof
from firmware_bridge.grbl.link import GrblLink, keep_dtr_on_close
from firmware_bridge.grbl.link_check import GrblLinkCheck
from firmware_bridge.grbl.probe import SwitchProbe
from firmware_bridge.grbl.protocol import (
    HOMING_ALARMS,
    RT_CYCLE_START,
    RT_FEED_HOLD,
    RT_RESET,
    RT_STATUS,
    StatusReport,
    default_origins,
    describe_alarm,
    format_number,
    format_setting,
    parse_setting,
)
from firmware_bridge.grbl.session import GrblSession
from firmware_bridge.grbl.switches import SwitchRelease
from firmware_bridge.grbl.timing import GrblTiming
from firmware_bridge.mount import AXES, AxisLimits, Mount, MountState, MountStatus, Pose, SoftLimits
from firmware_bridge.ports import busy_message, permission_hint

log = logging.getLogger(__name__)


class GrblMount(GrblLinkCheck, BusyWait, SwitchProbe, SwitchRelease, HomingProof, GrblSession, GrblTiming,
                Mount):
    """A `Mount` driven by Grbl 1.1. Open with `GrblMount.open(url)` or `open_mount(url)`.

    `simulator` is the `GrblSimulator` when opened with `sim://` (else None). `busy_waits` lists the
    waits for a board found moving (`firmware_bridge.grbl.busy_wait`): (message, seconds).
    """

    def __init__(
        self,
        link: GrblLink,
        limits: SoftLimits | None = None,
        *,
        reply_timeout_s: float = 5.0,
        status_timeout_s: float = 0.2,
        retries: int = 5,
        poll_s: float = 0.02,
        origin: Mapping[str, float] | None = None,
        state_dir: str | os.PathLike[str] | None = None,
        busy_wait_s: float = 300.0,
    ) -> None:
        super().__init__(link.name, limits)
        self.busy_wait_s = float(busy_wait_s)
        self.busy_waits: list[tuple[str, float]] = []
        self.state_dir = Path(state_dir) if state_dir is not None else None
        self._limits_given = limits is not None
        if retries < 1:
            raise MountConfigError(f"retries must be at least 1, got {retries}")
        self._link = link
        self.reply_timeout_s = reply_timeout_s
        self.status_timeout_s = status_timeout_s
        self.retries = retries
        self.poll_s = poll_s
        self._origin_override = dict(origin or {})
        self._io = threading.RLock()  # one exchange with the firmware at a time
        self.simulator: Any = None
        self.firmware = "Grbl"
        self.settings: dict[int, float] = {}
        self.axes: dict[str, AxisMap] = {}
        self.garbled_lines = 0
        self._homing_enabled = True
        self._status: StatusReport | None = None
        self._wco: tuple[float, ...] | None = None
        self._target: Pose | None = None
        self._alarm_code: int | None = None
        self._alarm_count = 0
        self._move_mark = 0
        self._needs_recovery = False
        self._reset_msg_seen = False
        self._awaiting_banner = False
        self._expect_reset = False
        self._banner_seen = False
        self._lost: BaseException | None = None

    # ---- opening ---------------------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        url: str,
        limits: SoftLimits | None = None,
        *,
        baudrate: int = 115200,
        connect_timeout_s: float = 3.0,
        simulator: Any = None,
        owns_simulator: bool = False,
        **opts: Any,
    ) -> GrblMount:
        """Open `url` (device path, pty path or pyserial URL), check that Grbl 1.1 answers, read `$$`
        and check the soft limits against the machine travel.

        simulator: a started `GrblSimulator` to open instead (`url` then only names the port;
        `open_mount` does this for `sim://?options`); owns_simulator: close it with the mount."""
        known = {"reply_timeout_s", "status_timeout_s", "retries", "poll_s", "origin", "state_dir",
                 "busy_wait_s"}
        unknown = set(opts) - known
        if unknown:
            raise MountConfigError(
                f"unknown GRBL bridge option(s) {sorted(unknown)}: use baudrate, connect_timeout_s, "
                f"{', '.join(sorted(known))}"
            )
        owned = simulator if owns_simulator else None
        path = simulator.path if simulator is not None else url
        try:
            # exclusive: an advisory lock, so a second eyevla-edge (or anything using pyserial's lock)
            # on this port is refused instead of eating the daemon's replies
            port = serial.serial_for_url(path, baudrate=baudrate, timeout=0.05, write_timeout=2.0,
                                         exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            if owned is not None:
                owned.close()
            if "exclusively lock" in str(exc):
                raise PortBusy(busy_message(path), port=url) from None
            if getattr(exc, "errno", None) == errno.EACCES or isinstance(exc, PermissionError):
                raise ConnectionLost(permission_hint(path), port=url) from None
            raise ConnectionLost(
                f"cannot open {url}: {exc}: check the path (eyevla-edge find-port) and that no other "
                f"program holds the port",
                port=url,
            ) from None
        keep_dtr_on_close(port)
        link = GrblLink(port, url)
        try:
            mount = cls(link, limits, **opts)
        except BaseException:  # a bad option: release the port (its lock) and the reader thread
            link.close()
            if owned is not None:
                owned.close()
            raise
        mount.simulator = simulator
        mount._owned_simulator = owned
        try:
            mount._connect(connect_timeout_s, baudrate)
        except BaseException:
            mount.close()
            raise
        return mount

    _owned_simulator: Any = None
    _homing_active = False

    def _connect(self, timeout_s: float, baudrate: int) -> None:
        # A board that resets on open prints its banner; one already running answers `?`.
        deadline = time.monotonic() + timeout_s
        next_probe = 0.0
        reset_sent, reset_at, homing_checked = False, 0.0, False
        self._expect_reset = True  # a banner now is the board booting, not a surprise
        with self._io:
            while not (self._banner_seen or self._status is not None):
                now = time.monotonic()
                if reset_sent and self._link.last_rx > reset_at:
                    # it answered our reset (a reset inside another process's `$H`: ALARM:6, then
                    # the banner seconds later): wait while it talks, up to 4 timeouts after the reset
                    deadline = min(max(deadline, self._link.last_rx + timeout_s), reset_at + 4 * timeout_s)
                if now >= deadline:
                    if reset_sent:
                        raise NoResponse(
                            f"no response from {self.port} at {baudrate} baud: is the firmware GRBL? "
                            f"check the baud rate, or try --bridge modbus",
                            port=self.port,
                        )
                    if not homing_checked:  # a killed process's `$H` may run: wait for it, bounded
                        homing_checked = True
                        extra = self._homing_wait_s()
                        if extra > 0:
                            deadline = now + extra + timeout_s
                            continue
                    # maybe an alarm lock that answers nothing, or a homing cycle (Grbl answers no `?`
                    # inside `$H`) nobody recorded, or one past its bound: one soft reset, a last wait
                    self._expect_reset = reset_sent = True
                    reset_at = time.monotonic()
                    self._write(RT_RESET)
                    deadline = now + max(0.5, timeout_s / 2)
                if now >= next_probe:
                    self._write(RT_STATUS)
                    next_probe = now + 0.25
                self._pump_one(min(deadline, next_probe))
            waited_for_cycle = self._end_of_foreign_cycle()  # the `ok` (or alarm) of a `$H` waited for
            if self._banner_seen:
                self._settle(0.05)  # the lock message follows the banner
            # the banner of a board that booted as the port opened, not the one our own reset of a
            # stray hold (below) or a failed homing cycle brings
            booted_on_open = self._banner_seen and not waited_for_cycle
            if self._status is not None and self._status.state in ("Run", "Jog"):
                self._wait_while_moving("on connect")  # `$$` and `$I` need Idle (error:8)
            if self._status is not None and self._status.state in ("Hold", "Door"):
                self._clear_stray_hold("on connect")  # a held Grbl answers no line, `$I` included
            self._identify()
            self.settings = self.read_settings()
            self._configure(self.settings)
            self._restore_pending_settings()  # $20/$21 a process that died while backing off left off
            report = self._read_status()
            if self._alarm_code in HOMING_ALARMS:  # a cycle cut short (by our reset, or failed unseen)
                self._note_aborted_cycle(report)
            self._expect_reset = False
            # an in-process sim:// simulator always greets its first client: no restart to warn about
            booted = booted_on_open and not reset_sent and self._owned_simulator is None
            self._adopt_firmware_homing(board_restarted=booted)

    def _adopt_firmware_homing(self, board_restarted: bool) -> None:
        """Homed only with proof (`firmware_bridge.grbl.homing_proof`): Grbl keeps no homed flag, and
        Idle on connect may be a board unlocked by `$X`, one whose $22=1 was set at run time, or one
        built without HOMING_INIT_LOCK, each with a position nobody referenced."""
        if board_restarted:
            log.warning("%s: Grbl printed its start-up banner on connect: it has just booted, or it reset "
                        "when the port was opened (an Arduino resets on a DTR edge; this bridge keeps DTR up "
                        "between opens, but the first open after plugging in resets it). To keep homing "
                        "across reconnects on such a board, disable its auto-reset (a 10 uF capacitor from "
                        "RESET to GND, or the RESET-EN jumper)", self.port)
        state = self._status.state if self._status is not None else ""
        if not (self._homing_enabled and state and state != "Alarm" and not self._needs_recovery):
            return
        proven = self._proven_homed_axes()
        for axis in proven:
            self._homed[axis] = True
        if proven:
            log.info("%s: still homed (%s): the board carries the homing marker this bridge set (G92 "
                     "offset, cleared by any reset or power cycle)", self.port, ", ".join(proven))
        else:
            log.warning("%s: Grbl is %s but nothing proves it was homed since its last reset (Grbl keeps "
                        "no homed flag: `$X`, a run-time $22=1 or a build without HOMING_INIT_LOCK leave "
                        "it Idle, unreferenced): home before moving", self.port, state)

    def _identify(self) -> None:
        try:
            info = self._command("$I")
        except FirmwareError:
            return  # not idle (error:8): keep the banner's version
        for text in info:
            if text.startswith("[VER:"):
                version = text[5:].split(".20")[0].split(":")[0]
                self.firmware = f"Grbl {version}"
        version = self.firmware.removeprefix("Grbl ").strip()
        if version and not version.startswith("1.1"):
            raise MountConfigError(
                f"{self.port} runs Grbl {version}; this bridge speaks Grbl 1.1: flash Grbl 1.1h"
            )

    def _configure(self, s: Mapping[int, float]) -> None:
        missing = [n for n in (10, 13, 22, 130, 131, 132) if n not in s]
        if missing:
            raise MountConfigError(f"{self.port}: `$$` did not list ${missing[0]}; is this Grbl 1.1?")
        if int(s[13]) != 0:
            raise MountConfigError(f"{self.port} reports inches ($13={int(s[13])}): set $13=0")
        travel = [s[130], s[131], s[132]]
        origins = default_origins(travel, s.get(27, 0.0))
        self.axes = {}
        for i, axis in enumerate(AXES):
            if travel[i] <= 0:
                raise MountConfigError(f"{self.port}: ${130 + i} (max travel of {axis}) must be above 0")
            origin = float(self._origin_override.get(axis, origins[i]))
            self.axes[axis] = AxisMap("XYZ"[i], origin, travel[i])
        unknown = set(self._origin_override) - set(AXES)
        if unknown:
            raise MountConfigError(f"origin: unknown axis {sorted(unknown)}: use {', '.join(AXES)}")
        self._homing_enabled = bool(s[22])
        if not self._limits_given:
            self._limits = self._fit_default_limits(self._limits, s.get(27, 0.0))
        self._check_limits_fit(self.limits)

    def _fit_default_limits(self, limits: SoftLimits, pulloff: float) -> SoftLimits:
        """Default limits narrowed to stay a pull-off (at least 0.5) inside each switch, so an
        uncalibrated board with a shorter travel still opens. Given limits are never changed."""
        margin = max(float(pulloff), 0.5)
        fitted = {}
        for axis in AXES:
            lim, (lo, hi) = limits.axis(axis), self.axes[axis].mount_range
            new_min, new_max = max(lim.min, lo + margin), min(lim.max, hi - margin)
            if new_min >= new_max:
                new_min, new_max = lo + margin / 2, hi - margin / 2
            if (new_min, new_max) != lim.as_tuple():
                log.warning("%s: default %s limits narrowed to [%g, %g] to fit the travel", self.port, axis,
                            new_min, new_max)  # fmt: skip
            fitted[axis] = AxisLimits(new_min, new_max)
        return SoftLimits(**fitted)

    def _check_limits_fit(self, limits: SoftLimits) -> None:
        for i, axis in enumerate(AXES):
            lim, amap = limits.axis(axis), self.axes[axis]
            lo, hi = amap.mount_range
            # the ends of the travel are the limit switches: touching one is a hard-limit alarm
            if lim.min <= lo or lim.max >= hi:
                raise MountConfigError(
                    f"soft limits of {axis} [{lim.min:g}, {lim.max:g}] reach the firmware's travel on "
                    f"{self.port} [{lo:g}, {hi:g}] (${130 + i}={amap.travel:g}, limit switches at both "
                    f"ends): narrow soft_limits.{axis} in the calibration/config, or raise ${130 + i}"
                )

    def set_limits(self, limits: SoftLimits) -> None:
        """Replace the soft limits; they must lie inside the firmware's travel."""
        if self.axes:
            self._check_limits_fit(limits)
        super().set_limits(limits)

    # ---- the Mount interface --------------------------------------------------------------------
    def read_settings(self) -> dict[int, float]:
        """`$$`: every Grbl setting, number -> value."""
        out: dict[int, float] = {}
        for text in self._command("$$"):
            with contextlib.suppress(ValueError):
                number, value = parse_setting(text)
                out[number] = value
        return out

    def write_setting(self, number: int, value: float) -> None:
        """`$N=value` (stored in the firmware's EEPROM), then re-read and re-check `$$`."""
        self._command(format_setting(int(number), value))
        self.settings = self.read_settings()
        self._configure(self.settings)

    def _home_axes(self, axes: list[str], timeout: float) -> None:
        if not self._homing_enabled:
            raise HomingError(
                f"homing is disabled in the firmware on {self.port} ($22=0): enable it with $22=1 "
                f"(and wire the limit switches)",
                port=self.port,
            )
        letters = "" if len(axes) == len(AXES) else "".join(self.axes[a].letter for a in axes)
        line = f"$H{letters}"
        with self._io:
            # `$H` and `$N=` need Idle (error:8); outside the cycle's `try`: its timeout resets the board
            self._wait_while_moving("before homing")
            self._homing_active = True
            try:
                self._clear_stray_hold("before homing")  # a held Grbl never starts the cycle
                self._home_line(line, axes, timeout)  # backs an axis off a switch on ALARM:8
            except FirmwareError as exc:
                if exc.code == 3 and letters:
                    raise HomingError(
                        f"{self.port} does not home single axes ({line!r} refused): home all axes, or "
                        f"build Grbl with HOMING_SINGLE_AXIS_COMMANDS",
                        port=self.port,
                    ) from None
                raise
            except MountTimeout:
                self._homing_active = False
                self._expect_reset = True
                self._write(RT_RESET)  # aborts the cycle (ALARM:6)
                self._awaiting_banner = True
                with contextlib.suppress(MountError):
                    self._recover()
                raise MountTimeout(
                    f"homing on {self.port} did not finish within {describe_timeout(timeout)}: aborted "
                    f"with a reset; check the limit switches, or pass a longer timeout",
                    port=self.port,
                ) from None
            finally:
                self._homing_active = False
            for axis in AXES if not letters else axes:
                self._homed[axis] = True
            self._alarm_code = None
            self._target = None
            self._read_status()
            self._write_homing_proof()

    def _continuous_checked(self, target: Pose, moving: list[str], speeds: Mapping[str, float]) -> None:
        """A feed move (G1) towards the limit at the largest requested fraction of the slowest moving axis's
        max rate ($110-$112): one path feed for the whole move (Grbl has no per-axis feed)."""
        rates = [self.settings.get(110 + "XYZ".index(self.axes[a].letter)) if self.axes[a].letter in "XYZ"
                 else None for a in moving]
        if not all(rates):
            self._move_to_checked(target, moving)  # settings not read: the normal (rapid) move
            return
        feed = max(1.0, max(speeds.values()) * min(rates))  # mm/min (degrees or zoom units a minute)
        self._move_to_checked(target, moving, motion=f"G1 F{format_number(feed)}")

    def _move_to_checked(self, target: Pose, moving: list[str], motion: str = "G0") -> None:
        words = " ".join(
            f"{self.axes[a].letter}{format_number(self.axes[a].to_machine(target.value(a)))}" for a in moving
        )
        with self._io:
            # an alarm or restart may sit unread in the queue since `check_target`: handle it and
            # re-check homing, so an axis it un-homed is refused before the line goes out
            self._catch_up()
            not_homed = [a for a in moving if not self._homed[a]]
            if not_homed:
                raise NotHomedError(not_homed, port=self.port)
            self._move_mark = self._alarm_count
            self._target = target
            line = f"G53 {motion} {words}"
            self._note_motion({a: self.axes[a].to_machine(target.value(a)) for a in moving})
            try:
                try:
                    self._command(line)
                except FirmwareError as exc:
                    if exc.code is not None:
                        raise
                    # a garbled `ok`/`error`: an absolute move is safe to send again (a repeat is
                    # a zero-length block Grbl drops), and its answer tells us where we stand
                    log.warning("%s: resending %r after a garbled reply", self.port, line)
                    self._command(line)
            except BaseException:
                self._target = None
                raise

    def wait_idle(self, timeout: float = 30.0) -> Pose:
        deadline = time.monotonic() + timeout
        mismatches = 0
        while True:
            with self._io:
                report = self._read_status()
                if self._alarm_count != self._move_mark or self._needs_recovery:
                    self._move_mark = self._alarm_count
                    raise self._alarm_error("during a move")
                pose = self._pose_from(report)
                target = self._target
            if report.state == "Alarm":
                raise FirmwareAlarm(
                    f"{self.port} is in an alarm lock: axes are un-homed; home again", port=self.port
                )
            if report.state == "Idle" and pose is not None:
                if target is None or self._reached(pose, target):
                    self._target = None
                    return pose
                mismatches += 1  # Grbl may report Idle a moment before the cycle starts
                if mismatches >= 5:
                    self._target = None
                    raise MountError(
                        f"mount on {self.port} stopped at pan {pose.pan_deg:.3f}, tilt {pose.tilt_deg:.3f}, "
                        f"zoom {pose.zoom_units:.3f}, not at the target pan {target.pan_deg:.3f}, "
                        f"tilt {target.tilt_deg:.3f}, zoom {target.zoom_units:.3f} (was it stopped?)",
                        port=self.port,
                    )
            if time.monotonic() >= deadline:
                with contextlib.suppress(MountError):
                    self.stop()
                raise MountTimeout(
                    f"mount on {self.port} not idle after {describe_timeout(timeout)} (state "
                    f"{report.state}): motion stopped; check for a stalled axis or a feed hold",
                    port=self.port,
                )
            time.sleep(self.poll_s)

    def _reached(self, pose: Pose, target: Pose) -> bool:
        for i, axis in enumerate(AXES):
            steps = self.settings.get(100 + i, 0.0)
            tolerance = max(1.0 / steps if steps > 0 else 0.0, 0.002)
            if not math.isclose(pose.value(axis), target.value(axis), abs_tol=tolerance):
                return False
        return True

    def position(self) -> Pose:
        with self._io:
            self._catch_up()
            for _ in range(self.retries):
                pose = self._pose_from(self._read_status())
                if pose is not None:
                    return pose
                # WPos without a known WCO: Grbl adds WCO to one of the next reports
            raise MountTimeout(
                f"{self.port} reports WPos without WCO: set $10=1 to report machine positions",
                port=self.port,
            )

    def status(self) -> MountStatus:
        now = time.monotonic()
        if self._homing_active and self._lost is None:
            # Grbl answers no status while the cycle runs; say so instead of waiting for it
            return MountStatus(
                MountState.HOME, None, self.homed, None, self.firmware, self.port, "Home", time_s=now
            )
        try:
            with self._io:
                self._catch_up()
                report = self._read_status()
        except ConnectionLost as exc:
            return MountStatus(
                MountState.DISCONNECTED, None, self.homed, str(exc), self.firmware, self.port, time_s=now
            )
        except MountTimeout as exc:
            return MountStatus(
                MountState.UNKNOWN, None, self.homed, str(exc), self.firmware, self.port, time_s=now
            )
        state = MountState(report.state)
        alarm = None
        if state is MountState.ALARM:
            code = self._alarm_code
            alarm = f"ALARM:{code} ({describe_alarm(code)})" if code else "alarm lock: home first"
        detail = report.state if report.substate is None else f"{report.state}:{report.substate}"
        return MountStatus(
            state, self._pose_from(report), self.homed, alarm, self.firmware, self.port, detail, time_s=now
        )

    def hold(self) -> None:
        """Feed hold (`!`): decelerate and pause; `resume()` continues the same move."""
        self._check_link()
        self._write(RT_FEED_HOLD)

    def resume(self) -> None:
        """Cycle start (`~`): continue after `hold()` (waits for the hold to complete first)."""
        deadline = time.monotonic() + self.reply_timeout_s
        while time.monotonic() < deadline:
            report = self._read_status()
            if report.state != "Hold" or report.substate == 0:
                break
            time.sleep(self.poll_s)
        self._write(RT_CYCLE_START)

    def stop(self) -> None:
        """Stop now and drop every queued move; Grbl is left Idle (or Alarm), never in a hold.

        Idle with no move of ours outstanding: nothing is sent. Moving: feed hold, wait for the
        hold to complete, then a reset that keeps the position and the homing (Grbl 1.1). During
        homing (which ignores a feed hold) a reset aborts the cycle instead (ALARM:6).
        """
        if self._homing_active:
            self._write(RT_RESET)
            return
        self._halt()

    def close(self) -> None:
        if getattr(self, "_closed", False):
            return
        self._closed = True
        if self._lost is None and self._link.lost is None and self._target is not None:
            with contextlib.suppress(MountError):
                self.stop()
        self._link.close()
        if self._owned_simulator is not None:
            self._owned_simulator.close()
