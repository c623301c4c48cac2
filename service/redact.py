"""Keep API keys out of the logs: a filter on the server's loggers that masks `?token=`
values and key headers in any record, a second line of defence behind the auth middleware
(which strips the token from the request before uvicorn logs it).

A parameter is a token however its name is spelled: in any case, percent-encoded (even
more than once), `+`-encoded or padded with blanks (`%74oken`, `TOKEN`, `%2574oken`,
`token%20`); `is_token_name` is the one test, shared with the middleware."""

from __future__ import annotations

import logging
import re
from urllib.parse import unquote_plus

MASK = "[redacted]"
TOKEN_NAME = "token"
LOGGERS = ("uvicorn", "uvicorn.error", "uvicorn.access", "websockets", "websockets.server")
_PARAM = re.compile(r"(?P<lead>^|[?&;\s\"'])(?P<name>[^=&;?\s\"']+)=(?P<value>[^&;\s\"']*)")
_PATTERNS = (
    re.compile(r"(authorization[\"']?\s*[:=,]\s*[\"']?bearer\s+)[^\s\"',]+", re.IGNORECASE),
    re.compile(r"(x-api-key[\"']?\s*[:=,]\s*[\"']?)[^\s\"',]+", re.IGNORECASE),
)


def is_token_name(name: str) -> bool:
    """Whether a query parameter named `name` (raw or decoded) is a `token`: decoded until
    it stops changing (each round but a `+` one shortens it, so this ends)."""
    while (decoded := unquote_plus(name)) != name:
        name = decoded
    return name.strip().casefold() == TOKEN_NAME


def redact(text: str) -> str:
    """`text` with token values and key headers masked."""
    text = _PARAM.sub(_mask_token, text)
    for pattern in _PATTERNS:
        text = pattern.sub(lambda m: m.group(1) + MASK, text)
    return text


def _mask_token(match: re.Match[str]) -> str:
    if not is_token_name(match["name"]):
        return match[0]
    return f"{match['lead']}{match['name']}={MASK}"


class RedactSecrets(logging.Filter):
    """Rewrite a record's message when it carries something key-like."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        masked = redact(message)
        if masked != message:
            record.msg, record.args = masked, ()
        return True


def install() -> None:
    """Put the filter on uvicorn's and websockets' loggers and on the root handlers
    (which every propagated record passes), once each."""
    targets: list[logging.Filterer] = [logging.getLogger(name) for name in LOGGERS]
    targets += logging.getLogger().handlers
    for target in targets:
        if not any(isinstance(f, RedactSecrets) for f in target.filters):
            target.addFilter(RedactSecrets())
