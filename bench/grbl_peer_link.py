"""Issue 32 on real Grbl 1.1h (the peer in ../shared/peers/grbl): the mount link scenarios and a fault soak.

    python bench/grbl_peer_link.py [--exe GRBL_SIM_EXE] [--soak N] [--fast-rates] [--seed S]

The board is the peer's grbl_sim.exe behind socat (a pty, as its README launches it); the "cable" is a
second socat relaying that pty to the port the daemon opens (`--port`), so pulling it (SIGTERM to that
socat: the port's link vanishes, the daemon's pty hangs up) leaves the board powered with its state, and
a board reset is the simulator restarted (a power cycle: the position and the G92 marker gone). The
daemon is `python -m edge.cli run` in a subprocess on the reference bundle and a virtual camera.

Scenarios (each prints one line with its figures): idle cable pull (503 within 2 s, healthy again with the
homing proof kept), a board that stops answering (SIGSTOP, then SIGCONT), a power cycle (healthy and homed
within the homing cycle + 10 s), start-up while another program's move runs (comes up once it ends),
/healthz 503 "homing" during start-up homing, a start-up while a killed process's back-off jog runs with $20
left off (waits, restores, comes up), and with --switch-faults the far-switch loop. The soak then injects N
random faults (cable pull/replug, board reset, SIGKILL and SIGTERM mid-move) between looks and moves,
sampling /v1/status at 10 Hz for a pose outside the soft limits or motion while unhomed, and prints the
counts. Needs socat and a built peer (the peer's build.sh; default path
/tmp/grblpeer/grbl/grbl/sim/grbl_sim.exe); says so and exits 2 without them. Figures are for the machine it
runs on: name its CPU with them.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import serial

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_EXE = "/tmp/grblpeer/grbl/grbl/sim/grbl_sim.exe"
# the peer README's launch settings; --fast-rates adds quicker rates so a soak gets more faults an hour
PEER_SETTINGS = {22: 1, 20: 1, 21: 0, 23: 4, 130: 360, 131: 180, 132: 1000}
FAST_RATES = {110: 2000, 111: 2000, 112: 4000, 120: 200, 121: 200, 122: 400, 25: 1500, 24: 300}
LIMITS = {"pan_deg": (-170.0, 170.0), "tilt_deg": (-45.0, 45.0), "zoom_units": (0.0, 900.0)}
# --switch-faults: the far pan switch 5 degrees inside the soft limits (a switch mounted too far in, or
# debris at the end stop) and hard limits on, so a move to SWITCH_TRIP_PAN trips it
SWITCH_LAYOUT, SWITCH_TRIP_PAN = "-165,180", -168.0


class Peer:
    """The board (grbl_sim behind socat) and the cable (a socat relay to `port`)."""

    def __init__(self, exe: str, work: Path, switch: str = "-178,180", capture: bool = False):
        self.exe, self.work, self.switch, self.capture = exe, work, switch, capture
        self.board_link, self.port = str(work / "board"), str(work / "ttyGRBL")
        self.board = self.cable = None

    def power_on(self) -> None:
        env = {**os.environ, "GRBL_SIM_SWITCH": self.switch}
        self.board = subprocess.Popen(
            ["nice", "-n", "19", "socat", f"pty,raw,echo=0,link={self.board_link}",
             f"EXEC:'{self.exe} -n -b /dev/null',pty,raw,echo=0"], cwd=self.work, env=env,
            stderr=open(self.work / "board.err", "ab"))  # noqa: SIM115 (the process keeps it)
        wait_for(lambda: os.path.exists(self.board_link), 10, "the board's pty")

    def power_off(self) -> None:
        stop(self.board)
        self.board = None

    def plug(self) -> None:
        dump = ["-x", "-v"] if self.capture else []  # every byte, timed: "> " from the board, "< " to it
        err = open(self.work / "capture.txt", "ab") if self.capture else subprocess.DEVNULL  # noqa: SIM115
        self.cable = subprocess.Popen(["nice", "-n", "19", "socat", *dump, f"{self.board_link},raw,echo=0",
                                       f"pty,raw,echo=0,link={self.port}"], stderr=err)
        wait_for(lambda: os.path.exists(self.port), 10, "the cable's pty")

    def unplug(self) -> None:
        stop(self.cable)
        self.cable = None

    def close(self) -> None:
        self.unplug()
        self.power_off()

    def firmware_pid(self) -> int:
        """grbl_sim.exe's pid (socat's child)."""
        pid = self.board.pid
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        return int(children[0])

    def mechanics(self) -> tuple[float, str]:
        """The simulated pan axis' physical position (X) and the pressed pins, from the simulator's
        SIGUSR2 report on its stderr."""
        err = self.work / "board.err"
        size = err.stat().st_size if err.exists() else 0
        os.kill(self.firmware_pid(), signal.SIGUSR2)
        for _ in range(40):
            time.sleep(0.05)
            text = err.read_bytes()[size:].decode(errors="replace")
            found = re.search(r"position X (-?[\d.]+) .* limit pins (\S+)", text)
            if found:
                return float(found.group(1)), found.group(2)
        raise TimeoutError("no SIGUSR2 report from grbl_sim")


def stop(proc, sig=signal.SIGTERM) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wait_for(pred, seconds: float, what: str, step: float = 0.05) -> float:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > seconds:
            raise TimeoutError(f"{what} not within {seconds:g} s")
        time.sleep(step)
    return time.monotonic() - t0


def raw_lines(port: str, lines: list[str], wait_s: float = 0.3) -> str:
    """Another program on the port: send lines (each waits for its reply), close."""
    out = ""
    with serial.Serial(port, 115200, timeout=0.05) as s:
        s.write(b"\r\n\r\n")
        time.sleep(wait_s)
        s.reset_input_buffer()
        for line in lines:
            s.write(line.encode() + b"\n")
            end, got = time.monotonic() + 5, b""
            while time.monotonic() < end and not (b"ok" in got or b"error" in got):
                got += s.read(4096)
            out += got.decode(errors="replace")
    return out


def configure_board(port: str, settings: dict[int, float]) -> None:
    """Write settings until `$$` shows them all (a fresh EEPROM's first boot restores the defaults
    meanwhile, and bytes sent during an EEPROM write are lost)."""
    time.sleep(3.0)  # the first boot: error:7, the `$$` dump, the defaults written
    for _ in range(5):
        dump = raw_lines(port, ["$$"], wait_s=1.0)
        have = dict(re.findall(r"\$(\d+)=([-\d.]+)", dump))
        missing = [f"${k}={v}" for k, v in settings.items() if float(have.get(str(k), "nan")) != v]
        if not missing:
            return
        for line in missing:
            raw_lines(port, [line], wait_s=0.2)
    raise RuntimeError(f"could not write the peer's settings: {missing}")


class Daemon:
    """`eyevla-edge run` in a subprocess; HTTP helpers."""

    def __init__(self, peer: Peer, work: Path, api_port: int, extra: tuple[str, ...] = ()):
        self.peer, self.work, self.api = peer, work, f"http://127.0.0.1:{api_port}"
        self.api_port, self.proc, self.starts = api_port, None, 0
        self.extra = list(extra)  # more `run` options (bench/modbus_link_soak.py: --bridge modbus)

    def start(self) -> None:
        self.starts += 1
        env = {**os.environ, "STATE_DIRECTORY": str(self.work / "state")}
        log = open(self.work / f"daemon-{self.starts}.log", "wb")  # noqa: SIM115 (the process keeps it)
        self.proc = subprocess.Popen(
            ["nice", "-n", "19", sys.executable, "-m", "edge.cli", "run", "--port", self.peer.port,
             "--camera", "sim:generate?seed=1", "--bundle", "reference", "--listen",
             f"127.0.0.1:{self.api_port}", "--config", "/dev/null", "--settle-ms", "0", "--threads", "1",
             *self.extra],
            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)

    def signal(self, sig) -> float:
        t0 = time.monotonic()
        stop(self.proc, sig)
        return time.monotonic() - t0

    def log_text(self) -> str:
        return (self.work / f"daemon-{self.starts}.log").read_text(errors="replace")

    def get(self, path: str, timeout: float = 5.0) -> tuple[int, dict]:
        try:
            with urllib.request.urlopen(self.api + path, timeout=timeout) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"{}")
        except (OSError, ValueError):
            return 0, {}

    def post(self, path: str, body: dict, timeout: float = 120.0) -> tuple[int, dict]:
        req = urllib.request.Request(self.api + path, json.dumps(body).encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"{}")
        except (OSError, ValueError):
            return 0, {}

    def health(self) -> int:
        return self.get("/healthz", 2.0)[0]

    def wait_health(self, want: int, seconds: float) -> float:
        return wait_for(lambda: self.health() == want, seconds, f"/healthz {want}")


class Monitor(threading.Thread):
    """Samples /v1/status at 10 Hz: a pose outside the soft limits once ready, or motion while unhomed
    (between two unhomed samples: the end of a trip, which its alarm un-homes, is not)."""

    def __init__(self, daemon: Daemon):
        super().__init__(daemon=True)
        self.d, self.running = daemon, True
        self.homing_requested = False  # the bench's POST /v1/home runs: its back-off jog moves unhomed
        self.samples = self.outside = self.unhomed_moves = 0
        self.notes: list[str] = []
        self._last, self._last_homed = None, True

    def run(self) -> None:
        while self.running:
            code, st = self.d.get("/v1/status", 1.0)
            mount = st.get("mount") if code == 200 else None
            if mount and mount.get("pose"):
                self.samples += 1
                pose, stage = mount["pose"], st.get("stage")
                homed = all(mount.get("homed", {}).values())
                settled = stage == "ready" and mount.get("state") != "Home" and not self.homing_requested
                if settled and homed and any(not lo - 1e-3 <= pose[k] <= hi + 1e-3
                                             for k, (lo, hi) in LIMITS.items()):
                    self.outside += 1
                    self.notes.append(f"outside the limits: {pose}")
                if (self._last is not None and settled and not homed and not self._last_homed
                        and any(abs(pose[k] - self._last[k]) > 1e-3 for k in LIMITS)):
                    self.unhomed_moves += 1
                    self.notes.append(f"moved while unhomed: {self._last} -> {pose}")
                self._last, self._last_homed = pose, homed
            else:
                self._last = None
            time.sleep(0.1)


def homed(d: Daemon) -> bool:
    """/v1/status says every axis is homed."""
    mount = d.get("/v1/status", 2.0)[1].get("mount") or {}
    return bool(mount.get("homed")) and all(mount["homed"].values())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def homing_seconds(d: Daemon) -> list[float]:
    """Every homing cycle's time so far, from the daemon's `event=homed ms=` log lines."""
    return [float(ms) / 1000 for ms in re.findall(r"event=homed ms=([\d.]+)", d.log_text())]


# --- the soak's steps, shared with bench/modbus_link_soak.py
def send_traffic(d: Daemon, counts: dict, move: dict) -> None:
    """One round of a soak's traffic, counted: two looks, then the move `move`."""
    for _ in range(2):
        counts["looks"] += 1
        code, _ = d.post("/v1/look", {"instruction": "Look at the red cup."})
        counts["looks_ok"] += code == 200
    counts["moves"] += 1
    code, _ = d.post("/v1/move", move)
    counts["moves_ok"] += code == 200


def await_notice(d: Daemon, counts: dict) -> float:
    """Seconds until /healthz says 503 (0.0 when it never did within 10 s), counted against 2 s."""
    try:
        noticed = d.wait_health(503, 10)
    except TimeoutError:
        return 0.0
    counts["noticed_within_2_s"] += noticed <= 2.0
    return noticed


def kill_mid_move(d: Daemon, rng: random.Random, fault: str) -> None:
    """SIGKILL or SIGTERM (`fault`) the daemon during a far move, then start it again."""
    mover = threading.Thread(target=d.post, args=("/v1/move", {"pan_deg": rng.choice([-160, 160])}))
    mover.start()
    time.sleep(rng.uniform(0.3, 1.5))
    d.signal(signal.SIGKILL if fault == "sigkill" else signal.SIGTERM)
    mover.join()
    d.start()


def count_recovery(counts: dict, worst: dict, fault: str, took: float, bound: float, digits: int) -> None:
    counts["recoveries"] += 1
    counts["late_recoveries"] += took > bound
    worst[fault] = round(max(worst.get(fault, 0.0), took), digits)


def events(d: Daemon) -> list[str]:
    return [e["event"] for e in d.get("/v1/status")[1].get("link", {}).get("events", [])]


def first_start(peer: Peer, d: Daemon, bound_s: float) -> dict:
    """Start the daemon on a board that needs homing; record /healthz during it."""
    d.start()
    t0, seen = time.monotonic(), []
    while time.monotonic() - t0 < bound_s:
        code, body = d.get("/healthz", 2.0)
        seen.append((round(time.monotonic() - t0, 1), code, body.get("reason"), body.get("progress")))
        if code == 200:
            break
        time.sleep(0.5)
    homing = [s for s in seen if s[2] == "homing"]
    found = re.search(r"event=homed ms=([\d.]+)", d.log_text())
    return {"ready_s": seen[-1][0], "homing_s": round(float(found.group(1)) / 1000, 1) if found else None,
            "first_answer_s": next((s[0] for s in seen if s[1]), None),
            "homing_503_seen": len(homing), "last_progress": homing[-1][3] if homing else None}


def scenario_idle_pull(peer: Peer, d: Daemon) -> dict:
    peer.unplug()
    lost_s = d.wait_health(503, 10)
    time.sleep(2.0)
    peer.plug()
    back_s = d.wait_health(200, 90)
    return {"503_after_s": round(lost_s, 2), "healthy_after_replug_s": round(back_s, 1),
            "proof_kept": "homing_proof_kept" in events(d)}


def scenario_board_hangs(peer: Peer, d: Daemon) -> dict:
    """The board stops answering with the port still there (SIGSTOP), then runs on (SIGCONT)."""
    pid, kept_before = peer.firmware_pid(), events(d).count("homing_proof_kept")
    os.kill(pid, signal.SIGSTOP)
    try:
        lost_s = d.wait_health(503, 10)
        reason = d.get("/healthz")[1].get("reason", "")
    finally:
        os.kill(pid, signal.SIGCONT)
    back_s = d.wait_health(200, 90)
    return {"503_after_s": round(lost_s, 2), "reason_no_answer": "no answer" in reason,
            "healthy_after_resume_s": round(back_s, 1),
            "proof_kept": events(d).count("homing_proof_kept") > kept_before}


def scenario_power_cycle(peer: Peer, d: Daemon, homing_s: float) -> dict:
    peer.unplug()
    lost_s = d.wait_health(503, 10)
    peer.power_off()
    peer.power_on()
    peer.plug()
    back_s = d.wait_health(200, homing_s + 120)
    ev = events(d)
    # the simulator runs slower on a loaded host (its clock slips): judge by this cycle's own time too
    cycles = re.findall(r"event=homed ms=([\d.]+)", d.log_text())
    this_cycle = float(cycles[-1]) / 1000 if cycles else homing_s
    return {"503_after_s": round(lost_s, 2), "healthy_homed_after_s": round(back_s, 1),
            "this_homing_s": round(this_cycle, 1), "beyond_homing_s": round(back_s - this_cycle, 1),
            "within_own_cycle_plus_10_s": back_s <= this_cycle + 10,
            "within_start_up_cycle_plus_10_s": back_s <= homing_s + 10,
            "rehomed": "homed" in ev and ev.index("homed") > ev.index("mount_reconnected")}


def scenario_start_while_moving(peer: Peer, d: Daemon) -> dict:
    d.signal(signal.SIGTERM)
    raw_lines(peer.port, ["G53 G0 X-100"])  # another program: a 100-degree pan, then it closes the port
    t0 = time.monotonic()
    d.start()
    up_s = d.wait_health(200, 180)
    waited = "waited_for_board" in d.log_text()
    return {"daemon_ready_after_s": round(time.monotonic() - t0, 1), "said_it_waited": waited,
            "wait_s": round(up_s, 1), "start_failed": "start_failed" in d.log_text()}


def scenario_backoff_jog(peer: Peer, d: Daemon) -> dict:
    """A killed process's back-off jog still runs with $20=0 and its journal says to restore $20=1."""
    d.signal(signal.SIGTERM)
    journal = d.work / "state" / "grbl-motion.json"
    raw_lines(peer.port, ["$20=0", "$J=G53 X-60 F300"])  # 60 units at 300/min: ~12 s of jog
    data = json.loads(journal.read_text()) if journal.exists() else {}
    for entry in data.values() if isinstance(data, dict) else ():
        if isinstance(entry, dict):
            entry["restore"] = {"20": 1.0}
    if data:
        journal.write_text(json.dumps(data))
    d.start()
    up_s = d.wait_health(200, 180)
    d.signal(signal.SIGTERM)
    settings = raw_lines(peer.port, ["$$"])
    restored = "$20=1" in settings
    d.start()
    d.wait_health(200, 180)
    return {"journal_had_entry": bool(data), "ready_after_s": round(up_s, 1), "$20_restored": restored}


def _cli_sampling(peer: Peer, d: Daemon, args: list[str], kill_after_s: float | None = None,
                  ) -> tuple[int, str, float]:
    """Run `eyevla-edge ARGS --port PORT` (the daemon's state directory: its journal and proof) while
    sampling the simulator's pan position; SIGKILL it after `kill_after_s`. (rc, output, lowest X)."""
    env = {**os.environ, "STATE_DIRECTORY": str(d.work / "state")}
    command = ["nice", "-n", "19", sys.executable, "-m", "edge.cli", *args, "--port", peer.port]
    proc = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    t0, lowest = time.monotonic(), peer.mechanics()[0]
    while proc.poll() is None and time.monotonic() - t0 < 600:
        lowest = min(lowest, peer.mechanics()[0])
        if kill_after_s is not None and time.monotonic() - t0 >= kill_after_s:
            proc.kill()
        time.sleep(0.2)
    out = proc.communicate()[0].decode(errors="replace")
    return proc.returncode, out, min(lowest, peer.mechanics()[0])


def scenario_switch_loop(peer: Peer, d: Daemon, rng: random.Random, rounds: int = 3) -> dict:
    """On hard limits, `rounds` times: `move --home` into the far switch (ALARM:1), a `home` SIGKILLed as it
    backs off or homes, a new `home` (`waited_for_cycle`: for the killed one's `$H`; `alarm_6`: a reset cut
    it short); then the daemon. No creep (no `$H` on the far switch drives the axis lower); $21=1 after."""
    d.signal(signal.SIGTERM)
    rows = []
    for _ in range(rounds):
        rc, out, low_trip = _cli_sampling(peer, d, ["move", "--home", "--pan", str(SWITCH_TRIP_PAN)])
        x_trip, pins = peer.mechanics()
        kill_after = rng.uniform(1.5, 4.0)
        _, _, low_killed = _cli_sampling(peer, d, ["home"], kill_after_s=kill_after)
        t0 = time.monotonic()
        rc_home, out_home, low_home = _cli_sampling(peer, d, ["home"])
        (d.work / f"home-round{len(rows) + 1}.txt").write_text(out_home)  # what the new `home` said
        settings = raw_lines(peer.port, ["$$"])
        rows.append({"trip_alarm_1": rc != 0 and "ALARM:1" in out, "stopped_at_x": x_trip, "pins": pins,
                     "killed_after_s": round(kill_after, 1), "new_home_rc": rc_home, "waited_for_cycle":
                     "homing cycle a stopped process" in out_home, "alarm_6": "ALARM:6 (" in out_home,
                     "new_home_s": round(time.monotonic() - t0, 1), "alarm_8": "ALARM:8" in out + out_home,
                     "lowest_x": min(low_trip, low_killed, low_home), "x_after": peer.mechanics()[0],
                     "$21=1": "$21=1" in settings, **({"home_output": out_home[-300:]} if rc_home else {})})
    d.start()
    d.wait_health(200, 300)
    lows = [r["lowest_x"] for r in rows]
    return {"rounds": rows, "all_homed": all(r["new_home_rc"] == 0 for r in rows),
            "lowest_x_each_round": lows, "creep": max(lows) - min(lows) > 0.01}


def trip_switch(peer: Peer, d: Daemon, mon: Monitor) -> dict:
    """A move beyond the far pan switch (`--switch-faults` puts it at -165, inside the soft limits, with
    hard limits on): the daemon must report the ALARM, refuse the next move with a fix, and recover by
    the homing its fix names (POST /v1/home: a back-off from the switch, then the cycle)."""
    lost_before, t_move = d.log_text().count("event=mount_lost"), time.monotonic()
    code, body = d.post("/v1/move", {"pan_deg": SWITCH_TRIP_PAN})
    t0 = time.monotonic()  # recovery counts from the alarm's answer
    mount, (x, pins) = d.get("/v1/status")[1].get("mount") or {}, peer.mechanics()
    refused, why = d.post("/v1/move", {"pan_deg": 0.0})
    mon.homing_requested, t_home = True, time.monotonic()
    try:
        homed, _ = d.post("/v1/home", {}, timeout=300)
    finally:
        mon.homing_requested = False
    home_s, (x_after, _), message = time.monotonic() - t_home, peer.mechanics(), body.get("message", "")
    alarm = code == 502 and body.get("error") == "alarm" and "ALARM:1" in message
    return {"alarm_502": alarm, "silent_lock": "no status reply" in message, "move_s": t0 - t_move,
            "link_lost": d.log_text().count("event=mount_lost") > lost_before,  # issue 32's last round
            "status_alarm": mount.get("state") == "Alarm" or "ALARM" in str(mount.get("alarm")),
            "stopped_at_x": x, "pins": pins,
            "next_move_refused_with_fix": refused == 409 and "/v1/home" in why.get("fix", ""),
            "home_200": homed == 200, "x_after_home": x_after, "home_s": home_s,
            "after_alarm_s": time.monotonic() - t0}


def soak(peer: Peer, d: Daemon, n: int, rng: random.Random, ready_s: float, switch: bool = False,
         only: list[str] | None = None) -> dict:
    """`n` random faults between looks and moves; after each, the daemon must notice (cable, reset:
    /healthz 503 within 2 s) and be healthy again within its bound: cable 10 s; reset this re-homing's
    own time + 10 s; SIGKILL/SIGTERM the first start-up's time + 10 s (a new process, no homing when the
    proof holds); `switch` (with --switch-faults): a tripped far switch, reported as an ALARM and
    recovered by POST /v1/home (from the alarm's answer: healthy within that request's time + 10 s)."""
    kinds = ["cable", "reset", "sigkill", "sigterm"] + (["switch"] if switch else [])
    kinds = [k for k in kinds if k in only] if only else kinds
    counts = {k: 0 for k in ("looks", "looks_ok", "moves", "moves_ok", *kinds,
                             "noticed_within_2_s", "recoveries", "late_recoveries", "failed_recoveries")}
    counts.update({f"switch_{k}": 0 for k in ("alarm_reported", "move_refused_with_fix", "rehomed",
                                              "silent_lock", "link_lost")} if switch else {})
    trip_x, trip_answer_s = [], []  # where each trip stopped, when its move answered (from its start)
    worst: dict[str, float] = {}
    worst_notice = 0.0
    mon = Monitor(d)
    mon.start()
    try:
        for _ in range(n):
            send_traffic(d, counts, {"pan_deg": rng.uniform(-150, 150), "tilt_deg": rng.uniform(-40, 40)})
            fault = rng.choice(kinds)
            counts[fault] += 1
            if fault == "switch":
                trip = trip_switch(peer, d, mon)
                counts["switch_alarm_reported"] += trip["alarm_502"] and trip["status_alarm"]
                for key, field in (("move_refused_with_fix", "next_move_refused_with_fix"),
                                   ("rehomed", "home_200"), ("silent_lock",) * 2, ("link_lost",) * 2):
                    counts[f"switch_{key}"] += trip[field]
                trip_x.append(trip["stopped_at_x"])
                trip_answer_s.append(round(trip["move_s"], 1))
            elif fault in ("cable", "reset"):
                peer.unplug()
                worst_notice = max(worst_notice, await_notice(d, counts))
                if fault == "cable":
                    time.sleep(rng.uniform(0.5, 3.0))
                else:
                    peer.power_off()
                    peer.power_on()
                peer.plug()
            else:
                kill_mid_move(d, rng, fault)
            try:  # healthy and homed: a 'ready' daemon with unhomed axes has not recovered
                took = wait_for(lambda: d.health() == 200 and homed(d), ready_s + 180, "healthy and homed")
            except TimeoutError:
                counts["failed_recoveries"] += 1
                continue
            if fault == "reset":
                cycles = homing_seconds(d)
                bound = (cycles[-1] if cycles else ready_s) + 10
            elif fault == "switch":  # a full cycle from the far side: bound by that cycle, as a reset
                took, bound = trip["after_alarm_s"] + took, trip["home_s"] + 10
            else:
                bound = 10.0 if fault == "cable" else ready_s + 10
            count_recovery(counts, worst, fault, took, bound, digits=1)
    finally:
        mon.running = False
        mon.join()
    return {**counts, "worst_notice_s": round(worst_notice, 2), "worst_recovery_s": worst,
            **({"switch_stopped_at_x": trip_x, "switch_move_answered_s": trip_answer_s} if switch else {}),
            "status_samples": mon.samples, "outside_limits": mon.outside,
            "moves_while_unhomed": mon.unhomed_moves, "notes": mon.notes[:5]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--exe", default=os.environ.get("GRBL_PEER_EXE", DEFAULT_EXE))
    ap.add_argument("--soak", type=int, default=0, help="faults to inject after the scenarios")
    ap.add_argument("--fast-rates", action="store_true", help="faster $110-$122, $24, $25 than the factory's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-scenarios", action="store_true")
    ap.add_argument("--only", nargs="+", choices=["pull", "hang", "power", "moving", "jog", "switchloop"],
                    help="run these scenarios only")
    ap.add_argument("--soak-kinds", nargs="+", choices=["cable", "reset", "sigkill", "sigterm", "switch"],
                    help="draw the soak's faults from these kinds only")
    ap.add_argument("--switch-faults", action="store_true",
                    help=f"the far pan switch at {SWITCH_LAYOUT.split(',')[0]} (inside the soft limits) and "
                         "$21=1: the soak trips it, and the switchloop scenario runs")
    ap.add_argument("--capture", action="store_true", help="every byte to and from the board: capture.txt")
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # clean up the peer and the daemon
    if not os.access(args.exe, os.X_OK) or shutil.which("socat") is None:
        print(f"skipped: needs socat and the peer built at {args.exe} (../shared/peers/grbl/build.sh)")
        return 2
    work = Path(tempfile.mkdtemp(prefix="grbl-peer-link-"))
    (work / "state").mkdir()
    peer = Peer(args.exe, work, SWITCH_LAYOUT if args.switch_faults else "-178,180", args.capture)
    d = Daemon(peer, work, free_port())
    try:
        peer.power_on()
        peer.plug()
        settings = {**PEER_SETTINGS, **(FAST_RATES if args.fast_rates else {}),
                    **({21: 1} if args.switch_faults else {})}
        configure_board(peer.port, settings)
        peer.unplug()
        peer.power_off()  # power-up with $22=1: the alarm lock, as a board that must home
        peer.power_on()
        peer.plug()
        start = first_start(peer, d, 240)
        homing_s = start["homing_s"] or start["ready_s"]  # the cycle and the move to home_pose
        print(f"start-up homing: {start}", flush=True)
        scenarios = {
            "pull": ("idle cable pull", lambda: scenario_idle_pull(peer, d)),
            "hang": ("board stops answering", lambda: scenario_board_hangs(peer, d)),
            "power": ("power cycle", lambda: scenario_power_cycle(peer, d, homing_s)),
            "moving": ("start while another program's move runs",
                       lambda: scenario_start_while_moving(peer, d)),
            "jog": ("start while a killed process's back-off jog runs",
                    lambda: scenario_backoff_jog(peer, d)),
            "switchloop": ("far-switch trip, SIGKILL mid back-off, new home (x3)",
                           lambda: scenario_switch_loop(peer, d, random.Random(args.seed))),
        }
        default = [k for k in scenarios if k != "switchloop" or args.switch_faults]
        for name in [] if args.skip_scenarios else (args.only or default):
            title, run = scenarios[name]
            print(f"{title}: {run()}", flush=True)
        if args.soak:
            result = soak(peer, d, args.soak, random.Random(args.seed), start["ready_s"], args.switch_faults,
                          args.soak_kinds)
            print(f"soak ({args.soak} faults, seed {args.seed}): {result}")
    finally:
        d.signal(signal.SIGTERM)
        peer.close()
        print(f"logs in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
