"""The daemon's side of the mount link: the stage it is in, what changed, and getting the mount back.

A mixin of `Service` (edge.daemon.service). `firmware_bridge.watchdog.LinkWatchdog` reports a dead link
from its own thread (`_on_link_lost`: health 503 at once, a `mount_lost` event, the mount closed); the
worker thread, between requests, reopens it through the mount factory (the configured path, so a by-id
link that now points at a new device node works) with `Backoff` between failed attempts, and homes again
only where the homing proof is gone (the board was reset or power-cycled; `home_on_start = never` leaves
that to the user). Every change is an event: logged, counted in /metrics
(`eyevla_mount_events_total{event=...}`) and listed in /v1/status (`link.events`).

Stages: opening, homing, warming (start-up); ready; lost, reconnecting, rehoming; stopping.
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
EVENTS_KEPT = 20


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
        """The `link` section of /v1/status: stage, its progress, reconnect attempts, recent events."""
        return {**self._progress(), "connected": self._mount is not None,
                "reconnect_attempts": self._reconnect_attempts, "events": list(self.events)}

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
            self._rehome(mount)
        self.set_stage("ready" if self._mount is mount else "lost")  # lost again while re-homing

    def _rehome(self, mount: Mount) -> None:
        self.set_stage("rehoming", float(mount.homing_deadline()))
        self.link_event("homing", reason="reconnect: the homing proof is gone (the board was reset or "
                                         "power-cycled)")
        t0 = time.monotonic()
        try:
            deadline = self._floored(mount.homing_deadline())
            with self.vouching(deadline):
                pose = mount.home(timeout=deadline)
            pose = self._to_home_pose(mount) or pose
        except ConnectionLost as exc:  # the link failed under the cycle: lost again, the loop retries
            self.link_event("rehome_failed", level="error", error=str(exc))
            if self._mount is mount:
                self._mark_lost(str(exc))
            return
        except MountError as exc:
            self.link_event("rehome_failed", level="error", error=str(exc))
            return
        self.link_event("homed", ms=(time.monotonic() - t0) * 1000, pose=pose_text(pose), reason="reconnect")
