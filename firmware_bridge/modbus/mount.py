"""The Modbus `Mount`: three stepper drives in PR mode, one slave per axis (`ModbusMount`)."""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from typing import Any

from firmware_bridge.deadlines import describe_timeout
from firmware_bridge.errors import (
    ConnectionLost,
    FirmwareAlarm,
    HomingError,
    MountConfigError,
    MountError,
    MountTimeout,
    NoResponse,
    NotHomedError,
)
from firmware_bridge.modbus.bus import DriveBus
from firmware_bridge.modbus.link_check import ModbusLinkCheck
from firmware_bridge.modbus.profile import PR0_BLOCK, AxisDrive, Cmd, Reg, StatusBit, from_int32, to_int32
from firmware_bridge.modbus.timing import ModbusTiming
from firmware_bridge.mount import AXES, Mount, MountState, MountStatus, Pose, SoftLimits


# ---- the mount ------------------------------------------------------------------------------------
class ModbusMount(ModbusLinkCheck, ModbusTiming, Mount):
    """A pan-tilt-zoom mount whose axes are Modbus stepper drives in PR mode.

    Homed means: this drive completed a homing cycle since it powered up (its HOMING_DONE bit) and
    no alarm was seen since. The bit is re-read before every move, so a drive that lost power is
    refused ("home first") even though the link stayed up. Every position is read fresh.
    """

    reference_note = "every drive still reports HOMING_DONE: none lost power"

    def __init__(
        self,
        bus: DriveBus,
        axes: Mapping[str, AxisDrive],
        *,
        limits: SoftLimits | None = None,
        poll_interval_s: float = 0.01,
        trigger_settle_s: float = 0.2,
        simulator: Any = None,
    ) -> None:
        super().__init__(bus.url, limits)
        self.trigger_settle_s = trigger_settle_s  # how long a drive may take to show a trigger
        self.bus = bus
        self.profile = bus.profile
        self.axes = dict(axes)
        self.poll_interval_s = poll_interval_s
        self.simulator = simulator  # the mock.DriveSimulator behind sim://, else None
        self._pending: dict[str, int] = {}  # axis -> target counter (pulses) of a triggered move
        self._homing = False
        self._homing_epoch = 0  # counts homing starts and ends
        self._last_alarm: str | None = None
        self._link_lost = False
        self._reset_axes: set[str] = set()  # drives seen reset (homing lost, no alarm): see check_link
        self._closed = False
        self._check_limits_fit(self.limits)

    def _check_limits_fit(self, limits: SoftLimits) -> None:
        """Soft limits must lie strictly inside each axis's switch-to-switch travel, as on GRBL:
        touching a switch is a drive alarm, and limits past it would promise motion the mount lacks."""
        for axis, drive in self.axes.items():
            lim = limits.axis(axis)
            lo, hi = drive.home_units, drive.home_units + drive.max_travel_units
            if lim.min <= lo or lim.max >= hi:
                raise MountConfigError(
                    f"soft limits of {axis} [{lim.min:g}, {lim.max:g}] reach the drive's travel on "
                    f"{self.port} [{lo:g}, {hi:g}] (home switch at home_units={lo:g}, the other end "
                    f"max_travel_units={drive.max_travel_units:g} away): narrow soft_limits.{axis} in the "
                    f"calibration/config, or fix axes.{axis} in the mount profile"
                )

    def set_limits(self, limits: SoftLimits) -> None:
        """Replace the soft limits; they must lie inside each drive's travel."""
        self._check_limits_fit(limits)
        super().set_limits(limits)

    # ---- connect ---------------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the link, check each drive answers with the expected pulses/rev, adopt its homed bit."""
        self.bus.connect()
        for axis, drive in self.axes.items():
            try:
                (ppr,) = self.bus.read(drive.slave_id, Reg.PULSES_PER_REV)
            except MountTimeout:
                raise NoResponse(
                    f"no reply from Modbus slave {drive.slave_id} ({axis}) on {self.bus.describe}: "
                    "check the slave id, baud rate and wiring, or try --bridge grbl",
                    port=self.port,
                ) from None
            if ppr != drive.pulses_per_rev:
                raise MountConfigError(
                    f"drive slave {drive.slave_id} ({axis}) on {self.bus.describe} is set to "
                    f"{ppr} pulses/rev "
                    f"but the mount config says {drive.pulses_per_rev}: set the drive's "
                    f"{Reg.PULSES_PER_REV.value} or axes.{axis}.pulses_per_rev to match"
                )
        self._adopt_drive_homing()

    def _adopt_drive_homing(self) -> None:
        for axis, status in self._read_statuses(AXES).items():
            self._homed[axis] = self.profile.has(status, StatusBit.HOMING_DONE) and not self.profile.has(
                status, StatusBit.FAULT
            )
        self._link_lost = False

    # ---- reads -----------------------------------------------------------------------------------
    def _guard(self, fn: Any, *args: Any) -> Any:
        """Run a bus operation; on a lost link forget homing (the drives may have restarted)."""
        try:
            return fn(*args)
        except ConnectionLost:
            self._link_lost = True
            self._homed = dict.fromkeys(AXES, False)
            self._pending.clear()
            raise

    def _read_statuses(self, axes: Iterable[str]) -> dict[str, int]:
        return {a: self._guard(self.bus.read, self.axes[a].slave_id, Reg.MOTION_STATUS)[0] for a in axes}

    def position(self) -> Pose:
        """The current pose (deg, deg, zoom units) read from the drives' position registers."""
        values = {
            a: self.axes[a].pulses_to_units(
                self._guard(self.bus.read_int32, self.axes[a].slave_id, Reg.FEEDBACK_POSITION_HIGH)
            )
            for a in AXES
        }
        return Pose(values["pan"], values["tilt"], values["zoom"])

    def status(self) -> MountStatus:
        """A fresh snapshot; a lost link gives DISCONNECTED, no reply UNKNOWN, both with pose None."""
        try:
            epoch = self._proof_epoch()
            statuses = self._read_statuses(AXES)
            if self._link_lost:
                self._adopt_drive_homing()
            alarms = []
            for axis, word in statuses.items():
                if self.profile.has(word, StatusBit.FAULT):
                    (code,) = self._guard(self.bus.read, self.axes[axis].slave_id, Reg.ALARM_CODE)
                    alarms.append(f"{axis}: {self.profile.alarm_text(code)}")
                    self._homed[axis] = False  # an alarm may have lost steps
                elif not self.profile.has(word, StatusBit.HOMING_DONE):
                    self._note_lost_proof(axis, epoch)  # a reset: the link probe reports it
                    self._homed[axis] = False
            pose = self.position()
        except ConnectionLost as exc:
            return self._snapshot(MountState.DISCONNECTED, None, detail=str(exc))
        except MountError as exc:
            return self._snapshot(MountState.UNKNOWN, None, detail=str(exc))
        running = any(self.profile.has(w, StatusBit.RUNNING) for w in statuses.values())
        if alarms:
            state = MountState.ALARM
        elif running:
            state = MountState.HOME if self._homing else MountState.RUN
        else:
            state = MountState.IDLE
        words = " ".join(f"{a}={w:#06x}" for a, w in statuses.items())
        detail = f"{state.value} (MOTION_STATUS {words})"
        return self._snapshot(state, pose, alarm="; ".join(alarms) or None, detail=detail)

    def _snapshot(
        self, state: MountState, pose: Pose | None, *, alarm: str | None = None, detail: str = ""
    ) -> MountStatus:
        return MountStatus(
            state=state,
            pose=pose,
            homed=self.homed,
            alarm=alarm if alarm is not None else (self._last_alarm if state is MountState.ALARM else None),
            firmware=self.firmware,
            port=self.port,
            detail=detail,
            time_s=time.monotonic(),
        )

    @property
    def firmware(self) -> str:
        """Identity: the profile and the slave id of each axis."""
        slaves = " ".join(f"{a}={d.slave_id}" for a, d in self.axes.items())
        return f"Modbus {self.bus.transport.upper()} drives, profile {self.profile.name} ({slaves})"

    # ---- homing ----------------------------------------------------------------------------------
    def _home_axes(self, axes: list[str], timeout: float) -> None:
        p = self.profile
        fresh: set[str] = set()  # axes whose HOMING_DONE was 0 before the trigger: a 1 is new
        for axis in axes:
            slave = self.axes[axis].slave_id
            (word,) = self._guard(self.bus.read, slave, Reg.MOTION_STATUS)
            if p.has(word, StatusBit.FAULT):  # homing is the recovery: clear the alarm first
                self._guard(self.bus.write, slave, Reg.CONTROL_WORD, p.value(Cmd.ALARM_RESET))
                (word,) = self._guard(self.bus.read, slave, Reg.MOTION_STATUS)
                if p.has(word, StatusBit.FAULT):
                    (code,) = self._guard(self.bus.read, slave, Reg.ALARM_CODE)
                    raise HomingError(
                        f"cannot home {axis}: drive slave {slave} on {self.bus.describe} stays in alarm "
                        f"{p.alarm_text(code)} after a reset: remove the cause "
                        "(power-cycle the drive if needed)",
                        code=code,
                        port=self.port,
                    )
            if not p.has(word, StatusBit.HOMING_DONE):
                fresh.add(axis)
        self._last_alarm = None
        self._homing = True
        self._homing_epoch += 1  # readers that began before this ignore what they read (see link_check)
        try:
            for axis in axes:
                drive = self.axes[axis]
                self._homed[axis] = False
                for reg, value in (
                    (Reg.HOMING_MODE, p.value(Cmd.HOMING_MODE_NEGATIVE_LIMIT)),
                    (Reg.HOMING_HIGH_SPEED, drive.homing_high_rpm),
                    (Reg.HOMING_LOW_SPEED, drive.homing_low_rpm),
                    (Reg.HOMING_ACCELERATION, drive.accel_ms),
                    (Reg.HOMING_DECELERATION, drive.accel_ms),
                ):
                    self._guard(self.bus.write, drive.slave_id, reg, value)
                self._guard(self.bus.write, drive.slave_id, Reg.PR_CONTROL, p.value(Cmd.TRIGGER_HOMING))
            self._wait_homed(axes, timeout, fresh)
        except (MountTimeout, HomingError):
            self._stop_quietly()
            raise
        finally:
            self._homing = False
            self._homing_epoch += 1

    def _wait_homed(self, axes: list[str], timeout: float, fresh: set[str]) -> None:
        """Poll until each axis reports HOMING_DONE and stands still. A drive homed before may still
        show the old HOMING_DONE just after the trigger, so the bit is believed only if it was 0
        before (`fresh`), or the axis was seen started since, or `trigger_settle_s` has passed."""
        p = self.profile
        triggered = time.monotonic()
        deadline = triggered + timeout
        waiting = set(axes)
        started = set(fresh)
        while waiting:
            for axis, word in self._read_statuses(sorted(waiting)).items():
                if p.has(word, StatusBit.FAULT):
                    slave = self.axes[axis].slave_id
                    (code,) = self._guard(self.bus.read, slave, Reg.ALARM_CODE)
                    self._last_alarm = f"{axis}: {p.alarm_text(code)}"
                    raise HomingError(
                        f"homing {axis} failed: drive slave {slave} on {self.bus.describe} raised "
                        f"{p.alarm_text(code)}; motion stopped: check the home switch and its wiring, "
                        "then home again",
                        code=code,
                        port=self.port,
                    )
                running, done = p.has(word, StatusBit.RUNNING), p.has(word, StatusBit.HOMING_DONE)
                if running or not done:
                    started.add(axis)
                elif axis in started or time.monotonic() - triggered >= self.trigger_settle_s:
                    self._homed[axis] = True
                    waiting.discard(axis)
            if waiting and time.monotonic() > deadline:
                raise MountTimeout(
                    f"homing {', '.join(sorted(waiting))} on {self.bus.describe} did not finish "
                    f"within {describe_timeout(timeout)}; "
                    "motion stopped: check the home switch, or pass a longer timeout",
                    port=self.port,
                )
            if waiting:
                time.sleep(self.poll_interval_s)

    # ---- moves -----------------------------------------------------------------------------------
    def _move_to_checked(self, target: Pose, moving: list[str]) -> None:
        p = self.profile
        # Re-check the drives before sending anything: alarms and lost homing (drive power cycle).
        epoch = self._proof_epoch()
        statuses = self._read_statuses(moving)
        for axis, word in statuses.items():
            if p.has(word, StatusBit.FAULT):
                (code,) = self._guard(self.bus.read, self.axes[axis].slave_id, Reg.ALARM_CODE)
                self._homed[axis] = False
                raise FirmwareAlarm(
                    f"{axis} drive (slave {self.axes[axis].slave_id}) on {self.bus.describe} is in alarm "
                    f"{p.alarm_text(code)}: nothing was sent; clear the cause, then home again",
                    code=code,
                    port=self.port,
                )
        lost = [a for a, w in statuses.items() if not p.has(w, StatusBit.HOMING_DONE)]
        if lost:
            for axis in lost:
                self._note_lost_proof(axis, epoch)
                self._homed[axis] = False
            raise NotHomedError(lost, port=self.port)
        frames = {axis: self._pr0_frame(axis, target.value(axis)) for axis in moving}
        try:
            for axis, frame in frames.items():
                self._guard(self.bus.write_block, self.axes[axis].slave_id, PR0_BLOCK[0], frame)
                self._pending[axis] = to_int32(frame[1], frame[2])
        except MountError:
            self._stop_quietly()  # never leave some axes running after a half-sent move
            raise

    def _pr0_frame(self, axis: str, target_units: float) -> list[int]:
        """The 8-register PR0 frame: absolute move to a mount coordinate, then trigger."""
        p, drive = self.profile, self.axes[axis]
        high, low = from_int32(drive.units_to_pulses(target_units))
        return [
            p.value(Cmd.MODE_ABSOLUTE),
            high,
            low,
            drive.rpm_for(drive.max_rate_units_s),
            drive.accel_ms,
            drive.accel_ms,
            0,  # dwell, ms
            p.value(Cmd.TRIGGER_PR0),
        ]

    def wait_idle(self, timeout: float = 30.0) -> Pose:
        """Block until no drive runs and every triggered move reports done; return the pose.

        A drive alarm stops all axes, marks the faulted axis un-homed, re-reads the position and
        raises FirmwareAlarm. Timeout: all axes are stopped and MountTimeout raised.
        """
        p = self.profile
        deadline = time.monotonic() + timeout
        while True:
            statuses = self._read_statuses(AXES)
            faulted = [a for a, w in statuses.items() if p.has(w, StatusBit.FAULT)]
            if faulted:
                self._raise_alarm(faulted)
            busy = [a for a, w in statuses.items() if p.has(w, StatusBit.RUNNING)]
            for axis, target in list(self._pending.items()):
                if axis in busy:
                    continue
                # "Done" needs the drive to say so AND its counter at the target: right after a
                # trigger a real drive may still show the previous move's PATH_DONE, not RUNNING.
                drive = self.axes[axis]
                if p.has(statuses[axis], StatusBit.PATH_DONE):
                    counter = self._guard(self.bus.read_int32, drive.slave_id, Reg.FEEDBACK_POSITION_HIGH)
                    if abs(counter - target) <= drive.in_position_pulses:
                        self._pending.pop(axis, None)  # stop() from another thread may have cleared it
                        continue
                busy.append(axis)
            if not busy:
                self._pending.clear()
                return self.position()
            if time.monotonic() > deadline:
                self._stop_quietly()
                raise MountTimeout(
                    f"mount on {self.bus.describe} not idle after {describe_timeout(timeout)} "
                    f"({', '.join(busy)} still moving); "
                    "motion stopped: check for a stalled axis, or pass a longer timeout",
                    port=self.port,
                )
            time.sleep(self.poll_interval_s)

    def _raise_alarm(self, faulted: list[str]) -> None:
        p = self.profile
        self._stop_quietly()
        texts, codes = [], []
        for axis in faulted:
            self._homed[axis] = False
            (code,) = self._guard(self.bus.read, self.axes[axis].slave_id, Reg.ALARM_CODE)
            codes.append(code)
            texts.append(f"{axis} (slave {self.axes[axis].slave_id}) {p.alarm_text(code)}")
        self._last_alarm = "; ".join(texts)
        self._pending.clear()
        try:
            pose = self.position()
            where = (
                f"position re-read: pan {pose.pan_deg:.2f} deg, tilt {pose.tilt_deg:.2f} deg, "
                f"zoom {pose.zoom_units:.1f}"
            )
        except MountError as exc:
            where = f"position could not be re-read ({exc})"
        raise FirmwareAlarm(
            f"drive alarm on {self.bus.describe}: {self._last_alarm}; all axes stopped, {where}; "
            f"{', '.join(faulted)} marked un-homed: clear the cause, then home again",
            code=codes[0],
            port=self.port,
        )

    # ---- stop and close --------------------------------------------------------------------------
    def stop(self) -> None:
        """Quick-stop every drive (each is tried even if one fails; the first error is raised)."""
        first: MountError | None = None
        for drive in self.axes.values():
            try:
                self._guard(
                    self.bus.write, drive.slave_id, Reg.PR_CONTROL, self.profile.value(Cmd.QUICK_STOP)
                )
            except MountError as exc:
                first = first or exc
        self._pending.clear()
        if first is not None:
            raise first

    def _stop_quietly(self) -> None:
        try:
            self.stop()
        except MountError:
            pass  # the caller is already raising the error that matters

    def close(self) -> None:
        """Stop the drives (if reachable), close the link, stop an in-process simulator."""
        if self._closed:
            return
        self._closed = True
        if not self._link_lost:
            self._stop_quietly()
        self.bus.close()
        if self.simulator is not None:
            self.simulator.stop()
