"""Training samples for the reference EyeVLA: episodes of the TRAIN split -> model inputs and answers.

A sample is what the runtime would feed the model, plus the answer it should write:
- the frame the virtual camera renders at the episode's start pose, preprocessed exactly as the device
  does (`edge.inference.preprocess.prepare_image`: Pillow-exact resize to the model input, patches);
- the chat prompt's ids (`build_prompt_ids` with the bundle's template), image pads included;
- the answer: `<|box_start|>(x1,y1),(x2,y2)<|box_end|>` in model-input pixels (the truth box, clipped to
  the frame) + the action tokens `edge.actions` encodes for the truth action (`bbox_to_action` of the
  truth box, the paper's pseudo-label) + end of turn. The text is tokenized by the checkpoint's own
  tokenizer and checked by `edge.inference.grammar.OutputGrammar.parse`, so every target is one the
  constrained decoder can write;
- `pointer`: the merged image token that holds the clipped box's centre (for the pointer loss);
- the dense targets of every merged image token (for `export.train.auxiliary`'s dense loss): which object
  covers it (`token_labels`, 0 = background, else 1 + the label's index in `edge.sim.scene.LABELS`) and
  that object's clipped box over the input size (`token_boxes`, 0..1).

`Curriculum` picks the episode settings by the share of the run done: one object first, then more
(and so smaller on average), then partly visible targets. Eval-split episodes come from the same
encoder (`SampleEncoder.sample`), so train and eval differ only in the split (disjoint scene seeds,
`edge.sim.episodes.SPLIT_SCENE_SEEDS`). Torch-free.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from edge.actions import DEFAULT_VOCABULARY, ActionVocabulary
from edge.inference.grammar import OutputGrammar, corner_separator_tokens
from edge.inference.preprocess import ImageSettings, build_prompt_ids, prepare_image
from edge.inference.reference import REFERENCE_CAMERA_SPEC
from edge.sim.episodes import Episode, EpisodeError, EpisodeSettings, make_episode
from edge.sim.scene import LABELS

DEFAULT_IMAGE_SIZE = (224, 168)  # model input (width, height): a 6x8 grid of 48 merged image tokens
DEFAULT_CAMERA_SPEC = REFERENCE_CAMERA_SPEC  # the reference model's camera: appearance scenes, half scale
IGNORE = -100  # a class target no loss counts (torch's cross-entropy ignore_index)
SPECIAL_TOKENS = ("<|box_start|>", "<|box_end|>", "<|im_end|>", "<|image_pad|>", "<|vision_start|>",
                  "<|vision_end|>", "<|im_start|>")


@dataclass(frozen=True)
class Sample:
    """One training (or held-out) example. `answer_start`: index in `input_ids` of the first answer
    token (the loss covers input_ids[answer_start:]); `box`: the target box in model-input pixels."""

    input_ids: np.ndarray  # int64 [seq]: prompt + answer
    answer_start: int
    pixel_values: np.ndarray  # float32 [n_patches, patch_dim]
    grid_thw: tuple[int, int, int]
    box: tuple[int, int, int, int]
    pointer: int  # merged image token (row-major on the merged grid) holding the box centre
    episode: Episode | None  # None: a recorded look (export.train.recorded), not a generated episode
    token_labels: np.ndarray  # int64 [n_tokens]: 0 background, 1 + LABELS index of the covering object
    token_boxes: np.ndarray  # float32 [n_tokens, 4]: that object's clipped box / input size (0 if none)
    # False for a recorded look: only the target's box is known, so token_labels is IGNORE throughout and
    # token_boxes holds the target's box on the target's tokens only (the dense losses mask the rest).
    dense: bool = True

    @property
    def target_label(self) -> int:
        """The target's class in `token_labels` (IGNORE for a recorded look: its label is not known)."""
        return 1 + LABELS.index(self.episode.label) if self.episode is not None else IGNORE

    @property
    def target_tokens(self) -> np.ndarray:
        """bool [n_tokens]: the target's tokens (for a recorded look, those that carry its box)."""
        if self.dense:
            return self.token_labels == self.target_label
        return self.token_boxes.any(axis=1)


@dataclass(frozen=True)
class Stage:
    """A curriculum stage: from `start` (share of the run, 0..1) on, episodes use these settings."""

    start: float
    n_objects: int
    min_visible: float


DEFAULT_STAGES = (Stage(0.0, 1, 1.0), Stage(0.15, 3, 1.0), Stage(0.4, 5, 0.8), Stage(0.65, 8, 0.3))


class Curriculum:
    """Episode settings by progress: `settings_at(progress)` gives the last stage whose start <= progress.

    `base`: what every stage shares (camera, flavour, split ...); the stages set `n_objects` and
    `min_visible`.
    """

    def __init__(self, base: EpisodeSettings, stages: Sequence[Stage] = DEFAULT_STAGES):
        if not stages or stages[0].start != 0.0:
            raise ValueError("a curriculum needs stages, the first starting at 0.0")
        if any(b.start < a.start for a, b in itertools.pairwise(stages)):
            raise ValueError(f"curriculum stages must start in order, got {[s.start for s in stages]}")
        self.base = base
        self.stages = tuple(stages)
        self._settings = [dataclasses.replace(base, n_objects=s.n_objects, min_visible=s.min_visible)
                          for s in self.stages]

    def stage_at(self, progress: float) -> int:
        """The index of the stage in force at `progress` (0..1)."""
        return max(i for i, s in enumerate(self.stages) if s.start <= progress)

    def settings_at(self, progress: float) -> EpisodeSettings:
        return self._settings[self.stage_at(progress)]

    @property
    def final(self) -> EpisodeSettings:
        """The last stage's settings: the task the held-out eval measures."""
        return self._settings[-1]


class SampleEncoder:
    """Turns episodes into `Sample`s for one tokenizer (a `PreTrainedTokenizerFast`) and input size."""

    def __init__(self, tokenizer, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                 vocabulary: ActionVocabulary = DEFAULT_VOCABULARY):
        self.tokenizer = tokenizer
        self.vocabulary = vocabulary
        self.image = ImageSettings(width=image_size[0], height=image_size[1])
        self.width, self.height = image_size
        vocab = tokenizer.get_vocab()
        missing = [t for t in (*SPECIAL_TOKENS, *vocabulary.all_tokens) if t not in vocab]
        if missing:
            raise ValueError(f"the tokenizer lacks the tokens {missing[:5]}: build it with "
                             f"export.tiny.build_tokenizer (Qwen's specials + the 43 action tokens)")
        self.token_ids = {t: int(vocab[t]) for t in SPECIAL_TOKENS}
        backend = tokenizer.backend_tokenizer
        self.grammar = OutputGrammar(vocab, vocabulary, self.width, self.height,
                                     corner_separator=corner_separator_tokens(
                                         lambda text: backend.encode(text, add_special_tokens=False).tokens))
        self._special = [t for t in SPECIAL_TOKENS if t != "<|image_pad|>"]

    @property
    def grid(self) -> tuple[int, int]:
        """The merged image token grid (rows, columns)."""
        return self.height // self.image.factor, self.width // self.image.factor

    def encode(self, text: str) -> list[int]:
        """Token ids of `text` as the bundle's tokenizer.json writes them (special tokens kept)."""
        return self.tokenizer.backend_tokenizer.encode(text, add_special_tokens=False).ids

    def input_box(self, episode: Episode, frame_box: Sequence[float] | None = None
                  ) -> tuple[int, int, int, int]:
        """The truth box (or `frame_box`, in start-frame pixels) in whole model-input pixels, clipped to
        the image (x1 < x2, y1 < y2)."""
        cam = episode.camera
        sx, sy = self.width / cam.width_px, self.height / cam.height_px
        x1, y1, x2, y2 = episode.truth_box if frame_box is None else frame_box
        bx1 = min(max(round(x1 * sx), 0), self.width - 1)
        by1 = min(max(round(y1 * sy), 0), self.height - 1)
        bx2 = min(max(round(x2 * sx), bx1 + 1), self.width)
        by2 = min(max(round(y2 * sy), by1 + 1), self.height)
        return bx1, by1, bx2, by2

    def answer_text(self, box: tuple[int, int, int, int], episode: Episode) -> str:
        """The answer the grammar accepts: box, the truth action's tokens (edge.actions), end of turn."""
        x1, y1, x2, y2 = box
        action = "".join(self.vocabulary.encode(episode.truth_action))
        return f"<|box_start|>({x1},{y1}),({x2},{y2})<|box_end|>{action}<|im_end|>"

    def answer_ids(self, box: tuple[int, int, int, int], episode: Episode) -> list[int]:
        """`answer_text` as token ids, checked against the output grammar (ValueError if it refuses)."""
        ids = self.encode(self.answer_text(box, episode))
        parsed = self.grammar.parse(ids)
        if parsed.bbox != box or parsed.action != self.vocabulary.decode(list(parsed.action_tokens)):
            raise ValueError(f"answer for {episode.to_dict()} does not read back: {parsed}")
        return ids

    def prompt_ids(self, instruction: str) -> np.ndarray:
        """The chat prompt (default template, as the bundle's prompt.json), image pads included."""
        n = self.grid[0] * self.grid[1]
        return build_prompt_ids(self.encode, instruction, n, image_pad_id=self.token_ids["<|image_pad|>"],
                                special_tokens=self._special)

    def sample(self, episode: Episode) -> Sample:
        """The `Sample` of one episode: its start frame rendered and preprocessed, prompt and answer."""
        cam = episode.open_camera()  # one scene for the frame and the dense targets
        try:
            prepared = prepare_image(_resize_like_runtime(cam.render(episode.start_pose), self.width,
                                                          self.height), self.image, color="rgb")
            found = cam.targets(episode.start_pose)
            frame_size = (cam.camera_model.width_px, cam.camera_model.height_px)
        finally:
            cam.close()
        box = self.input_box(episode)
        prompt = self.prompt_ids(episode.instruction)
        answer = self.answer_ids(box, episode)
        pointer = self._token_at(box)
        labels, boxes = self.dense_targets(episode, found, frame_size, box, pointer)
        ids = np.concatenate([prompt, np.asarray(answer, np.int64)])
        return Sample(ids, len(prompt), prepared.pixel_values, prepared.grid_thw, box, pointer, episode,
                      labels, boxes)

    def token_at(self, box: Sequence[float]) -> int:
        """The merged token (row-major) under the centre of `box` (model-input pixels)."""
        return self._token_at(box)

    def box_tokens(self, box: tuple[int, int, int, int]) -> np.ndarray:
        """bool [n_tokens]: the tokens `dense_targets` gives an object of `box` (their centres inside it,
        and the token under its centre)."""
        rows, cols = self.grid
        f = self.image.factor
        cx, cy = (np.arange(cols) + 0.5) * f, (np.arange(rows) + 0.5) * f
        x1, y1, x2, y2 = box
        inside = ((cy[:, None] >= y1) & (cy[:, None] < y2) & (cx[None, :] >= x1) & (cx[None, :] < x2))
        inside = inside.reshape(-1)
        inside[self._token_at(box)] = True
        return inside

    def unit_box(self, box: Sequence[float]) -> np.ndarray:
        """float32 [4]: a model-input pixel box over the input size (0..1), as `token_boxes` holds it."""
        return np.asarray(box, np.float32) / np.array([self.width, self.height] * 2, np.float32)

    def _token_at(self, box: Sequence[float]) -> int:
        """The merged token (row-major) under the centre of `box` (model-input pixels)."""
        cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        f = self.image.factor
        rows, cols = self.grid
        return min(int(cy // f), rows - 1) * cols + min(int(cx // f), cols - 1)

    def dense_targets(self, episode: Episode, found: dict[str, Sequence[float] | None],
                      frame_size: tuple[int, int], target_box: tuple[int, int, int, int],
                      pointer: int) -> tuple[np.ndarray, np.ndarray]:
        """(token_labels, token_boxes): each merged token takes the object whose clipped box covers its
        centre (the one drawn last where several do), or the object whose centre it holds; the target
        wins its own tokens, so the pointer token is always the target's. `found`: every object's box in
        the start frame (`VirtualPTZCamera.targets`), `frame_size` that frame's (width, height)."""
        rows, cols = self.grid
        labels = np.zeros(rows * cols, np.int64)
        boxes = np.zeros((rows * cols, 4), np.float32)
        objects = [(label, self.input_box(episode, b)) for label, b in found.items()
                   if b is not None and label != episode.label and _overlaps(b, frame_size)]
        objects.append((episode.label, target_box))
        for label, box in objects:
            inside = self.box_tokens(box)
            labels[inside] = 1 + LABELS.index(label)
            boxes[inside] = self.unit_box(box)
        assert labels[pointer] == 1 + LABELS.index(episode.label)
        return labels, boxes


class SampleStream:
    """Train-split samples in a fixed order: sample `position` is episode `position` of run `seed`, with
    the curriculum's settings at the progress it is drawn at. `position` is the data position a
    checkpoint records (`--resume` continues from it)."""

    def __init__(self, encoder: SampleEncoder, curriculum: Curriculum, seed: int = 0, position: int = 0):
        if curriculum.base.split != "train":
            raise ValueError(f"training samples must come from the train split, not "
                             f"{curriculum.base.split!r}")
        self.encoder, self.curriculum, self.seed, self.position = encoder, curriculum, seed, position

    def batch(self, size: int, progress: float) -> list[Sample]:
        """The next `size` samples (the position advances past them and any episode skipped)."""
        settings = self.curriculum.settings_at(progress)
        out = []
        while len(out) < size:
            sample = sample_at(self.encoder, self.seed, self.position, settings)
            self.position += 1
            if sample is not None:
                out.append(sample)
        return out


def sample_at(encoder: SampleEncoder, seed: int, position: int, settings: EpisodeSettings) -> Sample | None:
    """The training sample at data `position` of run `seed` under `settings`, or None where that episode
    is skipped (its scene has no completable target): what every stream, inline or made ahead, draws."""
    episode = _episode_or_none(seed, position, settings)
    return None if episode is None else encoder.sample(episode)


def eval_samples(encoder: SampleEncoder, settings: EpisodeSettings, count: int,
                 seed: int = 0) -> list[Sample]:
    """`count` held-out samples: episodes 0..count-1 of the EVAL split with `settings`, always first looks
    from wide (the paper's task), whatever share of second looks the training settings have."""
    held_out = dataclasses.replace(settings, split="eval", relook_share=0.0)
    out, index = [], 0
    while len(out) < count:
        episode = _episode_or_none(seed, index, held_out)
        index += 1
        if episode is not None:
            out.append(encoder.sample(episode))
    return out


def _episode_or_none(seed: int, index: int, settings: EpisodeSettings) -> Episode | None:
    """The episode, or None where its scene has no completable target under these settings (a
    one-object scene whose object no start pose sees whole): skipped, deterministically."""
    try:
        return make_episode(seed, index, settings)
    except EpisodeError:
        return None


def _resize_like_runtime(frame_bgr: np.ndarray, width: int, height: int) -> np.ndarray:
    """The model-input RGB image the runtime makes of a BGR frame, by Pillow itself: the runtime's
    `resize_bicubic_like_pil` is bit-exact with `PIL.Image.resize(BICUBIC)` (tests/edge/inference check
    it) and Pillow is 3-8x faster, a quarter of a training step's time on these 640x480 frames."""
    from PIL import Image

    rgb = np.ascontiguousarray(frame_bgr[..., ::-1])
    return np.asarray(Image.fromarray(rgb).resize((width, height), Image.BICUBIC))


def _overlaps(box: Sequence[float], frame_size: tuple[int, int]) -> bool:
    """Whether a start-frame box reaches into a frame of `frame_size` (width, height) at all."""
    return box[2] > 0 and box[3] > 0 and box[0] < frame_size[0] and box[1] < frame_size[1]


def default_settings(camera_spec: str = DEFAULT_CAMERA_SPEC, *,
                     episodes_per_scene: int = 8) -> EpisodeSettings:
    """The train split's base settings from a virtual-camera template (appearance scenes by default)."""
    return EpisodeSettings.from_spec(camera_spec, split="train", episodes_per_scene=episodes_per_scene)

