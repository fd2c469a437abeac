"""Options that mean the same in several commands, declared once: `--providers` and `--action-source`.

One spelling, one syntax, one metavar everywhere (`run`, `infer`, `eval`, `look`, `demo`). A bad value
is a usage error: one line naming the option, exit 2.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import click

PROVIDERS_METAVAR = "NAME[:KEY=VALUE;...],..."
PROVIDERS_HELP = ("Execution providers, most preferred first, comma-separated, each NAME:KEY=VALUE;... "
                  "or NAME (cpu, cuda, tensorrt/trt, openvino/ov or onnxruntime's full name), e.g. "
                  "'cuda:device_id=0,cpu'; repeating the option appends. No silent CPU fallback "
                  "without cpu  [default: cpu]")

# The action sources a look can use; eval adds `oracle` (the truth box through the geometry).
LOOK_SOURCES = ("model", "geometry", "check")
EVAL_SOURCES = (*LOOK_SOURCES, "oracle")


class ProvidersType(click.ParamType):
    """`--providers` text, checked by `edge.inference.providers.parse_providers`: one entry a tuple
    item ("cuda:device_id=0", "cpu"), as written."""

    name = "providers"

    def convert(self, value: Any, param: Any, ctx: Any) -> Any:
        if isinstance(value, tuple):
            return value
        from edge.inference.providers import ProviderError, parse_providers

        try:
            specs = parse_providers(str(value), where="--providers")
        except ProviderError as exc:
            self.fail(str(exc).removeprefix("--providers: "), param, ctx)
        if not specs:
            self.fail(f"{value!r} names no provider; e.g. cpu or 'cuda,cpu'", param, ctx)
        return tuple(part.strip() for part in str(value).split(",") if part.strip())


def providers_option(func: Callable[..., Any]) -> Callable[..., Any]:
    """`--providers` (alias `--provider`, repeatable): the value is a tuple of tuples; `joined` flattens."""
    return click.option("--providers", "--provider", "providers", type=ProvidersType(), multiple=True,
                        metavar=PROVIDERS_METAVAR, help=PROVIDERS_HELP)(func)


def joined(providers: Sequence[Sequence[str]] | None) -> tuple[str, ...] | None:
    """The repeated `--providers` values as one list of entries; None when none was given (the CPU, or
    the config file's list)."""
    entries = tuple(entry for group in providers or () for entry in group)
    return entries or None


def action_source_option(sources: Sequence[str] = LOOK_SOURCES, default: str | None = None,
                         help: str = "") -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """`--action-source` as a fixed choice (a wrong value: exit 2 naming the choices)."""
    return click.option("--action-source", type=click.Choice(list(sources)), default=default,
                        show_default=default is not None, help=help)


def bundle_failure(bundle: Any, exc: Exception) -> click.ClickException:
    """One line for a bundle that did not load: the error alone where it already names the bundle's
    path (BundleError does: "B/tokenizer.json: sha256 …"), else prefixed with which bundle."""
    message = str(exc)
    return click.ClickException(message if str(bundle) in message else f"bundle {bundle}: {message}")
