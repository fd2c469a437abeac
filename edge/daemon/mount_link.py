"""The daemon's side of the mount link: the stage it is in, what changed, and getting the mount back.

A mixin of `Service` (edge.daemon.service). `firmware_bridge.watchdog.LinkWatchdog` reports a dead link
from its own thread (`_on_link_lost`: health 503 at once, a `mount_lost` event, the mount closed); the
worker thread, between requests, reopens it through the mount factory (the configured path, so a by-id
link that now points at a new device node works) with `Backoff` between failed attempts, and homes again
only where the homing proof is gone (the board was reset or power-cycled; `home_on_start = never` leaves
that to the user). Every change is an event: logged, counted in /metrics
(`eyevla_mount_events_total{event=...}`) and listed in /v1/status (`link.events`).

A re-homing that fails with the link up (a firmware alarm: a switch not found, a jammed axis) is not
a lost link: the board answers, but nothing can move. The daemon then says so (/healthz 503 with the
firmware's error, stage `homing_failed`) and tries the cycle again REHOME_ATTEMPTS times in all, with
a growing wait between (`Backoff`: REHOME_FIRST_S doubling): a reset that came with a glitch homes on
the next try. A fault that is still there after them is mechanical or wiring, and driving into it
again and again is what a robot must not do: stage `needs_home`, 503 until a `POST /v1/home`
succeeds (someone looked). The attempts count until a homing succeeds, across reconnects.

Stages: opening, homing, warming (start-up); ready; lost, reconnecting, rehoming, homing_failed,
needs_home; stopping.
"""

from __future__ import annotations

import collections
import os
import time
from typing import Any

from edge.daemon.logs import log_event, pose_text
from firmware_bridge import ConnectionLost, Mount, MountError
from firmware_bridge.watchdog import Backoff, LinkWatchdog

STARTING = ("opening", "homing", "warming")
HOMING_FAILED = ("homing_failed", "needs_home")  # connected, unhomed, 503 until a homing succeeds
EVENTS_KEPT = 20
# automatic re-homing cycles after a failed one (in all, until one succeeds), and the waits between
REHOME_ATTEMPTS = 3
REHOME_FIRST_S, REHOME_MAX_S = 5.0, 20.0


class MountLink:
    """Stage, events, the watchdog and the reconnect loop of a `Service`."""

    stage = "opening"
    _stage_since = 0.0
    _homing_expected_s: float | None = None

    def _init_link(self) -> None:
        self.events: collections.deque[dict[str, Any]] = collections.deque(maxlen=EVENTS_KEPT)
        self._backoff = Backoff()
        self._next_attempt = 0.0
        self._reconnect_attempts = 0
        self._rehome_backoff = Backoff(REHOME_FIRST_S, REHOME_MAX_S)
        self._rehome_failures = 0  # failed re-homings since the last homing that succeeded
        self._rehome_at: float | None = None  # when the next automatic attempt is due (homing_failed)
        self._rehome_error: str | None = None
        self._stage_since = time.monotonic()
        self.watchdog = LinkWatchdog(lambda: self._mount, self._on_link_lost)
        self.metrics._help.update({
            "eyevla_mount_events_total": "Mount link changes, by event (mount_lost, mount_reconnected, ...).",
            "eyevla_mount_connected": "1 while the mount's link is up.",
            "eyevla_mount_homed": "1 while every axis is homed."})

    # ---- events and stage ------------------------------------------------------------------------
    def link_event(self, event: str, level: str = "info", **fields: Any) -> None:
        """Log `event`, count it, keep it for /v1/status."""
        log_event(event, level=level, **fields)
        self.metrics.inc("eyevla_mount_events_total", event=event)
        self.events.append({"event": event, "time": round(time.time(), 3), **fields})

    def set_stage(self, stage: str, expected_s: float | None = None) -> None:
        """Enter `stage`; `expected_s`: how long it should take (homing), for /healthz's progress."""
        self.stage, self._stage_since, self._homing_expected_s = stage, time.monotonic(), expected_s
        self.update_link_gauges()

    def update_link_gauges(self) -> None:
        """/metrics' eyevla_mount_connected and eyevla_mount_homed, as they are now."""
        mount = self._mount
        self.metrics.set_gauge("eyevla_mount_connected", 0 if mount is None else 1)
        homed = mount is not None and all(mount.homed.values())
        self.metrics.set_gauge("eyevla_mount_homed", 1 if homed else 0)

    def _progress(self) -> dict[str, Any]:
        elapsed = time.monotonic() - self._stage_since
        out: dict[str, Any] = {"stage": self.stage, "elapsed_s": round(elapsed, 1)}
        if self._homing_expected_s:
            out["deadline_s"] = round(self._homing_expected_s, 1)
            out["fraction"] = round(min(elapsed / self._homing_expected_s, 0.99), 2)
        return out

    def link_status(self) -> dict[str, Any]:
        """The `link` section of /v1/status: stage, its progress, reconnect attempts, the failed
        re-homing (when the stage is homing_failed or needs_home), recent events."""
        out = {**self._progress(), "connected": self._mount is not None,
               "reconnect_attempts": self._reconnect_attempts, "events": list(self.events)}
        if self.stage in HOMING_FAILED:
            out["homing_failed"] = self._rehome_state()
        return out

    def _rehome_state(self) -> dict[str, Any]:
        retry = None if self._rehome_at is None else round(max(self._rehome_at - time.monotonic(), 0.0), 1)
        return {"error": self._rehome_error, "attempts": self._rehome_failures,
                "max_attempts": REHOME_ATTEMPTS, "retry_in_s": retry}

    def health(self) -> dict[str, Any]:
        """/healthz's body: ok only when the loop runs, the mount is connected and no homing runs."""
        loop_ok, reason = self.healthy()
        connected = self._mount is not None
        body: dict[str, Any] = {"ok": False, "loop_ok": loop_ok, "mount_connected": connected}
        if self.stage in STARTING or self.stage == "rehoming":
            body.update(reason="homing" if self.stage in ("homing", "rehoming") else self.stage,
                        progress=self._progress(),
                        fix="wait: the daemon is starting (GET /v1/status shows the stage)"
                            if self.stage in STARTING else "wait: homing again after the board was reset")
            body["loop_ok"] = self.stage not in STARTING and loop_ok
            return body
        if loop_ok and connected and self.stage in HOMING_FAILED:
            state = self._rehome_state()
            retry = state["retry_in_s"]
            body.update(reason=f"homing failed: {self._rehome_error}", homing_failed=state,
                        fix=(f"the daemon homes again in {retry:g} s (attempt {state['attempts'] + 1} of "
                             f"{REHOME_ATTEMPTS}); POST /v1/home tries at once" if retry is not None else
                             f"{REHOME_ATTEMPTS} homing cycles failed: check the limit switches, their "
                             "wiring and that nothing blocks an axis, then POST /v1/home"))
            return body
        if loop_ok and not connected:
            body.update(reason=f"the mount is disconnected ({self._mount_lost or 'lost'})",
                        fix="the daemon reconnects by itself when the mount is back on its port "
                            f"({self._reconnect_attempts} attempts so far): check the cable and the "
                            "power; POST /v1/home retries at once")
            return body
        body["ok"], body["reason"] = loop_ok and connected, reason
        if not body["ok"]:
            body["fix"] = "restart the daemon (systemctl restart eyevla-edge); see its log"
        return body

    # ---- losing the link -------------------------------------------------------------------------
    def _on_link_lost(self, mount: Mount, reason: str) -> None:
        """The watchdog's report (its thread): mark the mount lost unless it was replaced meanwhile."""
        if mount is self._mount:
            self._mark_lost(reason)

    # ---- getting it back (the worker thread, between requests) -----------------------------------
    def _reconnect_if_due(self) -> None:
        """A reconnect attempt when the mount is lost and the backoff allows; home where the proof is gone."""
        if self._mount is not None or not self.config.reconnect or self._closing.is_set():
            return
        now = time.monotonic()
        if now < self._next_attempt:
            return
        port = self.config.port or ""
        if port.startswith("/") and not os.path.exists(port):
            self._next_attempt = now + 0.25  # nothing to open yet: look again soon, no backoff spent
            return
        self.set_stage("reconnecting")
        self._reconnect_attempts += 1
        try:
            mount = self.open_mount()
        except Exception as exc:  # MountUnavailable and anything a factory raises: try again later
            delay = self._backoff.next_delay_s()
            self._next_attempt = time.monotonic() + delay
            self.link_event("reconnect_failed", level="warning", attempt=self._reconnect_attempts,
                            retry_in_s=delay, error=str(exc))
            self.set_stage("lost")
            return
        self._backoff.reset()
        homed = all(mount.homed.values())
        self.link_event("mount_reconnected", port=mount.port, attempt=self._reconnect_attempts, homed=homed)
        self._reconnect_attempts = 0
        if homed:
            self.link_event("homing_proof_kept", port=mount.port, why=mount.reference_note)
        elif self.config.home_on_start != "never":
            if self._rehome_failures >= REHOME_ATTEMPTS:  # no more automatic cycles: a person must look
                self._rehome_at = None
                self.set_stage("needs_home")
                return
            self._rehome(mount)
            return
        self.set_stage("ready")

    def _rehome_if_due(self) -> None:
        """The next automatic attempt after a failed re-homing, when its wait is over."""
        mount = self._mount
        if (mount is None or self.stage != "homing_failed" or self._rehome_at is None
                or time.monotonic() < self._rehome_at or self._closing.is_set()):
            return
        self._rehome(mount)

    def homing_succeeded(self) -> None:
        """A homing of every axis succeeded (here or by POST /v1/home): the failures are forgotten and a
        daemon that waited for it (homing_failed, needs_home; lost, when `home` reopened) is ready."""
        self._rehome_failures, self._rehome_at, self._rehome_error = 0, None, None
        self._rehome_backoff.reset()
        if self.stage in (*HOMING_FAILED, "lost", "reconnecting", "rehoming"):
            self.set_stage("ready")

    def _rehome(self, mount: Mount) -> None:
        """One re-homing cycle; the stage after it: ready, lost (the link went), homing_failed/needs_home."""
        self.set_stage("rehoming", float(mount.homing_deadline()))
        self._rehome_at = None
        self.link_event("homing", reason="reconnect: the homing proof is gone (the board was reset or "
                                         "power-cycled)" if not self._rehome_failures else
                                         f"retry {self._rehome_failures + 1} of {REHOME_ATTEMPTS} after a "
                                         "failed homing")
        t0 = time.monotonic()
        try:
            deadline = self._floored(mount.homing_deadline())
            with self.vouching(deadline):
                pose = mount.home(timeout=deadline)
            pose = self._to_home_pose(mount) or pose
        except ConnectionLost as exc:  # the link failed under the cycle: lost again, the loop retries
            self.link_event("rehome_failed", level="error", error=str(exc), link_lost=True)
            if self._mount is mount:
                self._mark_lost(str(exc))
            else:
                self.set_stage("lost")
            return
        except MountError as exc:  # the board answers but cannot home: not healthy, retried (bounded)
            self._rehome_failed(mount, exc)
            return
        self.link_event("homed", ms=(time.monotonic() - t0) * 1000, pose=pose_text(pose), reason="reconnect")
        if self._mount is mount:  # else lost right after the cycle: the stage stays lost
            self.homing_succeeded()

    def _rehome_failed(self, mount: Mount, exc: MountError) -> None:
        self._rehome_failures += 1
        self._rehome_error = str(exc)
        retry_in = None
        if self._rehome_failures < REHOME_ATTEMPTS:
            retry_in = self._rehome_backoff.next_delay_s()
            self._rehome_at = time.monotonic() + retry_in
        self.link_event("rehome_failed", level="error", error=str(exc), link_lost=False,
                        attempt=self._rehome_failures, retry_in_s=retry_in)
        if self._mount is not mount:  # lost meanwhile (the watchdog): the reconnect comes first
            return
        if retry_in is None:
            self.link_event("needs_home", level="error", attempts=self._rehome_failures,
                            fix="check the limit switches and the axes, then POST /v1/home")
        self.set_stage("homing_failed" if retry_in is not None else "needs_home")
