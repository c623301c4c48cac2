"""Solver options from a request: a multipart JSON object or query parameters, validated
by the one options model (`solver.SolverOptions`); errors become 422 naming the field.

The JSON is checked before it is built: nesting deeper than a flat object needs, and
integers longer than any option allows, are refused in time linear in the text, so an
options field cannot cost the API much CPU or reach Python's recursion or digit limits."""

from __future__ import annotations

import json
import re
from itertools import accumulate
from typing import Any

from pydantic import ValidationError

from solver import SolverOptions

from .problems import Problem, validation_errors

MAX_NESTING = 8  # levels of [ and {; the options are one flat object
MAX_INT_DIGITS = 20  # longer than any integer option's upper bound
_STRINGS = re.compile(r'"(?:[^"\\]|\\.)*"')
_BRACKETS = re.compile(r"[\[\]{}]")


class _OversizedInt:
    """An integer literal of the options JSON too long to be any option's value."""

    def __init__(self, digits: int) -> None:
        self.digits = digits


def parse_options(values: dict[str, Any]) -> SolverOptions:
    """Validate a mapping of option names to values (strings allowed, as from a query)."""
    try:
        return SolverOptions.model_validate(values)
    except ValidationError as exc:
        raise _invalid(validation_errors(exc.errors())) from None


def parse_options_json(text: str) -> SolverOptions:
    """Options from the multipart `options` field (a JSON object; empty means defaults)."""
    if not text.strip():
        return SolverOptions()
    if _nesting_depth(text) > MAX_NESTING:
        raise _invalid_field(f"The options field is nested too deeply (more than {MAX_NESTING} "
                             "levels of [ and {); the solver options are one flat JSON object.",
                             "nested too deeply")
    try:
        values = json.loads(text, parse_int=_parse_int)
    except json.JSONDecodeError as exc:
        raise _invalid_field(f"The options field is not valid JSON: {exc.msg} at position "
                             f"{exc.pos}.", "not valid JSON") from None
    if not isinstance(values, dict):
        raise _invalid_field("The options field must be a JSON object of solver options, "
                             'such as {"max_iterations": 20}.', "not a JSON object")
    oversized = [{"field": name, "message": f"an integer of {value.digits} digits is too large"}
                 for name, value in values.items() if isinstance(value, _OversizedInt)]
    if oversized:
        raise _invalid(oversized)
    return parse_options(values)


def _nesting_depth(text: str) -> int:
    """How deeply [ and { nest in `text`, outside JSON strings (an upper bound on what
    json.loads would recurse through)."""
    if text.count("[") + text.count("{") <= MAX_NESTING:
        return 0
    steps = [1 if c in "[{" else -1 for c in _BRACKETS.findall(_STRINGS.sub('""', text))]
    return max(accumulate(steps), default=0)


def _parse_int(literal: str) -> int | _OversizedInt:
    digits = len(literal.lstrip("-"))
    return int(literal) if digits <= MAX_INT_DIGITS else _OversizedInt(digits)


def _invalid(errors: list[dict[str, str]]) -> Problem:
    text = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
    return Problem(422, f"The solver options are invalid: {text}.", slug="invalid-options",
                   title="Invalid solver options", errors=errors)


def _invalid_field(detail: str, message: str) -> Problem:
    """A fault of the options field as a whole."""
    return Problem(422, detail, slug="invalid-options", title="Invalid solver options",
                   errors=[{"field": "options", "message": message}])
