"""Far-switch trips on real Grbl 1.1h (the peer) over a raw serial line, no bridge: is a reset right behind
"[MSG:Reset to continue]" taken?

    python bench/grbl_peer_trips.py [--trips N] [--poll-s S] [--first-reset-after-s D] [--exe EXE]

The board is bench/grbl_peer_link.py's peer with its `--switch-faults` layout (the far pan switch at
-165, hard limits on). Each trip: unlock (`$X`), hard limits off, back to X-120, hard limits on, `G53 G0
X-170`, polling `?` every S seconds (the bridge's wait polls every 20 ms) until the ALARM and the message;
then one Ctrl-X at once (or D seconds later), and one more every 0.5 s until the banner (as the bridge
does since issue 32's last round). Prints a line a trip (alarm and message times, resets needed) and
the counts; every byte both ways, timed, is in the work folder's capture.txt. Figures are for the
machine it runs on: name its CPU with them.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import serial

sys.path.insert(0, str(Path(__file__).resolve().parent))

from grbl_peer_link import DEFAULT_EXE, FAST_RATES, PEER_SETTINGS, SWITCH_LAYOUT, Peer, configure_board

MSG = "[MSG:Reset to continue]"


class Line:
    """A raw serial line: timed lines in, bytes out."""

    def __init__(self, port: str):
        self.s, self.buf = serial.Serial(port, 115200, timeout=0.01), b""

    def until(self, want, timeout: float, poll_s: float = 0.0) -> tuple[float, str] | None:
        """Read lines until one satisfies `want`: (its arrival time, it), or None after `timeout`; `?`
        every `poll_s` meanwhile."""
        end, next_poll = time.monotonic() + timeout, 0.0
        while time.monotonic() < end:
            if poll_s and time.monotonic() >= next_poll:
                self.s.write(b"?")
                next_poll = time.monotonic() + poll_s
            self.buf += self.s.read(4096)
            while b"\n" in self.buf:
                raw, self.buf = self.buf.split(b"\n", 1)
                text = raw.strip().decode(errors="replace")
                if want(text):
                    return time.monotonic(), text
        return None

    def command(self, line: str) -> None:
        self.s.write(line.encode() + b"\n")
        self.until(lambda t: t == "ok" or t.startswith("error"), 5.0)

    def wait_idle(self) -> None:
        while True:
            self.s.write(b"?")
            report = self.until(lambda t: t.startswith("<"), 1.0)
            if report and report[1].startswith("<Idle"):
                return
            time.sleep(0.1)


def trip(line: Line, poll_s: float, first_reset_after_s: float = 0.0) -> dict:
    for command in ("$X", "$21=0", "G53 G0 X-120"):
        line.command(command)
    line.wait_idle()
    line.command("$21=1")
    t0 = time.monotonic()
    line.command("G53 G0 X-170")
    alarm = (line.until(lambda t: t.startswith("ALARM"), 60.0, poll_s) or (None,))[0]
    message = (line.until(lambda t: t == MSG, 10.0, poll_s) or (None,))[0]
    time.sleep(first_reset_after_s)
    resets, banner = 0, None
    while banner is None and resets < 20:
        line.s.write(b"\x18")
        resets += 1
        banner = line.until(lambda t: t.startswith("Grbl "), 0.5)
    line.until(lambda t: False, 0.6)  # the lock message after the banner
    return {"alarm_after_s": None if alarm is None else round(alarm - t0, 2),
            "message_after_alarm_s": None if None in (alarm, message) else round(message - alarm, 3),
            "resets": resets, "restarted": banner is not None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--exe", default=os.environ.get("GRBL_PEER_EXE", DEFAULT_EXE))
    ap.add_argument("--trips", type=int, default=15)
    ap.add_argument("--first-reset-after-s", type=float, default=0.0, help="wait this long after the message")
    ap.add_argument("--poll-s", type=float, default=0.02, help="`?` every S s until the message (0: none)")
    args = ap.parse_args()
    if not os.access(args.exe, os.X_OK) or shutil.which("socat") is None:
        print(f"skipped: needs socat and the peer built at {args.exe} (../shared/peers/grbl/build.sh)")
        return 2
    work = Path(tempfile.mkdtemp(prefix="grbl-peer-trips-"))
    peer = Peer(args.exe, work, SWITCH_LAYOUT, capture=True)
    rows = []
    try:
        peer.power_on()
        peer.plug()
        configure_board(peer.port, {**PEER_SETTINGS, **FAST_RATES, 21: 1})
        line = Line(peer.port)
        line.s.write(b"\x18")
        line.until(lambda t: t.startswith("Grbl "), 3.0)
        for i in range(args.trips):
            rows.append(trip(line, args.poll_s, args.first_reset_after_s))
            print(f"trip {i + 1}: {rows[-1]}", flush=True)
    finally:
        peer.close()
        print(f"logs in {work}")
    delays = [r["message_after_alarm_s"] for r in rows if r["message_after_alarm_s"] is not None]
    print(f"trips {len(rows)}, first reset lost {sum(r['resets'] > 1 for r in rows)}, most resets "
          f"{max(r['resets'] for r in rows)}, all restarted {all(r['restarted'] for r in rows)}, message "
          f"{min(delays, default=0)}-{max(delays, default=0)} s after the alarm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
