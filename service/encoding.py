"""JSON that always encodes. A stored value that strict JSON cannot carry (a non-finite
float from an old record or an overflowing solve, a lone surrogate from a `\\ud800`
escape) is written as null or as escaped text, so no read of a job can fail on it."""

from __future__ import annotations

import json
import math
from typing import Any

from fastapi.responses import JSONResponse


def json_safe(value: Any) -> Any:
    """`value` with non-finite floats as None and unencodable strings escaped."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, str):
        return _text(value)
    if isinstance(value, dict):
        return {_text(k) if isinstance(k, str) else k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def dumps_safe(value: Any) -> str:
    """Strict JSON text of `value` (as a websocket message), through `json_safe` only when
    the plain encoding fails: a solution's points cost no extra walk."""
    try:
        text = json.dumps(value, allow_nan=False, separators=(",", ":"), ensure_ascii=False)
        text.encode("utf-8")
        return text
    except (ValueError, UnicodeEncodeError):
        return json.dumps(json_safe(value), allow_nan=False, separators=(",", ":"),
                          ensure_ascii=False)


def _text(text: str) -> str:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return text.encode("utf-8", "backslashreplace").decode("utf-8")
    return text


class SafeJSONResponse(JSONResponse):
    """A JSONResponse that, when the plain encoding fails, encodes `json_safe(content)`:
    the common case costs nothing extra."""

    def render(self, content: Any) -> bytes:
        try:
            return super().render(content)
        except ValueError:  # out-of-range floats; UnicodeEncodeError is a ValueError too
            return super().render(json_safe(content))
