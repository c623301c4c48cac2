"""`solver.parallel`: thread counts, balanced ranges, running parts at once."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from solver import SolverOptions, solve
from solver.parallel import available_cpus, balanced_ranges, resolve_threads, run_parts
from solver.synthetic import make_synthetic


def test_resolve_threads_caps_at_the_available_cpus() -> None:
    cpus = available_cpus()
    assert resolve_threads(0) == cpus
    assert resolve_threads(1) == 1
    assert resolve_threads(cpus + 5) == cpus


def test_balanced_ranges_cover_every_item_once_with_equal_weights() -> None:
    counts = np.array([5, 0, 7, 1, 1, 9, 3, 0, 4, 10])
    indptr = np.r_[0, np.cumsum(counts)]
    for parts in (1, 2, 3, 4, 20):
        ranges = balanced_ranges(indptr, parts)
        assert ranges[0][0] == 0 and ranges[-1][1] == len(counts)
        assert all(a < b for a, b in ranges)
        assert all(b == c for (_, b), (c, _) in zip(ranges[:-1], ranges[1:], strict=True))
        assert len(ranges) <= min(parts, len(counts))
    weights = [int(indptr[b] - indptr[a]) for a, b in balanced_ranges(indptr, 2)]
    assert weights == [23, 17]
    assert balanced_ranges(np.array([0]), 4) == [(0, 0)]


def test_run_parts_runs_every_part_in_order_on_several_threads() -> None:
    seen: list[tuple[int, str]] = []
    barrier = threading.Barrier(2, timeout=10)

    def part(i: int, value: int) -> int:
        if available_cpus() > 1:
            barrier.wait()  # both parts are running at the same time
        seen.append((i, threading.current_thread().name))
        return value * 10

    assert run_parts(part, [3, 4]) == [30, 40]
    assert sorted(i for i, _ in seen) == [0, 1]
    if available_cpus() > 1:
        assert len({name for _, name in seen}) == 2


def test_run_parts_waits_for_every_started_part_before_raising() -> None:
    started, finished = threading.Event(), threading.Event()
    release = threading.Event()

    def part(i: int, _: None) -> None:
        if i == 0:
            release.wait(5)  # part 1 is running on the pool thread by now
            raise ValueError("part 0 failed")
        started.set()
        release.set()
        finished.wait(0.2)
        finished.set()

    with pytest.raises(ValueError, match="part 0 failed"):
        run_parts(part, [None, None])
    assert not started.is_set() or finished.is_set()


@pytest.mark.skipif(available_cpus() < 2, reason="needs a pool thread")
def test_run_parts_does_not_wait_for_a_pool_thread_that_is_late() -> None:
    """When the pool thread cannot start (here: busy with another task), the caller takes
    every part itself and returns; the late thread's claim is cancelled."""
    from solver.parallel import _shared_pool

    busy, release = threading.Event(), threading.Event()
    blockers = [_shared_pool().submit(lambda: (busy.set(), release.wait(10)))
                for _ in range(available_cpus() - 1)]
    try:
        assert busy.wait(5)
        names = []

        def part(i: int, value: int) -> int:
            names.append(threading.current_thread().name)
            return value * 2

        assert run_parts(part, [1, 2, 3, 4], workers=2) == [2, 4, 6, 8]
        assert set(names) == {threading.current_thread().name}
    finally:
        release.set()
        for blocker in blockers:
            blocker.result(10)


def test_run_parts_shares_parts_among_fewer_workers() -> None:
    seen: list[int] = []
    assert run_parts(lambda i, v: seen.append(i) or v + i, [10] * 9, workers=2) == [
        10 + i for i in range(9)]
    assert sorted(seen) == list(range(9))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_run_parts_works_in_a_forked_child() -> None:
    """RQ's work horses fork: the child gets a fresh pool, not the parent's dead threads."""
    run_parts(lambda i, v: v, [1, 2])
    pid = os.fork()
    if pid == 0:
        try:
            ok = run_parts(lambda i, v: v + 1, [1, 2]) == [2, 3]
        finally:
            os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


@pytest.mark.parametrize("linear_solver", ["pcg", "cholmod"])
def test_threads_do_not_change_the_solve(linear_solver: str) -> None:
    """One thread or several: the same LM path to rounding (the right-hand side is summed
    per thread, so only the summation order differs)."""
    problem = make_synthetic(12, 3000, seed=4).problem
    costs = {}
    for threads in (1, 3):
        summary = solve(problem, SolverOptions(linear_solver=linear_solver, max_iterations=6,
                                               num_threads=threads))
        costs[threads] = (summary.final_cost, summary.iterations)
    assert costs[1][1] == costs[3][1]
    assert costs[3][0] == pytest.approx(costs[1][0], rel=1e-9)
