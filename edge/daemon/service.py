"""The daemon loop: one mount, one camera, one model; requests serialised through a bounded queue.

A look: bring the mount to the start pose, grab a fresh frame, decide with the live limits (what the
soft limits still allow from the current pose), move, wait until idle and settled, grab the after-
frame, answer. A full queue answers `Busy` at once; every request has a deadline. Any failure answers
the caller with a `ServiceError` that says what happened and what to do, and leaves the mount stopped;
after an alarm the next request says "home first". A lost link is noticed by the link watchdog while
nothing runs, and the worker reconnects (and re-homes where the proof is gone) by itself
(`edge.daemon.mount_link`); `home` reopens a lost link at once.

Only the worker thread commands motion (look, home, move). `stop_motion`, `status` and the frame
store may be used from any thread. The worker's loop is what vouches for the daemon to systemd: it
pings the watchdog between requests and between the stages of one.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from edge.daemon.config import EdgeConfig
from edge.daemon.errors import (
    Aborted,
    Busy,
    DeadlineExceeded,
    MountUnavailable,
    ServiceError,
    ShuttingDown,
    service_error_from,
)
from edge.daemon.frames import FrameStore
from edge.daemon.job import Job
from edge.daemon.logs import Metrics, log_event, pose_text
from edge.daemon.looks import default_max_looks
from edge.daemon.mount_link import STARTING, MountLink
from edge.daemon.requests import RequestHandlers
from edge.daemon.sdnotify import Notifier
from firmware_bridge import (
    ConnectionLost,
    Deadline,
    FirmwareAlarm,
    Mount,
    MountError,
    MountState,
    MountStatus,
    Pose,
)

FrameGrabber = Callable[[], np.ndarray]

# A decision may take this many times the warm-up decision before the daemon counts it as stuck: a
# look's deadline grows by that much (a 7B model on a Jetson decides in a minute, not in 30 s), and
# the watchdog is pinged for that long while the decision runs.
DECISION_MARGIN = 2.0


class Service(MountLink, RequestHandlers):
    """The daemon: owns the mount (reopened through `mount_factory` after a lost link), the frame
    grabber and the runtime, and serves requests one at a time on its worker thread.

    runtime: an object with `decide(frame_bgr, instruction, limits=, action_source=, camera=)`
    (edge.inference.runtime.Runtime). grab_frame: returns a fresh BGR frame taken after the call began.
    """

    def __init__(self, config: EdgeConfig, mount_factory: Callable[[], Mount], grab_frame: FrameGrabber,
                 runtime: Any, *, camera_model: Any = None, notifier: Notifier | None = None,
                 metrics: Metrics | None = None, fault_injector: Callable[[Mount, str], None] | None = None):
        self.config = config
        self._mount_factory = mount_factory
        self._grab_frame = grab_frame
        self.runtime = runtime
        self.camera_model = camera_model
        self.notifier = notifier or Notifier(env={})
        self.metrics = metrics or Metrics()
        self.frames = FrameStore(keep=config.frames_kept)
        self._fault_injector = fault_injector
        self._armed_fault: str | None = None
        self._queue: queue.Queue[Job | None] = queue.Queue(maxsize=config.queue_size)
        self._ids = itertools.count(1)
        self._abort = threading.Event()
        self._closing = threading.Event()
        self._worker: threading.Thread | None = None
        self._current: Job | None = None
        self._last_beat = time.monotonic()
        self._mount: Mount | None = None
        self._mount_lost: str | None = "not opened yet"
        self._mount_lock = threading.Lock()
        self._last_error: str | None = None
        self._grab_lock = threading.Lock()  # camera objects need not be thread-safe
        self.decision_s: float | None = None  # how long the warm-up decision took
        bundle_path = getattr(getattr(runtime, "bundle", None), "path", None)
        # a look's max_looks when its request names none, and why (the measured figures, or the setting)
        self.max_looks_default, self.max_looks_why = default_max_looks(
            config.max_looks, None if bundle_path is None else bundle_path / "manifest.json")
        self.stage = "created"
        self._init_link()

    # ------------------------------------------------------------------ mount handle
    @property
    def mount(self) -> Mount | None:
        """The open mount, or None while the link is lost (until `home` reopens it)."""
        return self._mount

    def open_mount(self) -> Mount:
        """Open (or reopen) the mount through the factory."""
        with self._mount_lock:
            old, self._mount = self._mount, None
        if old is not None:
            _quietly(old.close)
        try:
            mount = self._mount_factory()
        except MountError as exc:
            self._mount_lost = str(exc)
            raise MountUnavailable(f"cannot open the mount: {exc}",
                                   fix="check the cable and the --port setting, then POST /v1/home") from exc
        mount.home_pose = Pose(*self.config.home_pose)  # where every homing ends (inside the limits)
        with self._mount_lock:
            self._mount = mount
            self._mount_lost = None
        return mount

    def _require_mount(self) -> Mount:
        mount = self._mount
        if mount is None:
            fix = ("the daemon reconnects by itself once the mount is back on its port: check the cable "
                   "and the power (GET /healthz); POST /v1/home retries at once" if self.config.reconnect
                   else "reconnect it, then POST /v1/home to reopen and home")
            raise MountUnavailable(f"the mount is not connected ({self._mount_lost})", fix=fix)
        return mount

    def grab(self) -> np.ndarray:
        """A fresh frame from the camera (serialised: API threads and the worker share it)."""
        from edge.frames import CameraError

        with self._grab_lock:
            try:
                return self._grab_frame()
            except CameraError as exc:
                raise ServiceError(f"camera: {exc}", code="camera", http_status=503,
                                   fix="check the camera (cable, URL, --camera); GET /v1/frame.jpg to test"
                                   ) from exc

    def snapshot_jpeg(self) -> bytes:
        """Grab a frame now, keep it in the frame store, return its JPEG bytes."""
        data = self.frames.get(self.frames.put(self.grab()))
        assert data is not None
        return data

    def pose_tuple(self) -> tuple[float, float, float]:
        """(pan_deg, tilt_deg, zoom_units) as the firmware reports it; for a virtual camera."""
        return self._require_mount().position().as_tuple()

    # ------------------------------------------------------------------ lifecycle
    def start(self, home: str = "auto", warm: bool = True) -> None:
        """Open the mount, home it (home = auto: when not homed; always; never), warm the model with
        one decision, start the worker. Raises ServiceError/MountError when start-up fails."""
        self.notifier.status("opening the mount")
        self.set_stage("opening")
        mount = self._mount or self.open_mount()
        log_event("mount_open", port=mount.port, homed=all(mount.homed.values()))
        for note, seconds in getattr(mount, "busy_waits", ()):  # a board found still moving
            self.link_event("waited_for_board", level="warning", port=mount.port, s=round(seconds, 1),
                            message=note)
        self.watchdog.start()
        if home == "always" or (home == "auto" and not all(mount.homed.values())):
            self.notifier.status("homing")
            deadline = self._floored(mount.homing_deadline())
            self.set_stage("homing", float(deadline))
            log_event("homing", reason="start-up", homed=dict(mount.homed))
            t0 = time.monotonic()
            # the homing and the move to home_pose may outlast TimeoutStartSec: ask systemd for them
            self.notifier.extend_timeout(float(deadline) + EXTEND_SLACK_S, "homing")
            pose = mount.home(timeout=deadline)
            log_event("homed", ms=(time.monotonic() - t0) * 1000, pose=pose_text(pose))
            self._to_home_pose(mount)
        if warm:
            self.set_stage("warming")
            self.notifier.status("warming the model")
            t0 = time.monotonic()
            frame = self.grab()
            self.runtime.decide(frame, "Look at the object in the centre.", limits=None)
            self.decision_s = time.monotonic() - t0
            log_event("model_warm", ms=self.decision_s * 1000,
                      look_deadline_s=self.config.deadline_s + self.decision_allowance_s())
        self._worker = threading.Thread(target=self._run, name="eyevla-service", daemon=True)
        self._worker.start()
        self.set_stage("ready")

    def shutdown(self, park: bool | None = None) -> None:
        """Stop taking requests, abort the current one (the mount decelerates), answer the queued
        ones with ShuttingDown, park (config.park unless given) and close the mount. Idempotent."""
        if self._closing.is_set():
            return
        self._closing.set()
        self.set_stage("stopping")
        self.watchdog.close()
        self.notifier.stopping("stopping")
        self._abort.set()
        if self._current is not None and self._mount is not None:
            _quietly(self._mount.stop)
        self._drain(ShuttingDown("the daemon is shutting down", fix="retry when it is back"))
        worker_busy = False
        if self._worker is not None:
            self.notifier.extend_timeout(self._current_budget_s() + EXTEND_SLACK_S, "stopping")
            with contextlib.suppress(queue.Full):  # it polls _closing anyway; the sentinel only wakes it
                self._queue.put_nowait(None)
            self._worker.join(timeout=self._current_budget_s() + 5)
            worker_busy = self._worker.is_alive()
        # A request queued in the instant between the first drain and the worker's exit.
        self._drain(ShuttingDown("the daemon is shutting down", fix="retry when it is back"))
        park = self.config.park if park is None else park
        mount = self._mount
        if mount is not None:
            if worker_busy:  # never drive the mount from two threads: stop it, don't park
                log_event("park_skipped", level="warning", reason="the worker is still in a request")
                _quietly(mount.stop)
            elif park:
                self._park(mount)
            _quietly(mount.close)
            log_event("mount_closed", port=mount.port)

    def _to_home_pose(self, mount: Mount) -> Pose | None:
        """After homing the mount sits at its switches, often outside the soft limits: go to
        home_pose (clamped into the limits), the known pose every look can start from."""
        pan, tilt, zoom = self.config.home_pose
        _target, need = mount.planned_move(pan, tilt, zoom, relative=False, clamp=True)
        # at start-up and on SIGTERM systemd times this move: ask for what the firmware says it takes
        self.notifier.extend_timeout(float(self._floored(need)) + EXTEND_SLACK_S)
        result = mount.move_to(pan, tilt, zoom, clamp=True, wait=False)
        timeout = self._floored(result.deadline)
        with self.vouching(timeout):  # a slow pan back from the switches is progress
            return mount.wait_idle(timeout)

    def _park(self, mount: Mount) -> None:
        try:
            if not all(mount.homed.values()):
                log_event("park_skipped", level="warning", reason="not homed")
                return
            log_event("parked", pose=pose_text(self._to_home_pose(mount)))
        except MountError as exc:
            log_event("park_failed", level="warning", error=str(exc))

    def _drain(self, error: ServiceError) -> None:
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                return
            if job is not None:
                self._finish(job, error=error)

    # ------------------------------------------------------------------ requests
    def submit(self, kind: str, params: dict[str, Any], deadline_s: float | None = None) -> Job:
        """Queue a request; Busy at once when the queue is full, ShuttingDown when stopping."""
        if self._closing.is_set():
            raise ShuttingDown("the daemon is shutting down", fix="retry when it is back")
        if self.stage in STARTING:
            raise ServiceError(f"the daemon is starting ({self.stage})", code="starting", http_status=503,
                               fix="wait until GET /healthz answers 200; it shows the progress")
        limit = self.config.deadline_s
        if kind == "look":  # its decisions take what the model takes (measured at warm-up)
            limit += self.decision_allowance_s() * int(params.get("max_looks") or 1)
        requested = None if deadline_s is None else float(deadline_s)
        deadline_s = limit if requested is None else min(requested, limit)
        job = Job(kind, params, time.monotonic() + deadline_s, id=next(self._ids),
                  requested_deadline_s=requested)
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            self.metrics.inc("eyevla_busy_total")
            raise Busy(f"{self.config.queue_size} requests are already waiting for the mount",
                       fix="retry shortly (see Retry-After)") from None
        self.metrics.set_gauge("eyevla_queue_depth", self._queue.qsize())
        return job

    def call(self, kind: str, params: dict[str, Any], deadline_s: float | None = None) -> dict[str, Any]:
        """Submit and wait for the answer; raises the job's ServiceError."""
        job = self.submit(kind, params, deadline_s)
        # The worker always answers; the cap only guards against a worker that died. A homing job's
        # deadline grows to what the firmware needs (`_extend`), so wait on the current one.
        while not job.done.wait(timeout=max(job.remaining_s(), 0) + 10):
            if job.remaining_s() + 10 <= 0:
                raise DeadlineExceeded(f"request {job.id} got no answer in time", fix="see GET /v1/status")
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    def stop_motion(self) -> dict[str, Any]:
        """Stop the mount now (any thread) and abort the current request."""
        self._abort.set()
        mount = self._mount
        if mount is not None:
            try:
                mount.cancel_continuous()
                mount.stop()
            except MountError as exc:
                raise service_error_from(exc) from exc
        log_event("stop", current=self._current.id if self._current else None)
        return {"stopped": True, "aborted": self._current.id if self._current else None}

    def arm_fault(self, fault: str) -> dict[str, Any]:
        """Debug only (sim://): inject `fault` into the mock just after the next move is sent."""
        if self._fault_injector is None or not self.config.debug_faults:
            raise ServiceError("fault injection is off", code="forbidden", http_status=403,
                               fix="start the daemon with --port sim:// and debug_faults = true")
        self._armed_fault = fault
        return {"armed": fault}

    def status(self) -> dict[str, Any]:
        mount = self._mount
        out: dict[str, Any] = {
            "mount": None,
            "mount_lost": self._mount_lost,
            "queue_depth": self._queue.qsize(),
            "queue_size": self.config.queue_size,
            "current_request": self._current.id if self._current else None,
            "last_error": self._last_error,
            "healthy": self.health()["ok"],
            "stage": self.stage,
            "link": self.link_status(),
            "max_looks_default": {"value": self.max_looks_default, "why": self.max_looks_why},
        }
        if mount is not None:
            status = mount.status()
            out["mount"] = status.to_dict()
            out["limits"] = mount.limits.to_dict()
        out["providers"] = getattr(self.runtime, "providers_in_use", None)  # per graph (issue 16)
        camera = getattr(self, "camera_source", None)  # set by `run` once the camera is open
        if camera is not None:
            out["camera"] = {"name": camera.name, "lost": bool(getattr(camera, "lost", False)),
                             "stream_error": getattr(camera, "stream_error", None)}
        live = getattr(self, "live", None)  # `run --live`: viewers, published and dropped messages
        if live is not None:
            out["live"] = live.status()
        if getattr(self.runtime, "threads_why", None) is not None:
            out["threads"] = {"intra_op": self.runtime.threads, "why": self.runtime.threads_why}
        return out

    def healthy(self) -> tuple[bool, str]:
        """(ok, reason): the worker runs and its loop went round recently."""
        if self._worker is None or not self._worker.is_alive():
            return False, "the service loop is not running"
        budget = self._current_budget_s() + 5
        age = time.monotonic() - self._last_beat
        if age > budget:
            return False, f"the service loop has not gone round for {age:.0f} s"
        return True, "ok"

    def decision_allowance_s(self) -> float:
        """How long one decision may take: DECISION_MARGIN x the warm-up decision (0 unwarmed)."""
        return 0.0 if self.decision_s is None else DECISION_MARGIN * self.decision_s

    @contextlib.contextmanager
    def vouching(self, seconds: float) -> Iterator[None]:
        """While one blocking stage runs (a decision), keep the watchdog fed, for `seconds` at most:
        a stage that overruns what was measured for it stops the pings, as a stuck loop would."""
        if seconds <= 0:
            yield
            return
        done, until = threading.Event(), time.monotonic() + seconds

        def keep() -> None:
            while not done.wait(0.5) and time.monotonic() < until:
                self._beat()

        keeper = threading.Thread(target=keep, name="eyevla-vouch", daemon=True)
        keeper.start()
        try:
            yield
        finally:
            done.set()
            keeper.join(timeout=1.0)

    # ------------------------------------------------------------------ the worker
    def _beat(self) -> None:
        self._last_beat = time.monotonic()
        self.update_link_gauges()
        self.notifier.watchdog_if_due()  # never raises: a missing manager must not stop the loop

    def _run(self) -> None:
        while not self._closing.is_set():
            self._beat()
            self._reconnect_if_due()
            self._rehome_if_due()
            try:
                job = self._queue.get(timeout=0.5 if self._mount is not None else 0.25)
            except queue.Empty:
                continue
            if job is None:
                continue
            self.metrics.set_gauge("eyevla_queue_depth", self._queue.qsize())
            if self._closing.is_set():
                self._finish(job, error=ShuttingDown("the daemon is shutting down"))
                continue
            self._serve(job)

    def _serve(self, job: Job) -> None:
        # Clear first: a /v1/stop that arrives once the job is current must abort it, not be cleared.
        self._abort.clear()
        self._current = job
        t0 = time.monotonic()
        try:
            if job.remaining_s() <= 0:
                raise DeadlineExceeded(f"request {job.id} waited {t0 - job.enqueued:.1f} s in the queue, "
                                       f"past its deadline", fix="retry, or send fewer requests at once")
            handler = {"look": self._looks, "home": self._home, "move": self._move,
                       "continuous": self._continuous, "preset_save": self._preset_save,
                       "preset_goto": self._preset_goto}[job.kind]
            result = handler(job)
            self._finish(job, result=result)
        except ServiceError as exc:
            self._fail(job, exc)
        except MountError as exc:
            self._fail(job, service_error_from(exc))
        except Exception as exc:  # answer the caller; the loop must survive a bad decision
            log_event("request_crashed", level="error", id=job.id, error=repr(exc))
            self._fail(job, ServiceError(f"{job.kind} failed: {type(exc).__name__}: {exc}",
                                         fix="see the daemon's log (journalctl -u eyevla-edge)"))
        finally:
            self._current = None
            elapsed = time.monotonic() - t0
            self.metrics.observe("eyevla_request_seconds", elapsed, kind=job.kind)
            self._beat()

    def _finish(self, job: Job, result: dict[str, Any] | None = None,
                error: ServiceError | None = None) -> None:
        job.result, job.error = result, error
        label = "ok" if error is None else error.code
        self.metrics.inc("eyevla_requests_total", kind=job.kind, outcome=label)
        job.done.set()

    def _fail(self, job: Job, error: ServiceError) -> None:
        """Leave the mount stopped in a known state, note whether it is lost, answer the caller."""
        mount = self._mount
        if isinstance(error.__cause__, ConnectionLost):
            self._mark_lost(str(error.__cause__))
        elif mount is not None:
            try:
                status = mount.status()  # documented never to raise: DISCONNECTED on a lost link
            except MountError as exc:
                status = MountStatus(MountState.UNKNOWN, None, mount.homed, detail=str(exc))
            if status.state == MountState.DISCONNECTED:
                self._mark_lost(status.detail or "the link went down")
                lost = ConnectionLost(f"the link to {mount.port} went down", port=mount.port)
                error = service_error_from(lost)
            elif status.alarm:
                # The firmware has halted the motors itself and answers nothing until reset: a stop
                # would only wait for replies. Say it was the alarm, whatever error surfaced first.
                if error.code in ("mount_timeout", "mount", "internal"):
                    cause = error
                    error = service_error_from(FirmwareAlarm(status.alarm, port=mount.port))
                    error.__context__ = cause
            elif job.moved or status.state is not MountState.IDLE:  # Idle, nothing sent: no byte
                try:
                    mount.stop()
                except ConnectionLost as exc:
                    self._mark_lost(str(exc))
                except MountError as exc:
                    log_event("stop_failed", level="warning", error=str(exc))
        self._last_error = f"{error.code}: {error.message}"
        self.metrics.inc("eyevla_errors_total", kind=job.kind, error=error.code)
        log_event("request_failed", level="warning", id=job.id, kind=job.kind, error=error.code,
                  message=error.message)
        self._finish(job, error=error)

    def _mark_lost(self, why: str) -> None:
        with self._mount_lock:
            old, self._mount = self._mount, None
            self._mount_lost = why
        self.link_event("mount_lost", level="error", port=old.port if old else None, reason=why)
        self._next_attempt = 0.0
        if not self._closing.is_set():
            self.set_stage("lost")
        if old is not None:
            _quietly(old.close)

    def _check(self, job: Job, stage: str) -> None:
        """Between stages: ping the watchdog, honour /v1/stop and the deadline."""
        self._beat()
        if self._stopped():
            raise Aborted(f"request {job.id} was stopped before {stage}", fix="send the request again")
        if job.remaining_s() <= 0:
            raise DeadlineExceeded(f"request {job.id} ran past its deadline before {stage}",
                                   fix="raise deadline_s, or use start_pose 'current' to skip the start move")

    def _stopped(self) -> bool:
        # _closing too: a shutdown's abort can land just before _serve clears the flag for a new job.
        return self._abort.is_set() or self._closing.is_set()

    def _floored(self, deadline: float | None) -> float:
        """A motion deadline from the firmware's settings, never below move_timeout_s when set."""
        derived = deadline if isinstance(deadline, Deadline) else Deadline(None)
        return derived.at_least(self.config.move_timeout_s)

    def _move_timeout(self, job: Job, deadline: float | None) -> float:
        """The wait for one move of a request: its derived deadline, cut by the request's own (which
        `_cover` has made long enough before the move was sent)."""
        return max(0.1, min(self._floored(deadline), job.remaining_s()))

    def _cover(self, job: Job, need_s: float, what: str) -> None:
        """Make the request's deadline cover motion the firmware says takes `need_s`, before it is sent.

        A request without its own deadline_s gets the time on top of what it had left (as homing does);
        one that set deadline_s is refused with the estimate (422, nothing moved): a move is never cut
        halfway by a deadline that could not have covered it."""
        left = job.remaining_s()
        if need_s <= left:
            return
        if job.requested_deadline_s is not None:
            asked_left = job.enqueued + job.requested_deadline_s - time.monotonic()
            if need_s <= asked_left:  # the client asked for that long (above the config's cap)
                job.deadline = job.enqueued + job.requested_deadline_s
                return
            raise ServiceError(
                f"{what} needs up to {need_s:.1f} s by the firmware's rates and accelerations, more than the "
                f"{max(asked_left, 0.0):.1f} s left of this request's deadline_s; nothing was moved",
                code="deadline_too_short", http_status=422,
                fix=f"send deadline_s of at least {math.ceil(need_s) + 1} for this motion alone, or leave "
                    f"deadline_s out: the request then gets the time its motion needs")
        job.deadline = max(job.deadline, time.monotonic()) + need_s
        log_event("deadline_extended", id=job.id, what=what, need_s=round(need_s, 1))

    def _extend(self, job: Job, deadline_s: float) -> float:
        """Let a homing request run as long as the firmware needs (a cycle cut short ends in ALARM:6)."""
        job.deadline = max(job.deadline, time.monotonic() + deadline_s)
        return deadline_s

    def _current_budget_s(self) -> float:
        """How long the worker may stay in one request: deadline_s, or the current one's if longer."""
        job, budget = self._current, self.config.deadline_s + (self.config.move_timeout_s or 0.0)
        return budget if job is None else max(budget, job.deadline - job.enqueued)


# Added to every EXTEND_TIMEOUT_USEC: closing the mount and the process after the motion.
EXTEND_SLACK_S = 10.0


def _quietly(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except Exception as exc:  # best effort on the way down; log it, never mask the first error
        log_event("cleanup_failed", level="warning", what=getattr(fn, "__qualname__", "?"), error=repr(exc))
