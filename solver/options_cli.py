"""Command-line flags derived from `SolverOptions`, so the CLI never lists options itself."""

from __future__ import annotations

import argparse
import typing
from collections.abc import Iterable
from typing import Any

from pydantic import ValidationError

from .options import SolverOptions

# Further spellings of some derived flags: the short names people type.
ALIASES: dict[str, tuple[str, ...]] = {
    "fixed_cameras": ("--fix-cameras",),
    "fixed_points": ("--fix-points",),
}


def add_option_flags(parser: argparse.ArgumentParser, exclude: Iterable[str] = ()) -> None:
    """Add one `--kebab-name` flag per SolverOptions field (default: unset), with its
    `ALIASES`; the fields in `exclude` get none (the command defines its own flag for
    them, as `solve --covariance FILE.npz` does)."""
    group = parser.add_argument_group("solver options (see SolverOptions)")
    skipped = set(exclude)
    for name, field in SolverOptions.model_fields.items():
        if name in skipped:
            continue
        flags = ("--" + name.replace("_", "-"), *ALIASES.get(name, ()))
        help_text = (field.description or "").replace("%", "%%")
        choices = typing.get_args(field.annotation) if typing.get_origin(
            field.annotation) is typing.Literal else None
        if field.annotation is bool:
            group.add_argument(*flags, dest=name, action=argparse.BooleanOptionalAction,
                               default=None, help=f"{help_text} (default {field.default})")
        else:
            group.add_argument(*flags, dest=name, default=None, choices=choices,
                               metavar=None if choices else "VALUE",
                               help=f"{help_text} (default {field.default})")


def options_from_args(args: argparse.Namespace, **extra: Any) -> SolverOptions:
    """Validate the flags that were given through SolverOptions (raises ValueError)."""
    given = {name: getattr(args, name) for name in SolverOptions.model_fields
             if getattr(args, name, None) is not None}
    given.update(extra)
    try:
        return SolverOptions.model_validate(given)
    except ValidationError as err:
        raise ValueError(format_validation_error(err)) from None


def format_validation_error(err: ValidationError) -> str:
    """One line per invalid option, naming the field."""
    return "; ".join(
        f"{'.'.join(str(p) for p in e['loc']) or 'options'}: {e['msg']}" for e in err.errors())
