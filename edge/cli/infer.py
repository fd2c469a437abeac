"""`eyevla-edge infer`: one decision on one image file, printed (or as JSON), optionally drawn."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import click

from edge.cli.options import action_source_option, joined, providers_option

# One rule for `infer`, `eval` and `run` (edge.inference.threads): small decoders decide fastest on one
# thread (tiny bundle, 2-core host: 31 ms a decision on 1 thread, 103 ms on 2), a 7B one on every
# physical core (57.6 s on 1 thread, 32.7 s on 2).
THREADS_HELP = ("onnxruntime intra-op threads; 0 = auto: 1 for a decoder under 256 MiB (the fastest for "
                "small models), every physical core for a larger one (the event=providers line says which).")


def _interval(text: str | None, option: str) -> tuple[float, float] | None:
    """'LO:HI' -> (lo, hi); either side may be empty for unbounded."""
    if text is None:
        return None
    parts = text.split(":")
    if len(parts) != 2:
        raise click.BadParameter(f"{text!r}: expected LO:HI, e.g. -10:25 (either side may be empty)",
                                 param_hint=option)
    try:
        lo = float(parts[0]) if parts[0].strip() else -math.inf
        hi = float(parts[1]) if parts[1].strip() else math.inf
    except ValueError:
        raise click.BadParameter(f"{text!r}: LO and HI must be numbers", param_hint=option) from None
    return lo, hi


def _pose(text: str, option: str) -> tuple[float, float, float]:
    """'PAN,TILT,ZOOM' -> three floats."""
    try:
        pan, tilt, zoom = (float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{text!r}: expected PAN,TILT,ZOOM, e.g. 0,0,0", param_hint=option) from None
    return pan, tilt, zoom


def _usage(check: Any, value: Any, hint: str) -> Any:
    """`check(value)`, its ClickException as a usage error naming `hint` (exit 2)."""
    try:
        return check(value)
    except click.ClickException as exc:
        if isinstance(exc, click.UsageError):
            raise
        raise click.BadParameter(exc.message, param_hint=hint) from None


def read_image(path: str):
    """A BGR uint8 frame from an image file; ClickException naming the file when it cannot be used."""
    import cv2
    import numpy as np

    p = Path(path)
    if not p.is_file():
        raise click.ClickException(f"image {p} does not exist; give the path of a PNG or JPEG file")
    if p.stat().st_size == 0:
        raise click.ClickException(f"image {p} is empty (0 bytes); give a PNG or JPEG file")
    frame = cv2.imdecode(np.fromfile(str(p), dtype=np.uint8), cv2.IMREAD_COLOR)
    if frame is None or frame.size == 0:
        raise click.ClickException(f"image {p} cannot be decoded by OpenCV; give a PNG or JPEG file")
    return frame


def _overlay_suffix(overlay: str | None) -> str | None:
    """The image format of the --overlay file (.png when it has no suffix); ClickException when OpenCV
    has no encoder for it (cv2.imencode would raise cv2.error, not return False)."""
    if overlay is None:
        return None
    import cv2

    suffix = Path(overlay).suffix or ".png"
    if not cv2.haveImageWriter("overlay" + suffix):
        raise click.ClickException(f"--overlay {overlay}: OpenCV cannot write {suffix} images; "
                                   f"use a .png or .jpg name")
    return suffix


def _format_action(action: Any) -> str:
    """'pan +1.0°  tilt -2.0°  zoom +30 units' for an Action or its JSON dict."""
    a = action if isinstance(action, dict) else action.as_dict()
    return f"pan {a['pan_deg']:+.1f}°  tilt {a['tilt_deg']:+.1f}°  zoom {a['zoom_units']:+.0f} units"


def check_lines(model: Any, geometry: Any, delta: Any, disagreement: Any, width: int = 10,
                wanted: Any = None, clamped: Any = ()) -> list[str]:
    """The model's and the geometry's action and their difference (check mode), as `infer` prints them
    and `look` too; Actions or their JSON dicts. Nothing without a geometry action. `wanted`/`clamped`:
    what the geometry wanted on the axes the action range or the live limits cut (said, never silent)."""
    if geometry is None or model is None:
        return []
    lines = [f"{'model':<{width}}{_format_action(model)}", f"{'geometry':<{width}}{_format_action(geometry)}"]
    lines += clamp_lines(wanted, clamped, width)
    if delta is not None:
        verdict = f"DISAGREE on {', '.join(disagreement)}" if disagreement else "agree within tolerance"
        lines.append(f"{'delta':<{width}}{_format_action(delta)}   {verdict}")
    return lines


def clamp_lines(wanted: Any, clamped: Any, width: int = 10) -> list[str]:
    """One line saying on which axes the geometry's action was clamped, and what it wanted."""
    if not clamped or wanted is None:
        return []
    w = wanted if isinstance(wanted, dict) else wanted.as_dict()
    units = {"pan": ("pan_deg", "°"), "tilt": ("tilt_deg", "°"), "zoom": ("zoom_units", " units")}
    parts = [f"{axis} {w[units[axis][0]]:+.1f}{units[axis][1]}" for axis in clamped]
    return [f"{'':<{width}}CLAMPED: the geometry wanted {', '.join(parts)}, beyond the action range or the "
            f"mount's soft limits from this pose"]


def _report(d: Any) -> str:
    t = d.timings
    x1, y1, x2, y2 = d.bbox
    lines = [
        f"bbox      ({x1:.1f}, {y1:.1f}) - ({x2:.1f}, {y2:.1f}) px of the "
        f"{d.frame_size[0]}x{d.frame_size[1]} frame   "
        f"[model input {d.input_size[0]}x{d.input_size[1]}: {tuple(d.bbox_model)}]",
        f"action    {_format_action(d.action)}   (source: {d.action_source})",
    ]
    delta = d.action_delta if d.action_source == "check" else None
    if d.action_source == "geometry":
        lines += clamp_lines(d.geometry_wanted, d.geometry_clamped)
    lines += check_lines(d.model_action, d.geometry_action, delta, d.disagreement,
                         wanted=d.geometry_wanted, clamped=d.geometry_clamped)
    lines += [
        f"output    {d.text}",
        f"decoder   {d.decoder_calls} calls for {len(d.tokens)} output tokens ({d.sampled_tokens} sampled, "
        f"{d.forced_tokens} forced); prompt {d.prompt_tokens} tokens",
        f"time      total {t.total_ms:.1f} ms = preprocess {t.preprocess_ms:.1f} + vision {t.vision_ms:.1f}"
        f" + prefill {t.prefill_ms:.1f} + decode {t.decode_ms:.1f} (+ the rest)",
    ]
    return "\n".join(lines)


@click.command("infer")
@click.option("--bundle", "bundle_dir", default="reference", show_default=True,
              help="Bundle directory, or the shipped reference model.")
@click.option("--image", required=True, type=click.Path(), help="Camera frame: a PNG/JPEG file.")
@click.option("--instruction", required=True, help="What to look at, e.g. 'What is the brand of the pen?'.")
@click.option("--json", "as_json", is_flag=True, help="Print the decision as JSON.")
@click.option("--overlay", type=click.Path(dir_okay=False), default=None,
              help="Write the frame with the box and the post-action field of view here (PNG/JPEG).")
@action_source_option(default="model", help="Action from the model's tokens, from its box by the camera "
                                             "geometry, or both compared (geometry/check need "
                                             "--calibration).")
@click.option("--calibration", type=click.Path(dir_okay=False), default=None,
              help="Calibration file giving the camera model (for geometry/check and the overlay).")
@click.option("--tolerance", default="2.5,2.5,70", show_default=True,
              help="check mode: PAN,TILT,ZOOM disagreement beyond which the model and geometry differ.")
@click.option("--pose", default="0,0,0", show_default=True,
              help="The mount's current PAN,TILT,ZOOM (degrees, degrees, zoom units) for the geometry.")
@click.option("--pan-range", default=None, help="Reachable relative pan LO:HI in degrees (live limits).")
@click.option("--tilt-range", default=None, help="Reachable relative tilt LO:HI in degrees.")
@click.option("--zoom-range", default=None, help="Reachable zoom increase LO:HI in zoom units.")
@click.option("--threads", type=click.IntRange(min=0), default=0, show_default=True, help=THREADS_HELP)
@providers_option
@click.option("--no-spin", is_flag=True, help="Idle onnxruntime threads sleep instead of busy-waiting "
                                           "(faster when other processes share the cores).")
@click.option("--no-forced-runs", is_flag=True, help="One decoder call per output token (for comparison).")
@click.option("--temperature", type=float, default=0.0, show_default=True, help="0 = greedy.")
@click.option("--top-p", type=float, default=1.0, show_default=True,
              help="Nucleus sampling: sample from the smallest set of tokens this likely (1 = all).")
@click.option("--seed", type=int, default=None, help="Sampling seed.")
def infer(bundle_dir: str, image: str, instruction: str, as_json: bool, overlay: str | None,
          action_source: str, calibration: str | None, tolerance: str, pose: str, pan_range: str | None,
          tilt_range: str | None, zoom_range: str | None, threads: int | None,
          providers: tuple[tuple[str, ...], ...],
          no_spin: bool, no_forced_runs: bool, temperature: float, top_p: float, seed: int | None) -> None:
    """Decide once: bbox, action and timings for one image and one instruction."""
    from edge.inference.generate import Sampling
    from edge.inference.grammar import ActionLimits
    from edge.inference.preprocess import check_instruction
    from edge.inference.reference import ReferenceBundleMissing, resolve_bundle
    from edge.inference.runtime import CheckTolerance, Runtime

    # Every argument is checked before the model loads: a bad one is a usage error (exit 2).
    try:
        check_instruction(instruction)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--instruction") from None
    frame = _usage(read_image, image, hint="--image")
    overlay_suffix = _usage(_overlay_suffix, overlay, hint="--overlay")  # a bad name fails at once
    start = _pose(pose, "--pose")
    tol = _pose(tolerance, "--tolerance")
    if action_source != "model" and calibration is None:
        raise click.UsageError(f"--action-source {action_source} needs --calibration FILE (the camera "
                               f"model); or use --action-source model")
    try:
        limits_given = any(r is not None for r in (pan_range, tilt_range, zoom_range))
        limits = ActionLimits(pan=_interval(pan_range, "--pan-range"),
                              tilt=_interval(tilt_range, "--tilt-range"),
                              zoom=_interval(zoom_range, "--zoom-range")) if limits_given else None
        sampling = Sampling(temperature, top_p, seed)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    camera = None
    if calibration is not None:
        from edge.calibration.file import load_calibration

        try:
            camera = load_calibration(calibration).camera_model()
        except (ValueError, OSError) as exc:
            raise click.BadParameter(str(exc), param_hint="--calibration") from None
    try:
        bundle_path = resolve_bundle(bundle_dir)
    except ReferenceBundleMissing as exc:
        raise click.BadParameter(str(exc), param_hint="--bundle") from None
    if not (Path(bundle_path) / "manifest.json").is_file():
        raise click.BadParameter(f"{bundle_path} is not a bundle (no manifest.json); pass a directory from "
                                 f"`eyevla-export build`, or reference", param_hint="--bundle")
    try:
        chosen = joined(providers)
        runtime = Runtime.load(bundle_path, threads=threads, providers=list(chosen) if chosen else None,
                               forced_runs=not no_forced_runs, spin=not no_spin)
        try:
            runtime.prompt_ids(instruction)  # the bundle's own checks (its special tokens) too
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--instruction") from None
        w, h = runtime.input_size
        if (frame.shape[1], frame.shape[0]) != (w, h):
            same_aspect = abs(frame.shape[1] * h - frame.shape[0] * w) <= max(w, h)
            click.echo(f"note: {image} is {frame.shape[1]}x{frame.shape[0]} px; the bundle's vision graph "
                       f"takes {w}x{h}, so the frame is resized to that"
                       f"{'' if same_aspect else ' (the aspect ratio differs: the image is stretched)'}; "
                       f"the bbox is reported in the frame's own pixels", err=True)
        decision = runtime.decide(frame, instruction, limits=limits, action_source=action_source,
                                  camera=camera, pose=start, sampling=sampling,
                                  tolerance=CheckTolerance(*tol))
    except ValueError as exc:  # BundleError (a broken bundle), ProviderError, a frame it cannot use
        raise click.ClickException(str(exc)) from exc
    if overlay is not None:
        import cv2

        from edge.inference.overlay import draw_decision

        drawn = draw_decision(frame, decision, camera, start, instruction=instruction)
        ok, data = cv2.imencode(overlay_suffix, drawn)
        if not ok:
            raise click.ClickException(f"cannot encode {overlay} as {overlay_suffix}; use .png or .jpg")
        try:
            Path(overlay).write_bytes(data.tobytes())
        except OSError as exc:
            raise click.ClickException(f"cannot write {overlay}: {exc.strerror}") from exc
    if as_json:
        data = decision.to_dict()
        if overlay is not None:
            data["overlay"] = str(overlay)
        click.echo(json.dumps(data, indent=2))
    else:
        click.echo(_report(decision))
        if overlay is not None:
            click.echo(f"overlay   {overlay}")
