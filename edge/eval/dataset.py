"""`eyevla-edge dataset`: recorded looks a person labelled -> fine-tuning samples in EyeVLA's answer format.

Each look whose box a person confirmed or corrected (`labels.jsonl` beside its recording,
`edge.daemon.labels`) becomes one sample: the before frame resized to the model input (the runtime's
Pillow-exact bicubic, so the box's coordinates are that image's pixels), the instruction, and the
answer the constrained decoder writes: the box in model-input pixels, then the action tokens of the
action the camera geometry takes from that box (`edge.geometry.bbox_to_action` from the look's start
pose through its recorded camera model: the paper's pseudo-label), rounded to the codec and kept in
the live limits the look was decided under, as the grammar would. Rejected looks never become
samples; unlabelled ones only with `include_unconfirmed` (the model's own box, marked "unconfirmed").

The layout (docs/recordings.md has an example of each line):
    images/<look_id>.png   the model input image
    train.jsonl            Qwen2.5-VL fine-tuning conversations (qwen-vl-finetune's / LLaMA-Factory's
                           sharegpt layout): {"id", "image", "conversations": [human "<image>…", gpt answer]}
    samples.jsonl          one sample a line with every field (box in frame and input pixels, action
                           values and tokens, the answer with its end of turn, pose, limits, camera,
                           label, recording, bundle): what a trainer of this repository reads
    dataset.json           the options and what was kept out, by reason
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.actions import DEFAULT_VOCABULARY, ActionVocabulary
from edge.daemon.labels import read_labels
from edge.daemon.record_format import RecordedLook, limits_from_json, read_recording, recordings_in
from edge.geometry import CameraModel, bbox_to_action
from edge.inference.preprocess import resize_bicubic_like_pil
from edge.inference.runtime import clamped_axes, fit_action

IMAGE_TOKEN = "<image>"  # where Qwen2.5-VL fine-tuning tools put <|vision_start|><|image_pad|>…<|vision_end|>
END_OF_TURN = "<|im_end|>"


@dataclass
class DatasetResult:
    """What `build_dataset` wrote: the samples (as in samples.jsonl) and the looks kept out, by reason."""

    out: Path
    samples: list[dict[str, Any]] = field(default_factory=list)
    excluded: Counter = field(default_factory=Counter)
    looks: int = 0

    def summary(self) -> dict[str, Any]:
        labels = Counter(s["label"] for s in self.samples)
        return {"looks": self.looks, "samples": len(self.samples), "by_label": dict(labels),
                "excluded": dict(self.excluded)}


def input_box(box: Sequence[float], frame_size: Sequence[int], input_size: Sequence[int]
              ) -> tuple[int, int, int, int]:
    """A frame-pixel box in whole model-input pixels, clipped to the image, x1 < x2, y1 < y2 (as the
    reference model's training samples, export/train/data.py)."""
    (fw, fh), (w, h) = frame_size, input_size
    sx, sy = w / fw, h / fh
    x1 = min(max(round(box[0] * sx), 0), w - 1)
    y1 = min(max(round(box[1] * sy), 0), h - 1)
    x2 = min(max(round(box[2] * sx), x1 + 1), w)
    y2 = min(max(round(box[3] * sy), y1 + 1), h)
    return x1, y1, x2, y2


def answer_text(box: Sequence[int], action_tokens: Sequence[str]) -> str:
    """The assistant's answer without its end of turn: `<|box_start|>(x1,y1),(x2,y2)<|box_end|>` + tokens."""
    x1, y1, x2, y2 = box
    return f"<|box_start|>({x1},{y1}),({x2},{y2})<|box_end|>{''.join(action_tokens)}"


def sample_of(look: RecordedLook, box: Sequence[float], label: str, input_size: Sequence[int] | None,
              vocabulary: ActionVocabulary) -> tuple[dict[str, Any], np.ndarray]:
    """One look's sample (samples.jsonl's fields) and its model input image (BGR). ValueError when the
    look cannot make one (no before frame)."""
    d = look.data
    frame = look.before_bgr()
    if frame is None:
        raise ValueError("no before frame")
    fh, fw = frame.shape[:2]
    size = tuple(input_size or d["decision"].get("input_size") or (fw, fh))
    camera = CameraModel.from_dict(d["camera_model"])
    if (camera.width_px, camera.height_px) != (fw, fh):
        camera = camera.scaled_to(fw, fh)
    start = d["start_pose"]
    pose = (start["pan_deg"], start["tilt_deg"], start["zoom_units"])
    wanted = bbox_to_action(box, camera, pose)
    action = fit_action(wanted, vocabulary, limits_from_json(d.get("limits")))
    tokens = vocabulary.encode(action)
    in_box = input_box(box, (fw, fh), size)
    rgb = resize_bicubic_like_pil(np.ascontiguousarray(frame[..., ::-1]), size[1], size[0])
    answer = answer_text(in_box, tokens)
    sample = {"id": look.look_id, "image": f"images/{look.look_id}.png", "image_size": list(size),
              "instruction": look.instruction, "box": list(in_box), "box_frame": [round(v, 2) for v in box],
              "frame_size": [fw, fh], "action": action.as_dict(), "action_tokens": tokens,
              "geometry_clamped": list(clamped_axes(wanted, action, vocabulary)),
              "answer": answer + END_OF_TURN, "label": label, "start_pose": start,
              "limits": d.get("limits"), "camera_model": d["camera_model"],
              "recording": str(look.path), "bundle": (d.get("bundle") or {}).get("sha256")}
    return sample, np.ascontiguousarray(rgb[..., ::-1])


def conversation(sample: dict[str, Any]) -> dict[str, Any]:
    """train.jsonl's line: the image path and the two turns (the tool's chat template adds the system
    prompt and the end of each turn)."""
    return {"id": sample["id"], "image": sample["image"],
            "conversations": [{"from": "human", "value": IMAGE_TOKEN + sample["instruction"]},
                              {"from": "gpt", "value": sample["answer"].removesuffix(END_OF_TURN)}]}


def build_dataset(paths: Sequence[str | Path], out_dir: str | Path, *, include_unconfirmed: bool = False,
                  input_size: Sequence[int] | None = None,
                  vocabulary: ActionVocabulary = DEFAULT_VOCABULARY) -> DatasetResult:
    """Every labelled look of the recordings `paths` (files or directories) as samples in `out_dir`.
    `input_size` (width, height): the model input; by default each look's, as its bundle had it."""
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    result = DatasetResult(out)
    labels: dict[Path, dict[str, Any]] = {}
    seen: set[str] = set()
    for path in recordings_in(paths):
        if path.parent not in labels:
            labels[path.parent] = read_labels(path.parent)
        for look in read_recording(path).looks():
            result.looks += 1
            label = labels[path.parent].get(look.look_id)
            if look.look_id in seen:
                result.excluded["duplicate look_id"] += 1
                continue
            seen.add(look.look_id)
            if label is not None and label.verdict == "rejected":
                result.excluded["rejected"] += 1
                continue
            if label is None and not include_unconfirmed:
                result.excluded["unconfirmed (no label; --include-unconfirmed keeps them)"] += 1
                continue
            box = label.box if label is not None else look.bbox
            if not look.data.get("camera_model"):
                result.excluded["no camera model recorded (run the daemon with --calibration)"] += 1
                continue
            try:
                sample, image = sample_of(look, box, label.verdict if label else "unconfirmed", input_size,
                                          vocabulary)
            except ValueError as exc:
                result.excluded[str(exc)] += 1
                continue
            if not cv2.imwrite(str(out / sample["image"]), image):
                raise OSError(f"could not write {out / sample['image']}")
            result.samples.append(sample)
    _write_jsonl(out / "train.jsonl", [conversation(s) for s in result.samples])
    _write_jsonl(out / "samples.jsonl", result.samples)
    summary = {"recordings": [str(p) for p in recordings_in(paths)],
               "include_unconfirmed": include_unconfirmed,
               "input_size": list(input_size) if input_size else None, **result.summary()}
    (out / "dataset.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    return result


def _write_jsonl(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    with open(path, "w", encoding="utf-8") as f:
        for row in rows:
            f.write(json.dumps(row, ensure_ascii=False) + "\n")
