"""Recorded looks as training samples: the datasets `eyevla-edge dataset` writes (`eyevla-export train
--dataset DIR`), mixed into the generated episodes' batches or alone.

A dataset directory holds `samples.jsonl` (one look a line: the model input image's path, the
instruction, the box in model-input pixels, the answer text with its end of turn), `images/` and
`dataset.json` (the options it was written with, the input size among them). `read_dataset` checks it
all before any model is built and refuses, with the fix, a missing, empty or corrupt `samples.jsonl`,
a sample whose image is missing or unreadable, and a dataset written for another model input size.

A recorded sample is preprocessed exactly as a generated one (`export.train.data`): its image is
already the before frame resized to the model input by the runtime's Pillow-exact bicubic, which is
what `_resize_like_runtime` makes of a generated frame (Pillow returns an image of the asked size
unchanged), then `prepare_image`; the prompt is the runtime's, and the answer is tokenized by the run's
tokenizer and read back through the output grammar. A look has only its target's box, not every
object's, so its dense targets are not made up: `Sample.dense` is False, `token_labels` is IGNORE
throughout and `token_boxes` holds the target's box on the target's tokens alone (the tokens
`SampleEncoder.box_tokens` gives it, as for a generated target); `export.train.auxiliary` masks what
needs the other objects or the label.

`RecordedStream` draws them in a fixed order, a fresh permutation of all samples each epoch (seed,
epoch), from `position` on: the data position the resume state keeps beside the episodes'.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edge.inference.preprocess import prepare_image
from export.train.data import IGNORE, Sample, SampleEncoder

SAMPLES_FILE = "samples.jsonl"
SUMMARY_FILE = "dataset.json"
FIELDS = ("id", "image", "image_size", "instruction", "box", "answer")
# The share of each batch drawn from --dataset's recorded looks by default: a quarter keeps most of each
# batch on the generated task, whose dense targets recorded looks cannot give, and a few hundred looks
# from being learnt by heart in the first minutes of a run.
DATASET_SHARE = 0.25
WRITE_HINT = "write it with `eyevla-edge dataset REC --out DIR` (after `eyevla-edge label REC`)"


class DatasetError(ValueError):
    """A dataset directory that cannot be trained on (the message names the fix)."""


@dataclass(frozen=True)
class RecordedRow:
    """One line of samples.jsonl that passed the checks: its fields and the image's path."""

    fields: dict[str, Any]
    image: Path


@dataclass(frozen=True)
class Dataset:
    """One checked dataset directory: its rows and the fingerprint a run records (path, sample count,
    sha256 of samples.jsonl)."""

    path: Path
    rows: tuple[RecordedRow, ...]
    sha256: str

    def fingerprint(self) -> dict[str, Any]:
        """What the run's config and log keep of it, and what a resume must match."""
        return {"path": str(self.path), "samples": len(self.rows), "sha256": self.sha256}


def read_dataset(directory: str | Path, image_size: tuple[int, int]) -> Dataset:
    """The checked dataset in `directory` for a model input of `image_size` (width, height);
    DatasetError when it cannot be trained on."""
    from PIL import Image, UnidentifiedImageError

    path = Path(directory).resolve()
    samples = path / SAMPLES_FILE
    if not samples.is_file():
        raise DatasetError(f"--dataset {directory}: no {SAMPLES_FILE} there; {WRITE_HINT}")
    raw = samples.read_bytes()
    want = list(image_size)
    summary_path = path / SUMMARY_FILE
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DatasetError(f"--dataset {directory}: {SUMMARY_FILE} is missing or unreadable ({exc}); "
                           f"{WRITE_HINT}") from None
    size_hint = (f"this run's model input is {_size(want)}: write the dataset again with `eyevla-edge "
                 f"dataset REC --out DIR --bundle B` and a {_size(want)} bundle")
    if summary.get("input_size") not in (None, want):
        raise DatasetError(f"--dataset {directory} was written for a {_size(summary['input_size'])} model "
                           f"input ({SUMMARY_FILE}); {size_hint}")
    rows = []
    for n, line in enumerate(raw.decode("utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        where = f"--dataset {directory}: {SAMPLES_FILE} line {n}"
        try:
            fields = json.loads(line)
        except ValueError as exc:
            raise DatasetError(f"{where} is not JSON ({exc}); {WRITE_HINT}") from None
        missing = [k for k in FIELDS if not isinstance(fields, dict) or k not in fields]
        if missing:
            raise DatasetError(f"{where} lacks {', '.join(missing)}; {WRITE_HINT}")
        if list(fields["image_size"]) != want:
            raise DatasetError(f"{where} (look {fields['id']}) is a {_size(fields['image_size'])} model "
                               f"input image; {size_hint}")
        image = path / fields["image"]
        if not image.is_file():
            raise DatasetError(f"{where}: the image of look {fields['id']} is missing ({image}); copy the "
                               f"whole dataset directory, or write it again")
        try:
            with Image.open(image) as img:
                img.verify()
                got = list(img.size)
        except (OSError, UnidentifiedImageError) as exc:
            raise DatasetError(f"{where}: the image of look {fields['id']} is unreadable ({exc})") from None
        if got != want:
            raise DatasetError(f"{where}: the image {image.name} is {_size(got)}; {size_hint}")
        rows.append(RecordedRow(fields, image))
    if not rows:
        raise DatasetError(f"--dataset {directory}: {SAMPLES_FILE} holds no sample (no look was confirmed "
                           f"or corrected); label looks with `eyevla-edge label REC`, then write it again")
    return Dataset(path, tuple(rows), hashlib.sha256(raw).hexdigest())


def _size(size: Sequence[int]) -> str:
    return f"{size[0]}x{size[1]}"


def answer_of(encoder: SampleEncoder, fields: dict[str, Any]) -> tuple[tuple[int, int, int, int], list[int]]:
    """(box, answer ids) of a samples.jsonl line, the answer read back through the output grammar
    (DatasetError when it does not parse or names another box)."""
    box = tuple(int(v) for v in fields["box"])
    answer = encoder.encode(fields["answer"])
    try:
        parsed = encoder.grammar.parse(answer)
    except ValueError as exc:
        raise DatasetError(f"look {fields['id']}: its answer is not one this model's grammar writes ({exc}): "
                           f"was the dataset written with another action vocabulary (--bundle)?") from None
    if tuple(parsed.bbox) != box:
        raise DatasetError(f"look {fields['id']}: its answer's box {parsed.bbox} is not its box {list(box)}")
    return box, answer


def check_answers(encoder: SampleEncoder, datasets: Sequence[Dataset]) -> None:
    """Every recorded answer reads back through `encoder`'s grammar (before a run trains on them)."""
    for d in datasets:
        for row in d.rows:
            answer_of(encoder, row.fields)


def recorded_sample(encoder: SampleEncoder, row: RecordedRow) -> Sample:
    """The `Sample` of one recorded look: its image preprocessed as a generated frame is, the prompt,
    the answer read back through the grammar, the target's box on its tokens (no other dense target)."""
    from PIL import Image

    fields = row.fields
    with Image.open(row.image) as img:
        rgb = np.asarray(img.convert("RGB"))
    prepared = prepare_image(rgb, encoder.image, color="rgb")
    box, answer = answer_of(encoder, fields)
    prompt = encoder.prompt_ids(fields["instruction"])
    pointer = encoder.token_at(box)
    n = encoder.grid[0] * encoder.grid[1]
    boxes = np.zeros((n, 4), np.float32)
    boxes[encoder.box_tokens(box)] = encoder.unit_box(box)
    ids = np.concatenate([prompt, np.asarray(answer, np.int64)])
    return Sample(ids, len(prompt), prepared.pixel_values, prepared.grid_thw, box, pointer, None,
                  np.full(n, IGNORE, np.int64), boxes, dense=False)


class RecordedStream:
    """The recorded samples of `datasets` in a fixed order: draw `position` is sample
    `permutation(seed, epoch)[position % n]` of epoch `position // n`, so a resumed run goes on where
    its checkpoint stopped (`position` is kept in the resume state)."""

    def __init__(self, encoder: SampleEncoder, datasets: Sequence[Dataset], seed: int = 0, position: int = 0):
        self.encoder = encoder
        self.rows = [row for d in datasets for row in d.rows]
        if not self.rows:
            raise DatasetError("no recorded sample to train on")
        self.seed, self.position = seed, position
        self._order: tuple[int, np.ndarray] | None = None

    def _index(self, draw: int) -> int:
        epoch, i = divmod(draw, len(self.rows))
        if self._order is None or self._order[0] != epoch:
            self._order = (epoch, np.random.default_rng([self.seed, epoch]).permutation(len(self.rows)))
        return int(self._order[1][i])

    def take(self, count: int) -> list[Sample]:
        """The next `count` samples (the position advances past them)."""
        out = [recorded_sample(self.encoder, self.rows[self._index(self.position + i)]) for i in range(count)]
        self.position += count
        return out


def recorded_count(share: float, size: int, batches: int) -> int:
    """How many of batch number `batches` (0-based) of `size` samples are recorded at `share`: the running
    total stays floor(share x samples so far), so a share of 0.25 with a batch of 2 alternates 0, 1."""
    return int(np.floor(share * size * (batches + 1) + 1e-9)) - int(np.floor(share * size * batches + 1e-9))


def read_datasets(directories: Sequence[str], image_size: Sequence[int]) -> list[Dataset]:
    """The checked --dataset directories at the run's model input size (DatasetError: which and why)."""
    return [read_dataset(d, tuple(image_size)) for d in directories]


def _describe(fingerprints: Sequence[dict[str, Any]]) -> str:
    if not fingerprints:
        return "the generated episodes alone (no --dataset)"
    return " ".join(f"--dataset {d['path']} ({d['samples']} samples, samples.jsonl sha256 {d['sha256'][:12]})"
                    for d in fingerprints)


def open_datasets(directories: Sequence[str], share: float | None, encoder: SampleEncoder,
                  state: dict[str, Any] | None, datasets: Sequence[Dataset] = ()) -> tuple[list[Dataset],
                                                                                           float | None]:
    """(the checked datasets, the share a run draws from them): `datasets` read already, else read
    here at `encoder`'s input size; every answer read back through its grammar. Resuming (`state`), the
    run trains on the recorded looks it started with (the same samples.jsonl, in order) at its share;
    a run that has not trained yet (a warm start, `export.train.state`) takes them now."""
    datasets = list(datasets) or read_datasets(directories, (encoder.width, encoder.height))
    check_answers(encoder, datasets)
    if state is not None:
        before = state.get("datasets") or []
        given = [d.fingerprint() for d in datasets]
        started = state.get("step", 0) > 0 or bool(before)
        if started and [d["sha256"] for d in before] != [d["sha256"] for d in given]:
            raise DatasetError(f"--resume: this run trains on {_describe(before)}, not on "
                               f"{_describe(given)}; resume with the same --dataset (another dataset is "
                               f"a new run: a new --out)")
        kept = state.get("config", {}).get("dataset_share")
        if started and share is not None and kept is not None and share != kept:
            raise DatasetError(f"--resume: this run draws {kept:g} of each batch from its --dataset, not "
                               f"{share:g}; leave --dataset-share out to keep it, or start a new run")
        share = kept if share is None and datasets else share
    if datasets and share is None:
        share = DATASET_SHARE
    return datasets, share


def mix_line(datasets: Sequence[Dataset], share: float, dense: bool) -> str:
    """The line a run prints about its recorded looks (`dense`: under a dense auxiliary loss)."""
    return (f"recorded looks: {sum(len(d.rows) for d in datasets)} sample(s) from "
            + ", ".join(f"{d.path} ({len(d.rows)})" for d in datasets)
            + f", {share:.0%} of each batch" + (" (alone)" if share == 1 else " beside generated episodes")
            + ("; their dense terms are masked (only the target's box is known)" if dense else ""))
