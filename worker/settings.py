"""Every setting of the service and the workers, in one pydantic-settings class.

Read from environment variables prefixed `FAISCEAU_` (e.g. `FAISCEAU_REDIS_URL`). The
service imports this module; workers never import the service.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from .apikeys import parse_keys
from .webhooks import parse_host_patterns

MIB = 1024 * 1024


class Settings(BaseSettings):
    """Configuration shared by the API and the workers (they share nothing else but Redis)."""

    # hide_input_in_errors: a bad setting's error must not print FAISCEAU_API_KEYS.
    model_config = SettingsConfigDict(env_prefix="FAISCEAU_", extra="ignore",
                                      hide_input_in_errors=True)

    redis_url: str | None = Field(
        None, description="Redis URL; unset runs the embedded queue and an in-process worker.")
    data_dir: Path | None = Field(
        None, description="Without a Redis URL: the directory of the embedded store (a "
        "private redis-server with its append-only file); unset: `$XDG_DATA_HOME/faisceau`, "
        "else `~/.local/share/faisceau`. One service at a time may use a directory.")
    host: str = Field("127.0.0.1", description="Address the API listens on.")
    port: int = Field(8000, ge=0, le=65535, description="Port the API listens on.")
    queue: str = Field("faisceau", description="Name of the RQ queue (and key prefix).")
    max_upload_bytes: int = Field(256 * MIB, gt=0, description="Cap on the uploaded body.")
    max_decompressed_bytes: int = Field(
        2048 * MIB, gt=0, description="Cap on the decompressed BAL text (bz2/gzip bombs).")
    validate_max_bytes: int = Field(
        64 * MIB, ge=0, description="The API checks the numbers of the first this many "
        "decompressed bytes of an upload (400 on any format error); the layout of the whole "
        "body (counts, extra data, token sizes) is checked as it streams, whatever its size.")
    upload_chunk_bytes: int = Field(1 * MIB, gt=0, description="Size of stored blob chunks.")
    job_timeout_s: float = Field(3600.0, gt=0, description="Per-job time limit.")
    max_attempts: int = Field(3, ge=1, description="Runs of a job whose worker was lost.")
    events_maxlen: int = Field(10_000, ge=10, description="Approximate bound of each event stream.")
    result_ttl_s: int = Field(7 * 24 * 3600, gt=0, description="Finished jobs expire after this.")
    heartbeat_s: float = Field(
        5.0, gt=0, description="A running job refreshes its heartbeat this often; it counts "
        "as lost after three missed beats.")
    snapshot_every: int = Field(
        1, ge=0, description="While a websocket client asks for live points (`points_every` "
        "> 0), store them every N iterations (0 = never); nobody watching, nothing is stored.")
    checkpoint_s: float = Field(
        30.0, ge=0, description="A running job stores its current cameras and points this "
        "often (seconds; 0 = never); a run after a lost worker resumes from the last one.")
    api_keys: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="Comma-separated API keys (plain, or `sha256:<hex>` of a key); held "
        "only as SHA-256 digests. Empty: no authentication (for a service on 127.0.0.1).")
    max_active_jobs_per_key: int = Field(
        100, ge=0, description="Queued plus running jobs one key may have (0 = no limit).")
    max_submissions_per_minute: int = Field(
        120, ge=0, description="Submissions one key may make in any 60 s (0 = no limit); "
        "counted in Redis, so every API process shares the window.")
    max_streams_per_key: int = Field(
        20, ge=0, description="Websockets plus long-polls (`events?wait=`) one key may hold "
        "open at once on each API process (0 = no limit); without API keys, per client "
        "address. Past it: 429, or websocket close 4429.")
    max_cameras: int = Field(100_000, gt=0, description="Most cameras a problem may have.")
    max_points: int = Field(20_000_000, gt=0, description="Most points a problem may have.")
    max_observations: int = Field(
        200_000_000, gt=0, description="Most observations a problem may have.")
    max_threads_per_job: int = Field(
        0, ge=0, description="Cap on each job's `num_threads` on this worker (0: the job's "
        "own value, whose default uses every CPU the worker may run on): set it when several "
        "workers share a host's cores.")
    webhook_hosts: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="Comma-separated `host[:port]` patterns a job's `webhook` URL may "
        "name (`hooks.example.com`, `*.example.com`, `127.0.0.1:9000`, `*` for any public "
        "host; without a port, any port). Empty: webhooks are refused. A host that resolves "
        "to a private or loopback address is allowed only when listed by its own name or "
        "address, never by a wildcard.")
    webhook_secret: SecretStr | None = Field(
        None, description="Key of the HMAC-SHA256 signature of every webhook delivery "
        "(`X-Faisceau-Signature`, docs/api.md); webhooks are refused while it is unset.")
    worker_name: str | None = Field(None, description="Name the worker advertises.")
    log_level: str = Field("info", description="Log level of the service and workers.")

    @field_validator("api_keys", mode="before")
    @classmethod
    def _hash_api_keys(cls, value: Any) -> tuple[str, ...]:
        return parse_keys(value)

    @field_validator("webhook_hosts", mode="before")
    @classmethod
    def _parse_webhook_hosts(cls, value: Any) -> tuple[str, ...]:
        return parse_host_patterns(value)

    @field_validator("webhook_secret", mode="before")
    @classmethod
    def _blank_secret_is_unset(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("data_dir", mode="before")
    @classmethod
    def _blank_data_dir_is_unset(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    @property
    def embedded_data_dir(self) -> Path:
        """The embedded store's directory, absolute: `data_dir`, else the XDG data home's
        `faisceau` (outside any checkout, and the same whatever directory the service is
        started from)."""
        if self.data_dir is not None:
            return self.data_dir.expanduser().absolute()
        xdg = os.environ.get("XDG_DATA_HOME", "").strip()
        base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".local" / "share"
        return (base / "faisceau").absolute()

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys)

    @property
    def heartbeat_ttl_s(self) -> float:
        """How long a heartbeat stays valid: three beats."""
        return 3 * self.heartbeat_s


_configured: Settings | None = None


def configure(settings: Settings) -> None:
    """Make `settings` this process's settings (embedded mode: the app's settings are the
    job function's too)."""
    global _configured
    _configured = settings


def get_settings() -> Settings:
    """The settings of this process: the configured ones, else read from the environment."""
    global _configured
    if _configured is None:
        _configured = Settings()
    return _configured
