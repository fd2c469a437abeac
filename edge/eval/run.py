"""Running episodes through the daemon's own look: an in-process `Service` on the mock firmware.

One `Rig` holds one real `Service` (the daemon's loop, live limits, deadlines) on `sim://` (the Grbl
simulator behind a pty) and a virtual camera whose scene is swapped per episode. An episode: move the
mount to the episode's start pose (`move`), then `service.call("look", ...)` — the same request the
HTTP API sends — and score the answer against the truth the episode and the virtual camera hold.

    with Rig(runtime, EvalOptions(action_source="geometry")) as rig:
        results = rig.run(progress=print)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge.daemon.config import EdgeConfig
from edge.daemon.errors import ServiceError
from edge.daemon.looks import check_max_looks
from edge.daemon.service import Service
from edge.eval.score import EpisodeResult, score_episode
from edge.eval.sources import EVAL_SOURCES, TruthRuntime
from edge.geometry import CameraModel
from edge.sim.episodes import Episode, EpisodeSettings, make_episode
from edge.sim.virtual_camera import VirtualPTZCamera
from firmware_bridge import open_mount

DEFAULT_MOUNT = "sim://?fast=1"


class EvalError(ValueError):
    """Evaluation options that cannot run (the message names the option and the fix)."""


@dataclass(frozen=True)
class EvalOptions:
    """One evaluation run. `camera_spec`: the virtual-camera template (truth camera, noise, scenes;
    `EpisodeSettings.from_spec`); `camera_model`: what the runtime believes (a calibration's camera),
    None = the truth camera; `max_looks`: the closed-loop re-look (1 = the paper's single pass)."""

    episodes: int = 200
    seed: int = 0
    action_source: str = "model"
    max_looks: int = 1
    camera_spec: str = "sim:generate"
    camera_model: CameraModel | None = None
    mount_url: str = DEFAULT_MOUNT
    settings_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.action_source not in EVAL_SOURCES:
            raise EvalError(f"--action-source {self.action_source!r} is unknown; use one of "
                            f"{', '.join(EVAL_SOURCES)}")
        if self.episodes < 1:
            raise EvalError(f"--episodes {self.episodes} must be >= 1")
        if self.seed < 0:
            raise EvalError(f"--seed {self.seed} must be >= 0")
        try:
            check_max_looks(self.max_looks)
        except ServiceError as exc:
            raise EvalError(f"--max-looks: {exc.message}") from None


class Rig:
    """A real Service on the mock mount, a virtual camera per episode, the truth for the scorer."""

    def __init__(self, runtime: Any, options: EvalOptions):
        self.options = options
        self.camera: VirtualPTZCamera | None = None
        self.episode: Episode | None = None
        self.truth_runtime = TruthRuntime(runtime, self._truth_box)
        config = EdgeConfig(port=options.mount_url, listen="127.0.0.1:0", start_pose="current", park=False,
                            settle_ms=0.0, deadline_s=120.0, frames_kept=4, action_source="model")
        self.service = Service(config, lambda: open_mount(options.mount_url), self._grab, self.truth_runtime)
        self.settings: EpisodeSettings | None = None

    def __enter__(self) -> Rig:
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def start(self) -> None:
        """Open and home the mock mount, start the service; the episode settings take its limits."""
        mount = self.service.open_mount()
        lim = mount.limits
        limits = tuple((lim.axis(a).min, lim.axis(a).max) for a in ("pan", "tilt", "zoom"))
        self.settings = EpisodeSettings.from_spec(self.options.camera_spec, limits=limits,
                                                  **self.options.settings_overrides)
        self.service.camera_model = self.options.camera_model or self.settings.camera
        self.service.start(home="auto", warm=False)

    def close(self) -> None:
        self.service.shutdown(park=False)

    # ------------------------------------------------------------------ what the service sees
    def _pose(self) -> tuple[float, float, float]:
        """Where the optics point: the simulator's physical pose (backlash included)."""
        mount = self.service.mount
        sim = getattr(mount, "simulator", None)
        return sim.physical_pose() if sim is not None else self.service.pose_tuple()

    def _grab(self) -> np.ndarray:
        assert self.camera is not None, "no episode is loaded"
        return self.camera.read_latest().image

    def _truth_box(self) -> Any:
        assert self.camera is not None and self.episode is not None
        return self.camera.targets()[self.episode.label]

    # ------------------------------------------------------------------ episodes
    def episodes(self) -> Iterable[Episode]:
        """The run's episodes (deterministic in seed and settings)."""
        assert self.settings is not None, "start the rig first"
        for index in range(self.options.episodes):
            yield make_episode(self.options.seed, index, self.settings)

    def run_episode(self, episode: Episode) -> EpisodeResult:
        """Start pose, then the daemon's look (`max_looks` of them at most), scored."""
        self.episode = episode
        self.camera = episode.open_camera(pose_source=self._pose)
        pan, tilt, zoom = episode.start_pose
        t0 = time.monotonic()
        self.service.call("move", {"relative": False, "pan_deg": pan, "tilt_deg": tilt, "zoom_units": zoom,
                                   "clamp": False})
        params = {"instruction": episode.instruction, "execute": True, "start_pose": "current",
                  "action_source": self.options.action_source, "max_looks": self.options.max_looks}
        try:
            answer, error = self.service.call("look", params), None
        except ServiceError as exc:  # a box the geometry cannot use, say: the episode fails, the run goes on
            answer, error = None, f"{exc.code}: {exc.message}"
        return score_episode(episode, answer, self.camera, error=error,
                             wall_ms=(time.monotonic() - t0) * 1000)

    def run(self, progress: Callable[[EpisodeResult], None] | None = None) -> list[EpisodeResult]:
        """Every episode in order; `progress(result)` after each."""
        results = []
        for episode in self.episodes():
            results.append(self.run_episode(episode))
            if progress is not None:
                progress(results[-1])
        return results
