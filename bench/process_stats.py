"""Run a command as a child process and measure what a user feels of it: whole-process wall
time, peak resident memory and CPU time (`os.wait4`'s resource usage of that child alone)."""

from __future__ import annotations

import os
import subprocess
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ProcessRun:
    """Outcome of one child process. `timed_out`: killed after the time limit."""

    returncode: int
    stdout: str
    stderr: str
    wall_s: float
    peak_rss_mb: float
    user_s: float
    sys_s: float
    timed_out: bool = False


def run_measured(cmd: Sequence[str], *, env: Mapping[str, str] | None = None,
                 cwd: str | Path | None = None, timeout_s: float | None = None) -> ProcessRun:
    """Run `cmd` to completion (killed after `timeout_s`); its output goes to temporary
    files, not pipes, so a chatty child never blocks and reading costs it nothing."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        proc = subprocess.Popen(list(cmd), stdout=out, stderr=err, cwd=cwd,
                                env=None if env is None else dict(env))
        killed = threading.Event()

        def kill() -> None:
            killed.set()
            proc.kill()

        timer = threading.Timer(timeout_s, kill) if timeout_s else None
        if timer:
            timer.start()
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        finally:
            if timer:
                timer.cancel()
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return ProcessRun(returncode=proc.returncode,
                          stdout=out.read().decode(errors="replace"),
                          stderr=err.read().decode(errors="replace"), wall_s=wall,
                          peak_rss_mb=usage.ru_maxrss / 1024, user_s=usage.ru_utime,
                          sys_s=usage.ru_stime, timed_out=killed.is_set())
