"""`eyevla-edge replay`, `dataset` and `label`: what is done with the recordings of `run --record`.

Nothing heavy is imported at module level: `eyevla-edge --help` stays fast.
"""

from __future__ import annotations

from typing import Any

import click

from edge.cli.infer import THREADS_HELP

RECORDINGS = click.argument("recordings", nargs=-1, required=True, type=click.Path(exists=True))


def _load(bundle: str, threads: int) -> Any:
    from edge.inference.bundle import BundleError
    from edge.inference.reference import ReferenceBundleMissing, resolve_bundle
    from edge.inference.runtime import Runtime

    try:
        return Runtime.load(resolve_bundle(bundle), threads=threads)
    except (BundleError, ReferenceBundleMissing, ValueError, OSError) as exc:
        raise click.ClickException(f"bundle {bundle}: {exc}") from None


def _need_extra() -> None:
    from edge.daemon.record_format import RECORD_EXTRA_HINT

    try:
        import mcap  # noqa: F401
    except ImportError:
        raise click.ClickException(RECORD_EXTRA_HINT) from None


@click.command("replay")
@RECORDINGS
@click.option("--bundle", required=True,
              help="Bundle directory (or 'reference') to re-run the looks through.")
@click.option("--compare", help="A second bundle: its decisions are compared with --bundle's instead of "
                                "with the recorded ones.")
@click.option("--report", "report_dir", type=click.Path(file_okay=False),
              help="Write replay.json, replay.md and disagreements.png (the largest disagreements) here.")
@click.option("--threads", type=click.IntRange(min=0), default=0, show_default=True, help=THREADS_HELP)
@click.option("--min-same-action", type=click.FloatRange(0, 1),
              help="Exit 1 when fewer looks than this share keep their action (a rollout gate).")
def replay(recordings: tuple[str, ...], bundle: str, compare: str | None, report_dir: str | None,
           threads: int, min_same_action: float | None) -> None:
    """Re-run recorded looks (REC.mcap files or directories) through a bundle, no mount needed, and
    report where its decisions differ from the recorded ones (or from --compare's)."""
    _need_extra()
    from edge.daemon.record_format import recordings_in
    from edge.eval.replay import bundle_notes, summarise, summary_lines, write_report
    from edge.eval.replay import replay as run_replay

    files = recordings_in(recordings)
    if not files:
        raise click.ClickException(f"no .mcap recordings in {', '.join(recordings)}")
    first = _load(bundle, threads)
    second = _load(compare, threads) if compare else None
    reference, new = ("the recording", bundle) if second is None else (bundle, compare)
    click.echo(f"replaying {len(files)} recording(s): reference = {reference}, new = {new}")

    def progress(d: Any) -> None:
        flag = "" if d.same_tokens else "  <- differs"
        click.echo(f"  {d.look_id}  IoU {d.iou:.3f}  action {'same' if d.same_action else 'differs'}{flag}")
    notes: list[str] = []
    diffs = run_replay(files, first, second, progress=progress, notes=notes)
    notes += bundle_notes(diffs, {bundle: first, **({compare: second} if compare else {})})
    summary = summarise(diffs)
    click.echo("\n".join([*notes, *summary_lines(summary)]))
    if report_dir:
        options = {"reference": reference, "new": new, "recordings": [str(f) for f in files],
                   "notes": notes}
        paths = write_report(report_dir, options, diffs)
        click.echo(f"report: {', '.join(str(p) for p in paths)}")
    if min_same_action is not None and (summary["same_action"] or 0.0) < min_same_action:
        share = 100 * (summary["same_action"] or 0.0)
        raise click.ClickException(f"only {share:.1f} % of the looks keep their action, below "
                                   f"--min-same-action {100 * min_same_action:.1f} %")


COMMANDS = [replay]
