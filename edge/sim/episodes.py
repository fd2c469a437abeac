"""Episodes: reproducible tasks for the virtual PTZ camera, shared by evaluation and training data.

An episode is fully determined by `(split, seed, index)` and the `EpisodeSettings`: a generated scene
(`sim:generate`), the truth camera (a `CameraModel`), a start pose inside the soft limits, a target
object visible in the start frame (wholly or partly: `visible_share`), an instruction from
`INSTRUCTION_TEMPLATES`, and the truth: the target's box in the start frame (projected by the virtual
camera, unclipped) and the action `edge.geometry.bbox_to_action` gives for it with the truth camera.

    settings = EpisodeSettings.from_spec("sim:generate?w=448&h=336&hfov=58")
    ep = make_episode(seed=0, index=3, settings=settings)
    cam = ep.open_camera(pose_source=mount_pose)        # the VirtualPTZCamera that renders it

Every episode is one the lens and the mount can complete: the truth action lies inside the codec's
range and the soft limits, and executing it meets EYEVLA.md's completion criterion at the truth.

Splits: the eval and train splits draw scene seeds from disjoint ranges (`SPLIT_SCENE_SEEDS`) and
seed their random streams with a split tag, so no eval scene is ever a training scene, whatever
seeds either side uses. Torch-free (numpy, OpenCV through the scene module).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge.actions import DEFAULT_VOCABULARY, Action
from edge.geometry import BBox, CameraModel, Pose, bbox_to_action
from edge.sim.scene import FLAVOURS
from edge.sim.virtual_camera import VirtualPTZCamera, camera_model_from_options, parse_sim_spec

INSTRUCTION_TEMPLATES: tuple[str, ...] = (
    "What is the brand of the {label}?",
    "Zoom in on the {label}.",
    "Read the text on the {label}.",
    "Look at the {label}.",
    "What is written on the {label}?",
    "Show me the {label} up close.",
    "Centre the {label} and zoom in.",
    "How many marks are on the {label}?",
)
SPLITS = ("eval", "train")
# Scene seeds per split: [start, stop). Disjoint, so the two splits never share a scene.
SPLIT_SCENE_SEEDS: dict[str, tuple[int, int]] = {"eval": (0, 1 << 31), "train": (1 << 31, 1 << 32)}
_SPLIT_TAG = {"eval": 0x45564C, "train": 0x54524E}  # mixed into every random stream of the split
_CAMERA_KEYS = {"hfov", "vfov", "w", "h", "units_per_x", "zoom_max", "cx", "cy"}
_ATTEMPTS = 200
# A re-look's start: the first look's truth end pose, off by up to these: the magnification by a factor
# exp(+-zoom), pan and tilt by a share of the field of view there. Each error is u * |u| * the bound (u
# uniform in -1..1), so small errors, whose looks already meet the criterion, are the likeliest; the
# codec only zooms in, so a start zoomed past what the target allows is drawn again.
RELOOK_ERROR = {"zoom": 0.7, "pan": 0.3, "tilt": 0.3}
_RELOOK_ATTEMPTS = 20


class EpisodeError(ValueError):
    """Episode settings that cannot make an episode (the message names the setting and the fix)."""


@dataclass(frozen=True)
class EpisodeSettings:
    """What the episodes of a run share. Poses are absolute (pan deg, tilt deg, zoom units).

    `camera`: the truth camera; `noise`/`blur`: the virtual camera's sensor; `n_objects`,
    `scene_scale`: the generated scenes; `episodes_per_scene`: consecutive episodes that share one
    scene (scenes are the slow part to build); `start_pan`/`start_tilt`/`start_zoom`: the ranges start
    poses are drawn from (zoom: the widest, as the daemon's default `start_pose = "wide"` starts every
    look; a model sees only the frame, so a start zoom it cannot see would make the same picture need
    different actions: with the box known exactly, assuming the middle of 0..60 completes 46.5% of
    looks); `limits`: the mount's soft limits per axis, which the start pose and the truth action's end
    pose stay inside; `min_visible`: the smallest share of the target's box inside the start frame.
    """

    camera: CameraModel = dataclasses.field(default_factory=CameraModel)
    noise: float = 0.0
    blur: float = 0.0
    n_objects: int = 8
    scene_scale: float = 1.0
    episodes_per_scene: int = 4
    start_pan: tuple[float, float] = (-12.0, 12.0)
    start_tilt: tuple[float, float] = (-8.0, 8.0)
    start_zoom: tuple[float, float] = (0.0, 0.0)
    limits: tuple[tuple[float, float], ...] = ((-170.0, 170.0), (-45.0, 45.0), (0.0, 900.0))
    min_visible: float = 0.3
    split: str = "eval"
    flavour: str = "textured"  # the generated scenes' flavour (edge.sim.scene.FLAVOURS)
    relook_share: float = 0.0

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise EpisodeError(f"split {self.split!r} is unknown; use one of {SPLITS}")
        if self.episodes_per_scene < 1:
            raise EpisodeError(f"episodes_per_scene = {self.episodes_per_scene} must be >= 1")
        if not 0.0 < self.min_visible <= 1.0:
            raise EpisodeError(f"min_visible = {self.min_visible} must lie in (0, 1]")
        for name in ("start_pan", "start_tilt", "start_zoom"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise EpisodeError(f"{name} = {(lo, hi)} must be a finite range (min <= max)")
        if not 0.0 <= self.relook_share <= 1.0:
            raise EpisodeError(f"relook_share = {self.relook_share} must lie in [0, 1]")
        if self.flavour not in FLAVOURS:
            raise EpisodeError(f"flavour {self.flavour!r} is unknown; use one of {FLAVOURS}")
        if len(self.limits) != 3 or any(lo > hi for lo, hi in self.limits):
            raise EpisodeError(f"limits = {self.limits} must be three (min, max) ranges: pan, tilt, zoom")

    @classmethod
    def from_spec(cls, spec: str = "sim:generate", **overrides: Any) -> EpisodeSettings:
        """Settings from a virtual-camera spec template, e.g. `sim:generate?w=448&h=336&hfov=58&noise=2`:
        its camera keys make the truth camera; `noise`, `blur`, `objects`, `scene_scale` pass through.
        The episodes choose the scene, so `seed` is refused. EpisodeError names a bad spec."""
        try:
            scene, opt = parse_sim_spec(spec)
        except ValueError as exc:
            raise EpisodeError(str(exc)) from None
        if scene != "generate":
            raise EpisodeError(f"camera template {spec!r}: episodes need generated scenes; use "
                               f"'sim:generate?...'")
        if "seed" in opt:
            raise EpisodeError(f"camera template {spec!r}: the episodes choose the scene seed; drop seed=")
        try:
            camera = camera_model_from_options(opt)
        except ValueError as exc:
            raise EpisodeError(f"camera template {spec!r}: {exc}") from None
        found = {"camera": camera, "noise": opt.get("noise", 0.0), "blur": opt.get("blur", 0.0),
                 "n_objects": opt.get("objects", 8), "scene_scale": opt.get("scene_scale", 1.0),
                 "flavour": opt.get("flavour", "textured")}
        return cls(**{**found, **overrides})


@dataclass(frozen=True)
class Episode:
    """One task: look at `label` in scene `scene_seed` from `start_pose`, told `instruction`.

    `truth_box`: the target in start-frame pixels (unclipped: it may reach past the frame);
    `visible_share`: the share of its area inside the frame (1.0 = wholly visible);
    `truth_action`: `bbox_to_action(truth_box, camera, start_pose)`, unrounded.
    """

    split: str
    seed: int
    index: int
    scene_seed: int
    settings: EpisodeSettings
    start_pose: Pose
    label: str
    template: str
    truth_box: BBox
    visible_share: float
    truth_action: Action

    @property
    def instruction(self) -> str:
        return self.template.format(label=self.label)

    @property
    def camera(self) -> CameraModel:
        """The truth camera."""
        return self.settings.camera

    @property
    def wholly_visible(self) -> bool:
        return self.visible_share >= 1.0 - 1e-9

    def open_camera(self, pose_source: Callable[[], Any] | None = None) -> VirtualPTZCamera:
        """The virtual camera that renders this episode's scene with the truth camera."""
        return _scene_camera(self.scene_seed, self.settings, pose_source)

    def start_frame(self) -> np.ndarray:
        """The BGR frame the camera sees at the start pose: what a look on this episode decides on."""
        cam = self.open_camera()
        try:
            return cam.render(self.start_pose)
        finally:
            cam.close()

    def truth_box_at(self, pose: Any) -> BBox | None:
        """The target's box in the frame seen at `pose` (unclipped), None when behind the camera."""
        return self.open_camera().targets(pose)[self.label]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (what a report or a training-data writer records)."""
        return {"split": self.split, "seed": self.seed, "index": self.index, "scene_seed": self.scene_seed,
                "start_pose": list(self.start_pose), "label": self.label, "instruction": self.instruction,
                "truth_box": [round(v, 3) for v in self.truth_box],
                "visible_share": round(self.visible_share, 4), "truth_action": self.truth_action.as_dict(),
                "camera": self.camera.to_dict()}


def scene_seed(split: str, seed: int, scene_index: int) -> int:
    """The generated scene's seed for scene `scene_index` of run `seed`, inside the split's range."""
    lo, hi = SPLIT_SCENE_SEEDS[split]
    word = np.random.default_rng([_SPLIT_TAG[split], int(seed), int(scene_index)]).integers(0, hi - lo)
    return lo + int(word)


def make_episode(seed: int, index: int, settings: EpisodeSettings | None = None) -> Episode:
    """Episode `index` of run `seed` (deterministic in both and the settings); EpisodeError when the
    settings leave no completable target (e.g. start ranges that see no object)."""
    settings = settings or EpisodeSettings()
    if seed < 0 or index < 0:
        raise EpisodeError(f"seed ({seed}) and index ({index}) must be >= 0")
    split = settings.split
    scene = scene_seed(split, seed, index // settings.episodes_per_scene)
    camera = _scene_camera(scene, settings)
    rng = np.random.default_rng([_SPLIT_TAG[split], int(seed), int(index), 1])
    for _attempt in range(_ATTEMPTS):
        start = _draw_pose(rng, settings)
        choices = _completable_targets(camera, start, settings)
        if choices:
            label, box, share, action = choices[int(rng.integers(len(choices)))]
            template = INSTRUCTION_TEMPLATES[int(rng.integers(len(INSTRUCTION_TEMPLATES)))]
            # Its own stream, so relook_share = 0 leaves every episode as it was.
            second = np.random.default_rng([_SPLIT_TAG[split], int(seed), int(index), 2])
            if settings.relook_share and second.random() < settings.relook_share:
                start, box, share, action = (_relook_start(camera, start, label, action, settings, second)
                                             or (start, box, share, action))
            return Episode(split, int(seed), int(index), scene, settings, start, label, template, box,
                           share, action)
    raise EpisodeError(f"no completable target from {_ATTEMPTS} start poses in scene {scene}; widen "
                       f"start_pan/start_tilt or lower min_visible")


def make_episodes(seed: int, count: int, settings: EpisodeSettings | None = None) -> Iterator[Episode]:
    """Episodes 0..count-1 of run `seed`."""
    if count < 1:
        raise EpisodeError(f"episode count {count} must be >= 1")
    for index in range(count):
        yield make_episode(seed, index, settings)


# ---------------------------------------------------------------------------------- helpers
def _scene_camera(scene: int, settings: EpisodeSettings,
                  pose_source: Callable[[], Any] | None = None) -> VirtualPTZCamera:
    spec = (f"sim:generate?seed={scene}&objects={settings.n_objects}&scene_scale={settings.scene_scale}"
            f"&noise={settings.noise}&blur={settings.blur}")
    if settings.flavour != "textured":  # the default's spec stays as it was
        spec += f"&flavour={settings.flavour}"
    return VirtualPTZCamera.from_spec(spec, pose_source=pose_source, camera=settings.camera)


def _draw_pose(rng: np.random.Generator, settings: EpisodeSettings) -> Pose:
    pose = tuple(round(float(rng.uniform(lo, hi)), 1) for lo, hi in
                 (settings.start_pan, settings.start_tilt, settings.start_zoom))
    # Inside the soft limits (and the lens), whatever the ranges say.
    limits = list(settings.limits)
    limits[2] = (max(limits[2][0], 0.0), min(limits[2][1], settings.camera.zoom_max_units))
    return tuple(min(max(v, lo), hi) for v, (lo, hi) in zip(pose, limits, strict=True))  # type: ignore[return-value]


def _visible_share(box: BBox, width: int, height: int) -> float:
    x1, y1, x2, y2 = box
    iw = max(0.0, min(x2, width) - max(x1, 0.0))
    ih = max(0.0, min(y2, height) - max(y1, 0.0))
    return iw * ih / ((x2 - x1) * (y2 - y1))


def _completable_targets(camera: VirtualPTZCamera, start: Pose,
                         settings: EpisodeSettings) -> list[tuple[str, BBox, float, Action]]:
    """The objects visible enough from `start` whose truth action the codec and the limits allow and
    that meets the completion criterion when executed (at the truth)."""
    out = []
    for label, box in camera.targets(start).items():
        found = _completable(camera, start, label, box, settings)
        if found is not None:
            out.append((label, box, *found))
    return out


def _completable(camera: VirtualPTZCamera, start: Pose, label: str, box: BBox | None,
                 settings: EpisodeSettings) -> tuple[float, Action] | None:
    """(visible share, truth action) of `label` seen at `box` from `start`, or None where it is not
    visible enough, its action is outside the codec or the limits, or executing it misses the criterion."""
    cm = settings.camera
    if box is None:
        return None
    share = _visible_share(box, cm.width_px, cm.height_px)
    if share < settings.min_visible:
        return None
    try:
        action = bbox_to_action(box, cm, start)
    except ValueError:
        return None
    if DEFAULT_VOCABULARY.clamp(action) != action:
        return None
    end = (start[0] + action.pan_deg, start[1] + action.tilt_deg, start[2] + action.zoom_units)
    if any(not lo <= v <= hi for v, (lo, hi) in zip(end, settings.limits, strict=True)):
        return None
    return (share, action) if camera.score(label, pose=end).ok else None


def _relook_start(camera: VirtualPTZCamera, first: Pose, label: str, first_action: Action,
                  settings: EpisodeSettings, rng: np.random.Generator
                  ) -> tuple[Pose, BBox, float, Action] | None:
    """A second look at `label`: (start pose, box, visible share, truth action) from where the first
    look from `first` ended, off by an error drawn within RELOOK_ERROR; None when no draw of
    _RELOOK_ATTEMPTS keeps the target completable (the episode then stays a first look)."""
    cm = settings.camera
    (pan_lo, pan_hi), (tilt_lo, tilt_hi), (zoom_lo, zoom_hi) = settings.limits
    zoom_lo, zoom_hi = max(zoom_lo, 0.0), min(zoom_hi, cm.zoom_max_units)
    end_zoom = min(max(first[2] + first_action.zoom_units, zoom_lo), zoom_hi)
    for _attempt in range(_RELOOK_ATTEMPTS):
        u = rng.uniform(-1.0, 1.0, 3)
        err = u * np.abs(u) * [RELOOK_ERROR["zoom"], RELOOK_ERROR["pan"], RELOOK_ERROR["tilt"]]
        m = cm.magnification(end_zoom) * math.exp(err[0])
        zoom = min(max(cm.zoom_units_for(min(max(m, 1.0), cm.magnification_max)), zoom_lo), zoom_hi)
        pan = first[0] + first_action.pan_deg + err[1] * cm.hfov_deg_at(zoom)
        tilt = first[1] + first_action.tilt_deg + err[2] * cm.vfov_deg_at(zoom)
        pose = (round(min(max(pan, pan_lo), pan_hi), 2), round(min(max(tilt, tilt_lo), tilt_hi), 2),
                round(zoom, 1))
        box = camera.targets(pose)[label]
        found = _completable(camera, pose, label, box, settings)
        if found is not None:
            return (pose, box, *found)  # type: ignore[return-value]
    return None
