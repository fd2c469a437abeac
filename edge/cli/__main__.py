"""`python -m edge.cli`: the same as the `eyevla-edge` command."""

from edge.cli.main import main

main(prog_name="eyevla-edge")
