"""A Grbl 1.1 firmware simulator behind a real pseudo-terminal, for CI and the demo.

The client opens `GrblSimulator.path` with plain pyserial, exactly like `/dev/ttyUSB0`. The
simulator runs one thread that reads bytes from the pty master, acts on real-time bytes at once,
executes lines the way Grbl does (planner queue, `ok`/`error:N`, `$$` settings, `$H` homing, `$J=`
jogging, `G53 G0/G1` motion) and integrates motion with per-axis max rate ($110-$112, per minute)
and acceleration ($120-$122, per second squared).

Physical model (per axis, in machine mm = degrees / zoom units):
- the *motor* position: where the stepper really is; limit switches sit at motor 0 (the max end)
  and motor -$13x (the min end), fixed when the simulator is built (`switch_travel` moves the min
  switch, so the physical travel can differ from what $13x says, as on a misconfigured board);
  the firmware boots believing it is at 0 wherever the motor is, and homing makes firmware and
  motor agree;
- the *output* position: what the optics see, which lags the motor by up to `backlash` after a
  reversal (output stays within [motor - backlash, motor]);
- a stalled axis (fault) misses every step: the firmware still counts, the motor stays.

`physical_pose()` gives the output in mount coordinates (pan deg, tilt deg, zoom units) using the
same origin convention as the client (`grbl.protocol.default_origins`), for the virtual camera.

Alarm behaviour follows Grbl 1.1h as seen on the real firmware (the delays are data in
`grbl_model`): boots into Alarm when homing is enabled, or with `[MSG:Check Limits]` when a limit pin
is engaged and hard limits are on; ALARM:1 (hard limit) and ALARM:2 (soft limit) print
`[MSG:Reset to continue]` a moment later, ignore resets sent before that message and answer no
status until reset; a reset during motion raises ALARM:3 and the banner follows a moment later (6
while homing); a line that raised ALARM:2 gets its `ok` only at the reset; a status request while
homing is answered `<Home|...>` only when the cycle ends, before the `ok` (Grbl 1.1h's homing loop runs
no real-time handling: a board inside `$H` is silent), and a reset inside it stops every axis where it
is, one that had found its switch resting on it (Pn shows it). Both switches of an axis share
one pin: hard limits fire when it closes or opens, and homing from either switch fails (ALARM:8).
A feed hold on an idle machine holds (`Hold:0`); no line is read in a hold until `~` or a reset.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import select
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from firmware_bridge.errors import MountConfigError
from firmware_bridge.grbl.protocol import (
    CRITICAL_ALARMS,
    DEFAULT_SETTINGS,
    MSG_CHECK_LIMITS,
    MSG_RESET_TO_CONTINUE,
    MSG_UNLOCK,
    RX_BUFFER_SIZE,
    default_origins,
    format_number,
)
from firmware_bridge.mock.grbl_gcode import GcodeMixin
from firmware_bridge.mock.grbl_model import (
    AXES,
    BANNER,
    BANNER_DELAY_S,
    FAST_EVENT_SCALE,
    FAST_SETTINGS,
    PLANNER_BLOCKS,
    REALTIME_BYTES,
    RESET_TO_CONTINUE_DELAY_S,
    VERSION,
    Faults,
    _Block,
    _index,
)
from firmware_bridge.mock.grbl_motion import MotionMixin

__all__ = ["AXES", "BANNER", "FAST_SETTINGS", "VERSION", "Faults", "GrblSimulator"]


class GrblSimulator(GcodeMixin, MotionMixin):
    """A simulated Grbl 1.1 board on a pty. Use as a context manager or call close().

    settings: overrides of `DEFAULT_SETTINGS` ($N -> value), kept for the simulator's lifetime.
    rate_mm_min / accel_mm_s2 / seek_mm_min / feed_mm_min / pulloff_mm: shortcuts for
    $110-112 / $120-122 / $25 / $24 / $27. fast=True applies FAST_SETTINGS first (tests).
    backlash: axis name -> mm (deg or units). start: axis name -> motor position at power-up
    (machine mm; default the middle of travel). switch_travel: axis name -> distance between its
    two limit switches (mm; default $13x): the physical travel, which calibration's switch probe
    measures. link: also create this symlink to the pty. event_scale: factor on the firmware's alarm
    delays (`RESET_TO_CONTINUE_DELAY_S`, `BANNER_DELAY_S`; default 1, or FAST_EVENT_SCALE when fast).
    homing_init_lock: the firmware was built with HOMING_INIT_LOCK (the default config): with $22=1 it
    powers up in Alarm; without it, or after `$X`, it is Idle with an unreferenced position.
    """

    def __init__(
        self,
        *,
        settings: Mapping[int, float] | None = None,
        fast: bool = False,
        rate_mm_min: float | None = None,
        accel_mm_s2: float | None = None,
        seek_mm_min: float | None = None,
        feed_mm_min: float | None = None,
        pulloff_mm: float | None = None,
        backlash: Mapping[str, float] | None = None,
        start: Mapping[str, float] | None = None,
        switch_travel: Mapping[str, float] | None = None,
        link: str | os.PathLike[str] | None = None,
        tick_s: float = 0.002,
        seed: int = 0,
        event_scale: float | None = None,
        homing_init_lock: bool = True,
    ) -> None:
        s = dict(DEFAULT_SETTINGS)
        if fast:
            s.update(FAST_SETTINGS)
        for value, numbers in (
            (rate_mm_min, (110, 111, 112)),
            (accel_mm_s2, (120, 121, 122)),
            (seek_mm_min, (25,)),
            (feed_mm_min, (24,)),
            (pulloff_mm, (27,)),
        ):
            if value is not None:
                if not (math.isfinite(value) and value > 0):
                    raise MountConfigError(
                        f"mock option for ${numbers[0]} must be a positive number, got {value}"
                    )
                s.update(dict.fromkeys(numbers, float(value)))
        for number, value in (settings or {}).items():
            if number not in DEFAULT_SETTINGS:
                raise MountConfigError(f"mock setting ${number} is not a Grbl 1.1 setting")
            s[number] = float(value)
        self.settings = s
        self.homing_init_lock = homing_init_lock
        self.faults = Faults()
        # the real firmware's alarm delays (grbl_model) are multiplied by this
        self.event_scale = (FAST_EVENT_SCALE if fast else 1.0) if event_scale is None else float(event_scale)
        self._rng = random.Random(seed)
        self._tick_s = tick_s
        travel = [s[130], s[131], s[132]]
        self._max_switch = [0.0, 0.0, 0.0]
        self._min_switch = [-t for t in travel]
        for name, value in (switch_travel or {}).items():
            if not (math.isfinite(value) and value > 0):
                raise MountConfigError(
                    f"mock switch_travel for {name} must be a positive number, got {value}"
                )
            self._min_switch[_index(name)] = -float(value)
        self.limit_trips = 0  # hard-limit alarms raised by a switch during motion (tests)
        self.homing_aborts = 0  # resets inside `$H` (ALARM:6), which may leave an axis on its switch
        self._origin = default_origins(travel, s[27])
        self._backlash = [0.0, 0.0, 0.0]
        for name, value in (backlash or {}).items():
            if value < 0:
                raise MountConfigError(f"mock backlash for {name} must be >= 0, got {value}")
            self._backlash[_index(name)] = float(value)
        self._motor = [-t / 2 for t in travel]
        for name, value in (start or {}).items():
            self._motor[_index(name)] = float(value)
        self._output = list(self._motor)
        self._lock = threading.RLock()
        self._running = False
        self._thread: threading.Thread | None = None
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave, termios.TCSANOW)
        self.path = os.ttyname(self._slave)
        self.link = Path(link) if link else None
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
            self.link.symlink_to(self.path)
        self._power_up()

    # ---- lifetime -------------------------------------------------------------------------------
    def _power_up(self) -> None:
        self._pos = [0.0, 0.0, 0.0]  # what the firmware believes (machine mm)
        self._g92 = [0.0, 0.0, 0.0]  # G92 coordinate offset (gc_init clears it at power-up and reset)
        # main.c, before the main loop (so at power-up only): with HOMING_INIT_LOCK and $22=1 Grbl
        # starts locked. `$X`, a run-time $22=1, or a build without the option leave it Idle with an
        # unreferenced position: Grbl keeps no "homed" flag.
        self.state = "Alarm" if self.settings[22] and self.homing_init_lock else "Idle"
        self.substate: int | None = None
        self._critical = False
        self._critical_msg_at: float | None = None  # when "[MSG:Reset to continue]" is due
        self._boot_at: float | None = None  # when the banner of a delayed restart is due
        self._deferred_ok = 0
        self._rx = bytearray()
        self._planner: deque[_Block] = deque()
        self._block: _Block | None = None
        self._speed = 0.0  # mm/s along the current block
        self._hold = False
        self._cancel = False
        self._homing: Any = None  # the homing generator while a cycle runs
        self._homing_ok_pending = False
        self._status_pending = False
        self._rt: set[str] = set()  # real-time requests read in this pass
        self._out: deque[tuple[float, bytes]] = deque()
        self._distance_relative = False
        self._motion_mode = "G0"
        self._feed: float | None = None
        self._reports = 0
        self.rx_overflows = 0
        self.ignored_in_lock = 0  # bytes other than a reset sent into a critical lock (`?` polls)
        # per axis (min, max) machine mm the firmware position reached outside homing cycles
        self.extremes: list[tuple[float, float]] = [(math.inf, -math.inf)] * 3
        self.lines_received: list[str] = []  # every line executed, for tests
        self._boot_messages()

    def _boot_messages(self) -> None:
        """The banner and what follows it at power-up and after every reset (`protocol_main_loop`)."""
        self._emit("")
        self._emit(BANNER)
        if self.settings[21] and any(self._switch(i) for i in range(3)):
            self.state = "Alarm"  # a limit pin engaged at start-up locks, with hard limits on
            self._emit(MSG_CHECK_LIMITS)
        if self.state == "Alarm":
            self._emit(MSG_UNLOCK)

    def start(self) -> GrblSimulator:
        """Start the firmware thread (idempotent). Returns self."""
        with self._lock:
            if self._running:
                return self
            self._running = True
        self._thread = threading.Thread(target=self._run, name=f"grbl-mock {self.path}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the firmware and close the pty (the client sees a disconnect)."""
        self._running = False
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._close_port()

    def _close_port(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = -1
        if self.link is not None:
            with contextlib.suppress(OSError):
                self.link.unlink()

    def disconnect(self) -> None:
        """Fault: the cable is pulled now (the pty closes under the client)."""
        self.close()

    def unplug(self) -> None:
        """Fault: the USB cable is pulled, the board keeps power: the pty closes under the client (a
        hang-up: its reads fail) and `link` disappears, while the firmware runs on with its state (motion,
        position, G92 marker). `replug()` brings the port back."""
        with self._lock:
            self._unplugged = True
            self._close_port()

    def replug(self) -> None:
        """The cable goes back in: a new pty (`path` may change, as a USB device node may) and `link`
        pointing at it again; the firmware is as the unplug left it (no reset: no DTR edge on a pty)."""
        with self._lock:
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave, termios.TCSANOW)
            self.path = os.ttyname(self._slave)
            if self.link is not None:
                with contextlib.suppress(FileNotFoundError):
                    self.link.unlink()
                self.link.symlink_to(self.path)
            self._unplugged = False

    _unplugged = False

    def run_line(self, line: str) -> None:
        """Another program on the port (before this client opened it) sends `line`: it runs as any line
        does, and its reply went to that program, so the client never reads it."""
        with self._lock:
            self._swallow_replies += 1
            self._rx += line.encode("ascii") + b"\n"
            self._execute_lines()

    _swallow_replies = 0

    def __enter__(self) -> GrblSimulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- accessors for tests and the virtual camera -----------------------------------------
    def reset_extremes(self) -> None:
        """Forget the range motion has covered so far (see `extremes_mount`)."""
        with self._lock:
            self.extremes = [(math.inf, -math.inf)] * 3

    def extremes_mount(self) -> dict[str, tuple[float, float]]:
        """Per axis, the (min, max) firmware position motion reached since the last reset, in mount
        units; homing cycles excluded. (inf, -inf) for an axis that has not moved."""
        with self._lock:
            return {a: (lo + self._origin[i], hi + self._origin[i]) for i, (a, (lo, hi)) in
                    enumerate(zip(AXES, self.extremes, strict=True))}  # fmt: skip

    def physical_pose(self) -> tuple[float, float, float]:
        """What the optics see, in mount units (pan deg, tilt deg, zoom units), backlash included."""
        with self._lock:
            return tuple(o + c for o, c in zip(self._output, self._origin, strict=True))  # type: ignore[return-value]

    def firmware_pose(self) -> tuple[float, float, float]:
        """What the firmware believes, in mount units (no backlash, no stall)."""
        with self._lock:
            return tuple(p + c for p, c in zip(self._pos, self._origin, strict=True))  # type: ignore[return-value]

    def machine_position(self) -> tuple[float, float, float]:
        """The firmware's machine position (what MPos reports), mm."""
        with self._lock:
            return tuple(self._pos)  # type: ignore[return-value]

    @property
    def origin(self) -> tuple[float, float, float]:
        """Mount coordinate of machine 0 per axis (the client's default mapping)."""
        return tuple(self._origin)  # type: ignore[return-value]

    def power_cycle(self) -> None:
        """Fault: the board restarts (brown-out, USB reset). The firmware forgets its position
        (boots at 0, in Alarm when homing is on); the motors stay where they are."""
        with self._lock:
            settings = self.settings
            self._power_up()
            self.settings = settings

    def trip_limit(self, axis: str) -> None:
        """Fault: the axis's limit switch fires now (ALARM:1 when hard limits are on)."""
        with self._lock:
            if self.settings[21] and not self._critical:
                self._alarm(1)

    def wait_until(self, predicate: Callable[[GrblSimulator], bool], timeout: float = 2.0) -> bool:
        """Poll `predicate(self)` until true or `timeout` s; returns the last result."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if predicate(self):
                    return True
            time.sleep(0.002)
        with self._lock:
            return predicate(self)

    # ---- the firmware loop ----------------------------------------------------------------------
    def _run(self) -> None:
        last = time.monotonic()
        while self._running:
            busy = self._block is not None or self._homing is not None or self._out or self._rx
            busy = busy or self._critical_msg_at is not None or self._boot_at is not None
            try:
                if self._unplugged:  # no port: the firmware runs on, hearing nothing
                    time.sleep(self._tick_s)
                    data = b""
                else:
                    ready, _, _ = select.select([self._master], [], [], self._tick_s if busy else 0.02)
                    data = os.read(self._master, 1024) if ready else b""
            except (OSError, ValueError):
                if self._unplugged:
                    continue
                break
            now = time.monotonic()
            dt = min(now - last, 0.05)
            last = now
            with self._lock:
                self._pass(data, dt, now)
                if not self._flush(now):
                    break
        self._running = False

    def _pass(self, data: bytes, dt: float, now: float) -> None:
        """One pass of the firmware loop: the bytes read, real-time requests, `dt` s of motion, lines."""
        for b in data:
            self._receive(b)
        self._realtime()
        self._due_messages(now)
        if self._homing is not None:
            self._step_homing(dt)
        else:
            self._step_motion(dt)
        self._execute_lines()

    def step(self, data: bytes = b"", dt: float = 0.002) -> None:
        """Run one pass of the firmware by hand, as if `data` had just been read and `dt` s had
        passed: deterministic timing for tests. Only on a simulator that is not started."""
        if self._running:
            raise MountConfigError("step() drives a simulator by hand: do not start() it as well")
        with self._lock:
            self._pass(data, dt, time.monotonic())

    def _flush(self, now: float) -> bool:
        """Write replies that are due. False when the pty is gone."""
        chunks = bytearray()
        while self._out and self._out[0][0] <= now:
            chunks += self._out.popleft()[1]
        if not chunks or self._unplugged:
            return True  # unplugged: what the firmware prints goes nowhere
        f = self.faults
        out = bytearray()
        for b in chunks:
            if f.drop_output_bytes > 0:
                f.drop_output_bytes -= 1
                continue
            if f.garble_output_bytes > 0:
                f.garble_output_bytes -= 1
                b = self._rng.choice(b"#%&*@^{}")
            out.append(b)
        try:
            os.write(self._master, bytes(out))
        except OSError:
            return False
        return True

    def _emit(self, line: str) -> None:
        if self.faults.mute:
            return
        if self._swallow_replies and (line == "ok" or line.startswith("error:")):
            self._swallow_replies -= 1  # the reply to `run_line`: its sender read it
            return
        self._out.append((time.monotonic() + self.faults.reply_delay_s, (line + "\r\n").encode("ascii")))

    # ---- bytes in -----------------------------------------------------------------------------
    def _receive(self, b: int) -> None:
        if self.faults.drop_input_bytes > 0:
            self.faults.drop_input_bytes -= 1
            return
        if self._boot_at is not None:
            return  # restarting: the start-up clears the receive buffer and real-time requests
        if b == 0x18 and self._critical_msg_at is not None:
            return  # a reset before "[MSG:Reset to continue]" is ignored, as on Grbl
        if b == 0x18 and self._critical and self.faults.lost_critical_resets > 0:
            self.faults.lost_critical_resets -= 1
            return
        if b == 0x18:
            self._rt.clear()  # a reset aborts everything, pending real-time requests included
            self._reset()
            return
        if self._critical:
            self.ignored_in_lock += 1
            return  # the critical lock ignores everything but reset, status requests included
        if b in REALTIME_BYTES:
            self._rt.add(REALTIME_BYTES[b])  # acted on once the bytes of this pass are read
        elif b >= 0x80:
            pass  # overrides and other extended real-time commands: accepted, not simulated
        elif len(self._rx) < RX_BUFFER_SIZE - 1:
            self._rx.append(b)
        else:
            self.rx_overflows += 1  # a real Grbl loses the byte, too

    def _realtime(self) -> None:
        """Act on the real-time requests of one pass in Grbl's order (`protocol_exec_rt_system`):
        the status report first, then the holds, then cycle start; a report therefore shows the
        state from before a `!` that came in the same pass."""
        rt, self._rt = self._rt, set()
        if not rt or self._critical:
            return
        if "status" in rt:
            if self._homing is not None:
                self._status_pending = True  # answered when the cycle ends (still `Home`)
            else:
                self._emit(self._status_line())
        if self._homing is not None:
            return  # the homing cycle only watches for a reset
        if "hold" in rt:
            if self.state == "Jog":
                self._jog_cancel()
            elif self.state == "Run":
                self._hold = True
                self.state, self.substate = "Hold", 1
            elif self.state == "Idle":  # nothing to stop: the hold is complete at once
                self._hold = True
                self.state, self.substate = "Hold", 0
        if "jog_cancel" in rt and self.state == "Jog":
            self._jog_cancel()
        if "cycle_start" in rt and "hold" not in rt and self.state == "Hold" and self.substate == 0:
            self._hold = False
            self.state, self.substate = ("Run", None) if self._block or self._planner else ("Idle", None)

    def _due_messages(self, now: float) -> None:
        """Emit the alarm messages the real firmware prints a moment after the alarm."""
        if self._critical_msg_at is not None and now >= self._critical_msg_at:
            self._critical_msg_at = None
            self._emit(MSG_RESET_TO_CONTINUE)
        if self._boot_at is not None and now >= self._boot_at:
            self._boot_at = None
            self._rx.clear()
            self._boot_messages()

    def _reset(self) -> None:
        aborted = None
        if self._homing is not None:
            self._homing = None
            aborted = 6
            self.homing_aborts += 1
        elif self.state in ("Run", "Jog") or (self.state == "Hold" and self.substate == 1):
            aborted = 3
        if aborted is not None:
            self._emit_alarm(aborted)
        if aborted == 6:
            self._emit("ok")  # the aborted `$H` line still gets its `ok` (seen on Grbl 1.1h, the peer)
        self._critical, self._critical_msg_at = False, None
        self._block, self._speed, self._hold, self._cancel = None, 0.0, False, False
        self._planner.clear()
        self._rx.clear()
        self._homing_ok_pending = False
        self._status_pending = False
        for _ in range(self._deferred_ok):
            self._emit("ok")
        self._deferred_ok = 0
        if self.state != "Alarm":
            self.state = "Idle"
        self.substate = None
        self._distance_relative, self._motion_mode, self._feed = False, "G0", None
        self._g92 = [0.0, 0.0, 0.0]  # gc_init() runs at every reset
        self._reports = 0
        delay = BANNER_DELAY_S.get(aborted or 0, 0.0) * self.event_scale
        if delay > 0:
            self._boot_at = time.monotonic() + delay
        else:
            self._boot_messages()

    def _emit_alarm(self, code: int) -> None:
        self.state, self.substate = "Alarm", None
        self._emit(f"ALARM:{code}")

    def _alarm(self, code: int) -> None:
        """Stop everything and raise an alarm; critical ones lock until a reset."""
        self._block, self._speed, self._hold = None, 0.0, False
        self._planner.clear()
        self._homing = None
        self._emit_alarm(code)
        if code in CRITICAL_ALARMS:
            delay = RESET_TO_CONTINUE_DELAY_S.get(code, 0.0) * self.event_scale
            self._critical_msg_at = time.monotonic() + delay
            self._critical = True
            self._rx.clear()
            self._drain_input()  # a reset sent before the message is ignored, as on Grbl

    def _drain_input(self) -> None:
        while True:
            try:
                ready, _, _ = select.select([self._master], [], [], 0)
                if not ready or not os.read(self._master, 4096):
                    return
            except OSError:
                return

    # ---- status -----------------------------------------------------------------------------------
    def _status_line(self) -> str:
        state = self.state if self.substate is None else f"{self.state}:{self.substate}"
        mask = int(self.settings[10])
        shown = self._pos if mask & 1 else [p - o for p, o in zip(self._pos, self._g92, strict=True)]
        pos = ",".join(format_number(p) for p in shown)
        fields = [state, f"MPos:{pos}" if mask & 1 else f"WPos:{pos}"]
        if mask & 2:
            fields.append(f"Bf:{PLANNER_BLOCKS - len(self._planner)},{RX_BUFFER_SIZE - 1 - len(self._rx)}")
        fields.append(f"FS:{round(self._speed * 60)},0")
        pins = "".join("XYZ"[i] for i in range(3) if self._switch(i))
        if pins:
            fields.append(f"Pn:{pins}")
        if self._reports % 10 == 0:
            fields.append("WCO:" + ",".join(format_number(o) for o in self._g92))
        elif self._reports % 10 == 1:
            fields.append("Ov:100,100,100")
        self._reports += 1
        return "<" + "|".join(fields) + ">"
