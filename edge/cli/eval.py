"""`eyevla-edge eval`: a bundle's paper-shaped scores in the virtual camera (edge.eval).

Nothing heavy is imported at module level: `eyevla-edge --help` stays fast. A bad argument prints one
line naming it and the fix, and exits 2.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import click

from edge.cli.infer import THREADS_HELP
from edge.cli.options import EVAL_SOURCES, action_source_option, joined, providers_option
from edge.inference.reference import REFERENCE_CAMERA_SPEC

SOURCES = EVAL_SOURCES  # edge.eval.sources.EVAL_SOURCES


class _OneLineErrors(click.Command):
    """Usage errors (a missing value, a non-number) as one line and exit 2, like the checks below."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        try:
            return super().parse_args(ctx, args)
        except click.UsageError as exc:
            _bad(exc.format_message())
            raise  # unreachable: _bad exits


def _bad(message: str) -> None:
    click.echo(f"eyevla-edge eval: {message}", err=True)
    sys.exit(2)


@click.command("eval", cls=_OneLineErrors)
@click.option("--bundle", default="reference", show_default=True,
              help="The bundle to evaluate: a directory from `eyevla-export build`, or the shipped "
                   "reference model.")
@click.option("--episodes", type=int, default=200, show_default=True, help="Episodes to run.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Episode seed (same seed: same episodes).")
@action_source_option(SOURCES, default="model",
                      help="The model's action tokens, its box through the geometry, both compared, or "
                           "the TRUE box through the geometry (oracle: the upper bound).")
@click.option("--calibration", type=click.Path(dir_okay=False),
              help="Use this calibration's camera model (what the runtime believes; truth stays).")
@click.option("--max-looks", type=int, default=1, show_default=True,
              help="Closed-loop re-look: up to K looks per episode (1 = the paper's single pass).")
@click.option("--camera", "camera_spec", default=REFERENCE_CAMERA_SPEC, show_default=True,
              help="Virtual-camera template: truth camera keys, noise, blur, flavour (the episodes pick the "
                   "scene); the default is the reference model's camera.")
@click.option("--compare", "compare_bundle", help="A second bundle on the same episodes: report agreement.")
@click.option("--threads", type=int, default=0, show_default=True, help=THREADS_HELP)
@providers_option
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option("--quiet", "-q", is_flag=True,
              help="No progress bar (it is drawn on stderr only when stderr is a terminal).")
@click.option("--report", "report_dir", type=click.Path(file_okay=False),
              help="Write report.json, report.md and PNGs here.")
def eval_command(bundle: str | None, episodes: int, seed: int, action_source: str, calibration: str | None,
                 max_looks: int, camera_spec: str, compare_bundle: str | None, threads: int, as_json: bool,
                 report_dir: str | None, providers: tuple[tuple[str, ...], ...] = (),
                 quiet: bool = False) -> None:
    """Score a bundle like the paper: pan/tilt/zoom MAE and completion rate in the virtual camera."""
    from edge.eval.run import EvalError, EvalOptions
    from edge.inference.reference import ReferenceBundleMissing, resolve_bundle
    from edge.sim.episodes import EpisodeError, EpisodeSettings

    if not bundle:
        _bad("--bundle is empty; pass --bundle DIR (build one with `eyevla-export build`) or reference")
    try:
        bundle = resolve_bundle(bundle)
        compare_bundle = compare_bundle and resolve_bundle(compare_bundle)
    except ReferenceBundleMissing as exc:
        _bad(str(exc))
    for name, path in (("--bundle", bundle), ("--compare", compare_bundle)):
        if path is not None and not (Path(path) / "manifest.json").is_file():
            _bad(f"{name} {path}: no bundle there (no manifest.json); pass a directory from "
                 f"`eyevla-export build`")
    if threads < 0:
        _bad(f"--threads {threads} must be >= 0 (0 = auto)")
    try:
        EpisodeSettings.from_spec(camera_spec)
        options = EvalOptions(episodes=episodes, seed=seed, action_source=action_source, max_looks=max_looks,
                              camera_spec=camera_spec, camera_model=_camera_model(calibration))
    except (EvalError, EpisodeError) as exc:
        _bad(str(exc))
    _quiet_logs()
    chosen, bar = joined(providers), show_progress(quiet)
    runs = [(bundle, _run(bundle, options, threads, label="run", providers=chosen, bar=bar))]
    if compare_bundle:
        runs.append((compare_bundle, _run(compare_bundle, options, threads, label="compare",
                                          providers=chosen, bar=bar)))
    _print(runs, options, as_json, report_dir)


def _camera_model(calibration: str | None) -> Any:
    if calibration is None:
        return None
    from edge.calibration.file import CalibrationFileError, load_calibration

    try:
        return load_calibration(calibration).camera_model()
    except (CalibrationFileError, ValueError, OSError) as exc:
        _bad(f"--calibration {calibration}: {exc}")


def show_progress(quiet: bool, stream: Any = None) -> bool:
    """The progress bar is drawn only on a terminal's stderr, and never with --quiet (a log file or a
    pipe gets no bar lines)."""
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    return not quiet and bool(isatty and isatty())


def _quiet_logs() -> None:
    from edge.daemon.logs import setup_logging

    setup_logging("error")  # the firmware bridge's too: the mock's banner notes


def _run(bundle: str, options: Any, threads: int, label: str, providers: Any = None,
         bar: bool = True) -> tuple[list[Any], float]:
    """Load the bundle and run every episode, with a progress bar on stderr (episodes done, running CR,
    ETA) when `bar`."""
    import contextlib

    from edge.eval.run import Rig
    from edge.inference.bundle import BundleError
    from edge.inference.runtime import Runtime

    try:
        runtime = Runtime.load(bundle, threads=threads, spin=False, providers=providers)
    except (BundleError, ValueError, OSError) as exc:
        click.echo(f"eyevla-edge eval: bundle {bundle}: {exc}", err=True)
        sys.exit(1)
    t0 = time.monotonic()
    done: list[Any] = []
    progress = click.progressbar(
        length=options.episodes, label=f"{label} {Path(bundle).name}", file=sys.stderr, show_eta=True,
        item_show_func=lambda _: f"CR {sum(r.completed for r in done) / max(len(done), 1):.0%}"
        if done else "") if bar else contextlib.nullcontext()
    with Rig(runtime, options) as rig, progress as shown:
        def step(result: Any) -> None:
            done.append(result)
            if shown is not None:
                shown.update(1, result)
        rig.run(progress=step)
    return done, time.monotonic() - t0


def _input_width(bundle: str) -> int | None:
    """The model input's width the bundle's vision graph was exported for (preprocess.json), or None."""
    try:
        width = json.loads((Path(bundle) / "preprocess.json").read_text(encoding="utf-8")).get("width")
    except (OSError, ValueError, AttributeError):
        return None
    return width if isinstance(width, int) else None


def _print(runs: list[tuple[str, tuple[list[Any], float]]], options: Any, as_json: bool,
           report_dir: str | None) -> None:
    from edge.eval.score import agreement, summarise, table

    decoded = options.action_source != "oracle"
    (bundle, (results, seconds)), *others = runs
    summary = summarise(results, model_decoded=decoded)
    opts = {"bundle": bundle, "episodes": options.episodes, "seed": options.seed,
            "action_source": options.action_source, "max_looks": options.max_looks,
            "camera": options.camera_spec, "seconds": round(seconds, 1)}
    width = _input_width(bundle)
    if width:
        opts["input_width"] = width
    extra: dict[str, Any] = {}
    if others:
        b2, (results2, _s2) = others[0]
        extra["compare"] = {"bundle": b2, "summary": summarise(results2, model_decoded=decoded),
                            "agreement": agreement(results, results2)}
    if report_dir:
        from edge.eval.report import write_report

        write_report(report_dir, opts, summary, results, extra)
    if as_json:
        click.echo(json.dumps({"options": opts, "summary": summary, **extra}, indent=1))
        return
    rows = [(options.action_source, summary)]
    if others:
        rows.append((f"{options.action_source} ({Path(others[0][0]).name})", extra["compare"]["summary"]))
    click.echo(table(rows, options.max_looks))
    click.echo(f"{options.episodes} episodes in {seconds:.1f} s; parse rate "
               f"{'-' if summary['parse_rate'] is None else format(summary['parse_rate'], '.1%')}, "
               f"decoder calls {summary['decoder_calls_mean']:.1f}/episode, failed {summary['failed']}")
    if others:
        a = extra["compare"]["agreement"]
        click.echo(f"agreement: same box (2 px) {a['same_box']:.1%}, same action tokens "
                   f"{a['same_tokens']:.1%}, same verdict {a['same_verdict']:.1%}")
    if report_dir:
        click.echo(f"report: {report_dir}/report.md")
