"""The job verbs' decisions on a fakeredis store (unit tests): a cancel that comes just
after the job finished changes nothing, names are cleaned."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from conftest import submit_fake

from service.job_actions import cancel_job, delete_job, job_name
from service.problems import Problem


def backend_of(stack) -> SimpleNamespace:
    store, queue, settings = stack
    return SimpleNamespace(store=store, queue=queue, settings=settings)


def test_cancel_just_after_the_job_finished_keeps_the_result(fake_stack):
    store = fake_stack[0]
    job_id = submit_fake(fake_stack, b"1 1 1\n")
    attempt = store.claim(job_id, "w", 10.0)
    seen_running = store.get_job(job_id)  # what the API read before the worker finished
    cameras, points = np.arange(9.0).reshape(1, 9), np.ones((1, 3))
    assert store.finish(job_id, "succeeded", attempt=attempt, summary={"status": "x"},
                        cameras=cameras, points=points)
    with pytest.raises(Problem) as refused:
        cancel_job(backend_of(fake_stack), seen_running)
    assert refused.value.status == 409 and refused.value.slug == "already-finished"
    assert refused.value.detail.endswith("already finished (succeeded); there is nothing to "
                                         "cancel. Its result is kept.")
    record = store.get_job(job_id)
    assert record["status"] == "succeeded" and record["result_kind"] == "final"
    np.testing.assert_array_equal(store.load_result(job_id)[0], cameras)
    assert not store.cancel_requested(job_id)


def test_cancel_running_asks_the_worker_and_delete_removes_everything(fake_stack):
    store = fake_stack[0]
    job_id = submit_fake(fake_stack, b"1 1 1\n")
    store.claim(job_id, "w", 10.0)
    assert cancel_job(backend_of(fake_stack), store.get_job(job_id)) == {
        "id": job_id, "status": "cancelling"}
    assert store.cancel_requested(job_id) and store.get_job(job_id)["status"] == "running"
    delete_job(backend_of(fake_stack), store.get_job(job_id))
    assert store.get_job(job_id) is None
    assert not any(store.redis.exists(k) for k in store.keys.per_job(job_id))
    assert store.running_ids() == []


def test_job_names_are_cleaned():
    assert job_name(None, "", filename="C:\\data\\ladybug.txt.bz2") == "ladybug.txt.bz2"
    assert job_name("  two\t\nwords  ", "ignored", filename="f.txt") == "two words"
    assert job_name("run 1/2", filename="f.txt") == "run 1/2"
    assert job_name(filename="/tmp/x/") is None and job_name(" \x00 ", None) is None
    assert job_name("a" * 300) == "a" * 200
