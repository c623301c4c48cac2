"""Run a command as a child process and measure what a user feels of it: whole-process wall
time, peak resident memory and CPU time (`os.wait4`'s resource usage of that child alone).

Linux folds the memory high-water mark of the process that calls exec into the new
program's peak RSS, and a forked child starts as a copy of its parent: a 30 MiB program
started straight from a benchmark process that has loaded a 1 GiB problem would report
1 GiB. So the command is started by a small launcher (`python -S`, ~10 MiB), which forks
and execs it and reports the grandchild's `wait4` usage: a peak RSS is then the command's
own, with a floor of the launcher's size.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

_LAUNCHER = r"""
import json, os, signal, sys, time
out, cmd = sys.argv[1], sys.argv[2:]
start = time.perf_counter()
pid = os.fork()
if pid == 0:
    try:
        os.execvp(cmd[0], cmd)
    except OSError as err:
        sys.stderr.write(f"cannot run {cmd[0]}: {err}\n")
    os._exit(127)
signal.signal(signal.SIGTERM, lambda *_: os.kill(pid, signal.SIGKILL))
_, status, ru = os.wait4(pid, 0)
wall = time.perf_counter() - start
with open(out, "w") as f:
    json.dump({"returncode": os.waitstatus_to_exitcode(status), "wall_s": wall,
               "maxrss_kib": ru.ru_maxrss, "user_s": ru.ru_utime, "sys_s": ru.ru_stime}, f)
"""


@dataclass(frozen=True)
class ProcessRun:
    """Outcome of one child process. `timed_out`: killed after the time limit; `stopped`:
    killed because `stop_when` said so (its usage up to then is still measured)."""

    returncode: int
    stdout: str
    stderr: str
    wall_s: float
    peak_rss_mb: float
    user_s: float
    sys_s: float
    timed_out: bool = False
    stopped: bool = False


def run_measured(cmd: Sequence[str], *, env: Mapping[str, str] | None = None,
                 cwd: str | Path | None = None, timeout_s: float | None = None,
                 stop_when: Callable[[str], bool] | None = None) -> ProcessRun:
    """Run `cmd` to completion, or until `timeout_s` or until `stop_when(line)` is true for
    a line of its stdout; then the command is killed (the launcher still reports it)."""
    with tempfile.TemporaryFile() as err, tempfile.TemporaryDirectory() as tmp:
        usage_file = Path(tmp) / "usage.json"
        proc = subprocess.Popen([sys.executable, "-S", "-c", _LAUNCHER, str(usage_file),
                                 *cmd], stdout=subprocess.PIPE, stderr=err, cwd=cwd,
                                env=None if env is None else dict(env),
                                start_new_session=True)
        timed_out, stopped = threading.Event(), False

        def time_up() -> None:
            timed_out.set()
            proc.terminate()

        timer = threading.Timer(timeout_s, time_up) if timeout_s else None
        if timer:
            timer.start()
        lines: list[bytes] = []
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                if stopped:
                    continue  # drained, not kept: the output ends at the line that stopped it
                lines.append(line)
                if stop_when and stop_when(line.decode(errors="replace")):
                    stopped = True
                    proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        finally:
            if timer:
                timer.cancel()
        err.seek(0)
        stdout = b"".join(lines).decode(errors="replace")
        stderr = err.read().decode(errors="replace")
        if not usage_file.exists():
            return ProcessRun(returncode=proc.returncode or -9, stdout=stdout, stderr=stderr,
                              wall_s=float("nan"), peak_rss_mb=float("nan"), user_s=0.0,
                              sys_s=0.0, timed_out=timed_out.is_set(), stopped=stopped)
        usage = json.loads(usage_file.read_text())
        return ProcessRun(returncode=usage["returncode"], stdout=stdout, stderr=stderr,
                          wall_s=usage["wall_s"], peak_rss_mb=usage["maxrss_kib"] / 1024,
                          user_s=usage["user_s"], sys_s=usage["sys_s"],
                          timed_out=timed_out.is_set(), stopped=stopped)
