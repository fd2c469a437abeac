"""The Grbl 1.1 backend: a `Mount` over a serial port (USB, pty or `sim://`).

Axis mapping: X = pan, Y = tilt, Z = zoom; one Grbl "mm" is one degree (or one zoom unit), set
with $100-$102. After homing Grbl's machine travel runs from -$13x to 0; `AxisMap` turns mount
coordinates into machine coordinates (mount = machine + origin), in this one place.

Layers, one job each (Klipper's host style), one module each:
- `protocol`: Grbl 1.1 lines, status reports, settings, alarm/error texts (shared with the mock);
- `link` (`GrblLink`): bytes on the port; a reader thread that only splits lines and queues them;
- `axes` (`AxisMap`): mount <-> machine coordinates of one axis;
- `session` (`GrblSession`): one line in flight at a time (so Grbl's 128-byte receive buffer never
  overflows), real-time bytes written straight through, status polling with bounded retries, the
  alarm recovery Grbl needs (wait for "[MSG:Reset to continue]", reset, re-read the position,
  un-home);
- `probe` (`SwitchProbe`): calibration's drive into a limit switch;
- `switches` (`SwitchRelease`): homing again when an axis rests on a limit switch (ALARM:8, or left
  on its homing switch by a cycle cut short): the one narrow use of `$X`, with `$20`/`$21` off for a
  short jog back and restored in a `finally`;
- `busy_wait` (`BusyWait`): waiting at connect for a board still moving, or silent inside a killed
  process's `$H` (bounded by that cycle's worst case, kept in `motion_journal`);
- `timing` (`GrblTiming`): move and homing estimates from `$110`-`$132`, `$24`-`$27`;
- `mount` (`GrblMount`): the `Mount` interface: connect, `$$`, soft limits vs travel, homing,
  moves, status, stop.
Moves are `G53 G0` lines to absolute machine targets, so `!` (feed hold) and `~` (resume) work and
a repeated line is harmless.
"""
