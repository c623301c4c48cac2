"""The web page's copy of the wire contract: `service/static/js/wire.js`, generated from
`client.wire` so that the page's statuses, message types, table columns and problem slugs
are the contract's. `python -m service.webwire` rewrites the file; a test checks that the
file in the tree is what this module generates."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from client.wire import constants

WIRE_JS = Path(__file__).parent / "static" / "js" / "wire.js"


def render() -> str:
    """The text of `wire.js`: one exported constant per entry of `client.wire.constants()`."""
    lines = ["// The wire contract's constants for the web page, generated from client/wire.py",
             "// by `python -m service.webwire`; edit client/wire.py, not this file.", ""]
    for name, value in constants().items():
        text = json.dumps(value, ensure_ascii=False)
        if isinstance(value, (list, dict)):
            text = f"Object.freeze({text})"
        lines.append(f"export const {name.upper()} = {text};")
    return "\n".join(lines) + "\n"


def main() -> int:
    """Write `wire.js`; with `--check`, exit 1 instead when the file is not current."""
    text = render()
    if "--check" in sys.argv[1:]:
        current = WIRE_JS.read_text(encoding="utf-8") if WIRE_JS.exists() else ""
        if current != text:
            print(f"{WIRE_JS} is stale: run python -m service.webwire", file=sys.stderr)
            return 1
        return 0
    WIRE_JS.write_text(text, encoding="utf-8")
    print(f"wrote {WIRE_JS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
