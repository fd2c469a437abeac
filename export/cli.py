"""The `eyevla-export` command line: checkpoint -> verified ONNX bundle (build-time, needs torch)."""

from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="eyevla-edge")
def main() -> None:
    """eyevla-export: turn a fine-tuned EyeVLA checkpoint into an ONNX bundle for eyevla-edge."""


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
    from export.tiny import make_checkpoint

    try:
        path = make_checkpoint(out, size=size, seed=seed)
    except (FileExistsError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {size} checkpoint to {path}")


@main.command("build")
@click.option("--model", "model_dir", required=True, type=click.Path(), help="Checkpoint directory.")
@click.option("--out", required=True, type=click.Path(), help="Bundle directory to create.")
@click.option("--quantize", type=click.Choice(["int8", "fp32"]), default="int8", show_default=True)
@click.option("--image-size", default="448x336", show_default=True,
              help="Model input WIDTHxHEIGHT in pixels (multiples of 28); the vision graph serves only it.")
@click.option("--opset", type=click.IntRange(14, 21), default=17, show_default=True, help="ONNX opset.")
@click.option("--actions", type=click.Path(dir_okay=False), default=None,
              help="actions.json naming the checkpoint's action tokens (default: the 43-token vocabulary).")
@click.option("--exporter", type=click.Choice(["auto", "torchscript", "dynamo"]), default="auto",
              show_default=True, help="torch.onnx exporter; auto: torchscript up to 1 GiB of weights, "
                                      "dynamo (slower, far less RAM) above.")
@click.option("--int8-method", type=click.Choice(["dynamic", "nbits8"]), default="dynamic", show_default=True,
              help="Decoder int8: dynamic (MatMulInteger, activations int8 per tensor) or nbits8 "
                   "(MatMulNBits, 8-bit weights in blocks of 32; closer to fp32; check its speed on the "
                   "device's CPU).")
@click.option("--force", is_flag=True, help="Replace an existing bundle at --out.")
@click.option("--threads", type=int, default=1, show_default=True, help="torch threads for the export.")
def build(model_dir: str, out: str, quantize: str, image_size: str, opset: int, actions: str | None,
          exporter: str, int8_method: str, force: bool, threads: int) -> None:
    """Export a checkpoint to a bundle: vision/embed/decoder ONNX, lm_head, tokenizer, settings, manifest."""
    from export.onnx_export import ExportError, build_bundle, parse_image_size

    try:
        size = parse_image_size(image_size)
        _threads(threads)
        build_bundle(model_dir, out, quantize=quantize, image_size=size, opset=opset, force=force,
                     actions=actions, exporter=exporter, int8_method=int8_method, progress=click.echo)
    except (ExportError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc


@main.command("verify")
@click.option("--model", "model_dir", required=True, type=click.Path(), help="Checkpoint directory.")
@click.option("--bundle", "bundle_dir", required=True, type=click.Path(), help="Bundle directory.")
@click.option("--n", "n_prompts", type=click.IntRange(1, 1000), default=20, show_default=True,
              help="How many synthetic image + instruction prompts.")
@click.option("--steps", type=click.IntRange(1, 256), default=24, show_default=True,
              help="Greedy tokens generated per prompt.")
@click.option("--max-diff", type=float, default=1e-4, show_default=True,
              help="fp32 bundles: the largest max-abs difference accepted per graph.")
@click.option("--min-agreement", type=float, default=0.9, show_default=True,
              help="The smallest share of prompts whose bbox + action, decoded under the grammar, must "
                   "match transformers.")
@click.option("--threads", type=int, default=1, show_default=True)
def verify(model_dir: str, bundle_dir: str, n_prompts: int, steps: int, max_diff: float,
           min_agreement: float, threads: int) -> None:
    """Compare a bundle with transformers on synthetic prompts; exit 1 when a threshold fails."""
    from edge.inference.bundle import BundleError
    from export.onnx_export import ExportError
    from export.verify import verify_bundle

    try:
        _threads(threads)
        report = verify_bundle(model_dir, bundle_dir, n_prompts=n_prompts, steps=steps, max_diff=max_diff,
                               min_agreement=min_agreement, threads=threads)
    except (ExportError, BundleError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(report.format())
    if not report.passed:
        raise click.ClickException("verification failed: " + "; ".join(report.failures))


if __name__ == "__main__":  # pragma: no cover
    main()
