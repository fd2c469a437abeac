"""Issue 32 on Modbus drives: a fault soak of the daemon on simulated drives behind a real pymodbus server.

    python bench/modbus_link_soak.py [--faults N] [--seed S] [--transport rtu|tcp]

The drives are `firmware_bridge.mock.modbus_server.DriveSimulator` (the profile's default axes and
rates) served from this process: RTU on a pty behind a by-id style link (`--port` of the daemon), or
TCP on a fixed 127.0.0.1 port. The daemon is `python -m edge.cli run --bridge modbus` in a subprocess on
the reference bundle and a virtual camera. Looks and moves run between faults drawn at random:

- cable: the server stops (RTU: the pty hangs up and the link goes, as a pulled USB adapter; TCP: the
  connections close) and starts again after 0.5-3 s (RTU: under a new pty behind the same link); the
  drives keep power, so the homing proof holds (no re-homing);
- reset: the drives restart, losing their homing: either silently for 2-3 s first (a reboot: the
  link probe's timeouts) or at once (a blip: only the HOMING_DONE bits tell); the daemon must home again;
- sigkill / sigterm: the daemon killed in the middle of a move, then started again.

After each: /healthz 503 within 2 s (cable, reset), healthy and homed again within a bound (cable 10 s;
reset this re-homing's time + 10 s; sigkill/sigterm the first start-up's time + 10 s). The drives
themselves are the judge: every PR0 move a drive received is logged with whether it was homed (0 moves
while unhomed, 0 targets outside the soft limits), and a 20 Hz sampler checks the physical pose of homed
drives once they are back inside from the switch (0 outside the soft limits). Prints one line of
counts. Figures are for the machine it runs on: name its CPU with them.
"""

from __future__ import annotations

import argparse
import logging
import random
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from grbl_peer_link import (  # the same daemon driver, limits and soak steps
    LIMITS,
    Daemon,
    await_notice,
    count_recovery,
    free_port,
    homed,
    homing_seconds,
    kill_mid_move,
    send_traffic,
    wait_for,
)

from firmware_bridge.mock.modbus_server import DriveSimulator
from firmware_bridge.mount import AXES

LIMIT_KEYS = dict(zip(AXES, LIMITS, strict=True))  # pan -> pan_deg, ...


class Drives:
    """The simulated drives and the server they sit behind; `port` is what the daemon opens."""

    def __init__(self, work: Path, transport: str):
        self.transport = transport
        self.sim = DriveSimulator(link=work / "usb-drives-if00" if transport == "rtu" else None)
        self.tcp_port = free_port() if transport == "tcp" else 0
        self.port = self.sim.start(transport, port=self.tcp_port)

    def unplug(self) -> None:
        self.sim.stop()

    def plug(self) -> None:
        self.sim.start(self.transport, port=self.tcp_port)

    def close(self) -> None:
        self.sim.stop()


class Judge(threading.Thread):
    """The drives' view: moves sent to an unhomed drive or outside the limits (exact, from each drive's
    move log), and the physical pose of each homed drive from the end of its move to home_pose after
    homing (sampled at 20 Hz; homing itself ends at the switch, outside the limits)."""

    def __init__(self, drives: Drives):
        super().__init__(daemon=True)
        self.sim, self.running = drives.sim, True
        self.samples = self.outside_samples = 0
        self.notes: list[str] = []

    def run(self) -> None:
        armed = dict.fromkeys(AXES, False)  # homed, and the move to home_pose after it has ended
        homes = dict.fromkeys(AXES, 0)
        while self.running:
            for axis in AXES:
                drive = self.sim.axis(axis)
                with drive.lock:
                    drive.advance()
                    n_homes = drive.commands.count("home")
                    if n_homes != homes[axis]:  # a new cycle: it ends at the switch, outside the limits
                        homes[axis], armed[axis] = n_homes, False
                    last = drive.commands[-1] if drive.commands else ""
                    if drive.homing_done and last.startswith("move") and drive.mode == "idle":
                        armed[axis] = True
                    settled = armed[axis] and drive.homing_done
                    units = drive.drive.home_units + drive.phys / drive.drive.pulses_per_unit
                    state = (f"mode {drive.mode}, v {drive.v / drive.drive.pulses_per_unit:.1f}/s, "
                             f"{drive.commands[-3:]}")
                if settled:
                    self.samples += 1
                    lo, hi = LIMITS[LIMIT_KEYS[axis]]
                    if not lo - 1e-3 <= units <= hi + 1e-3:
                        self.outside_samples += 1
                        self.notes.append(f"{time.strftime('%H:%M:%S')} {axis} at {units:.3f} outside "
                                          f"[{lo:g}, {hi:g}] ({state})")
            time.sleep(0.05)

    def moves(self) -> dict[str, int]:
        """Every PR0 move the drives received: how many, how many unhomed, how many outside the limits."""
        total = unhomed = outside = 0
        for axis in AXES:
            lo, hi = LIMITS[LIMIT_KEYS[axis]]
            for target, was_homed in self.sim.axis(axis).move_log:
                total += 1
                unhomed += not was_homed
                outside += was_homed and not lo - 1e-3 <= target <= hi + 1e-3
        return {"drive_moves": total, "drive_moves_unhomed": unhomed, "drive_targets_outside": outside}


def soak(drives: Drives, d: Daemon, n: int, rng: random.Random, ready_s: float) -> dict:
    kinds = ("cable", "reset_silent", "reset_blip", "sigkill", "sigterm")
    counts = {k: 0 for k in ("looks", "looks_ok", "moves", "moves_ok", *kinds, "noticed_within_2_s",
                             "recoveries", "late_recoveries", "failed_recoveries", "proof_kept_after_cable",
                             "rehomed_after_reset")}
    worst: dict[str, float] = {}
    worst_notice = 0.0
    judge = Judge(drives)
    judge.start()
    try:
        for _ in range(n):
            send_traffic(d, counts, {"pan_deg": rng.uniform(-150, 150), "tilt_deg": rng.uniform(-40, 40),
                                     "zoom_units": rng.uniform(0, 800)})
            fault = rng.choice(kinds)
            counts[fault] += 1
            kept_before, homed_before = d.log_text().count("event=homing_proof_kept"), len(homing_seconds(d))
            if fault in ("cable", "reset_silent", "reset_blip"):
                if fault == "cable":
                    drives.unplug()
                elif fault == "reset_silent":
                    drives.sim.mute = True
                else:
                    drives.sim.power_cycle()
                worst_notice = max(worst_notice, await_notice(d, counts))
                if fault == "cable":
                    time.sleep(rng.uniform(0.5, 3.0))
                    drives.plug()
                elif fault == "reset_silent":
                    time.sleep(rng.uniform(0.5, 1.5))
                    drives.sim.power_cycle()
                    drives.sim.mute = False
            else:
                kill_mid_move(d, rng, fault)
            try:  # healthy and homed: a daemon 'ready' with unhomed drives has not recovered
                took = wait_for(lambda: d.health() == 200 and homed(d), ready_s + 120, "healthy and homed")
            except TimeoutError:
                counts["failed_recoveries"] += 1
                continue
            if fault.startswith("reset"):
                cycles = homing_seconds(d)
                counts["rehomed_after_reset"] += len(cycles) > homed_before
                bound = (cycles[-1] if cycles else ready_s) + 10
            else:
                bound = 10.0 if fault == "cable" else ready_s + 10
            if fault == "cable":
                kept = d.log_text().count("event=homing_proof_kept") > kept_before
                counts["proof_kept_after_cable"] += kept and len(homing_seconds(d)) == homed_before
            count_recovery(counts, worst, fault, took, bound, digits=2)
    finally:
        judge.running = False
        judge.join()
    return {**counts, "worst_notice_s": round(worst_notice, 2), "worst_recovery_s": worst, **judge.moves(),
            "pose_samples": judge.samples, "poses_outside": judge.outside_samples, "notes": judge.notes[:5]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--faults", type=int, default=16, help="faults to inject")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--transport", choices=("rtu", "tcp"), default="rtu")
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # clean up the daemon and the server
    # the server's own complaints (a request cut by a pulled cable) would reach stderr by logging's
    # last resort, with pymodbus' frame dump: the soak's line says what counts
    logging.getLogger("pymodbus").addHandler(logging.NullHandler())
    work = Path(tempfile.mkdtemp(prefix="modbus-link-soak-"))
    (work / "state").mkdir()
    drives = Drives(work, args.transport)
    d = Daemon(drives, work, free_port(), extra=("--bridge", "modbus"))
    try:
        t0 = time.monotonic()
        d.start()
        ready_s = d.wait_health(200, 240)
        cycles = homing_seconds(d)
        print(f"start-up ({args.transport} on {drives.port}): ready after {ready_s:.1f} s, "
              f"homing {cycles[0] if cycles else float('nan'):.1f} s", flush=True)
        result = soak(drives, d, args.faults, random.Random(args.seed), ready_s)
        print(f"soak ({args.faults} faults, seed {args.seed}, {time.monotonic() - t0:.0f} s): {result}")
    finally:
        d.signal(signal.SIGTERM)
        drives.close()
        print(f"logs in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
