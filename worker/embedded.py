"""Embedded mode: the service with no FAISCEAU_REDIS_URL. A private `redis-server` child
process keeps its data in an append-only file under the data directory, and an RQ worker
in a thread of the API process runs the same job function as `python -m worker`, on real
Redis clients of that server. A complete service on a machine with nothing else running,
whose jobs and results survive a restart.

Ownership of a data directory is an exclusive `flock` on `service.lock`, held for the
service's life and released by the kernel when the process dies however it dies: a second
service on the same directory gets `EmbeddedStoreError` instead of a second server writing
the same append-only file. The child runs in its own session (a Ctrl-C in the terminal
reaches the service, which stops the worker before the server) and, on Linux, gets
SIGTERM when the service dies (`PR_SET_PDEATHSIG`); a server that outlived its service
anyway is found by its pid file and stopped before a new one starts.
"""

from __future__ import annotations

import atexit
import ctypes
import fcntl
import logging
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path
from typing import IO

from redis import Redis
from redis.exceptions import BusyLoadingError, RedisError
from redis.exceptions import ConnectionError as RedisConnectionError

from .jobs import checkpoint_before_stop
from .process import build, preload_solver
from .registration import take_name
from .settings import Settings, configure

log = logging.getLogger(__name__)

WORKER_NAME = "embedded"
# Why everysec: a write reaches the kernel before Redis answers, so a killed service or
# server loses nothing; only a crash of the machine loses up to the last second (an
# accepted upload, a last iteration event; a running job is re-run from its checkpoint
# anyway). `always` would fsync every iteration event, progress write and upload chunk.
APPENDFSYNC = "everysec"
# sun_path holds 108 bytes with its terminating NUL; past this, a loopback port is used.
MAX_SOCKET_PATH = 100
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 30.0
# How long a stop waits for the running job's checkpoint (its next accepted iteration).
STOP_CHECKPOINT_S = 5.0
PR_SET_PDEATHSIG = 1


class EmbeddedStoreError(RuntimeError):
    """The embedded store cannot run: no `redis-server`, a data directory another service
    uses or that cannot be written, or a server that failed to start."""


class EmbeddedRedis:
    """A private redis-server on `data_dir`: a Unix socket there (mode 700: only this
    user), or a free loopback port with a random password when the socket's path is too
    long; append-only file in `data_dir/appendonlydir`, no RDB snapshots."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = data_dir
        self.socket_path = data_dir / "redis.sock"
        self.conf_path = data_dir / "redis.conf"
        self.pid_path = data_dir / "redis.pid"
        self.log_path = data_dir / "redis.log"
        self.lock_path = data_dir / "service.lock"
        self.on_socket = len(os.fsencode(self.socket_path)) <= MAX_SOCKET_PATH
        self.port: int | None = None if self.on_socket else _free_port()
        self.password: str | None = None if self.on_socket else secrets.token_urlsafe(24)
        self.proc: subprocess.Popen | None = None
        self._lock: IO[str] | None = None

    @property
    def url(self) -> str:
        """The server's URL for `redis.Redis.from_url` (holds the password in port mode)."""
        if self.on_socket:
            return f"unix://{self.socket_path}?db=0"
        return f"redis://:{self.password}@127.0.0.1:{self.port}/0"

    @property
    def address(self) -> str:
        """Where the server listens, for logs (never the password)."""
        return str(self.socket_path) if self.on_socket else f"127.0.0.1:{self.port}"

    def start(self) -> EmbeddedRedis:
        """Take the data directory, stop a server a dead service left, start ours and
        wait until it has loaded the append-only file and answers."""
        binary = shutil.which("redis-server")
        if binary is None:
            raise EmbeddedStoreError(
                "redis-server was not found on PATH: the service without FAISCEAU_REDIS_URL "
                "runs its own Redis server. Install the redis-server package (Debian: "
                "`apt-get install redis-server`, which scripts/bootstrap.sh does), or set "
                "FAISCEAU_REDIS_URL to a Redis server's URL.")
        try:
            self.data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as exc:
            raise EmbeddedStoreError(
                f"cannot create the data directory {self.data_dir}: {exc.strerror}; set "
                "FAISCEAU_DATA_DIR to a directory this user may write") from None
        self._take_lock()
        try:
            self._reap_orphan()
            self._write_conf()
            self.proc = subprocess.Popen(
                [binary, str(self.conf_path)], cwd=self.data_dir,
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True, preexec_fn=_die_with_parent(os.getpid()))
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        atexit.register(self.stop)
        log.info("embedded store: redis-server pid %d on %s, append-only file in %s",
                 self.proc.pid, self.address, self.data_dir)
        return self

    def stop(self) -> None:
        """SIGTERM the server (Redis flushes and fsyncs the append-only file, then exits),
        wait for it, release the data directory; idempotent."""
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.error("redis-server pid %d did not stop in %.0f s; killing it",
                          proc.pid, STOP_TIMEOUT_S)
                proc.kill()
                proc.wait()
        if self._lock is not None:
            self._lock.close()
            self._lock = None
        atexit.unregister(self.stop)

    def client(self, **kwargs) -> Redis:
        """A sync client of this server."""
        return Redis.from_url(self.url, **kwargs)

    def _take_lock(self) -> None:
        lock = self.lock_path.open("a+")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip() or "unknown"
            lock.close()
            raise EmbeddedStoreError(
                f"the data directory {self.data_dir} is in use by another Faisceau service "
                f"(pid {holder}); stop that service, or start this one with another "
                "FAISCEAU_DATA_DIR") from None
        lock.seek(0)
        lock.truncate()
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        self._lock = lock

    def _reap_orphan(self) -> None:
        """Stop a redis-server still running on this directory: one whose service died
        without taking it along (no PR_SET_PDEATHSIG, or still flushing after its SIGTERM).
        The lock is ours, so no live service owns it; two servers on one append-only file
        would corrupt it."""
        try:
            pid = int(self.pid_path.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return
        if not _is_our_server(pid, self.data_dir):
            return
        log.warning("stopping redis-server pid %d, left running on %s by a service that "
                    "is gone", pid, self.data_dir)
        with suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while _alive(pid):
            if time.monotonic() > deadline:
                with suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
                break
            time.sleep(0.05)

    def _write_conf(self) -> None:
        listen = ([f"unixsocket {_quoted(self.socket_path)}", "unixsocketperm 700", "port 0"]
                  if self.on_socket else
                  [f"port {self.port}", "bind 127.0.0.1", f"requirepass {self.password}"])
        lines = [
            "# Written by the Faisceau service at each start; edits are overwritten.",
            "daemonize no",
            *listen,
            f"dir {_quoted(self.data_dir)}",
            f"pidfile {_quoted(self.pid_path)}",
            f"logfile {_quoted(self.log_path)}",
            "loglevel notice",
            "appendonly yes",
            f"appendfsync {APPENDFSYNC}",
            'save ""',
        ]
        fd = os.open(self.conf_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as conf:
            conf.write("\n".join(lines) + "\n")

    def _wait_ready(self) -> None:
        assert self.proc is not None
        client = self.client(socket_timeout=2, socket_connect_timeout=2)
        deadline = time.monotonic() + START_TIMEOUT_S
        try:
            while True:
                if self.proc.poll() is not None:
                    raise EmbeddedStoreError(
                        f"redis-server exited with status {self.proc.returncode} at start; "
                        f"its log {self.log_path} ends with: {_tail(self.log_path)}")
                try:
                    if client.ping():
                        return
                except BusyLoadingError:  # replaying the append-only file
                    pass
                except (RedisConnectionError, FileNotFoundError, ConnectionRefusedError):
                    pass
                if time.monotonic() > deadline:
                    raise EmbeddedStoreError(
                        f"redis-server did not answer on {self.address} within "
                        f"{START_TIMEOUT_S:.0f} s; see its log {self.log_path}")
                time.sleep(0.02)
        finally:
            client.close()


class EmbeddedBackend:
    """The private redis-server and the in-process worker. Built, the server runs (the
    API answers at once); `start()` starts the worker, its presence and watchdog;
    `stop()` stops them; `close()` stops the server."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.server = EmbeddedRedis(settings.embedded_data_dir).start()
        try:
            self.redis: Redis = self.server.client(health_check_interval=30)
            configure(settings)
            self.worker, self.presence, self.watchdog = build(
                self.redis, settings, name=WORKER_NAME, in_thread=True)
        except BaseException:
            self.server.stop()
            raise
        self._stopping = False
        self._thread = threading.Thread(target=self._work, name="embedded-worker", daemon=True)

    @property
    def url(self) -> str:
        return self.server.url

    def start(self) -> EmbeddedBackend:
        preload_solver()
        # The data directory's lock says no other process uses this server, so a previous
        # holder of the worker's name is a service that is gone: its record is dropped and
        # its RQ registration taken over. A job it was running has an expired heartbeat
        # (or gets one within three beats) and the watchdog re-queues or fails it.
        self.redis.delete(self.presence.keys.worker(WORKER_NAME))
        take_name(self.redis, self.presence.keys, WORKER_NAME, wait_s=0)
        self.presence.start()
        self.watchdog.start()
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the worker taking jobs, its presence and its watchdog. A job running now
        is asked for a checkpoint at its next accepted iteration (waited for up to
        STOP_CHECKPOINT_S) and stays `running` in the store; at the next start on this
        directory the watchdog re-queues it (it resumes from that checkpoint) or, after
        its last attempt, fails it."""
        self._stopping = True
        self.worker._stop_requested = True
        self.watchdog.stop()
        with suppress(RedisError):
            current = self.worker.get_current_job_id()
            if current:
                job_id = current.rsplit("-", 1)[0]
                stored = (self.settings.checkpoint_s > 0
                          and checkpoint_before_stop(STOP_CHECKPOINT_S))
                log.warning("stopping while job %s runs%s: the next start on %s re-queues "
                            "it (or fails it, after its last attempt)", job_id,
                            ", its checkpoint stored" if stored else "",
                            self.server.data_dir)
        with suppress(RedisError):
            self.presence.stop()

    def close(self) -> None:
        """Stop the server (after `stop()`); idempotent. The worker thread, blocked on the
        queue or in a solve, is left to end with the process: its reconnection attempts
        would only fill the log, so RQ's worker log is silenced first."""
        if self._stopping:
            logging.getLogger("rq.worker").disabled = True
        self.server.stop()

    def _work(self) -> None:
        try:
            self.worker.work(with_scheduler=False, logging_level="WARNING")
        except RedisError:
            if not self._stopping:
                raise


def _die_with_parent(parent: int) -> Callable[[], None]:
    """A `preexec_fn`: on Linux the child gets SIGTERM when the thread that started it
    dies (the service's main thread), and quits if that happened before the call."""
    prctl = None
    if sys.platform.startswith("linux"):
        with suppress(OSError, AttributeError):
            prctl = ctypes.CDLL(None, use_errno=True).prctl

    def preexec() -> None:
        if prctl is not None:
            prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:
            os._exit(1)

    return preexec


def _is_our_server(pid: int, data_dir: Path) -> bool:
    """Whether `pid` is a live redis-server working in `data_dir` (Linux /proc; elsewhere,
    a live process named in the pid file counts)."""
    if not _alive(pid):
        return False
    proc = Path(f"/proc/{pid}")
    if not proc.exists():
        return True
    try:
        comm = (proc / "comm").read_text().strip()
        cwd = Path(os.readlink(proc / "cwd"))
    except OSError:
        return False
    return comm.startswith("redis-server") and cwd == data_dir.resolve()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return not _zombie(pid)


def _zombie(pid: int) -> bool:
    with suppress(OSError, IndexError):
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    return False


def _quoted(path: Path) -> str:
    """A path as a redis.conf string (double quotes, backslashes and quotes escaped)."""
    text = str(path).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'


def _tail(path: Path, lines: int = 5) -> str:
    try:
        return " | ".join(path.read_text(errors="replace").strip().splitlines()[-lines:])
    except OSError:
        return "(no log)"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
