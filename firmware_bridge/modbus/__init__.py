"""Modbus backend: closed-loop / integrated stepper drives on RS-485 (RTU) or Modbus TCP, one slave per axis.

Three layers, top to bottom, one module each:
- `mount` (`ModbusMount`): the `Mount` interface (homing, soft limits, "home first") over three drives.
- `bus` (`DriveBus`): register reads and writes by *name* (`Reg`), over a pymodbus sync client; every
  transport error becomes a `firmware_bridge.errors` exception that names the port and the slave.
- `profile` (`DriveProfile`): a drive family's register map, command values and status bits,
  loaded from a JSON file in `firmware_bridge/profiles/` (the default is `leadshine-pr`). The code
  only ever names registers through the `Reg`, `Cmd` and `StatusBit` enums, and a profile must
  define every member, so a typo is a lint/attribute error and a missing register is a load-time
  error naming the file.

URLs (`open_mount(url, bridge="modbus")`, in `firmware_bridge.connect`): `tcp://HOST:PORT` (Modbus
TCP), a serial device or pseudo-terminal path such as `/dev/ttyUSB0` (Modbus RTU), or `sim://` (an
in-process simulated drive set, `firmware_bridge.mock.modbus_server`: RTU on a pty;
`sim://?transport=tcp` for TCP on 127.0.0.1).

Units: mount units (pan/tilt degrees, zoom units) are converted to drive pulses in one place,
`AxisDrive`; the drive's position counter is 0 at its home switch after homing, which lies at
`home_units` in mount coordinates (outside the soft limits by default, as GRBL's switches are).

Safety rules, each with a test: targets are checked before anything is sent (`Mount`); the drives'
alarm and HOMING_DONE bits are re-read before every move; a move counts as done only when the drive
says so *and* its counter is at the target; after any timeout the link is resynchronised, so a late
reply is never taken for a later answer; a lost link forgets homing and never yields a position.
"""
