"""The `eyevla-export` command line: checkpoint -> verified ONNX bundle (build-time, needs torch)."""

from __future__ import annotations

import importlib.util
import sys

import click

from export.verify import (
    CLEAR_MARGIN,
    MAX_DELTA_DEG,
    MAX_DELTA_ZOOM_UNITS,
    MAX_MEAN_KL,
    MIN_CLEAR_AGREEMENT,
    MIN_CLEAR_DECISIONS,
    MIN_DECISION_IOU,
    REFERENCE_DTYPES,
)

BUILD_SIDE = ("torch", "transformers", "onnx", "onnxscript", "safetensors")
INSTALL_HINT = "pip install torch==2.13.0 && pip install 'eyevla-edge[export]'"


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="eyevla-edge")
def main() -> None:
    """eyevla-export: turn a fine-tuned EyeVLA checkpoint into an ONNX bundle for eyevla-edge."""


def require_build_side(command: str) -> None:
    """Exit 2 with one line when the `export` extra is missing (a device install has no torch)."""
    missing = [m for m in BUILD_SIDE if importlib.util.find_spec(m) is None]
    if missing:
        click.echo(f"Error: eyevla-export {command} needs the build-time `export` extra, and this install "
                   f"lacks {', '.join(missing)}; install it with `{INSTALL_HINT}` (torch 2.13.0 is the "
                   f"CPU build), or run it on a build machine and copy the result", err=True)
        sys.exit(2)


def _threads(n: int) -> None:
    import torch

    torch.set_num_threads(max(1, n))


@main.command("tiny")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="New checkpoint directory.")
@click.option("--size", type=click.Choice(["tiny", "small"]), default="tiny", show_default=True,
              help="tiny: <1M parameters, for tests; small: Qwen2.5-0.5B's text shape, for benchmarks.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the random weights.")
def tiny(out: str, size: str, seed: int) -> None:
    """Write a random-weight EyeVLA-shaped Qwen2.5-VL checkpoint (offline stand-in for a real one)."""
    require_build_side("tiny")
    from export.tiny import make_checkpoint

    try:
        path = make_checkpoint(out, size=size, seed=seed)
    except (FileExistsError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {size} checkpoint to {path}")


WEIGHT_FORMATS = ("int8", "nbits8", "nbits4", "fp32")
BUILD_TARGETS = ("cpu", "cuda", "openvino", "tensorrt")  # stream_export.TARGETS
TRACED_WEIGHTS = ("int8", "nbits8", "fp32")  # what export/quantize.py can do after a torch.onnx trace


def resolve_weights(weights: str | None, quantize: str | None, int8_method: str | None,
                    default: str = "int8") -> str:
    """The decoder's weight format from `--weights`, or from the older `--quantize`/`--int8-method`.

    --quantize fp32 -> fp32; --quantize int8 -> int8 (or nbits8 with --int8-method nbits8); with none
    of the three, `default` (the target's: int8 for cpu/openvino, nbits8 for cuda).
    --quantize int8 goes with any quantized --weights; a contradiction is refused,
    naming both options.
    """
    if quantize == "fp32" and int8_method is not None:
        raise click.UsageError(f"--int8-method {int8_method} means nothing with --quantize fp32; drop one")
    implied = "fp32" if quantize == "fp32" else ("nbits8" if int8_method == "nbits8" else "int8")
    if weights is None:
        return default if quantize is None and int8_method is None else implied
    if quantize is not None and (quantize == "fp32") != (weights == "fp32"):
        raise click.UsageError(f"--weights {weights} contradicts --quantize {quantize}; pass only --weights")
    if int8_method is not None and implied != weights:
        raise click.UsageError(f"--weights {weights} contradicts --int8-method {int8_method} (which means "
                               f"{implied}); pass only --weights")
    return weights


@main.command("build")
@click.option("--model", "model_dir", required=True, type=click.Path(), help="Checkpoint directory.")
@click.option("--out", required=True, type=click.Path(), help="Bundle directory to create.")
@click.option("--weights", type=click.Choice(WEIGHT_FORMATS), default=None,
              help="Decoder linear layers: int8 (dynamic, MatMulInteger), nbits8/nbits4 (MatMulNBits 8/4-bit "
                   "in blocks of --block-size) or fp32  [default: the target's: int8; nbits8 for cuda; "
                   "fp32 for tensorrt]")
@click.option("--embed", type=click.Choice(["int4", "int8", "fp32"]), default=None,
              help="Embedding table [default: int4 for nbits4, int8 for int8/nbits8, fp32 for fp32; the "
                   "traced exporters: int8 or fp32 as the decoder].")
@click.option("--block-size", type=int, default=None,
              help="Weights per scale along K for nbits4/nbits8 and the int4 embedding (power of 2, >= 16) "
                   "[default: 32].")
@click.option("--quantize", type=click.Choice(["int8", "fp32"]), default=None,
              help="Older spelling: int8 = --weights int8, fp32 = --weights fp32.")
@click.option("--int8-method", type=click.Choice(["dynamic", "nbits8"]), default=None,
              help="Older spelling: dynamic = --weights int8, nbits8 = --weights nbits8.")
@click.option("--image-size", default="448x336", show_default=True,
              help="Model input WIDTHxHEIGHT in pixels (multiples of 28); the vision graph serves only it.")
@click.option("--opset", type=click.IntRange(14, 21), default=17, show_default=True, help="ONNX opset.")
@click.option("--actions", type=click.Path(dir_okay=False), default=None,
              help="actions.json naming the checkpoint's action tokens (default: the 43-token vocabulary).")
@click.option("--exporter", type=click.Choice(["auto", "streamed", "torchscript", "dynamo"]), default="auto",
              show_default=True,
              help="auto = streamed: embed/decoder written node by node from the safetensors, memory "
                   "independent of the model size (7B in < 8 GiB). torchscript/dynamo: the whole model "
                   "loaded in fp32 and traced with torch.onnx.export (kept for comparison; ~100 GiB for 7B).")
@click.option("--vision", "vision_format", type=click.Choice(["fp32", "int8"]), default="fp32",
              show_default=True, help="int8: the vision graph statically quantized on 16 train-split frames "
                                      "(faster on CPU; docs/reference-model.md gives its cost in accuracy).")
@click.option("--target", type=click.Choice(BUILD_TARGETS), default="cpu", show_default=True,
              help="The provider the bundle is for (docs/bundle.md, Targets): cpu and openvino take every "
                   "--weights; cuda takes nbits8 (default), nbits4 or fp32 and --vision fp32; tensorrt takes "
                   "fp32 only (an fp16 engine at load) and records its shape profiles. Recorded in the "
                   "manifest; the runtime checks it.")
@click.option("--force", is_flag=True, help="Replace an existing bundle at --out.")
@click.option("--threads", type=int, default=1, show_default=True, help="torch threads for the export.")
def build(model_dir: str, out: str, weights: str | None, embed: str | None, block_size: int | None,
          quantize: str | None, int8_method: str | None, image_size: str, opset: int, actions: str | None,
          exporter: str, vision_format: str, target: str, force: bool, threads: int) -> None:
    """Export a checkpoint to a bundle: vision/embed/decoder ONNX, lm_head, tokenizer, settings, manifest."""
    require_build_side("build")
    from export.onnx_export import ExportError, build_bundle, parse_image_size
    from export.stream_export import TARGETS, build_bundle_streamed, resolve_target

    fmt_name = resolve_weights(weights, quantize, int8_method,
                               TARGETS[target].weights[0] if target in TARGETS else "int8")
    try:
        resolve_target(target, fmt_name, embed, vision_format)
    except ExportError as exc:
        raise click.UsageError(str(exc)) from exc
    traced = exporter in ("torchscript", "dynamo")
    if traced and target != "cpu":
        raise click.UsageError(f"--target {target} needs the streamed exporter (it checks each graph "
                               f"against the target's kernels); drop --exporter {exporter}")
    if traced and fmt_name not in TRACED_WEIGHTS:
        raise click.UsageError(f"--exporter {exporter} writes {'/'.join(TRACED_WEIGHTS)} weights, not "
                               f"{fmt_name}; use --exporter streamed (the default) for {fmt_name}")
    if traced and (embed is not None or block_size is not None or vision_format != "fp32"):
        raise click.UsageError(f"--embed, --block-size and --vision int8 need the streamed exporter; drop "
                               f"them or use --exporter streamed (the default), not {exporter}")
    try:
        size = parse_image_size(image_size)
        _threads(threads)
        if traced:
            build_bundle(model_dir, out, quantize="fp32" if fmt_name == "fp32" else "int8", image_size=size,
                         opset=opset, force=force, actions=actions, exporter=exporter,
                         int8_method="nbits8" if fmt_name == "nbits8" else "dynamic", progress=click.echo)
        else:
            build_bundle_streamed(model_dir, out, weights=fmt_name, embed=embed, block_size=block_size or 32,
                                  image_size=size, opset=opset, force=force, actions=actions,
                                  vision=vision_format, target=target, progress=click.echo)
    except (ExportError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc


@main.command("verify")
@click.option("--model", "model_dir", required=True, type=click.Path(), help="Checkpoint directory.")
@click.option("--bundle", "bundle_dir", required=True, type=click.Path(), help="Bundle directory.")
@click.option("-n", "--n", "n_prompts", type=click.IntRange(1, 1000), default=20, show_default=True,
              help="How many synthetic image + instruction prompts.")
@click.option("--steps", type=click.IntRange(1, 256), default=24, show_default=True,
              help="Greedy tokens generated per prompt.")
@click.option("--max-diff", type=float, default=1e-4, show_default=True,
              help="fp32 bundles: the largest max-abs difference accepted per graph.")
@click.option("--max-kl", type=float, default=MAX_MEAN_KL, show_default=True,
              help="The largest mean KL(transformers || bundle) accepted over the grammar's open choices.")
@click.option("--min-clear-agreement", type=float, default=MIN_CLEAR_AGREEMENT, show_default=True,
              help=f"The smallest share of clear choices (transformers' top-1 ahead by >= {CLEAR_MARGIN:g} "
                   f"nats) where the bundle's top-1 token must be the same.")
@click.option("--min-clear-decisions", type=float, default=MIN_CLEAR_DECISIONS, show_default=True,
              help="The smallest share of clearly decided prompts (every choice clear) whose decision "
                   "(box + pan/tilt/zoom) the bundle must keep within the tolerances below.")
@click.option("--min-iou", type=float, default=MIN_DECISION_IOU, show_default=True,
              help="Decision tolerance: the bundle's box against the reference's box.")
@click.option("--max-delta-deg", type=float, default=MAX_DELTA_DEG, show_default=True,
              help="Decision tolerance: |pan| and |tilt| difference, degrees.")
@click.option("--max-delta-zoom", type=float, default=MAX_DELTA_ZOOM_UNITS, show_default=True,
              help="Decision tolerance: |zoom| difference, raw zoom units.")
@click.option("--reference-dtype", type=click.Choice(REFERENCE_DTYPES), default="fp32", show_default=True,
              help="What transformers runs in. bf16: for a checkpoint stored in bf16 (as a 7B is), "
                   "about half the memory (a 7B in about 15 GB instead of 30), freed before the bundle "
                   "loads; graph diffs are then not compared and the KL bound allows for bf16's own "
                   "rounding.")
@click.option("--threads", type=int, default=1, show_default=True)
def verify(model_dir: str, bundle_dir: str, n_prompts: int, steps: int, max_diff: float,
           max_kl: float, min_clear_agreement: float, min_clear_decisions: float, min_iou: float,
           max_delta_deg: float, max_delta_zoom: float, reference_dtype: str, threads: int) -> None:
    """Compare a bundle with transformers on synthetic prompts: per-graph parity, greedy tokens, the
    next-token distributions at the grammar's choices (KL), and the decisions themselves (box IoU,
    |delta| pan/tilt/zoom against the reference's); exit 1 when a threshold fails."""
    require_build_side("verify")
    from edge.inference.bundle import BundleError
    from export.onnx_export import ExportError
    from export.verify import failure_hints, verify_bundle

    try:
        _threads(threads)
        report = verify_bundle(model_dir, bundle_dir, n_prompts=n_prompts, steps=steps, max_diff=max_diff,
                               max_kl=max_kl, min_clear_agreement=min_clear_agreement,
                               min_clear_decisions=min_clear_decisions, min_iou=min_iou,
                               max_delta_deg=max_delta_deg, max_delta_zoom=max_delta_zoom,
                               reference_dtype=reference_dtype, threads=threads, progress=click.echo)
    except (ExportError, BundleError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(report.format())
    if not report.passed:
        for hint in failure_hints(report):
            click.echo(f"  what it means: {hint}")
        raise click.ClickException("verification failed: " + "; ".join(report.failures))


@main.command("build-streamed", hidden=True)
@click.option("--model", "model_dir", required=True, type=click.Path(),
              help="Checkpoint directory (safetensors).")
@click.option("--out", required=True, type=click.Path(), help="Bundle directory to create.")
@click.option("--weights", type=click.Choice(["nbits4", "nbits8", "int8", "fp32"]), default="nbits4",
              show_default=True, help="Decoder linear layers: MatMulNBits 4/8-bit, dynamic int8, or fp32.")
@click.option("--embed", type=click.Choice(["int4", "int8", "fp32"]), default=None,
              help="Embedding table format [default: int4 for nbits4, int8 for nbits8/int8, fp32 for fp32].")
@click.option("--block-size", type=int, default=32, show_default=True,
              help="Weights per scale along K for nbits4/nbits8 and the int4 embedding (power of 2, >= 16).")
@click.option("--image-size", default="448x336", show_default=True,
              help="Model input WIDTHxHEIGHT in pixels.")
@click.option("--force", is_flag=True, help="Replace an existing bundle at --out.")
@click.option("--threads", type=int, default=2, show_default=True, help="Threads for the vision trace.")
def build_streamed(model_dir: str, out: str, weights: str, embed: str | None, block_size: int,
                   image_size: str, force: bool, threads: int) -> None:
    """Deprecated alias of `build --exporter streamed` (default --weights nbits4 here)."""
    require_build_side("build-streamed")
    from export.onnx_export import ExportError, parse_image_size
    from export.stream_export import build_bundle_streamed

    try:
        _threads(threads)
        build_bundle_streamed(model_dir, out, weights=weights, embed=embed, block_size=block_size,
                              image_size=parse_image_size(image_size), force=force, progress=click.echo)
    except (ExportError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc


@main.command("standin")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="New checkpoint directory.")
@click.option("--size", type=click.Choice(["7b"]), default="7b", show_default=True)
@click.option("--layers", type=click.IntRange(1, 200), default=None, help="Override the decoder layer count.")
@click.option("--seed", type=int, default=0, show_default=True)
def standin(out: str, size: str, layers: int | None, seed: int) -> None:
    """Write a random bf16 Qwen2.5-VL-7B-shaped checkpoint tensor by tensor (16.6 GB; no model in RAM)."""
    from export.standin import write_standin

    try:
        path = write_standin(out, size, seed, text={"num_hidden_layers": layers} if layers else None,
                             progress=click.echo)
    except (FileExistsError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {size} stand-in checkpoint to {path}")


@main.command("train")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Checkpoint directory (what `build --model` reads), plus train-state.pt, train-log.json, "
                   "loss.png.")
@click.option("--steps", type=click.IntRange(1), default=None,
              help="Optimizer steps (with --minutes: whichever ends first).")
@click.option("--minutes", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Training-time budget in minutes, resumed sittings included (a stopped process's pause "
                   "does not count); without --samples the learning rate's cosine runs over it.")
@click.option("--samples", type=click.IntRange(1), default=None,
              help="A learning-rate schedule over this many samples from where it starts (a fresh run: 0; "
                   "a resumed run without one: its data position); the run ends there. A resumed run "
                   "continues its schedule where it stopped, whatever machine or sitting length; a new value "
                   "re-plans it from the same start.")
@click.option("--sitting-minutes", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop this sitting after so many training minutes, with a checkpoint (--resume goes on).")
@click.option("--precision", type=click.Choice(["auto", "fp32", "bf16"]), default="auto", show_default=True,
              help="auto: bf16 autocast where the CPU has avx512_bf16 or amx_bf16 (read at run time), fp32 "
                   "elsewhere; the weights, optimizer and losses stay fp32.")
@click.option("--data-workers", type=click.IntRange(0), default=1, show_default=True,
              help="N: the samples are rendered ahead in N worker processes (1 on a 2-core machine: the "
                   "second core; more where more cores are idle, e.g. beside a GPU); 0: inline. Any N "
                   "draws the same samples in the same order.")
@click.option("--device", default="cpu", show_default=True, help="cpu or cuda (cuda:N).")
@click.option("--resume", is_flag=True, help="Continue the run in --out (optimizer, step, data position).")
@click.option("--seed", type=int, default=0, show_default=True, help="Weights and training episodes.")
@click.option("--size", type=click.Choice(["tiny", "reference"]), default="reference", show_default=True,
              help="tiny: the test checkpoint's shape; reference: ~3M parameters (vision 4x128, LM 4x192).")
@click.option("--batch", type=click.IntRange(1), default=16, show_default=True)
@click.option("--lr", type=float, default=None,
              help="AdamW peak learning rate  [default: 0.001; a resumed run keeps its own]")
@click.option("--aux", type=click.Choice(["dense", "dense+query", "pointer", "none"]), default="dense",
              show_default=True,
              help="dense: supervise the LM's retrieval of the target (token classes, positions and "
                   "boxes, one attention head on the target, the retrieved box); dense+query: also the "
                   "query's label, box offsets, a linear grid code; pointer: a side head at "
                   "<|box_start|> picks the target's centre token; none: the answer loss alone.")
@click.option("--aux-layer", type=int, default=None,
              help="dense: the LM layer whose retrieval is supervised  [default: the middle one; a resumed "
                   "run keeps its own]")
@click.option("--digit-weight", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Weight of the digit tokens (box coordinates) in the answer loss  [default: 1; a resumed "
                   "run keeps its own]")
@click.option("--action-weight", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Weight of the action tokens (pan/tilt/zoom coins, start and end) in the answer loss  "
                   "[default: 1; a resumed run keeps its own]")
@click.option("--zoom-weight", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Weight of the zoom tokens alone in the answer loss (the rest of the action keeps "
                   "--action-weight)  [default: --action-weight's; a resumed run keeps its own]")
@click.option("--size-weight", type=click.FloatRange(min=0), default=None,
              help="Weight of a term on the answer box head (--aux dense): its log width and log height "
                   "against the target's, the relative size that sets the zoom (0: off)  [default: 0; a "
                   "resumed run keeps its own]")
@click.option("--eval-count", type=click.IntRange(0), default=50, show_default=True,
              help="Held-out eval-split episodes per evaluation (0: none).")
@click.option("--eval-minutes", type=float, default=5.0, show_default=True, help="Minutes between evals.")
@click.option("--checkpoint-minutes", type=float, default=5.0, show_default=True,
              help="Minutes between checkpoints.")
@click.option("--threads", type=int, default=1, show_default=True, help="torch CPU threads.")
@click.option("--dataset", "datasets", multiple=True, type=click.Path(file_okay=False),
              help="Also train on the recorded looks of this `eyevla-edge dataset` directory (samples.jsonl, "
                   "images/, dataset.json; written for this run's model input size); repeatable. A look has "
                   "only its target's box: under --aux dense its per-token classes (vision, position's "
                   "label part) and the query's label are masked, never made up; the answer loss, the grid "
                   "rows/columns, the box and attention on the target's tokens and the answer box stay. "
                   "--resume needs the same --dataset (recorded in train-log.json).")
@click.option("--dataset-share", type=click.FloatRange(0, 1, min_open=True), default=None,
              help="The share of each batch drawn from --dataset (1: the recorded looks alone)  "
                   "[default: 0.25; a resumed run keeps its own]")
@click.option("--relook-share", type=click.FloatRange(0, 1), default=None,
              help="The share of episodes that are a second look: started where a wide first look at the "
                   "target ended, off by an error (what --max-looks looks at); the held-out eval stays "
                   "first looks  [default: 0; a resumed run keeps its own]")
def train_command(out: str, steps: int | None, minutes: float | None, samples: int | None,
                  sitting_minutes: float | None, precision: str, data_workers: int, device: str, resume: bool,
                  seed: int, size: str, batch: int, lr: float | None, aux: str, aux_layer: int | None,
                  digit_weight: float | None,
                  action_weight: float | None, zoom_weight: float | None, size_weight: float | None,
                  eval_count: int, eval_minutes: float, checkpoint_minutes: float,
                  threads: int, datasets: tuple[str, ...], dataset_share: float | None,
                  relook_share: float | None) -> None:
    """Train a small EyeVLA (Qwen2.5-VL architecture) from scratch on virtual-camera episodes, and on
    recorded looks (--dataset)."""
    require_build_side("train")
    from export.train import TrainConfig, TrainError, train

    cfg = TrainConfig(out=out, steps=steps, minutes=minutes, samples=samples, sitting_minutes=sitting_minutes,
                      precision=precision, data_workers=data_workers, device=device, seed=seed, size=size,
                      batch=batch,
                      lr=lr, aux=aux, aux_layer=aux_layer, digit_weight=digit_weight,
                      action_weight=action_weight, zoom_weight=zoom_weight, size_weight=size_weight,
                      eval_count=eval_count,
                      eval_s=eval_minutes * 60, checkpoint_s=checkpoint_minutes * 60, threads=threads,
                      datasets=datasets, dataset_share=dataset_share, relook_share=relook_share)
    try:
        train(cfg, resume=resume, say=click.echo)
    except (TrainError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc


if __name__ == "__main__":  # pragma: no cover
    main()
