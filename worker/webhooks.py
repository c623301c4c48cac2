"""Webhooks: a job's `webhook` URL gets the job's final view as a signed POST when it ends.

Who may be called is the service's choice, not the submitter's: `FAISCEAU_WEBHOOK_HOSTS`
lists the allowed hosts (none by default, so a service never makes requests on a
submitter's behalf unless told to), and a host that resolves to a private, loopback or
link-local address is refused unless it is listed by its own name or address (a pattern
such as `*` or `*.example.com` never reaches the service's own network). The check runs at
submit (a 422 there) and again before every try, on the addresses the request then goes to
(the connection is made to the address checked, so a DNS answer that changes in between
cannot redirect it). Redirects are not followed.

Nothing is lost: a job with a webhook is registered in a Redis sorted set of pending
deliveries (`{prefix}:webhooks`, scored by when the next try is due; +inf while the job
runs). The worker marks it due right after the job's final write; a sweep marks due every
registered job found ended some other way (a cancel while queued, the watchdog, a crash
between the final write and the mark). A `Deliverer` thread in each API process claims due
deliveries (a claim is a lease: a process that dies mid-try leaves it due again after
`LEASE_S`), POSTs the job view the API would serve, and records the outcome in the job
record (`webhook_*` fields, shown as the view's `webhook` object). The body is built by the
API's own view function, handed to the `Deliverer`: the worker imports nothing of the
service.

Each try is signed: `X-Faisceau-Timestamp` is the Unix time of the try, and
`X-Faisceau-Signature` is `sha256=` and the hex HMAC-SHA256, keyed by
`FAISCEAU_WEBHOOK_SECRET`, of the timestamp, a dot, and the exact body bytes (`sign`,
`verify`). A try succeeds on any 2xx answer; otherwise it is tried again after 2, 4, 8 and
16 s (`RETRY_DELAYS_S`: 5 tries over about 30 s plus their timeouts), then given up.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qsl, quote, urlencode, urlsplit, urlunsplit

from .store import TERMINAL, JobStore, utc_now

if TYPE_CHECKING:
    import httpx

    from .settings import Settings

log = logging.getLogger(__name__)

SIGNATURE_HEADER = "X-Faisceau-Signature"
TIMESTAMP_HEADER = "X-Faisceau-Timestamp"
JOB_HEADER = "X-Faisceau-Job"
ATTEMPT_HEADER = "X-Faisceau-Attempt"
RETRY_DELAYS_S = (2.0, 4.0, 8.0, 16.0)
MAX_TRIES = len(RETRY_DELAYS_S) + 1
TIMEOUT_S = 10.0
# A claimed delivery is due again after this long: a process that died mid-try loses it
# for no longer than that.
LEASE_S = TIMEOUT_S + 20.0
POLL_S = 0.25
DELIVERY_THREADS = 4
MAX_URL_CHARS = 2048
MAX_ERROR_CHARS = 300
SIGNATURE_TOLERANCE_S = 300
MASK = "[redacted]"
# Query parameters whose values are kept out of the job view.
SECRET_PARAM_WORDS = ("token", "key", "secret", "sig", "pass", "auth", "cred", "code")
HOSTS_SETTING = "FAISCEAU_WEBHOOK_HOSTS"
SECRET_SETTING = "FAISCEAU_WEBHOOK_SECRET"
DEFAULT_PORTS = {"http": 80, "https": 443}

Resolver = Callable[[str, int], list[str]]


class WebhookRefused(ValueError):
    """A webhook URL this service will not call; the message is a sentence for the
    submitter, saying how an administrator can allow it where that is the reason."""


class WebhookUnresolved(WebhookRefused):
    """A webhook host that has no address now: refused at submit, tried again later
    during delivery (a DNS failure may pass)."""


# -- host patterns ---------------------------------------------------------------------------


@dataclass(frozen=True)
class HostPattern:
    """One entry of `FAISCEAU_WEBHOOK_HOSTS`: a host name or address, `*.suffix` (any name
    under suffix, not suffix itself) or `*` (any host), with an optional port (without
    one, any port)."""

    host: str
    port: int | None = None

    @property
    def wildcard(self) -> bool:
        return self.host.startswith("*")

    def matches(self, host: str, port: int) -> bool:
        """Whether the URL host `host` (lower case, an IPv6 address without brackets) on
        `port` is allowed by this pattern."""
        if self.port is not None and self.port != port:
            return False
        if self.host == "*":
            return True
        if self.wildcard:
            return host.endswith(self.host[1:]) and len(host) > len(self.host) - 1
        return host == self.host

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return host if self.port is None else f"{host}:{self.port}"


def parse_pattern(text: str) -> HostPattern:
    """A `HostPattern` from `host`, `host:port`, `[v6]`, `[v6]:port`, `*.suffix[:port]`
    or `*[:port]`; ValueError with the reason otherwise."""
    entry = text.strip().lower()
    if not entry:
        raise ValueError("an empty host pattern")
    if "/" in entry or "@" in entry:
        raise ValueError(f"{text!r} is not a host[:port] pattern (no scheme, path or user)")
    port: int | None = None
    bracketed = entry.startswith("[")
    if bracketed:
        host, _, rest = entry[1:].partition("]")
        if rest and not rest.startswith(":"):
            raise ValueError(f"{text!r} is not a host[:port] pattern")
        port_text = rest[1:] if rest else None
    elif entry.count(":") > 1:
        host, port_text = entry, None  # a bare IPv6 address
    else:
        host, _, port_text = entry.partition(":")
        port_text = port_text if ":" in entry else None
    if port_text is not None:
        if not port_text.isdigit() or not 0 < int(port_text) < 65536:
            raise ValueError(f"{text!r} has an invalid port")
        port = int(port_text)
    if not host or ("*" in host and host != "*" and (not host.startswith("*.")
                                                     or "*" in host[1:] or len(host) < 3)):
        raise ValueError(f"{text!r}: a wildcard is `*` or `*.suffix`")
    if bracketed or ":" in host:
        try:
            host = str(ipaddress.IPv6Address(host))
        except ValueError:
            raise ValueError(f"{text!r} is not a valid IPv6 address") from None
    return HostPattern(host, port)


def parse_host_patterns(value: Any) -> tuple[str, ...]:
    """The setting's value (a comma-separated string or a sequence) as normalized
    patterns; ValueError naming the first bad one."""
    if value is None:
        return ()
    items = value.split(",") if isinstance(value, str) else list(value)
    return tuple(str(parse_pattern(item)) for item in items if str(item).strip())


# -- URLs ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    """A checked webhook URL: its host, port, and the addresses it may be called on."""

    url: str
    host: str
    port: int
    addresses: tuple[str, ...]


def resolve(host: str, port: int) -> list[str]:
    """The host's addresses (its own, for an IP literal), by the system resolver."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return list(dict.fromkeys(str(info[4][0]) for info in infos))


def is_public(address: str) -> bool:
    """Whether `address` is a global unicast address (not private, loopback, link-local,
    shared, reserved, multicast or unspecified; an IPv4-mapped IPv6 address counts as
    its IPv4 address)."""
    ip = ipaddress.ip_address(address.split("%", 1)[0])
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_global and not ip.is_multicast


def check_url(url: str, settings: Settings, resolver: Resolver = resolve) -> Target:
    """The webhook `url` as this service will call it; `WebhookRefused` when it is not
    a URL it may call (scheme, host not allowed, private address, no signing key)."""
    if len(url) > MAX_URL_CHARS:
        raise WebhookRefused(f"The webhook URL is longer than {MAX_URL_CHARS} characters.")
    try:
        parts = urlsplit(url.strip())
        port = parts.port
        host = (parts.hostname or "").lower()
    except ValueError as exc:
        raise WebhookRefused(f"The webhook URL is not valid: {exc}.") from None
    if parts.scheme not in DEFAULT_PORTS or not host:
        raise WebhookRefused("The webhook must be an absolute http:// or https:// URL.")
    port = port or DEFAULT_PORTS[parts.scheme]
    shown = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    if not settings.webhook_hosts:
        raise WebhookRefused(
            f"Webhooks are off on this service: {HOSTS_SETTING} allows no host. An "
            f"administrator can allow this one by setting {HOSTS_SETTING}={shown}.")
    patterns = [parse_pattern(p) for p in settings.webhook_hosts]
    matching = [p for p in patterns if p.matches(host, port)]
    if not matching:
        raise WebhookRefused(
            f"The webhook host {shown} is not allowed on this service. An administrator "
            f"can allow it by adding {shown} to {HOSTS_SETTING} (now "
            f"{','.join(settings.webhook_hosts)}).")
    if settings.webhook_secret is None:
        raise WebhookRefused(
            f"Webhooks are off on this service: {SECRET_SETTING}, the key that signs "
            "them, is not set.")
    try:
        addresses = resolver(host, port)
    except (OSError, UnicodeError) as exc:
        raise WebhookUnresolved(f"The webhook host {host} cannot be resolved: {exc}.") from None
    if not addresses:
        raise WebhookUnresolved(f"The webhook host {host} has no address.")
    listed = any(not p.wildcard for p in matching)
    private = [a for a in addresses if not is_public(a)]
    if private and not listed:
        raise WebhookRefused(
            f"The webhook host {host} resolves to the non-public address {private[0]}; "
            f"such a host is allowed only when {HOSTS_SETTING} lists it by its own name or "
            f"address (for example {shown}), not by a wildcard.")
    return Target(url.strip(), host, port, tuple(addresses))


def redact_url(url: str) -> str:
    """`url` without its secrets, for the job view: a password in it is masked, and so
    is the value of every query parameter whose name looks like a credential."""
    try:
        parts = urlsplit(url)
        netloc = parts.netloc
        if parts.password is not None:
            user = parts.username or ""
            netloc = f"{quote(user, safe='')}:{MASK}@{netloc.rpartition('@')[2]}"
        query = parts.query
        if query:
            pairs = parse_qsl(query, keep_blank_values=True)
            query = urlencode([(k, MASK if _secret_name(k) else v) for k, v in pairs],
                              safe="[]")
        return urlunsplit((parts.scheme, netloc, parts.path, query, ""))
    except ValueError:
        return MASK


def _secret_name(name: str) -> bool:
    lowered = name.casefold()
    return any(word in lowered for word in SECRET_PARAM_WORDS)


# -- signatures ------------------------------------------------------------------------------


def sign(secret: str | bytes, timestamp: int, body: bytes) -> str:
    """The `X-Faisceau-Signature` value: `sha256=` and the hex HMAC-SHA256 of
    `<timestamp>.<body>` keyed by `secret`."""
    key = secret.encode() if isinstance(secret, str) else secret
    digest = hmac.new(key, str(int(timestamp)).encode() + b"." + body, hashlib.sha256)
    return "sha256=" + digest.hexdigest()


def verify(secret: str | bytes, timestamp: str | int, body: bytes, signature: str, *,
           tolerance_s: float = SIGNATURE_TOLERANCE_S, now: float | None = None) -> bool:
    """Whether `signature` signs `body` at `timestamp` and the timestamp is within
    `tolerance_s` of `now` (an old delivery replayed fails); what a receiver does."""
    try:
        stamp = int(timestamp)
    except (TypeError, ValueError):
        return False
    if abs((time.time() if now is None else now) - stamp) > tolerance_s:
        return False
    return hmac.compare_digest(sign(secret, stamp, body), signature)


# -- the pending set and the job record --------------------------------------------------------


def pending_key(store: JobStore) -> str:
    """The sorted set of pending deliveries: job id -> when its next try is due."""
    return f"{store.keys.prefix}:webhooks"


def register(store: JobStore, job_id: str, url: str) -> None:
    """Give job `job_id` (just created) the webhook `url` (already checked)."""
    with store.redis.pipeline() as pipe:
        pipe.hset(store.keys.job(job_id), mapping={
            "webhook_url": url, "webhook_attempts": 0, "webhook_state": "pending"})
        pipe.zadd(pending_key(store), {job_id: math.inf})
        pipe.execute()


def mark_due(store: JobStore, job_id: str) -> None:
    """Make job `job_id`'s delivery due now, if it has one not yet tried (the worker's
    call after the job's final write)."""
    store.redis.zadd(pending_key(store), {job_id: time.time()}, xx=True, lt=True)


def webhook_view(record: dict[str, Any]) -> dict[str, Any] | None:
    """The job view's `webhook` object (None without a webhook): the URL with its secrets
    masked, `state` (`pending`, `delivered`, `failed` once given up), `attempts` (tries
    made), `delivered_at` and the `last_error` of the last failed try."""
    url = record.get("webhook_url")
    if not url:
        return None
    return {"url": redact_url(url), "state": record.get("webhook_state") or "pending",
            "attempts": int(record.get("webhook_attempts") or 0),
            "delivered_at": record.get("webhook_delivered_at"),
            "last_error": record.get("webhook_last_error")}


# -- delivery --------------------------------------------------------------------------------


class Deliverer:
    """Delivers due webhooks of one deployment from this process: a thread claims due
    deliveries (and sweeps for ended jobs every `sweep_s`), a small pool makes the tries.
    `render(record)` is the job view the body carries."""

    def __init__(self, store: JobStore, settings: Settings,
                 render: Callable[[dict[str, Any]], dict[str, Any]], *,
                 sweep_s: float | None = None, resolver: Resolver = resolve) -> None:
        self.store, self.settings, self.render, self.resolver = store, settings, render, resolver
        self.sweep_s = sweep_s if sweep_s is not None else min(settings.heartbeat_s, 5.0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._client: httpx.Client | None = None

    def start(self) -> Deliverer:
        self._pool = ThreadPoolExecutor(DELIVERY_THREADS, thread_name_prefix="webhook")
        self._thread = threading.Thread(target=self._run, name="webhooks", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop claiming; tries in flight end by their timeout (their lease covers them)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * POLL_S + 1)
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        if self._client is not None:
            self._client.close()

    def _run(self) -> None:
        last_sweep = 0.0
        while not self._stop.wait(POLL_S):
            try:
                if time.monotonic() - last_sweep >= self.sweep_s:
                    self.sweep()
                    last_sweep = time.monotonic()
                for job_id in self.claim_due():
                    assert self._pool is not None
                    self._pool.submit(self._deliver_logged, job_id)
            except Exception:  # a Redis hiccup: the next pass retries
                log.warning("webhook pass failed", exc_info=True)

    def _deliver_logged(self, job_id: str) -> None:
        try:
            self.deliver(job_id)
        except Exception:
            log.exception("webhook delivery of job %s failed", job_id)

    def sweep(self) -> list[str]:
        """Make due every registered delivery whose job has ended (or forget it when the
        job is gone); returns the ids made due."""
        key, redis = pending_key(self.store), self.store.redis
        ids = [i.decode() for i in redis.zrangebyscore(key, "+inf", "+inf")]
        if not ids:
            return []
        with redis.pipeline() as pipe:
            for job_id in ids:
                pipe.hget(self.store.keys.job(job_id), "status")
            statuses = pipe.execute()
        ended = [i for i, s in zip(ids, statuses, strict=True) if s and s.decode() in TERMINAL]
        gone = [i for i, s in zip(ids, statuses, strict=True) if s is None]
        with redis.pipeline() as pipe:
            if ended:
                pipe.zadd(key, dict.fromkeys(ended, time.time()), xx=True, lt=True)
            if gone:
                pipe.zrem(key, *gone)
            pipe.execute()
        return ended

    def claim_due(self, limit: int = 4 * DELIVERY_THREADS) -> list[str]:
        """Take up to `limit` due deliveries for this process: each is leased (due again
        after `LEASE_S`) in the same transaction that reads it."""
        key, now = pending_key(self.store), time.time()

        def claim(pipe: Any) -> list[str]:
            ids = pipe.zrangebyscore(key, "-inf", now, start=0, num=limit)
            pipe.multi()
            if ids:
                pipe.zadd(key, dict.fromkeys(ids, now + LEASE_S), xx=True)
            return [i.decode() for i in ids]

        return self.store.redis.transaction(claim, key, value_from_callable=True)

    def deliver(self, job_id: str) -> str:
        """One try of job `job_id`'s delivery, its outcome recorded; returns the state
        after it (`delivered`, `pending`, `failed`), or `skipped` when there was nothing
        to deliver (no record, no webhook, not ended, already done)."""
        key, store = pending_key(self.store), self.store
        record = store.get_job(job_id)
        url = (record or {}).get("webhook_url")
        if (record is None or not url
                or record.get("webhook_state") in ("delivered", "failed")):
            store.redis.zrem(key, job_id)
            return "skipped"
        if record["status"] not in TERMINAL:
            store.redis.zadd(key, {job_id: math.inf}, xx=True)
            return "skipped"
        attempt = int(record.get("webhook_attempts") or 0) + 1
        try:
            error = self._try(record, url, attempt)
        except Exception as exc:  # counted as a failed try, so retries stay bounded
            log.exception("webhook of job %s: try %d failed unexpectedly", job_id, attempt)
            error = _short(f"internal error: {type(exc).__name__}: {exc}")
        if error is None:
            state = "delivered"
        elif error.startswith("refused:") or attempt >= MAX_TRIES:
            state = "failed"
        else:
            state = "pending"
        fields: dict[str, Any] = {"webhook_attempts": attempt, "webhook_state": state,
                                  "webhook_last_error": error}
        if state == "delivered":
            fields["webhook_delivered_at"] = utc_now()

        def schedule(pipe: Any, before: dict[str, Any]) -> None:
            if state == "pending":
                pipe.zadd(key, {job_id: time.time() + RETRY_DELAYS_S[attempt - 1]}, xx=True)
            else:
                pipe.zrem(key, job_id)

        if store.transition(job_id, TERMINAL, fields, extra=schedule) is None:
            store.redis.zrem(key, job_id)  # deleted meanwhile
            return "skipped"
        if error is not None:
            log.warning("webhook of job %s, try %d of %d: %s", job_id, attempt, MAX_TRIES,
                        error)
        return state

    def _try(self, record: dict[str, Any], url: str, attempt: int) -> str | None:
        """POST the signed job view once; None on a 2xx answer, else why not (`refused:`
        first when the URL may not be called any more, which is not retried)."""
        import httpx

        try:
            target = check_url(url, self.settings, self.resolver)
        except WebhookUnresolved as exc:
            return str(exc)
        except WebhookRefused as exc:
            return f"refused: {exc}"
        secret = self.settings.webhook_secret
        assert secret is not None  # check_url refuses without it
        view = self.render({**record, "webhook_attempts": attempt})
        body = json.dumps(view, separators=(",", ":"), allow_nan=False).encode()
        stamp = int(time.time())
        headers = {"Content-Type": "application/json", "User-Agent": "faisceau-webhook",
                   TIMESTAMP_HEADER: str(stamp),
                   SIGNATURE_HEADER: sign(secret.get_secret_value(), stamp, body),
                   JOB_HEADER: record["id"], ATTEMPT_HEADER: str(attempt)}
        try:
            response = self._post(target, body, headers)
        except httpx.HTTPError as exc:
            return _short(f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)
        if 200 <= response.status_code < 300:
            return None
        why = " (redirects are not followed)" if response.is_redirect else ""
        return f"the receiver answered HTTP {response.status_code}{why}"

    def _post(self, target: Target, body: bytes, headers: dict[str, str]) -> httpx.Response:
        """POST to the first checked address of `target`, naming its host in `Host` (and
        in TLS's SNI and certificate check): the address checked is the one called."""
        import httpx

        if self._client is None:
            self._client = httpx.Client(timeout=TIMEOUT_S, follow_redirects=False,
                                        trust_env=False)
        url = httpx.URL(target.url)
        address = target.addresses[0].split("%", 1)[0]
        extensions = {"sni_hostname": target.host} if url.scheme == "https" else {}
        return self._client.post(url.copy_with(host=address), content=body,
                                 headers={**headers, "Host": url.netloc.decode("ascii")},
                                 extensions=extensions)


def _short(text: str) -> str:
    return text if len(text) <= MAX_ERROR_CHARS else text[:MAX_ERROR_CHARS - 1] + "…"
