"""The `eyevla-edge` command line: the click group in `main`, one module per family of commands."""
