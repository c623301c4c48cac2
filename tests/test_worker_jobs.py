"""Unit tests of the job function (one run of one job) on fakeredis with the real solver."""

from __future__ import annotations

import bz2

import pytest
from conftest import DUBROVNIK, submit_fake

from solver import SolverOptions, read_bal, solve
from worker.jobs import JobRun


def run(fake_stack, job_id: str) -> str:
    store, _, settings = fake_stack
    return JobRun(store, settings, job_id, "unit-worker").run()


def test_success_publishes_every_iteration_and_the_result(fake_stack):
    store = fake_stack[0]
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=4)
    assert run(fake_stack, job_id) == "succeeded"
    record = store.get_job(job_id)
    direct = solve(read_bal(DUBROVNIK), SolverOptions(max_iterations=4))
    assert record["summary"]["final_cost"] == pytest.approx(direct.final_cost, rel=1e-12)
    events = store.events(job_id)
    assert [e["iteration"] for e in events] == list(range(direct.iterations + 1))
    assert record["progress"] == events[-1]
    cameras, points = store.load_result(job_id)
    assert points.shape == (7, 3) and cameras.shape == (3, 9)
    assert not store.heartbeat_alive(job_id)
    assert store.stats()["duration_count"] == 1
    assert run(fake_stack, job_id) == "skipped"


def test_format_error_fails_with_the_line(fake_stack):
    lines = bz2.decompress(DUBROVNIK.read_bytes()).decode().splitlines()
    lines[-1] = "not-a-number"
    job_id = submit_fake(fake_stack, ("\n".join(lines) + "\n").encode())
    assert run(fake_stack, job_id) == "failed"
    error = fake_stack[0].get_job(job_id)["error"]
    assert error.startswith("invalid BAL file: line ") and f"line {len(lines)}" in error


def test_cancel_flag_stops_at_the_next_iteration(fake_stack):
    store = fake_stack[0]
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=50,
                         function_tolerance=0, gradient_tolerance=0, parameter_tolerance=0)
    store.request_cancel(job_id, 60)
    assert run(fake_stack, job_id) == "cancelled"
    assert [e["iteration"] for e in store.events(job_id)] == [0]
    assert store.get_job(job_id)["summary"]["status"] == "cancelled"


def test_unexpected_errors_fail_with_a_message(fake_stack, monkeypatch):
    """(The job time limit is tested in test_time_limits.py.)"""
    store = fake_stack[0]

    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr("solver.bundle.solve", broken)
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes())
    assert run(fake_stack, job_id) == "failed"
    assert store.get_job(job_id)["error"] == (
        "internal error while solving: RuntimeError: disk on fire")


def _resumable(fake_stack, iterations: int):
    """A queued DUBROVNIK job at its second attempt (the first was lost): store, id, options."""
    from conftest import fixed_iterations

    store = fake_stack[0]
    options = fixed_iterations(iterations)
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), **options)
    store.update(job_id, attempts=1)  # an earlier attempt was lost
    return store, job_id, options


def test_a_later_attempt_resumes_from_the_checkpoint(fake_stack):
    from worker.store import Checkpoint

    store, job_id, options = _resumable(fake_stack, 6)
    problem = read_bal(DUBROVNIK)
    first = solve(problem, SolverOptions(**{**options, "max_iterations": 3}))
    store.save_checkpoint(job_id, Checkpoint(3, first.initial_cost, first.cameras,
                                             first.points, 1e3))
    assert run(fake_stack, job_id) == "succeeded"
    record = store.get_job(job_id)
    summary = record["summary"]
    assert summary["resumed_from_iteration"] == 3 and summary["iterations"] == 6
    assert summary["initial_cost"] == pytest.approx(first.initial_cost, rel=1e-12)
    events = store.events(job_id)
    assert [e["iteration"] for e in events] == [3, 4, 5, 6]
    assert events[0]["cost"] == pytest.approx(first.final_cost, rel=1e-12)
    assert events[0]["trust_region_radius"] == pytest.approx(1e3)  # the checkpoint's
    assert summary["final_cost"] <= first.final_cost
    assert not store.redis.exists(store.keys.checkpoint(job_id))


def test_a_checkpoint_of_the_float64_phase_resumes_in_that_phase(fake_stack):
    from conftest import fixed_iterations

    from worker.store import Checkpoint

    store = fake_stack[0]
    options = {**fixed_iterations(6), "precision": "float32-then-float64"}
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), **options)
    store.update(job_id, attempts=1)
    first = solve(read_bal(DUBROVNIK), SolverOptions(**{**options, "max_iterations": 3}))
    store.save_checkpoint(job_id, Checkpoint(3, first.initial_cost, first.cameras,
                                             first.points, 1e3, "float64"))
    assert store.load_checkpoint(job_id).precision == "float64"
    assert run(fake_stack, job_id) == "succeeded"
    summary = store.get_job(job_id)["summary"]
    assert [p["precision"] for p in summary["phases"]] == ["float64"]
    assert summary["resumed_from_iteration"] == 3 and summary["iterations"] == 6
    events = store.events(job_id)
    assert [(e["iteration"], e["precision"]) for e in events] == [
        (i, "float64") for i in range(3, 7)]


def test_a_checkpoint_of_another_shape_is_ignored(fake_stack):
    import numpy as np

    from worker.store import Checkpoint

    store, job_id, _ = _resumable(fake_stack, 4)
    store.save_checkpoint(job_id, Checkpoint(2, 1.0, np.zeros((2, 9)), np.zeros((5, 3)),
                                             1e4))
    assert run(fake_stack, job_id) == "succeeded"
    summary = store.get_job(job_id)["summary"]
    assert "resumed_from_iteration" not in summary and summary["iterations"] == 4
    assert [e["iteration"] for e in store.events(job_id)] == list(range(5))


def test_running_jobs_store_checkpoints_every_checkpoint_s(fake_stack, monkeypatch):
    store, queue, settings = fake_stack
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=5,
                         function_tolerance=0, gradient_tolerance=0, parameter_tolerance=0)
    saved = []
    monkeypatch.setattr(store, "save_checkpoint",
                        lambda jid, checkpoint, pipe=None: saved.append((jid, checkpoint)))
    quick = settings.model_copy(update={"checkpoint_s": 1e-9})
    assert JobRun(store, quick, job_id, "unit-worker").run() == "succeeded"
    # One per accepted iteration here, each with the radius of that iteration's report.
    accepted = {e["iteration"]: e["trust_region_radius"] for e in store.events(job_id)
                if e["step_accepted"] and e["iteration"] > 0}
    assert len(accepted) >= 3
    assert {c.iteration: c.radius for _, c in saved} == accepted
    assert {jid for jid, _ in saved} == {job_id}
    initial = store.get_job(job_id)["summary"]["initial_cost"]
    assert all(c.initial_cost == initial and c.precision == "float64" for _, c in saved)
    assert saved[-1][1].cameras.shape == (3, 9) and saved[-1][1].points.shape == (7, 3)
    off = settings.model_copy(update={"checkpoint_s": 0})
    saved.clear()
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=3)
    assert JobRun(store, off, job_id, "unit-worker").run() == "succeeded"
    assert saved == []
