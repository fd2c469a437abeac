"""The `eyevla-edge` command line: one click group, one module per family of commands."""

from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="eyevla-edge")
def main() -> None:
    """eyevla-edge: run EyeVLA on a pan-tilt-zoom camera mount."""


@main.command("vocab")
@click.option("--out", type=click.Path(dir_okay=False), help="Write actions.json here instead of stdout.")
def vocab(out: str | None) -> None:
    """Print (or write) the default 43-token action vocabulary as actions.json."""
    import json

    from edge.actions import DEFAULT_VOCABULARY

    if out:
        DEFAULT_VOCABULARY.save(out)
    else:
        click.echo(json.dumps(DEFAULT_VOCABULARY.to_dict(), indent=2))


from edge.cli.calibrate import calibrate_command  # noqa: E402 - registered after main exists

main.add_command(calibrate_command)

from edge.cli.demo import demo  # noqa: E402 - registered after main exists
from edge.cli.run import look, run  # noqa: E402 - registered after main exists

for _command in (run, look, demo):
    main.add_command(_command)

from edge.cli.mount import COMMANDS as _mount_commands  # noqa: E402 - registered after main exists

for _command in _mount_commands:
    main.add_command(_command)

from edge.cli.motion import COMMANDS as _motion_commands  # noqa: E402 - registered after main exists

for _command in _motion_commands:
    main.add_command(_command)

from edge.cli.infer import infer  # noqa: E402 - registered after main exists

main.add_command(infer)

from edge.cli.eval import eval_command  # noqa: E402 - registered after main exists

main.add_command(eval_command)

from edge.cli.doctor import doctor  # noqa: E402 - registered after main exists

main.add_command(doctor)

from edge.cli.record import COMMANDS as _record_commands  # noqa: E402 - registered after main exists

for _command in _record_commands:
    main.add_command(_command)
