"""A one-line terminal progress display (stderr, rewritten with `\\r`), no dependencies."""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO


class ProgressLine:
    """Shows `job <id>, <state>, elapsed T s` and rewrites it in place: the upload's bytes
    sent, the queue position while the job waits, then the iteration and its cost."""

    def __init__(self, job_id: str | None = None, stream: TextIO | None = None) -> None:
        self.job_id = job_id
        self.stream = stream if stream is not None else sys.stderr
        self.started = time.monotonic()
        self._width = 0
        self._state = "waiting"

    def uploading(self, sent: int, total: int | None) -> None:
        """Refresh the line with the bytes of the upload sent so far (of `total`)."""
        if total:
            self._state = (f"uploading {_size(sent)} of {_size(total)} "
                           f"({100 * min(sent / total, 1.0):.0f} %)")
        else:
            self._state = f"uploading {_size(sent)}"
        self._draw()

    def update(self, message: dict[str, Any]) -> None:
        """Refresh the line from one stream message."""
        kind = message.get("type")
        if kind == "queued":
            position = int(message.get("position", 0))
            ahead = "next to run" if position == 0 else f"{position} ahead"
            self._state = f"queued ({ahead})"
        elif kind == "iteration":
            self._state = (f"iteration {message['iteration']}, "
                           f"cost {float(message['cost']):.6e}")
        elif kind == "summary":
            self._state = (f"{message.get('status')}, final cost "
                           f"{float(message.get('final_cost', float('nan'))):.6e}")
        elif kind == "end":
            error = str(message.get("error") or "")
            self._state = f"{message.get('status')}" + (f": {error[:80]}" if error else "")
        else:
            return
        self._draw()

    def close(self) -> None:
        """End the line so later output starts on a fresh one."""
        if self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0

    def _draw(self) -> None:
        elapsed = time.monotonic() - self.started
        who = f"job {self.job_id}, " if self.job_id else ""
        text = f"{who}{self._state}, elapsed {elapsed:.1f} s"
        pad = " " * max(self._width - len(text), 0)
        self.stream.write(f"\r{text}{pad}")
        self.stream.flush()
        self._width = len(text)


def _size(count: int) -> str:
    """Bytes as `512 B`, `1.5 MiB` ..."""
    if count < 1024:
        return f"{count} B"
    if count < 1024 ** 2:
        return f"{count / 1024:.1f} KiB"
    return f"{count / 1024 ** 2:.1f} MiB"
