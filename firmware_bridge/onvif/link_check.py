"""The ONVIF link probe the watchdog calls (`OnvifLinkCheck.check_link`, a mixin of `OnvifMount`).

One GetStatus (what every PTZ client polls). A camera that refuses the connection or resets it (power
lost, service restarted) is dead at once; one that does not answer at all (a pulled network cable:
packets dropped, so a request waits out its whole timeout, 5 s by default) is dead once a probe has
gone unanswered for `DEAD_AFTER_S`. So that bound does not wait on the request timeout, the GetStatus
runs in a thread of its own and `check_link` only looks how long it has been out. A SOAP fault is an
answer: the link is alive. There is no homing to redo after a reconnect: the camera references itself.
"""

from __future__ import annotations

import threading
import time

from firmware_bridge.errors import ConnectionLost, MountError, NoResponse

DEAD_AFTER_S = 1.5  # unanswered this long: dead (the bound of the Grbl and Modbus probes)


class _Probe:
    """One GetStatus in its own thread; `error` once it has failed, `finished` once it is over."""

    def __init__(self, call) -> None:
        self.started = time.monotonic()
        self.finished = threading.Event()
        self.error: MountError | None = None
        threading.Thread(target=self._run, args=(call,), name="onvif-probe", daemon=True).start()

    def _run(self, call) -> None:
        try:
            call()
        except MountError as exc:
            self.error = exc
        finally:
            self.finished.set()


class OnvifLinkCheck:
    """`check_link` for an `OnvifMount` (uses its `link`, `port`, `_closed`, `_lost`)."""

    _probe: _Probe | None = None
    _lost: str | None = None

    def check_link(self, timeout_s: float = 0.5) -> str | None:
        """None while the camera answers; else why the link is dead (and the mount is marked lost, so
        later calls raise ConnectionLost at once instead of waiting out the request timeout)."""
        if self._closed:  # type: ignore[attr-defined]
            return None
        if self._lost is not None:
            return self._lost
        probe = self._probe
        if probe is None or probe.finished.is_set():
            probe = self._probe = _Probe(self.link.status)  # type: ignore[attr-defined]
        # no longer than the silence bound: a dead camera is reported DEAD_AFTER_S after the probe began
        probe.finished.wait(max(0.0, min(timeout_s, DEAD_AFTER_S - (time.monotonic() - probe.started))))
        if probe.finished.is_set():
            error = probe.error
            if isinstance(error, (ConnectionLost, NoResponse)):
                return self._dead(str(error))
            return None  # answered (a fault is an answer too)
        silent = time.monotonic() - probe.started
        if silent >= DEAD_AFTER_S:
            return self._dead(f"no answer to GetStatus for {silent:.1f} s (the camera or its network is "
                              f"gone)")
        return None

    def _dead(self, why: str) -> str:
        self._lost = f"lost the link to {self.port}: {why}"  # type: ignore[attr-defined]
        self._homed = {"pan": False, "tilt": False, "zoom": False}
        return self._lost

    def _raise_if_lost(self) -> None:
        if self._lost is not None:
            raise ConnectionLost(f"{self._lost}; reconnect (the daemon does so by itself)",
                                 port=self.port)  # type: ignore[attr-defined]
