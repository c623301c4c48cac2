"""Unit tests of worker/webhooks.py: host patterns, URL checks (with a fake resolver),
credential redaction, signatures, and the pending set's claims (fakeredis)."""

from __future__ import annotations

import hashlib
import hmac
import math

import pytest
from pydantic import ValidationError

from worker import webhooks
from worker.settings import Settings
from worker.store import JobStore
from worker.webhooks import (
    WebhookRefused,
    check_url,
    parse_host_patterns,
    parse_pattern,
    redact_url,
    sign,
    verify,
)


def settings(hosts: str = "", secret: str | None = "s3cret") -> Settings:
    return Settings(webhook_hosts=hosts, webhook_secret=secret, redis_url=None)


def resolver(table: dict[str, list[str]]):
    def lookup(host: str, port: int) -> list[str]:
        if host not in table:
            raise OSError(f"[Errno -2] Name or service not known: {host}")
        return table[host]
    return lookup


PUBLIC = resolver({"hooks.example.com": ["93.184.215.14"], "a.ci.example.com": ["93.184.215.15"],
                   "intranet.example.com": ["10.1.2.3"], "localhost": ["127.0.0.1", "::1"],
                   "127.0.0.1": ["127.0.0.1"], "169.254.169.254": ["169.254.169.254"],
                   "mapped.example.com": ["::ffff:10.0.0.1"]})


# -- patterns ----------------------------------------------------------------------------


@pytest.mark.parametrize("text, host, port", [
    ("hooks.example.com", "hooks.example.com", None),
    ("Hooks.Example.COM:8443", "hooks.example.com", 8443),
    ("*.example.com", "*.example.com", None),
    ("*", "*", None),
    ("*:443", "*", 443),
    ("127.0.0.1:9000", "127.0.0.1", 9000),
    ("[::1]:9000", "::1", 9000),
    ("::1", "::1", None),
])
def test_parse_pattern(text, host, port):
    pattern = parse_pattern(text)
    assert (pattern.host, pattern.port) == (host, port)


@pytest.mark.parametrize("text, reason", [
    ("https://hooks.example.com", "no scheme, path or user"),
    ("a.example.com:0", "invalid port"),
    ("a.example.com:http", "invalid port"),
    ("a.*.com", "a wildcard is"),
    ("*example.com", "a wildcard is"),
    ("[nonsense]:80", "not a valid IPv6 address"),
])
def test_bad_patterns_are_refused_with_the_reason(text, reason):
    with pytest.raises(ValueError, match=reason):
        parse_pattern(text)
    with pytest.raises(ValidationError, match=reason):
        Settings(webhook_hosts=f"ok.example.com,{text}")


def test_setting_is_normalized_and_blank_entries_are_dropped():
    assert parse_host_patterns(" A.example.com , ,*.b.org:81,[::1]") == (
        "a.example.com", "*.b.org:81", "[::1]")
    assert Settings(webhook_hosts="").webhook_hosts == ()
    assert Settings().webhook_hosts == () and Settings().webhook_secret is None


@pytest.mark.parametrize("pattern, host, port, allowed", [
    ("hooks.example.com", "hooks.example.com", 443, True),
    ("hooks.example.com", "evil-hooks.example.com", 443, False),
    ("hooks.example.com:8443", "hooks.example.com", 443, False),
    ("*.example.com", "a.b.example.com", 80, True),
    ("*.example.com", "example.com", 80, False),
    ("*.example.com", "badexample.com", 80, False),
    ("*", "anything.org", 1234, True),
    ("[::1]:9", "::1", 9, True),
])
def test_pattern_matching(pattern, host, port, allowed):
    assert parse_pattern(pattern).matches(host, port) is allowed


# -- URL checks -------------------------------------------------------------------------------


def test_no_hosts_setting_refuses_every_webhook_and_says_how_to_allow_it():
    with pytest.raises(WebhookRefused) as info:
        check_url("https://hooks.example.com/x", settings(""), PUBLIC)
    assert str(info.value) == (
        "Webhooks are off on this service: FAISCEAU_WEBHOOK_HOSTS allows no host. An "
        "administrator can allow this one by setting "
        "FAISCEAU_WEBHOOK_HOSTS=hooks.example.com:443.")


def test_host_not_listed_is_refused_naming_the_setting():
    with pytest.raises(WebhookRefused, match=r"The webhook host other.example.com:80 is not "
                       r"allowed .* adding other.example.com:80 to FAISCEAU_WEBHOOK_HOSTS"):
        check_url("http://other.example.com/x", settings("hooks.example.com"), PUBLIC)


def test_listed_host_is_accepted_with_its_addresses():
    target = check_url("https://hooks.example.com/in?x=1", settings("hooks.example.com"),
                       PUBLIC)
    assert (target.host, target.port, target.addresses) == (
        "hooks.example.com", 443, ("93.184.215.14",))


@pytest.mark.parametrize("url", ["http://127.0.0.1:9/x", "http://169.254.169.254/latest",
                                 "http://intranet.example.com/", "http://localhost:8000/",
                                 "http://mapped.example.com/"])
def test_a_wildcard_never_reaches_a_private_address(url):
    with pytest.raises(WebhookRefused, match="non-public address"):
        check_url(url, settings("*,*.example.com"), PUBLIC)


def test_a_private_address_listed_by_itself_is_allowed():
    for hosts, url in [("127.0.0.1", "http://127.0.0.1:9/x"),
                       ("localhost:8000", "http://localhost:8000/"),
                       ("intranet.example.com", "http://intranet.example.com/")]:
        assert check_url(url, settings(hosts), PUBLIC).addresses


def test_wildcard_allows_public_hosts():
    assert check_url("https://a.ci.example.com/", settings("*.example.com"), PUBLIC).port == 443


@pytest.mark.parametrize("url, message", [
    ("ftp://hooks.example.com/", "absolute http:// or https:// URL"),
    ("hooks.example.com/x", "absolute http:// or https:// URL"),
    ("http://hooks.example.com:99999/", "not valid"),
    ("http://nowhere.example.com/", "cannot be resolved"),
    ("http://hooks.example.com/" + "a" * 3000, "longer than 2048"),
])
def test_bad_urls_are_refused(url, message):
    with pytest.raises(WebhookRefused, match=message):
        check_url(url, settings("*"), PUBLIC)


def test_no_secret_refuses_even_an_allowed_host():
    with pytest.raises(WebhookRefused, match="FAISCEAU_WEBHOOK_SECRET, the key that signs"):
        check_url("https://hooks.example.com/", settings("hooks.example.com", None), PUBLIC)


def test_redaction_masks_passwords_and_credential_parameters():
    assert redact_url("https://bob:hunter2@hooks.example.com:8443/in?token=abc&job=1&"
                      "api_key=k&Signature=z") == (
        "https://bob:[redacted]@hooks.example.com:8443/in?token=[redacted]&job=1&"
        "api_key=[redacted]&Signature=[redacted]")
    assert redact_url("http://127.0.0.1:9/hook") == "http://127.0.0.1:9/hook"
    assert "hunter2" not in redact_url("http://:hunter2@h/")


# -- signatures -------------------------------------------------------------------------------


def test_signature_is_hmac_sha256_of_timestamp_dot_body():
    body = b'{"id":"abc","status":"succeeded"}'
    expected = hmac.new(b"s3cret", b"1700000000." + body, hashlib.sha256).hexdigest()
    assert sign("s3cret", 1700000000, body) == "sha256=" + expected
    assert verify("s3cret", "1700000000", body, "sha256=" + expected, now=1700000100)


def test_verify_refuses_tampering_other_keys_and_replays():
    body = b'{"final_cost":1.0}'
    signature = sign("s3cret", 1700000000, body)
    assert not verify("s3cret", 1700000000, body.replace(b"1.0", b"2.0"), signature,
                      now=1700000000)
    assert not verify("other", 1700000000, body, signature, now=1700000000)
    assert not verify("s3cret", 1700000001, body, signature, now=1700000000)
    assert not verify("s3cret", 1700000000, body, signature, now=1700000000 + 301)
    assert not verify("s3cret", "not-a-number", body, signature)


# -- the pending set ----------------------------------------------------------------------


@pytest.fixture
def store():
    import fakeredis

    return JobStore(fakeredis.FakeRedis(), "unit")


def test_registered_delivery_waits_until_the_job_ends(store):
    store.create_job("j1", {}, {}, 10)
    webhooks.register(store, "j1", "http://127.0.0.1:9/x")
    key = webhooks.pending_key(store)
    assert store.redis.zscore(key, "j1") == math.inf
    deliverer = webhooks.Deliverer(store, settings("127.0.0.1"), lambda r: r)
    assert deliverer.claim_due() == [] and deliverer.sweep() == []
    store.finish("j1", "cancelled")
    assert deliverer.sweep() == ["j1"]
    assert deliverer.claim_due() == ["j1"]
    # Claimed: leased to this process, not due again until the lease ends.
    assert deliverer.claim_due() == []
    assert store.redis.zscore(key, "j1") > webhooks.time.time() + webhooks.LEASE_S - 5
    assert webhooks.webhook_view(store.get_job("j1")) == {
        "url": "http://127.0.0.1:9/x", "state": "pending", "attempts": 0,
        "delivered_at": None, "last_error": None}


def test_mark_due_only_touches_registered_jobs(store):
    webhooks.mark_due(store, "nobody")
    assert store.redis.zcard(webhooks.pending_key(store)) == 0


def test_a_refused_url_is_given_up_at_once_and_a_deleted_job_forgotten(store):
    store.create_job("j2", {}, {}, 10)
    webhooks.register(store, "j2", "http://10.9.9.9/x")
    store.finish("j2", "failed", error="boom")
    deliverer = webhooks.Deliverer(store, settings("*"), lambda r: r)
    assert deliverer.deliver("j2") == "failed"
    view = webhooks.webhook_view(store.get_job("j2"))
    assert view["state"] == "failed" and view["attempts"] == 1
    assert view["last_error"].startswith("refused: The webhook host 10.9.9.9 resolves to the "
                                         "non-public address 10.9.9.9")
    assert store.redis.zcard(webhooks.pending_key(store)) == 0

    store.create_job("j3", {}, {}, 10)
    webhooks.register(store, "j3", "http://127.0.0.1:9/x")
    store.delete_job("j3")
    assert deliverer.deliver("j3") == "skipped"
    assert store.redis.zcard(webhooks.pending_key(store)) == 0


def test_a_host_that_does_not_resolve_is_tried_again(store):
    store.create_job("j4", {}, {}, 10)
    webhooks.register(store, "j4", "http://hooks.example.com/x")
    store.finish("j4", "succeeded")
    deliverer = webhooks.Deliverer(store, settings("hooks.example.com"), lambda r: r,
                                   resolver=resolver({}))
    assert deliverer.deliver("j4") == "pending"
    view = webhooks.webhook_view(store.get_job("j4"))
    assert view["attempts"] == 1 and view["last_error"].startswith(
        "The webhook host hooks.example.com cannot be resolved")
    due = store.redis.zscore(webhooks.pending_key(store), "j4")
    assert 0 < due - webhooks.time.time() <= webhooks.RETRY_DELAYS_S[0]


def test_a_try_that_breaks_counts_as_a_try(store):
    store.create_job("j5", {}, {}, 10)
    webhooks.register(store, "j5", "http://127.0.0.1:9/x")
    store.finish("j5", "succeeded")

    def broken(record):
        raise RuntimeError("no view")

    deliverer = webhooks.Deliverer(store, settings("127.0.0.1"), broken)
    for _ in range(webhooks.MAX_TRIES - 1):
        assert deliverer.deliver("j5") == "pending"
    assert deliverer.deliver("j5") == "failed"
    view = webhooks.webhook_view(store.get_job("j5"))
    assert view == {"url": "http://127.0.0.1:9/x", "state": "failed",
                    "attempts": webhooks.MAX_TRIES, "delivered_at": None,
                    "last_error": "internal error: RuntimeError: no view"}
    assert store.redis.zcard(webhooks.pending_key(store)) == 0
