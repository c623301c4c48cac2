"""Unit tests of the spellings of `token`: the middleware strips every one from the query
string, only the standard one (`token`, once decoded) authenticates, and the log filter
masks every one; plus the stream slots and the job id check."""

from __future__ import annotations

import pytest

from service.auth import Caller, _pop_query_token
from service.deps import is_job_id
from service.problems import Problem
from service.quotas import StreamSlots, stream_holder
from service.redact import MASK, is_token_name, redact
from worker.store import JobStore

SPELLINGS = ["token", "%74oken", "TOKEN", "Token", "to%6Ben", "%54%4F%4B%45%4E", "%2574oken",
             "%252574oken", "token%20", "+token", "%20token", "tok%65n"]


@pytest.mark.parametrize("name", SPELLINGS)
def test_every_spelling_is_a_token_name(name):
    assert is_token_name(name)


@pytest.mark.parametrize("name", ["tokens", "tok", "xtoken", "token_", "after", "%74oke"])
def test_other_names_are_not(name):
    assert not is_token_name(name)


@pytest.mark.parametrize("name", SPELLINGS)
def test_the_middleware_strips_every_spelling(name):
    scope = {"query_string": f"after=-1&{name}=s3cret&points_every=2".encode()}
    key = _pop_query_token(scope)
    assert scope["query_string"] == b"after=-1&points_every=2"
    assert key == ("s3cret" if name in ("token", "%74oken", "to%6Ben", "tok%65n") else None)


def test_repeated_tokens_are_all_stripped_and_the_last_standard_one_counts():
    scope = {"query_string": b"token=first&TOKEN=other&token=last&%2574oken=x"}
    assert _pop_query_token(scope) == "last" and scope["query_string"] == b""


@pytest.mark.parametrize("name", SPELLINGS)
def test_the_log_filter_masks_every_spelling(name):
    line = f'127.0.0.1:5 - "WebSocket /v1/jobs/j/stream?after=-1&{name}=s3cret&x=1" [accepted]'
    assert redact(line) == line.replace("s3cret", MASK)
    assert "s3cret" not in redact(f"GET /v1/jobs?{name}=s3cret HTTP/1.1")


def test_stream_slots_cap_each_holder_and_give_slots_back():
    slots = StreamSlots(2)
    with slots.hold("a"), slots.hold("a"):
        assert slots.total == 2
        with pytest.raises(Problem) as refused:
            with slots.hold("a"):
                pass
        assert refused.value.status == 429 and refused.value.slug == "too-many-streams"
        with slots.hold("b"):
            assert slots.total == 3
    assert slots.total == 0
    with slots.hold("a"), slots.hold("a"):
        pass
    unlimited = StreamSlots(0)
    with unlimited.hold("a"), unlimited.hold("a"), unlimited.hold("a"):
        assert unlimited.total == 3


def test_stream_holder_is_the_key_or_the_client_address():
    class Connection:
        client = type("Address", (), {"host": "10.0.0.7"})()

    assert stream_holder(Connection(), Caller("ab" * 8, enforced=True)) == "ab" * 8
    assert stream_holder(Connection(), Caller("anonymous", enforced=False)) == "address:10.0.0.7"


def test_job_ids_are_what_the_store_makes():
    assert is_job_id(JobStore.new_id())
    for other in ("", "abc", JobStore.new_id() + ":input", JobStore.new_id().upper(),
                  JobStore.new_id()[:-1], "../" + JobStore.new_id()[3:]):
        assert not is_job_id(other), other
