"""`OnvifMount`: an ONVIF PTZ camera behind the `Mount` interface.

No homing: a PTZ camera references itself at power-up, so an axis counts as homed while the camera
reports a position (GetStatus); `home()` only re-reads it and moves to `home_pose`. `status().detail`
says so. Moves are AbsoluteMove in the camera's absolute space, converted from mount units by
`OnvifUnits` (the calibration's, or the linear default); the soft limits are narrowed to that space when
the mount opens, and every target is checked again against the space itself before it is sent.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

from firmware_bridge.errors import ConnectionLost, HomingError, LimitError, MountError, MountTimeout
from firmware_bridge.mount import AXES, Mount, MountState, MountStatus, Pose, SoftLimits
from firmware_bridge.onvif.link import UNREADABLE, OnvifLink, PtzStatus
from firmware_bridge.onvif.link_check import OnvifLinkCheck
from firmware_bridge.onvif.units import OnvifUnits, inside

log = logging.getLogger(__name__)

POLL_S = 0.05  # GetStatus while waiting for a move
SETTLE_S = 1.0  # holding still this long is idle, wherever the camera is (see wait_idle)
ARRIVED_FRACTION = 0.005  # of an axis's space: "at the target" for a camera that rounds positions
REPORT_ROUNDING = 1e-5  # of an axis's space: how far a reported position may be rounded (see _onto_limits)
NO_HOMING = "no homing: a PTZ camera references itself; 'homed' means it reports a position (GetStatus)"


class OnvifMount(OnvifLinkCheck, Mount):
    """One media profile of one ONVIF camera. Open with `open_mount("onvif://…", bridge="onvif")`."""

    reference_note = NO_HOMING  # why a reconnected camera needs no homing (the daemon's link event says it)

    def __init__(
        self,
        link: OnvifLink,
        limits: SoftLimits | None = None,
        units: Mapping[str, Any] | None = None,
        state_dir: Any = None,
    ) -> None:
        self.state_dir = state_dir
        super().__init__(link.address.url, limits)
        self.link = link
        self.spaces = link.spaces()
        self.units = OnvifUnits.from_dict(units) if units else OnvifUnits.default(self.spaces)
        self.device_space = self.units.device_limits(self.spaces)
        self._requested_limits = self._limits
        self._limits, self.limit_notes = inside(self._limits, self.device_space)
        for note in self.limit_notes:
            log.info("%s: %s", self.port, note)
        self._closed = False
        self._target: Pose | None = None  # where the last move was sent (wait_idle's "arrived")
        self._refresh_homed(self._status())

    # ---- limits: always inside the camera's space ---------------------------------------------------
    def set_limits(self, limits: SoftLimits) -> None:
        super().set_limits(limits)
        self._limits, self.limit_notes = inside(limits, self.device_space)

    def set_units(self, units: OnvifUnits) -> None:
        """Use another map between mount units and the camera's spaces (calibration measures one). The
        soft limits become the camera's whole space in the new units: the old ones were in the old."""
        self.units = units
        self.device_space = units.device_limits(self.spaces)
        self._limits, self.limit_notes = self.device_space, ()
        self._target = None

    # ---- reading -----------------------------------------------------------------------------------
    def _status(self) -> PtzStatus:
        self._raise_if_lost()
        return self.link.status()

    def _refresh_homed(self, status: PtzStatus) -> None:
        known = status.pan is not None and status.tilt is not None
        self._homed = {
            "pan": known,
            "tilt": known,
            "zoom": known and (status.zoom is not None or self.spaces.zoom is None),
        }

    def _pose_of(self, status: PtzStatus) -> Pose:
        if status.pan is None or status.tilt is None:
            self._refresh_homed(status)
            raise MountError(
                f"{self.port} reports no position (GetStatus has none): the mount cannot move "
                f"from a pose nobody knows; check the camera's PTZ settings",
                port=self.port,
            )
        return self._onto_limits(self.units.to_pose(status.pan, status.tilt, status.zoom))

    def _onto_limits(self, pose: Pose) -> Pose:
        """A reported position a rounding away from a soft limit, on it. Cameras report xs:float values,
        often rounded to a few decimals: a move to the widest zoom (2/900 of the space) reads back as
        1.9998 units, just outside limits that start at 2, and nothing could move from there."""
        values = []
        for axis in AXES:
            value, lim = pose.value(axis), self._limits.axis(axis)
            space = self.device_space.axis(axis)
            slack = REPORT_ROUNDING * (space.max - space.min)
            if lim.min - slack <= value < lim.min:
                value = lim.min
            elif lim.max < value <= lim.max + slack:
                value = lim.max
            values.append(value)
        return Pose(*values)

    def position(self) -> Pose:
        return self._pose_of(self._status())

    def status(self) -> MountStatus:
        try:
            got = self._status()
        except ConnectionLost as exc:
            return MountStatus(
                MountState.DISCONNECTED,
                None,
                dict.fromkeys(AXES, False),
                port=self.port,
                detail=str(exc),
                time_s=time.monotonic(),
            )
        except MountError as exc:
            return MountStatus(
                MountState.UNKNOWN, None, self.homed, port=self.port, detail=str(exc), time_s=time.monotonic()
            )
        self._refresh_homed(got)
        pose = None
        if got.pan is not None and got.tilt is not None:
            pose = self._onto_limits(self.units.to_pose(got.pan, got.tilt, got.zoom))
        state = MountState.RUN if got.moving else MountState.IDLE
        parts = [
            state.value,  # first, as a firmware's raw state line would be (`eyevla-edge status` shows it)
            f"ONVIF profile {self.link.profile_token}",
            NO_HOMING,
            f"spaces from {self.spaces.source}",
            f"units: {self.units.source}",
        ]
        if got.moving is None:
            parts.append("the camera reports no valid move status (idle = at the target and holding still)")
        if UNREADABLE.count:
            parts.append(f"{UNREADABLE.count} values the schema's types cannot read left out")
        if self.link.repair.repaired:
            parts.append(f"{self.link.repair.repaired} undeclared ONVIF prefixes repaired in its answers")
        if got.error:
            parts.append(f"camera error: {got.error}")
        return MountStatus(
            state,
            pose,
            self.homed,
            alarm=None,
            firmware="ONVIF PTZ",
            port=self.port,
            detail="; ".join(parts),
            time_s=time.monotonic(),
        )

    # ---- what Mount asks of a backend ---------------------------------------------------------------
    def _home_axes(self, axes: list[str], timeout: float) -> None:
        status = self._status()
        self._refresh_homed(status)
        missing = [a for a in axes if not self._homed[a]]
        if missing:
            raise HomingError(
                f"{self.port} reports no position for {', '.join(missing)}; an ONVIF camera "
                f"cannot be homed from here ({NO_HOMING})",
                port=self.port,
            )

    def _camera_target(self, target: Pose) -> tuple[float, float, float]:
        x, y, z = self.units.to_camera(target)
        checks = [("pan", x, self.spaces.pan), ("tilt", y, self.spaces.tilt)]
        if self.spaces.zoom is not None:
            checks.append(("zoom", z, self.spaces.zoom))
        for axis, value, space in checks:
            if not space.contains(value):  # only a units map that disagrees with the space gets here
                raise LimitError(
                    axis, target.value(axis), self.device_space.axis(axis).as_tuple(), port=self.port
                )
        return x, y, z

    def _move_to_checked(self, target: Pose, moving: list[str]) -> None:
        self._send_absolute(target, moving, None)

    def _continuous_checked(self, target: Pose, moving: list[str], speeds: Mapping[str, float]) -> None:
        # An AbsoluteMove to the soft limit at the requested speed, not a ContinuousMove: the camera
        # stops at the limit by itself even if this process dies (the dead-man stops it sooner).
        self._send_absolute(target, moving, max(speeds.values()))

    def _send_absolute(self, target: Pose, moving: list[str], speed: float | None) -> None:
        x, y, z = self._camera_target(target)
        zoom = z if "zoom" in moving and self.spaces.zoom is not None else None
        self._target = target
        self.link.absolute_move(x, y, zoom, speed)

    def wait_idle(self, timeout: float = 30.0) -> Pose:
        """Idle: at the target the move was sent to (within ARRIVED_FRACTION of each axis's space) and
        either reported idle or holding still for a poll; or, wherever it is, holding still for SETTLE_S
        (a camera that rounds positions, or whose move status says nothing usable). A reported MOVING
        always waits. MountTimeout (after a stop) when `timeout` passes first."""
        end = time.monotonic() + float(timeout)
        last: Pose | None = None
        still_since: float | None = None
        while True:
            status = self._status()
            pose = self._pose_of(status)
            now = time.monotonic()
            held = last is not None and _same(pose, last)
            still_since = (still_since or now) if held else None
            if status.moving is not True:
                arrived = self._target is None or self._near(pose, self._target)
                if (arrived and (status.moving is False or held)) or (
                    still_since is not None and now - still_since >= SETTLE_S
                ):
                    self._target = None
                    return pose
            last = pose
            if now >= end:
                self.stop()
                raise MountTimeout(
                    f"{self.port} still moving after {timeout:g} s; stopped it", port=self.port
                )
            time.sleep(POLL_S)

    def _near(self, pose: Pose, target: Pose) -> bool:
        return all(
            abs(pose.value(a) - target.value(a))
            <= ARRIVED_FRACTION * (self.device_space.axis(a).max - self.device_space.axis(a).min)
            for a in AXES
        )

    def stop(self) -> None:
        self._deadman.disarm()
        self._target = None  # a stopped move ends where it is: idle once it holds still
        self.link.stop()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.continuous_active:
            try:
                self.link.stop()
            except MountError as exc:
                log.warning("%s: stop on close failed: %s", self.port, exc)
            self._deadman.disarm()


def _same(a: Pose, b: Pose, eps: float = 1e-6) -> bool:
    return all(abs(a.value(x) - b.value(x)) <= eps for x in AXES)
