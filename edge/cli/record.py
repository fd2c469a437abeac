"""`eyevla-edge replay`, `dataset` and `label`: what is done with the recordings of `run --record`.

Nothing heavy is imported at module level: `eyevla-edge --help` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from edge.cli.infer import THREADS_HELP
from edge.cli.options import bundle_failure

RECORDINGS = click.argument("recordings", nargs=-1, required=True, type=click.Path(exists=True))


def _load(bundle: str, threads: int) -> Any:
    from edge.inference.bundle import BundleError
    from edge.inference.reference import ReferenceBundleMissing, resolve_bundle
    from edge.inference.runtime import Runtime

    try:
        return Runtime.load(resolve_bundle(bundle), threads=threads)
    except (BundleError, ReferenceBundleMissing, ValueError, OSError) as exc:
        raise bundle_failure(bundle, exc) from None


def _need_extra() -> None:
    from edge.daemon.record_format import RECORD_EXTRA_HINT

    try:
        import mcap  # noqa: F401
    except ImportError:
        raise click.ClickException(RECORD_EXTRA_HINT) from None


def _bundle_name(bundle: str) -> str:
    """How replay names a --bundle/--compare value: 'reference' is the shipped bundle, not a role."""
    return "the shipped reference bundle" if bundle == "reference" else f"bundle {bundle}"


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
    reference, new = ("the recording", _bundle_name(bundle)) if second is None else (
        _bundle_name(bundle), _bundle_name(compare))
    click.echo(f"replaying {len(files)} recording(s): {new} against {reference}"
               + (" (its recorded decisions)" if second is None else ""))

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



def _recorded_looks(recordings: tuple[str, ...]) -> list[Any]:
    """Every look of the recordings named (files or directories), in file order."""
    _need_extra()
    from edge.daemon.record_format import read_recording, recordings_in

    files = recordings_in(recordings)
    if not files:
        raise click.ClickException(f"no .mcap recordings in {', '.join(recordings)}")
    return [look for path in files for look in read_recording(path).looks()]


def _find_look(looks: list[Any], wanted: str) -> list[Any]:
    """The looks a --look value names: its whole look_id, or a look's number in its run (`--look 1` for
    SESSION-00001, as the daemon numbers them; several runs may each have one)."""
    exact = [look for look in looks if look.look_id == wanted]
    if exact or not wanted.strip().isdigit():
        return exact
    number = int(wanted)
    return [look for look in looks if look.look_id.rpartition("-")[2].isdigit()
            and int(look.look_id.rpartition("-")[2]) == number]


def _label_text(label: Any) -> str:
    if label is None:
        return "unlabelled"
    box = label.to_dict()["box"]
    return label.verdict + ("" if box is None else f" {box}")


def _write_preview(directory: str, look: Any) -> str:
    import cv2

    img = look.before_bgr()
    if look.bbox:
        x1, y1, x2, y2 = (round(v) for v in look.bbox)
        cv2.rectangle(img, (x1, y1), (x2, y2), (40, 40, 230), 2)
    cv2.putText(img, look.instruction[:60], (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2,
                cv2.LINE_AA)
    out = Path(directory) / f"{look.look_id}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img)
    return str(out)


@click.command("label")
@RECORDINGS
@click.option("--look", "look_id", help="The look to label: its look_id, or its number in the run (1 for "
                                        "…-00001), with --confirm, --box or --reject.")
@click.option("--confirm", is_flag=True, help="The model's box is the target.")
@click.option("--box", help="The right box: x1,y1,x2,y2 in the before frame's pixels (a correction).")
@click.option("--reject", is_flag=True, help="No usable target in this look (kept out of any dataset).")
@click.option("--list", "list_only", is_flag=True, help="List the looks and their labels; change nothing.")
@click.option("--all", "walk_all", is_flag=True, help="Walk the labelled looks too (default: unlabelled).")
@click.option("--preview", type=click.Path(file_okay=False),
              help="While walking, write each look's before frame with the model's box to DIR/<look_id>.png.")
def label(recordings: tuple[str, ...], look_id: str | None, confirm: bool, box: str | None, reject: bool,
          list_only: bool, walk_all: bool, preview: str | None) -> None:
    """Confirm, correct or reject the model's box of recorded looks (labels.jsonl beside the recording,
    read by `eyevla-edge dataset`). With --look ID and one of --confirm/--box/--reject, one label;
    with --list, a table; else it walks the unlabelled looks and asks for each."""
    from edge.daemon.labels import LabelError, append_label, check_label, parse_box, read_labels

    looks = _recorded_looks(recordings)
    labels: dict[str, Any] = {}
    for directory in {look.path.parent for look in looks}:
        labels.update(read_labels(directory))

    def store(look: Any, verdict: str, box_value: Any) -> None:
        new = check_label(look.look_id, box_value, verdict, look.data["frame_size"], look.bbox, source="cli")
        append_label(look.path.parent, new)
        labels[look.look_id] = new
        click.echo(f"{look.look_id}: {_label_text(new)}")

    chosen = [flag for flag, on in (("--confirm", confirm), ("--box", box is not None), ("--reject", reject))
              if on]
    try:
        if list_only:
            for look in looks:
                click.echo(f"{look.look_id}  {look.instruction!r}  model box {look.bbox}  "
                           f"{_label_text(labels.get(look.look_id))}")
            return
        if look_id is not None or chosen:
            if look_id is None or len(chosen) != 1:
                raise click.UsageError("give --look ID and exactly one of --confirm, --box X1,Y1,X2,Y2, "
                                       "--reject")
            found = _find_look(looks, look_id)
            if len(found) > 1:
                ids = ", ".join(x.look_id for x in found)
                raise click.ClickException(f"look {look_id} is ambiguous: {ids} (give the whole look_id)")
            if not found:
                raise click.ClickException(f"look {look_id} is not in {', '.join(recordings)} "
                                           f"(`eyevla-edge label {recordings[0]} --list` lists them)")
            verdict = {"--confirm": "confirmed", "--box": "corrected", "--reject": "rejected"}[chosen[0]]
            store(found[0], verdict, parse_box(box) if box is not None else None)
            return
        todo = [look for look in looks if walk_all or look.look_id not in labels]
        click.echo(f"{len(todo)} look(s) to label of {len(looks)}; c = confirm the model's box, "
                   f"r = reject, x1,y1,x2,y2 = the right box, s = skip, q = quit")
        for i, look in enumerate(todo, 1):
            w, h = look.data["frame_size"]
            click.echo(f"[{i}/{len(todo)}] {look.look_id}  {look.instruction!r}  model box {look.bbox} "
                       f"({w}x{h})  now {_label_text(labels.get(look.look_id))}")
            if preview:
                click.echo(f"  preview: {_write_preview(preview, look)}")
            while True:
                answer = click.prompt("  label", default="s", show_default=True).strip().lower()
                try:
                    if answer in ("q", "quit"):
                        return
                    if answer in ("s", "skip", ""):
                        break
                    if answer in ("c", "confirm"):
                        store(look, "confirmed", None)
                    elif answer in ("r", "reject"):
                        store(look, "rejected", None)
                    else:
                        store(look, "corrected", parse_box(answer))
                    break
                except LabelError as exc:
                    click.echo(f"  {exc.message}; {exc.fix}")
    except LabelError as exc:
        raise click.ClickException(f"{exc.message}; {exc.fix}") from None


@click.command("dataset")
@RECORDINGS
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Write images/, train.jsonl, samples.jsonl and dataset.json here.")
@click.option("--include-unconfirmed", is_flag=True,
              help="Keep unlabelled looks too, with the model's own box (label \"unconfirmed\").")
@click.option("--bundle", help="Take the action vocabulary and the model input size from this bundle "
                               "[default: the 43-token vocabulary, each look's recorded input size].")
def dataset(recordings: tuple[str, ...], out_dir: str, include_unconfirmed: bool, bundle: str | None) -> None:
    """Turn recorded looks with a confirmed or corrected box (`eyevla-edge label`, POST /v1/label) into
    fine-tuning samples: the model input image, the instruction and EyeVLA's answer (the box, then the
    action tokens the camera geometry takes from it). Layout and an example: docs/recordings.md."""
    _need_extra()
    from edge.actions import DEFAULT_VOCABULARY
    from edge.daemon.record_format import recordings_in
    from edge.eval.dataset import build_dataset

    if not recordings_in(recordings):
        raise click.ClickException(f"no .mcap recordings in {', '.join(recordings)}")
    vocabulary, size = DEFAULT_VOCABULARY, None
    if bundle:
        from edge.inference.bundle import Bundle, BundleError
        from edge.inference.reference import ReferenceBundleMissing, resolve_bundle

        try:
            b = Bundle.load(resolve_bundle(bundle), verify_hashes=False)
            vocabulary, size = b.vocabulary(), (b.preprocess.width, b.preprocess.height)
        except (BundleError, ReferenceBundleMissing, OSError) as exc:
            raise bundle_failure(bundle, exc) from None
    result = build_dataset(recordings, out_dir, include_unconfirmed=include_unconfirmed, input_size=size,
                           vocabulary=vocabulary)
    s = result.summary()
    click.echo(f"{s['samples']} sample(s) of {s['looks']} look(s) in {out_dir} "
               f"({', '.join(f'{k} {v}' for k, v in s['by_label'].items()) or 'none'})")
    for reason, n in s["excluded"].items():
        click.echo(f"  kept out: {n} {reason}")
    if not result.samples:
        click.echo("  no sample: label looks first (eyevla-edge label REC), or pass --include-unconfirmed")


COMMANDS = [replay, label, dataset]
