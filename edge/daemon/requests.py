"""The daemon's request handlers, one method a kind: home, move, look (and the re-look around it).

A mixin of `Service` (edge.daemon.service), which owns the mount, the camera, the runtime, the queue
and the deadlines these handlers use; each runs on the service's worker thread only.
"""

from __future__ import annotations

import time
from typing import Any

from edge.daemon.errors import Aborted, BadRequest, DeadlineExceeded, NeedsHoming, NotFound, ServiceError
from edge.daemon.frames import decision_to_dict
from edge.daemon.job import Job
from edge.daemon.logs import log_event, ms_since, pose_text
from edge.daemon.looks import box_meets_criterion, look_sequence
from edge.daemon.record import LookToRecord
from firmware_bridge import Mount, MountTimeout, Pose
from firmware_bridge.presets import save_preset, store_of


class RequestHandlers:
    """`_home`, `_move` and `_looks` (a look, repeated up to `max_looks`), and what they share."""

    def _execute_move(self, job: Job, mount: Mount, relative: bool, pan: float | None,
                      tilt: float | None, zoom: float | None, clamp: bool) -> Any:
        """Send one move, fire an armed debug fault while it runs, wait for idle within the deadline."""
        if self._stopped():  # a /v1/stop or a shutdown that landed before anything was sent
            raise Aborted(f"request {job.id} was stopped before its move", fix="send the request again")
        _target, need = mount.planned_move(pan, tilt, zoom, relative=relative, clamp=clamp)
        self._cover(job, float(self._floored(need)), f"the move of request {job.id}")
        if relative:
            result = mount.move_by(pan or 0.0, tilt or 0.0, zoom or 0.0, clamp=clamp, wait=False)
        else:
            result = mount.move_to(pan, tilt, zoom, clamp=clamp, wait=False)
        job.moved = True
        fault, self._armed_fault = self._armed_fault, None
        if fault is not None and self._fault_injector is not None:
            log_event("fault_injected", fault=fault, id=job.id)
            self._fault_injector(mount, fault)
        try:
            timeout = self._move_timeout(job, result.deadline)
            with self.vouching(timeout):  # a long move (a slow pan) is progress, not a stuck loop
                pose = mount.wait_idle(timeout)
        except MountTimeout as exc:
            if job.remaining_s() <= 0:
                raise DeadlineExceeded(f"request {job.id} ran past its deadline while moving; the mount "
                                       f"was stopped", fix="raise deadline_s or move_timeout_s") from exc
            raise
        if self._stopped():
            raise Aborted(f"request {job.id} was stopped during its move", fix="send the request again")
        return result, pose

    def _continuous(self, job: Job) -> dict[str, Any]:
        """Start (or renew) a continuous move; answers at once, the mount's dead-man ends it."""
        mount = self._require_mount()
        p = job.params
        result = mount.continuous(p["pan"], p["tilt"], p["zoom"], timeout_s=p["timeout_s"])
        job.moved = any(p[a] for a in ("pan", "tilt", "zoom"))
        return {"heading_for": result.target.to_dict(), "timeout_s": p["timeout_s"],
                "active": mount.continuous_active}

    def _preset_save(self, job: Job) -> dict[str, Any]:
        mount = self._require_mount()
        pose = save_preset(mount, job.params["name"])
        log_event("preset_saved", name=job.params["name"], pose=pose_text(pose))
        return {"name": job.params["name"], "pose": pose.to_dict()}

    def _preset_goto(self, job: Job) -> dict[str, Any]:
        t0 = time.monotonic()
        mount = self._require_mount()
        pose = store_of(mount).all().get(job.params["name"])
        if pose is None:
            raise NotFound(f"no preset {job.params['name']!r}", fix="GET /v1/presets lists them")
        result, final = self._execute_move(job, mount, False, *pose.as_tuple(), clamp=True)
        return {"name": job.params["name"], "target": result.target.to_dict(),
                "clamped": list(result.clamped), "pose": final.to_dict(),
                "timings_ms": {"total": ms_since(t0)}}

    def presets(self) -> dict[str, Any]:
        """GET /v1/presets (any thread: it only reads the presets file)."""
        mount = self._require_mount()
        return {"presets": {name: pose.to_dict() for name, pose in sorted(store_of(mount).all().items())}}

    def delete_preset(self, name: str) -> dict[str, Any]:
        mount = self._require_mount()
        if not store_of(mount).delete(name):
            raise NotFound(f"no preset {name!r}", fix="GET /v1/presets lists them")
        log_event("preset_deleted", name=name)
        return {"deleted": name}

    def _settle(self) -> None:
        if self.config.settle_ms > 0:
            time.sleep(self.config.settle_ms / 1000)

    def _home(self, job: Job) -> dict[str, Any]:
        t0 = time.monotonic()
        reopened = False
        mount = self._mount
        if mount is None:
            mount = self.open_mount()
            reopened = True
        axes = job.params.get("axes")
        timeout = self._extend(job, self._floored(mount.homing_deadline(axes)))
        with self.vouching(timeout):  # a homing cycle may take minutes at slow rates
            pose = mount.home(axes, timeout=timeout)
        if all(mount.homed.values()):
            self._check(job, "the move to home_pose")
            target = mount.limits.clamp(Pose(*self.config.home_pose))
            self._extend(job, self._floored(mount.move_deadline(target, pose)))
            pose = self._to_home_pose(mount) or pose
            self.homing_succeeded()  # a daemon that waited for this (needs_home, lost) is ready again
        log_event("homed", id=job.id, reopened=reopened, pose=pose_text(pose))
        return {"homed": mount.homed, "pose": pose.to_dict(), "reopened": reopened,
                "timings_ms": {"total": ms_since(t0)}}

    def _move(self, job: Job) -> dict[str, Any]:
        t0 = time.monotonic()
        mount = self._require_mount()
        p = job.params
        result, pose = self._execute_move(job, mount, p["relative"], p.get("pan_deg"), p.get("tilt_deg"),
                                          p.get("zoom_units"), p.get("clamp", False))
        return {"target": result.target.to_dict(), "clamped": list(result.clamped), "pose": pose.to_dict(),
                "timings_ms": {"total": ms_since(t0)}}

    def _start_pose(self, job: Job, mount: Mount, start_pose: str) -> None:
        if start_pose == "current":
            return
        wide = (None, None, max(mount.limits.zoom.min, 0.0))  # widest zoom at the current pan/tilt
        target = self.config.home_pose if start_pose == "home" else wide
        if start_pose == "wide" and abs(mount.position().zoom_units - target[2]) < 1e-6:
            return
        self._execute_move(job, mount, False, *target, clamp=True)
        self._settle()

    def live_limits(self, mount: Mount) -> Any:
        """The relative moves the soft limits still allow from the current pose, as ActionLimits."""
        from edge.inference.grammar import ActionLimits

        pose = mount.position()
        lim = mount.limits
        outside = [f"{axis} {pose.value(axis):g} (limits [{lim.axis(axis).min:g}, {lim.axis(axis).max:g}])"
                   for axis in ("pan", "tilt", "zoom") if not lim.axis(axis).contains(pose.value(axis))]
        if outside:
            raise ServiceError(f"the mount is outside its soft limits: {', '.join(outside)}; no single "
                               f"action is safe from here", code="outside_limits", http_status=409,
                               fix="use start_pose 'home', or POST /v1/move to a pose inside the limits")
        zoom_lo = max(0.0, lim.zoom.min - pose.zoom_units)  # zoom only increases
        zoom_hi = max(zoom_lo, lim.zoom.max - pose.zoom_units)
        return ActionLimits(pan=(lim.pan.min - pose.pan_deg, lim.pan.max - pose.pan_deg),
                            tilt=(lim.tilt.min - pose.tilt_deg, lim.tilt.max - pose.tilt_deg),
                            zoom=(zoom_lo, zoom_hi))

    def _looks(self, job: Job) -> dict[str, Any]:
        """A look, repeated from the after-pose up to params["max_looks"] times (edge.daemon.looks)."""
        return look_sequence(job, self._look)

    def _look(self, job: Job) -> dict[str, Any]:
        p = job.params
        timings: dict[str, float] = {}
        t_all = time.monotonic()
        mount = self._require_mount()
        not_homed = [a for a, ok in mount.homed.items() if not ok]
        if not_homed and (p["execute"] or p["start_pose"] != "current"):
            raise NeedsHoming(f"axis {', '.join(not_homed)} is not homed (after an alarm, a reconnect or "
                              f"a power cycle)", fix="POST /v1/home, then send the look again")
        t = time.monotonic()
        self._start_pose(job, mount, p["start_pose"])
        timings["start_pose"] = ms_since(t)
        self._check(job, "the frame")
        t = time.monotonic()
        frame = self.grab()
        before_ns = time.time_ns()  # the recording's log time of this frame (edge.daemon.record)
        before_id = self.frames.put(frame)
        timings["frame"] = ms_since(t)
        start = mount.position()
        limits = self.live_limits(mount)
        self._check(job, "the decision")
        t = time.monotonic()
        try:
            with self.vouching(self.decision_allowance_s()):
                decision = self.runtime.decide(frame, p["instruction"], limits=limits,
                                               action_source=p["action_source"], camera=self.camera_model,
                                               pose=start.as_tuple())
        except ValueError as exc:  # the runtime names the input it cannot use
            raise BadRequest(f"the model cannot take this request: {exc}",
                             fix="change the instruction or the action_source") from exc
        timings["decide"] = ms_since(t)
        self.metrics.inc("eyevla_decisions_total", source=p["action_source"])
        action = decision.action
        out: dict[str, Any] = {
            "id": job.id,
            "instruction": p["instruction"],
            "decision": decision_to_dict(decision),
            "start_pose": start.to_dict(),
            "executed": False,
            "move": None,
            "before_frame_url": f"/v1/frame.jpg?id={before_id}",
        }
        # A re-look (edge.daemon.looks) stops without moving once the model's own box meets the criterion.
        if p["execute"] and not (p.get("stop_if_met") and box_meets_criterion(decision.bbox, frame)):
            self._check(job, "the move")
            t = time.monotonic()
            # clamp=True only absorbs float rounding: the grammar already kept the action in the limits.
            result, _pose = self._execute_move(job, mount, True, action.pan_deg, action.tilt_deg,
                                              action.zoom_units, clamp=True)
            self._settle()
            timings["move"] = ms_since(t)
            out["executed"] = True
            out["move"] = {"target": result.target.to_dict(), "clamped": list(result.clamped)}
            self._check(job, "the after-frame")
            t = time.monotonic()
            after = self.grab()
            after_ns = time.time_ns()
            timings["after_frame"] = ms_since(t)
            out["after_frame_url"] = f"/v1/frame.jpg?id={self.frames.put(after)}"
        final = mount.position()
        out["final_pose"] = final.to_dict()
        timings["total"] = ms_since(t_all)
        out["timings_ms"] = timings
        recorder = getattr(self, "recorder", None)  # `run --record`: edge.daemon.record.Recorder
        live = getattr(self, "live", None)  # `run --live`: edge.daemon.live.LivePublisher
        if recorder is not None or live is not None:  # queued only: their own threads encode it
            done = LookToRecord({**out}, frame, after if out["executed"] else None, limits, before_ns,
                                after_ns if out["executed"] else None, self.camera_model)
            if recorder is not None:
                out["look_id"] = recorder.submit(done)
            if live is not None:
                live.submit(done)
        self.metrics.observe("eyevla_look_seconds", timings["total"] / 1000)
        log_event("look_done", id=job.id, instruction=p["instruction"], source=p["action_source"],
                  pan=action.pan_deg, tilt=action.tilt_deg, zoom=action.zoom_units,
                  executed=out["executed"], ms=timings["total"], decide_ms=timings["decide"])
        return out

