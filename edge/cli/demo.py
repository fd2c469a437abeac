"""`eyevla-edge demo`: with nothing connected, the mock firmware, a virtual camera, the shipped reference
model (edge.inference.reference) and the daemon, a few looks through the API, each printed and drawn on
its saved frames.

Nothing heavy is imported at module level: `eyevla-edge --help` stays fast.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import click

from edge.cli.options import EVAL_SOURCES, action_source_option, bundle_failure
from edge.cli.run import _box, assemble, describe_look, load_runtime

DEMO_INSTRUCTIONS = ("What is the brand of the {label}?", "Zoom in on the {label}.",
                     "Read the text on the {label}.")


@click.command("demo")
@click.option("--bundle", default="reference", show_default=True,
              help="Bundle directory, or the shipped reference model.")
@click.option("--out", type=click.Path(file_okay=False), default="eyevla-demo", show_default=True,
              help="Where the before/after frames go.")
@click.option("--seed", type=int, default=1, show_default=True,
              help="Generated scene (of the reference model's camera and scene flavour).")
@click.option("-n", "--n", "n_looks", type=int, default=3, show_default=True, help="Instructions to send.")
@click.option("--max-looks", type=click.IntRange(0, 10), default=0, show_default=True,
              help="Looks per instruction (the closed loop); 0: the daemon's default, which on the reference "
                   "model is the count its measured figures pick (edge/reference_eval.json).")
@action_source_option(EVAL_SOURCES, default="model",
                      help="Action from the model, from its box by the geometry, both compared (check: "
                           "both printed and drawn), or oracle: the TRUE box through the geometry, no "
                           "model (the mount, camera and scoring end to end).")
def demo(bundle: str, out: str, seed: int, n_looks: int, max_looks: int, action_source: str) -> None:
    """With nothing connected: mock firmware + virtual camera + reference model, a few looks via the API."""
    from edge.daemon.api import ApiClient
    from edge.daemon.config import load_config
    from edge.daemon.errors import ServiceError
    from edge.daemon.logs import setup_logging
    from edge.inference.reference import (
        REFERENCE,
        REFERENCE_CAMERA_SPEC,
        ReferenceBundleMissing,
        resolve_bundle,
    )

    setup_logging("warning")
    say = click.echo
    say("eyevla-edge demo: mock GRBL firmware on a pty, a virtual PTZ camera on a generated scene, "
        "the daemon and its HTTP API on loopback.")
    oracle = action_source == "oracle"
    is_reference = bundle == REFERENCE
    try:
        if is_reference and not oracle:
            say("model: the shipped reference EyeVLA (docs/reference-model.md), trained on generated scenes "
                "of this virtual camera")
        bundle = resolve_bundle(bundle)
    except ReferenceBundleMissing as exc:
        raise click.ClickException(str(exc)) from None
    camera_spec = f"{REFERENCE_CAMERA_SPEC}&seed={seed}"
    config = load_config(None, {
        "port": "sim://?fast=1", "camera": camera_spec, "bundle": bundle, "listen": "127.0.0.1:0",
        "start_pose": "home", "settle_ms": 0.0, "action_source": "model" if oracle else action_source,
        "park": True, "threads": 1, "max_looks": max_looks,
    }, default_path=Path("/nonexistent"))
    t0 = time.monotonic()
    target: list[str] = []  # the label of the look in progress, for the oracle's truth box
    runtime = None
    if oracle:
        runtime = _oracle_runtime(config, lambda: target)
        say("oracle: each look acts on the target's TRUE box (from the generated scene) through the camera "
            "geometry; no model runs. It checks the mount, the camera, the geometry and the scoring.")
    daemon = assemble(config, runtime=runtime)
    looks_each = daemon.service.max_looks_default
    expectation = _expectation(n_looks, is_reference, oracle, looks_each)
    if oracle:
        runtime.camera = daemon.camera
    say(f"daemon ready on {daemon.server.address} in {time.monotonic() - t0:.1f} s "
        f"(bundle verified, mock homed, model warm)")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    client = ApiClient(daemon.server.address, timeout_s=60)
    camera = daemon.camera
    labels = _visible_labels(camera)
    verdicts = []
    say(f"each instruction: up to {looks_each} look{'s' if looks_each > 1 else ''} "
        f"({daemon.service.max_looks_why})")
    say(expectation.before)
    try:
        for i in range(n_looks):
            label = labels[i % len(labels)]
            target[:] = [label]
            instruction = DEMO_INSTRUCTIONS[i % len(DEMO_INSTRUCTIONS)].format(label=label)
            say(f"\n[{i + 1}/{n_looks}] POST /v1/look {json.dumps({'instruction': instruction})}")
            try:
                got = client.look(instruction)
            except ServiceError as exc:
                say(f"  error: {exc.message}")
                continue
            start = tuple(got["start_pose"].values())
            truth = camera.targets(start).get(label)
            say(f"  target   {label} at {_box(truth)} in the start frame (truth from the scene)")
            say("  " + describe_look(got).replace("\n", "\n  "))
            _save_demo_frames(client, got, camera, out_dir / f"look{i + 1}", instruction, label)
            if truth is not None:  # what a correct box would have given: checks geometry and scoring
                say("  " + _reference_line(camera, label, truth, start))
            try:
                verdict = camera.score(label)
                verdicts.append(verdict.ok)
                say(f"  completion ({label}): {'MET' if verdict.ok else 'not met'}  "
                    f"({_verdict_text(verdict)})")
            except ValueError as exc:  # the target is behind the camera after the move
                verdicts.append(False)
                say(f"  completion ({label}): not met ({exc})")
            say(f"  frames   {out_dir}/look{i + 1}-before.jpg, {out_dir}/look{i + 1}-after.jpg")
    finally:
        daemon.stop()
    met = sum(verdicts)
    say(f"\ncompletion criterion met {met}/{len(verdicts)}{expectation.after(met, len(verdicts))}. "
        f"Mount parked. Frames in {out_dir}/.")
    if len(verdicts) < n_looks:
        sys.exit(1)


class _OracleRuntime:
    """The demo's `oracle` source behind the daemon's API: every decision from the target's TRUE box
    (`edge.eval.sources.TruthRuntime`), whatever source the request names. The camera and the label
    are the demo's; the daemon never sees the truth."""

    def __init__(self, runtime: Any, label: Any):
        from edge.eval.sources import TruthRuntime

        self.camera: Any = None
        self._label = label
        self._truth = TruthRuntime(runtime, self._truth_box)
        self.runtime = runtime

    def _truth_box(self) -> Any:
        label = self._label()
        return self.camera.targets().get(label[0]) if self.camera is not None and label else None

    def decide(self, frame_bgr: Any, instruction: str, **kw: Any) -> Any:
        if self.camera is None or not self._label():  # the daemon's warm-up decision: the model's
            return self.runtime.decide(frame_bgr, instruction, **kw)
        return self._truth.decide(frame_bgr, instruction, **{**kw, "action_source": "oracle"})

    def __getattr__(self, name: str) -> Any:  # input_size, providers_in_use, ...: the wrapped runtime's
        return getattr(self.runtime, name)


def _oracle_runtime(config: Any, label: Any) -> _OracleRuntime:
    from edge.inference.bundle import BundleError

    try:
        return _OracleRuntime(load_runtime(config), label)
    except (BundleError, ValueError, OSError) as exc:
        raise bundle_failure(config.bundle, exc) from None


class _Expectation:
    """What the looks should give, said before them, and the count set against it after."""

    def __init__(self, before: str, rate: float | None, measured: bool = True, name: str = "CR@1"):
        self.before, self.rate, self.measured, self.name = before, rate, measured, name

    def after(self, met: int, looks: int) -> str:
        if self.rate is None or not looks:
            return ""
        if not self.measured:
            return f" (expected {self.rate * looks:.0f} of {looks})"
        return (f" (expected about {self.rate * looks:.1f} of {looks} at the measured {self.name} "
                f"{self.rate:.1%})")


def _expectation(n_looks: int, is_reference: bool, oracle: bool, max_looks: int = 1) -> _Expectation:
    """The line printed before the looks: the model's measured held-out accuracy and what to expect
    at `max_looks` looks per instruction, read from `edge/reference_eval.json` (written when the model
    is shipped), never typed here."""
    from edge.inference.reference import load_reference_eval

    if oracle:
        return _Expectation("expect: every look completes (the true box through the geometry); one that "
                            "does not points at the mount, the camera model or the scoring", 1.0,
                            measured=False)
    if not is_reference:
        return _Expectation("expect: no measured accuracy for this bundle (edge/reference_eval.json is the "
                            "shipped model's); `eyevla-edge eval --bundle DIR` measures it", None)
    ev = load_reference_eval()
    if ev is None:
        return _Expectation("expect: the reference model's measured accuracy is missing from this install "
                            "(edge/reference_eval.json); docs/reference-model.md has it", None)
    stale = "" if ev.current else " (measured on another build of the bundle than the one installed)"
    figure = ev.at(max_looks)
    if figure is None:  # a count nobody measured: say so rather than scale CR@1
        return _Expectation(f"expect: the reference model's completion at up to {max_looks} looks was not "
                            f"measured (edge/reference_eval.json has CR@1 {ev.cr_first:.1%}{stale})", None)
    name = f"CR@{max_looks}"
    return _Expectation(
        f"expect: the reference model's measured held-out accuracy{stale}: IoU>0.5 {ev.iou_hit:.1%}, "
        f"completion CR@1 {ev.cr_first:.1%}"
        + (f", {name} {figure.cr:.1%} ({figure.looks_mean:.2f} looks an instruction)"
           if max_looks > 1 else "")
        + f" over {ev.episodes} episodes (seed {ev.seed}; {ev.source}). So about "
        f"{figure.expected(n_looks):.1f} of these {n_looks} instructions should complete, and none with "
        f"probability {figure.chance_of_none(n_looks):.0%}: a weak toy model, not a broken pipeline "
        f"(`--action-source oracle` shows the pipeline completing)", figure.cr, name=name)


def _save_demo_frames(client: Any, got: dict[str, Any], camera: Any, stem: Path, instruction: str,
                      label: str) -> None:
    """Save one look's before/after frames (`<stem>-before.jpg`, `-after.jpg`) with the instruction, the
    target's true box and, on the before-frame, the model's box and where its action leads drawn on."""
    import cv2
    import numpy as np

    from edge.actions import Action
    from edge.inference.overlay import annotate

    d = got["decision"]

    def action(key: str) -> Any:
        return Action(**d[key]) if d.get(key) else None

    for key, name in (("before_frame_url", "before"), ("after_frame_url", "after")):
        if not got.get(key):
            continue
        p = got["start_pose" if name == "before" else "final_pose"]
        pose = (p["pan_deg"], p["tilt_deg"], p["zoom_units"])
        frame = cv2.imdecode(np.frombuffer(client.frame(got[key]), np.uint8), cv2.IMREAD_COLOR)
        drawn = {"box": d.get("bbox"), "action": action("action"),
                 "action_source": d.get("action_source", "model"),
                 "geometry_action": action("geometry_action") if d.get("action_source") == "check" else None}
        image = annotate(frame, camera=camera.camera_model, pose=pose, truth=camera.targets(pose).get(label),
                         instruction=f"{name}: {instruction}", **(drawn if name == "before" else {}),
                         caption=None if name == "before" else
                         f"after: pan {pose[0]:+.1f} deg  tilt {pose[1]:+.1f} deg  zoom {pose[2]:.0f}")
        cv2.imwrite(f"{stem}-{name}.jpg", image)


def _verdict_text(verdict: Any) -> str:
    dx, dy = verdict.centre_offset
    # A target not wholly in view has no fill worth printing: its projected box runs off the frame.
    fill = f"fill {verdict.fill:.0%} (>= 35%)" if verdict.inside else "fill n/a (not wholly in the frame)"
    inside = "yes" if verdict.inside else "no"
    return f"inside frame {inside}, centre offset {dx:.0%}/{dy:.0%} (<= 10%), {fill}"


def _visible_labels(camera: Any) -> list[str]:
    """Scene objects wholly in view from the home pose first, then the rest."""
    boxes = camera.targets((0.0, 0.0, 0.0))
    w, h = camera.camera_model.width_px, camera.camera_model.height_px
    seen = [k for k, b in boxes.items()
            if b is not None and b[0] >= 0 and b[1] >= 0 and b[2] <= w and b[3] <= h]
    return seen + [k for k in boxes if k not in seen]


def _reference_line(camera: Any, label: str, truth: Any, start: tuple[float, float, float]) -> str:
    """The geometric action from the TRUE box, and whether it would meet the completion criterion."""
    from edge.geometry import bbox_to_action

    try:
        ideal = bbox_to_action(truth, camera.camera_model, start)
        end = (start[0] + ideal.pan_deg, start[1] + ideal.tilt_deg, start[2] + ideal.zoom_units)
        met = camera.score(label, pose=end).ok
    except ValueError as exc:
        return f"reference: no geometric action from the true box ({exc})"
    return (f"reference: from the TRUE box the geometry gives pan {ideal.pan_deg:+.1f}°  tilt "
            f"{ideal.tilt_deg:+.1f}°  zoom {ideal.zoom_units:+.0f} -> completion "
            f"{'MET' if met else 'not met'} (not executed)")
