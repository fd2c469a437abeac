"""`python -m firmware_bridge.modbus_sim [rtu|tcp|bench]`: serve simulated Modbus drives, or time them."""

from __future__ import annotations

import time

from firmware_bridge.connect import open_modbus_mount
from firmware_bridge.mock.modbus_server import DriveSimulator
from firmware_bridge.modbus.profile import Reg


def bench(queries: int = 300) -> None:  # pragma: no cover - prints figures, asserts nothing
    """Print the round-trip time of one status query (read MOTION_STATUS of one drive) over RTU on
    the pty and over TCP on 127.0.0.1, and of one whole `ModbusMount.status()` (3 drives)."""
    import statistics

    for transport in ("rtu", "tcp"):
        with open_modbus_mount(f"sim://?transport={transport}", timeout_s=1.0) as mount:
            samples = []
            for _ in range(queries):
                t0 = time.perf_counter()
                mount.bus.read(1, Reg.MOTION_STATUS)
                samples.append((time.perf_counter() - t0) * 1000.0)
            whole = []
            for _ in range(queries // 10):
                t0 = time.perf_counter()
                mount.status()
                whole.append((time.perf_counter() - t0) * 1000.0)
            samples.sort()
            where = f"{mount.port} at {mount.bus.baudrate} baud" if transport == "rtu" else mount.port
            print(
                f"{transport.upper()} ({where}): status query round trip median "
                f"{statistics.median(samples):.2f} ms, p90 {samples[int(0.9 * len(samples))]:.2f} ms "
                f"over {queries}; Mount.status() (6 requests) median {statistics.median(whole):.1f} ms"
            )


def main(argv: list[str] | None = None) -> None:  # pragma: no cover - manual use
    """`python -m firmware_bridge.modbus_sim [rtu|tcp]` serves simulated drives until Ctrl-C;
    `python -m firmware_bridge.modbus_sim bench` prints status-query round-trip times."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m firmware_bridge.modbus_sim",
        description="Serve simulated Modbus drives (rtu: on a pty, tcp: on 127.0.0.1) until Ctrl-C, or "
                    "print the status round-trip times (bench).")
    parser.add_argument("mode", nargs="?", default="rtu", choices=("rtu", "tcp", "bench"),
                        help="rtu (default), tcp or bench")
    mode = parser.parse_args(argv).mode
    if mode == "bench":
        bench()
        return
    with DriveSimulator() as sim:
        print(f"simulated drives serving on {sim.start(mode)} (Ctrl-C to stop)", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":  # pragma: no cover
    main()
