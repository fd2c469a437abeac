"""`eyevla-export train`: train a small Qwen2.5-VL EyeVLA from scratch on virtual-camera episodes.

The model is `Qwen2_5_VLForConditionalGeneration` with `export.tiny`'s tokenizer (Qwen's specials + the
43 action tokens) and config builder (`--size tiny`, or `reference`: the notes' prototype-B shape,
~3M parameters). Samples come from `export.train.data` (train split, curriculum); the loss is the
answer tokens' cross-entropy, plus an auxiliary loss (`export.train.auxiliary`): `dense` (the default)
supervises the LM's own retrieval of the target (image-token classes, grid positions and boxes, one
attention head's mass on the target, the retrieved box), `pointer` a side head's pick of the target's
centre token at `<|box_start|>` (REFERENCE-MODEL-NOTES.md: supervise the language model's choice).
Off by default: `size_weight` (the retrieved box's log size) and `zoom_weight` (the zoom tokens' own weight).
`--dataset DIR` (`export.train.recorded`) draws a share of each batch from recorded looks a person
labelled (`eyevla-edge dataset`), whose dense terms that need every object are masked.

`--out` is the checkpoint directory itself, exactly what `eyevla-export build` reads (config,
safetensors, tokenizer, preprocessor_config.json), written every `checkpoint_s` and at the end, with
`train-state.pt` (optimizer, step, data position, auxiliary heads) for `--resume`, `train-log.json` and
`loss.png`. A held-out eval (eval-split episodes, grammar-constrained greedy decoding with
`export.verify.torch_greedy`: IoU > 0.5, the decoded action's errors and its completion) runs every
`eval_s` and at the end. `train-log.json` appends across resumes: every logged step and eval, and one
`runs` entry per sitting (when, the CPU, threads, the step and samples it started from); a run started
from a shipped checkpoint (`export.train.state.warm_start`) keeps that checkpoint's own log under
`history`. SIGTERM or SIGINT stop the loop after the current step, with a last eval and checkpoint.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import shutil
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edge.sim.scene import LABELS
from export.progress import format_seconds
from export.train.auxiliary import (
    ATTENTION_WEIGHT,
    AUX_LOSSES,
    LayerTap,
    aux_heads,
    dense_losses,
    pointer_loss,
    retrieval_layer,
)
from export.train.curve import plot_loss
from export.train.data import (
    DEFAULT_CAMERA_SPEC,
    DEFAULT_IMAGE_SIZE,
    DEFAULT_STAGES,
    Curriculum,
    Sample,
    SampleEncoder,
    SampleStream,
    Stage,
    default_settings,
    eval_samples,
)
from export.train.heldout import evaluate
from export.train.precision import PRECISIONS, autocast, cpu_name, resolve_precision
from export.train.prefetch import PrefetchedStream
from export.train.recorded import (
    DatasetError,
    RecordedStream,
    mix_line,
    open_datasets,
    read_datasets,
    recorded_count,
)
from export.train.schedule import SampleSchedule, TrainingClock, lr_factor

SIZES = ("tiny", "reference")
# The curricula: the default, and the eval task's stage alone (a run continued from a trained model).
STAGES = {"full": DEFAULT_STAGES, "final": (Stage(0.0, DEFAULT_STAGES[-1].n_objects,
                                                  DEFAULT_STAGES[-1].min_visible),)}
# What a resumed run keeps from the run it continues, whatever it is given: the data it trains on.
KEPT_ON_RESUME = ("image_size", "camera_spec", "stages", "size")
# What it keeps unless this sitting gives it: the recipe (a run from before these were kept: NEW_RUN's).
KEPT_UNLESS_GIVEN = ("lr", "aux_layer", "digit_weight", "action_weight", "relook_share", "size_weight",
                     "zoom_weight")
# A new run's values for what this sitting did not give (aux_layer None: the middle layer; zoom_weight
# None: action_weight's).
NEW_RUN = {"lr": 1e-3, "digit_weight": 1.0, "action_weight": 1.0, "relook_share": 0.0, "size_weight": 0.0}
STATE_FILE = "train-state.pt"
LOG_FILE = "train-log.json"
PLOT_FILE = "loss.png"
BEST_DIR = "best"  # the checkpoint of the best held-out eval so far (IoU > 0.5, then mean IoU)
# The reference size: REFERENCE-MODEL-NOTES.md's prototype B (vision 4 blocks of 128, LM 4 layers of 192).
REFERENCE_TEXT = dict(hidden_size=192, intermediate_size=512, num_hidden_layers=4, num_attention_heads=6,
                      num_key_value_heads=2,
                      rope_parameters={"rope_type": "default", "rope_theta": 1e4, "mrope_section": [4, 6, 6]})
REFERENCE_VISION = dict(depth=4, hidden_size=128, intermediate_size=256, num_heads=4,
                        fullatt_block_indexes=[1, 3])


class TrainError(ValueError):
    """Training options or an output directory that cannot work (the message names the fix)."""


@dataclass
class TrainConfig:
    """One run's settings (saved in the log; a resumed run keeps the model and data settings)."""

    out: str
    steps: int | None = None
    minutes: float | None = None  # training minutes (pauses excluded), resumed sittings included
    samples: int | None = None  # a schedule over this many samples from where it started (SampleSchedule)
    sitting_minutes: float | None = None  # this sitting stops after so many training minutes
    device: str = "cpu"
    seed: int = 0
    size: str = "reference"
    batch: int = 16
    lr: float | None = None  # the peak learning rate (kept on resume unless given; a new run: NEW_RUN's)
    warmup_steps: int = 50
    weight_decay: float = 0.01
    aux: str = "dense"
    aux_weight: float = 1.0
    aux_layer: int | None = None  # dense: the supervised LM layer k (None: the middle one)
    # The recipe's weights, which a resumed run keeps unless given (None: its own; a new run: NEW_RUN's).
    digit_weight: float | None = None  # the answer loss's weight on digit tokens (the box coordinates)
    action_weight: float | None = None  # its weight on the action tokens (start, coins, end)
    # size_weight: the answer box's log-size term (auxiliary.answer_size_loss, 0: off); zoom_weight: the
    # answer loss's weight on the zoom tokens alone (None: action_weight's).
    size_weight: float | None = None
    zoom_weight: float | None = None
    eval_count: int = 50
    eval_s: float = 300.0
    checkpoint_s: float = 300.0
    log_every: int = 10
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    camera_spec: str = DEFAULT_CAMERA_SPEC
    threads: int = 1  # 2 threads on a shared 2-core machine were 100x slower per op than 1
    precision: str = "auto"  # export.train.precision: bf16 autocast where the CPU has it natively
    data_workers: int = 1  # N >= 1: the samples are made ahead in N worker processes (export.train.prefetch)
    stages: str = "full"  # the curriculum: "full" (DEFAULT_STAGES) or "final" (the eval task throughout)
    datasets: tuple[str, ...] = ()  # `eyevla-edge dataset` directories (export.train.recorded)
    dataset_share: float | None = None  # the share of each batch drawn from them (None: 0.25)
    relook_share: float | None = None  # the share of second-look episodes (EpisodeSettings.relook_share)

    def recipe(self, name: str) -> Any:
        """The recipe value `name` (a KEPT_UNLESS_GIVEN field): the one given or kept, else NEW_RUN's."""
        value = getattr(self, name)
        return NEW_RUN.get(name) if value is None else value

    def check(self) -> None:
        if self.steps is None and self.minutes is None and self.samples is None:
            raise TrainError("give --samples N, --steps N or --minutes M (or several: whichever ends first)")
        if (self.steps is not None and self.steps < 1) or (self.minutes is not None and self.minutes <= 0):
            raise TrainError(f"--steps ({self.steps}) must be >= 1 and --minutes ({self.minutes}) > 0")
        if self.samples is not None and self.samples < 1:
            raise TrainError(f"--samples ({self.samples}) must be >= 1")
        if self.sitting_minutes is not None and self.sitting_minutes <= 0:
            raise TrainError(f"--sitting-minutes ({self.sitting_minutes}) must be > 0")
        if self.precision not in PRECISIONS:
            raise TrainError(f"--precision {self.precision!r} is unknown; use one of {PRECISIONS}")
        if self.data_workers < 0:
            raise TrainError(f"--data-workers {self.data_workers}: use N >= 1 worker processes or 0 (inline)")
        if self.size not in SIZES:
            raise TrainError(f"--size {self.size!r} is unknown; use one of {SIZES}")
        if self.aux not in AUX_LOSSES:
            raise TrainError(f"--aux {self.aux!r} is unknown; use one of {AUX_LOSSES}")
        if self.stages not in STAGES:
            raise TrainError(f"stages {self.stages!r} is unknown; use one of {tuple(STAGES)}")
        if self.batch < 1 or (self.lr is not None and self.lr <= 0):
            raise TrainError(f"batch ({self.batch}) must be >= 1 and lr ({self.lr}) > 0")
        if self.size_weight is not None and self.size_weight < 0:
            raise TrainError(f"--size-weight ({self.size_weight}) must be >= 0 (0: off)")
        if self.size_weight and self.aux not in ATTENTION_WEIGHT:
            raise TrainError(f"--size-weight is a term on the answer box head of --aux dense or dense+query, "
                             f"not --aux {self.aux}")
        if self.zoom_weight is not None and self.zoom_weight <= 0:
            raise TrainError(f"--zoom-weight ({self.zoom_weight}) must be > 0")
        if self.dataset_share is not None and not self.datasets:
            raise TrainError("--dataset-share is the share of recorded looks in a batch: give --dataset DIR "
                             "too")
        if self.dataset_share is not None and not 0 < self.dataset_share <= 1:
            raise TrainError(f"--dataset-share ({self.dataset_share}) must lie in (0, 1]; 1: the recorded "
                             f"looks alone")


# ---------------------------------------------------------------------------------- the model
def build_model(size: str, tokenizer, seed: int):
    """A random-init EyeVLA model of `size`, from export.tiny's config (reference: bigger layers)."""
    import torch
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    from edge.actions import DEFAULT_VOCABULARY
    from export.tiny import _config

    config = _config("tiny", tokenizer)
    if size == "reference":
        data = config.to_dict()
        data["text_config"].update(REFERENCE_TEXT)
        data["text_config"].pop("layer_types", None)  # derived again from the new layer count
        data["vision_config"].update(REFERENCE_VISION, out_hidden_size=REFERENCE_TEXT["hidden_size"])
        config = Qwen2_5_VLConfig(**data)
    torch.manual_seed(seed)
    model = Qwen2_5_VLForConditionalGeneration(config)
    rows = config.text_config.vocab_size + len(DEFAULT_VOCABULARY)  # as export.tiny: + the action tokens
    model.resize_token_embeddings(rows, mean_resizing=False)
    model.generation_config.do_sample = False
    return model


def collate(samples: list[Sample], pad_id: int, image_pad_id: int, device: str) -> dict[str, Any]:
    """A right-padded batch: model inputs, answer targets (-100 elsewhere), the auxiliary targets."""
    import torch

    seq = max(len(s.input_ids) for s in samples)
    ids = np.full((len(samples), seq), pad_id, np.int64)
    mask = np.zeros((len(samples), seq), np.int64)
    labels = np.full((len(samples), seq), -100, np.int64)
    for i, s in enumerate(samples):
        n = len(s.input_ids)
        ids[i, :n], mask[i, :n] = s.input_ids, 1
        labels[i, s.answer_start:n] = s.input_ids[s.answer_start:]
    t = {k: torch.from_numpy(v).to(device) for k, v in (("input_ids", ids), ("attention_mask", mask))}
    queries = np.zeros_like(labels, bool)
    queries[:, :-1] = labels[:, 1:] != -100  # position p predicts answer token p + 1
    return {**t, "labels": torch.from_numpy(labels).to(device),
            "pixel_values": torch.from_numpy(np.concatenate([s.pixel_values for s in samples])).to(device),
            "image_grid_thw": torch.tensor([s.grid_thw for s in samples], device=device),
            "mm_token_type_ids": (t["input_ids"] == image_pad_id).long(),
            "box_start": torch.tensor([s.answer_start for s in samples], device=device),
            "pointer": torch.tensor([s.pointer for s in samples], device=device),
            "answer_queries": torch.from_numpy(queries).to(device),
            "token_labels": torch.from_numpy(np.stack([s.token_labels for s in samples])).to(device),
            "token_boxes": torch.from_numpy(np.stack([s.token_boxes for s in samples])).to(device),
            "target_label": torch.tensor([s.target_label for s in samples], device=device),
            "target_tokens": torch.from_numpy(np.stack([s.target_tokens for s in samples])).to(device),
            "target_box": torch.from_numpy(np.stack([s.token_boxes[s.pointer] for s in samples])).to(device)}


def losses(model, heads, batch: dict[str, Any], image_pad_id: int, aux: str,
           tap: LayerTap | None = None, token_weights=None, size_weight: float = 0.0) -> dict[str, Any]:
    """{"text": answer-token cross-entropy, + the parts of the `aux` loss (export.train.auxiliary)}; `tap`
    (dense only) is the `LayerTap` hooked into `model`; `token_weights` [vocab] weighs the answer
    tokens by their target (a weighted mean); `size_weight` > 0 (dense only) adds `answer_size`."""
    import torch.nn.functional as F

    inputs = {k: batch[k] for k in ("input_ids", "attention_mask", "pixel_values", "image_grid_thw",
                                    "mm_token_type_ids")}
    hidden = model.model(**inputs).last_hidden_state  # [B, S, H]
    targets = batch["labels"][:, 1:]
    where = targets != -100  # position p predicts token p + 1
    logits = model.lm_head(hidden[:, :-1][where])
    out = {"text": F.cross_entropy(logits.float(), targets[where], weight=token_weights)}
    image_mask = batch["input_ids"] == image_pad_id
    if aux == "pointer":
        out["pointer"] = pointer_loss(heads, hidden, batch, image_mask)
    elif aux in ATTENTION_WEIGHT:  # dense, dense+query
        out.update(dense_losses(heads, tap.seen, batch, image_mask, ATTENTION_WEIGHT[aux], size_weight))
    return out


# ---------------------------------------------------------------------------------- files
def _write_log(out: Path, log: dict[str, Any]) -> None:
    tmp = out / (LOG_FILE + ".tmp")
    tmp.write_text(json.dumps(log, indent=1) + "\n", encoding="utf-8")
    tmp.replace(out / LOG_FILE)


def _merit(result: dict[str, Any]) -> tuple[float, float]:
    return result["iou50"], result["mean_iou"]


def save(out: Path, model, tokenizer, preprocessor: Path, state: dict[str, Any] | None) -> None:
    """The checkpoint (build-readable) and the resume state (None: none), each replaced whole."""
    import torch

    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".saving"
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp)
    tokenizer.save_pretrained(tmp)
    if preprocessor != tmp / preprocessor.name:
        shutil.copyfile(preprocessor, tmp / "preprocessor_config.json")
    if state is not None:
        torch.save(state, tmp / STATE_FILE)
    for f in tmp.iterdir():
        f.replace(out / f.name)
    tmp.rmdir()


# ---------------------------------------------------------------------------------- the run
def _start(cfg: TrainConfig, out: Path, resume: bool, say: Callable[[str], None]):
    """(model, tokenizer, state or None): a fresh model, or the one in `out` when resuming."""
    import torch
    from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration

    from export.tiny import make_checkpoint

    has_state = (out / STATE_FILE).is_file()
    if resume:
        if not has_state:
            raise TrainError(f"--resume: {out} holds no {STATE_FILE}; start without --resume")
        tokenizer = AutoTokenizer.from_pretrained(out)
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(out, dtype=torch.float32)
        state = torch.load(out / STATE_FILE, weights_only=False)
        for name in KEPT_ON_RESUME:  # the run's data settings, whatever this sitting was given
            if name in state.get("config", {}):
                value = state["config"][name]
                setattr(cfg, name, tuple(value) if isinstance(value, list) else value)
        kept = []
        for name in KEPT_UNLESS_GIVEN:  # the run's own, where this sitting gave none
            if getattr(cfg, name) is None and state.get("config", {}).get(name) is not None:
                setattr(cfg, name, state["config"][name])
                if state["config"][name] != NEW_RUN.get(name):  # what a new run would not do
                    kept.append(f"{name} {state['config'][name]:g}")
        if kept:
            say(f"kept from the run (give the option to change it): {', '.join(kept)}")
        return model, tokenizer, state
    if out.exists() and any(out.iterdir()):
        raise TrainError(f"{out} is not empty; pass --resume to continue that run, or choose a new --out")
    init = make_checkpoint(out / ".init", size="tiny", seed=cfg.seed)  # tokenizer + preprocessor files
    tokenizer = AutoTokenizer.from_pretrained(init)
    model = build_model(cfg.size, tokenizer, cfg.seed)
    shutil.move(init / "preprocessor_config.json", out / "preprocessor_config.json")
    shutil.rmtree(init)
    return model, tokenizer, None


def train(cfg: TrainConfig, *, resume: bool = False, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or continue) a training run; returns the log (also in `out/train-log.json`)."""
    import torch

    cfg.check()
    out = Path(cfg.out)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise TrainError("--device cuda: torch sees no CUDA device here; use --device cpu")
    torch.set_num_threads(max(1, cfg.threads))
    precision, precision_why = resolve_precision(cfg.precision, cfg.device)
    datasets = read_datasets(cfg.datasets, cfg.image_size) if not resume else []  # before --out is written
    model, tokenizer, state = _start(cfg, out, resume, say)
    for name in NEW_RUN:  # what neither this sitting nor the run gave: a new run's
        setattr(cfg, name, cfg.recipe(name))
    cfg.check()
    encoder = SampleEncoder(tokenizer, tuple(cfg.image_size))
    try:
        datasets, cfg.dataset_share = open_datasets(cfg.datasets, cfg.dataset_share, encoder, state, datasets)
    except DatasetError as exc:
        if not resume:  # leave --out as empty as it was
            for f in out.iterdir():
                shutil.rmtree(f) if f.is_dir() else f.unlink()
        raise TrainError(str(exc)) from None
    fingerprints = [d.fingerprint() for d in datasets]
    out.mkdir(parents=True, exist_ok=True)
    model.to(cfg.device).train()
    base = dataclasses.replace(default_settings(cfg.camera_spec), relook_share=cfg.relook_share)
    curriculum = Curriculum(base, STAGES[cfg.stages])
    hidden = model.config.text_config.hidden_size
    head = aux_heads(cfg.aux, hidden, len(LABELS), encoder.grid)
    if head is not None and state is not None and state.get("head") is not None:
        for name in [n for n in head if not any(k.startswith(f"{n}.") for k in state["head"])]:
            del head[name]  # a resumed run keeps the heads it started with (older runs had fewer)
    tap = None
    if head is not None:
        head.to(cfg.device)
    if cfg.aux in ATTENTION_WEIGHT:
        layers = model.config.text_config.num_hidden_layers
        k = retrieval_layer(layers) if cfg.aux_layer is None else cfg.aux_layer
        if not 0 < k < layers:
            raise TrainError(f"--aux-layer {k} must lie in 1..{layers - 1} (the LM has {layers} layers)")
        tap = LayerTap(model, k)
        tap.first(model)
    params = list(model.parameters()) + (list(head.parameters()) if head is not None else [])
    groups = [{"params": list(model.parameters())}]  # group 0: the model; group 1: the auxiliary heads
    if head is not None:
        groups.append({"params": list(head.parameters())})
    opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.98))
    # A run started from trained weights trains its new heads alone first (their random gradients
    # would otherwise pull the trained model around); the model's warm-up starts after them.
    heads_first = int(state.get("heads_first", 0)) if state is not None else 0
    log: dict[str, Any] = {"config": asdict(cfg), "runs": [], "train": [], "eval": []}
    log["datasets"] = fingerprints
    step, position, elapsed_before = 0, 0, 0.0
    if state is not None:
        if state.get("optimizer") is not None:  # None: a run started from a checkpoint's weights
            opt.load_state_dict(state["optimizer"])
        if head is not None and state.get("head") is not None:
            head.load_state_dict(state["head"])
        step, position, elapsed_before, log["train"], log["eval"] = (
            state["step"], state["position"], state["elapsed_s"], state["train"], state["eval"])
        log["runs"] = list(state.get("runs", []))
        for key in ("history", "best"):
            if state.get(key):
                log[key] = state[key]
    schedule = _schedule(cfg, state, position, say)
    log["runs"].append({**sitting(cfg, step, position, elapsed_before), "precision": precision,
                        "data_workers": cfg.data_workers,
                        **({"schedule": schedule.to_dict()} if schedule else {})})
    stream = (PrefetchedStream(encoder, curriculum, cfg.seed, position, workers=cfg.data_workers)
              if cfg.data_workers else SampleStream(encoder, curriculum, seed=cfg.seed, position=position))
    recorded = (RecordedStream(encoder, datasets, seed=cfg.seed,
                               position=int((state or {}).get("dataset_position", 0))) if datasets else None)
    if recorded is not None:
        log["runs"][-1]["start_recorded"] = recorded.position
    held_out = (eval_samples(encoder, curriculum.final, cfg.eval_count, seed=cfg.seed)
                if cfg.eval_count else [])
    pad_id, image_pad = int(tokenizer.pad_token_id), encoder.token_ids["<|image_pad|>"]
    weights = answer_weights(encoder, model.config.text_config.vocab_size, cfg)
    n_params = sum(p.numel() for p in model.parameters())
    say(f"training {cfg.size} ({n_params / 1e6:.2f}M parameters) on {cfg.device}, batch {cfg.batch}, "
        f"aux {cfg.aux}, from step {step} -> {out}")
    say(f"{precision} ({precision_why}), {cfg.threads} thread(s), samples made "
        + {0: "inline", 1: "in a worker process"}.get(cfg.data_workers, f"in {cfg.data_workers} workers")
        + (f"; schedule: samples {schedule.start_samples}..{schedule.end}" if schedule else ""))
    if recorded is not None:
        say(mix_line(datasets, cfg.dataset_share, cfg.aux in ATTENTION_WEIGHT))
    clock = TrainingClock(elapsed_before)
    last_eval = last_ckpt = time.monotonic()
    window: list[dict[str, float]] = []

    def progress_now() -> float:
        """The share of the run done: the first of its step, minute and sample budgets to end."""
        done = [step / cfg.steps] if cfg.steps else []
        if cfg.minutes:
            done.append(clock.total / (cfg.minutes * 60))
        if schedule is not None:
            done.append(schedule.progress(stream.position))
        return max(done)

    def lr_progress() -> float:
        return schedule.progress(stream.position) if schedule is not None else progress_now()

    def sitting_over() -> bool:
        return cfg.sitting_minutes is not None and clock.sitting >= cfg.sitting_minutes * 60

    def checkpoint() -> None:
        state = {"step": step, "position": stream.position, "optimizer": opt.state_dict(),
                 "dataset_position": recorded.position if recorded is not None else 0,
                 "datasets": fingerprints,
                 "head": head.state_dict() if head is not None else None,
                 "elapsed_s": clock.total, "train": log["train"], "schedule": schedule and schedule.to_dict(),
                 "eval": log["eval"], "config": asdict(cfg), "runs": log["runs"],
                 "history": log.get("history"), "heads_first": heads_first, "best": log.get("best")}
        log["runs"][-1].update(end_step=step, end_samples=stream.position,
                               end_elapsed_s=round(state["elapsed_s"], 1), paused_s=round(clock.paused_s, 1))
        if recorded is not None:
            log["runs"][-1]["end_recorded"] = recorded.position
        save(out, model, tokenizer, out / "preprocessor_config.json", state)
        _write_log(out, log)
        plot_loss(out / PLOT_FILE, log)

    def run_eval() -> None:
        if not held_out:
            return
        started = time.monotonic()
        result = {"step": step, "samples": stream.position,
                  "elapsed_s": round(clock.total, 1), **evaluate(model, encoder, held_out)}
        result["eval_s"] = round(time.monotonic() - started, 1)
        best = max(log["eval"], key=_merit, default=None)
        log["eval"].append(result)
        if best is None or _merit(result) > _merit(best):
            save(out / BEST_DIR, model, tokenizer, out / "preprocessor_config.json", None)
            log["best"] = result
        say(f"eval at step {step}: parse {result['parse']:.0%}, IoU>0.5 {result['iou50']:.0%}, mean IoU "
            f"{result['mean_iou']:.3f}, CR@1 {result['cr1']:.0%}, pan/tilt/zoom MAE "
            + "/".join("-" if result[f"{a}_mae"] is None else f"{result[f'{a}_mae']:.1f}"
                       for a in ("pan", "tilt", "zoom"))
            + f", {result['distinct_boxes']} distinct boxes ({result['n']} held-out episodes, "
              f"{result['eval_s']:.0f} s)")

    if state is not None and state.get("init") and not log["eval"]:
        run_eval()  # where a run from trained weights starts, on this run's held-out episodes
    stop: list[int] = []
    previous = {sig: signal.signal(sig, lambda number, _frame: stop.append(number))
                for sig in (signal.SIGTERM, signal.SIGINT)}
    start_progress = progress_now()
    try:
        while progress_now() < 1.0 and not stop and not sitting_over():
            progress = lr_progress()
            opt.param_groups[0]["lr"] = (cfg.lr * lr_factor(step - heads_first, progress, cfg.warmup_steps)
                                         if step >= heads_first else 0.0)
            for g in opt.param_groups[1:]:
                g["lr"] = cfg.lr * lr_factor(step, progress, cfg.warmup_steps)
            mixed = recorded_count(cfg.dataset_share, cfg.batch, step) if recorded is not None else 0
            samples = stream.batch(cfg.batch - mixed, progress) + (recorded.take(mixed) if mixed else [])
            batch = collate(samples, pad_id, image_pad, cfg.device)
            with autocast(precision, cfg.device):
                parts = losses(model, head, batch, image_pad, cfg.aux, tap, weights, cfg.size_weight)
                loss = parts["text"] + cfg.aux_weight * sum(v for k, v in parts.items() if k != "text")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            step += 1
            window.append({k: float(v.detach()) for k, v in parts.items()})
            clock.tick()
            if step % cfg.log_every == 0 or progress_now() >= 1.0:
                spent = clock.sitting
                entry = {"step": step, "samples": stream.position,
                         **({"recorded": recorded.position} if recorded is not None else {}),
                         "lr": opt.param_groups[0]["lr"],
                         "elapsed_s": round(clock.total, 1),
                         "stage": curriculum.stage_at(progress),
                         **{k: float(np.mean([w[k] for w in window])) for k in window[0]}}
                log["train"].append(entry)
                window = []
                drawn = recorded.position - log["runs"][-1]["start_recorded"] if recorded is not None else 0
                rate = (stream.position - position + drawn) / max(spent, 1e-9)
                done = progress_now()
                eta = (1.0 - done) * spent / max(done - start_progress, 1e-9)
                say(f"step {step}" + (f"/{cfg.steps}" if cfg.steps else "") + f" loss {entry['text']:.4f}"
                    + "".join(f" {k} {entry[k]:.3f}" for k in parts if k != "text")
                    + f" lr {entry['lr']:.2e} stage {entry['stage']} {rate:.1f} samples/s"
                    + f" ETA {format_seconds(eta)}")
            now = time.monotonic()
            if now - last_eval >= cfg.eval_s:
                run_eval()
                clock.tick()  # an eval or a checkpoint is training time too
                last_eval = time.monotonic()
            if now - last_ckpt >= cfg.checkpoint_s:
                checkpoint()
                clock.tick()
                last_ckpt = time.monotonic()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        clock.close()
        if isinstance(stream, PrefetchedStream):
            stream.close()
    run_eval()
    if tap is not None:
        tap.remove()
    checkpoint()
    say(f"wrote {out} (step {step}, {stream.position} samples"
        + (f", {recorded.position} recorded" if recorded is not None else "")
        + f"); log {out / LOG_FILE}, curve {out / PLOT_FILE}")
    return log


def answer_weights(encoder: SampleEncoder, vocab_size: int, cfg: TrainConfig) -> Any:
    """The answer loss's per-token-class weights: the box's digits `cfg.digit_weight`, the action tokens
    `cfg.action_weight`, of them the zoom tokens `cfg.zoom_weight` where given, every other token 1
    (None when all are 1; a weight not set counts as NEW_RUN's, as TrainConfig.recipe says)."""
    import torch

    digit, action = cfg.recipe("digit_weight"), cfg.recipe("action_weight")
    zoom = action if cfg.zoom_weight is None else cfg.zoom_weight
    if digit == 1.0 and action == 1.0 and zoom == 1.0:
        return None
    weights = torch.ones(vocab_size, device=cfg.device)
    weights[encoder.encode("0123456789")] = digit
    weights[encoder.encode("".join(encoder.vocabulary.all_tokens))] = action
    weights[encoder.encode("".join(t.token for t in encoder.vocabulary.tokens if t.axis == "zoom"))] = zoom
    return weights


def sitting(cfg: TrainConfig, step: int, samples: int, elapsed_s: float) -> dict[str, Any]:
    """The `runs` entry of one sitting: when and where it ran, and where it started from."""
    import torch

    return {"started_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "cpu": cpu_name(), "threads": cfg.threads, "device": cfg.device, "torch": torch.__version__,
            "batch": cfg.batch, "lr": cfg.lr, "minutes": cfg.minutes, "stages": cfg.stages,
            "aux_layer": cfg.aux_layer, "relook_share": cfg.relook_share, "digit_weight": cfg.digit_weight,
            "action_weight": cfg.action_weight, "size_weight": cfg.size_weight,
            "zoom_weight": cfg.zoom_weight, "start_step": step, "start_samples": samples,
            "start_elapsed_s": round(elapsed_s, 1)}


def _schedule(cfg: TrainConfig, state: dict[str, Any] | None, position: int,
              say: Callable[[str], None]) -> SampleSchedule | None:
    """The run's sample schedule: the state's, continued; a new one from `position` where `--samples`
    starts one; or the state's re-planned to a new `--samples` total (the learning rate moves to it)."""
    kept = SampleSchedule.from_dict((state or {}).get("schedule"))
    if cfg.samples is None or (kept is not None and kept.samples == cfg.samples):
        return kept
    if kept is None:
        return SampleSchedule(position, cfg.samples)
    say(f"--samples {cfg.samples}: the schedule from sample {kept.start_samples} re-planned from "
        f"{kept.samples} samples (the learning rate moves to the new curve's)")
    return SampleSchedule(kept.start_samples, cfg.samples)
