"""CPU threads for the numpy loops of a step: disjoint ranges of cameras or chunks at once.

numpy releases the GIL inside BLAS calls, `take`, einsum and ufunc loops, and scipy
inside its sparse products, so Python threads running the same per-camera or per-chunk
loop over disjoint ranges use several cores; what holds the GIL (the loops' Python
overhead, small arrays) stays serial. On the 2-core machine a 5-iteration pcg solve of
10^6 observations became 1.50x faster in float64 and 1.38x in `mixed` (the `precision`
block of docs/benchmarks.md).

One pool per process, created on first use (and anew in a forked child: RQ's work horses
fork); the caller's thread takes parts too, and does not wait for a pool thread that is late.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from typing import TypeVar

import numpy as np

T = TypeVar("T")
P = TypeVar("P")

_pool: ThreadPoolExecutor | None = None
_lock = threading.Lock()


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def resolve_threads(requested: int) -> int:
    """Threads to use for `num_threads = requested`: 0 means every available CPU, and more
    than there are is capped (extra threads would only take turns)."""
    cpus = available_cpus()
    return cpus if requested <= 0 else min(int(requested), cpus)


def balanced_ranges(indptr: np.ndarray, parts: int) -> list[tuple[int, int]]:
    """Items 0..n-1, item i weighing indptr[i+1] - indptr[i], cut into at most `parts`
    contiguous non-empty ranges of about equal weight (one range (0, n) for parts <= 1)."""
    n = len(indptr) - 1
    if parts <= 1 or n <= 1:
        return [(0, max(n, 0))]
    targets = float(indptr[-1]) * np.arange(1, parts) / parts
    cuts = np.clip(np.searchsorted(indptr, targets), 0, n)
    bounds = distinct_sorted(np.r_[0, cuts, n])
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def distinct_sorted(values: np.ndarray) -> np.ndarray:
    """The distinct values of a non-decreasing array, in order. `np.unique` would do, but in
    numpy 2 its first call imports numpy.ma (~40 ms and ~2 MiB, inside a solve's clock)."""
    values = np.asarray(values)
    if len(values) == 0:
        return values
    return values[np.r_[True, values[1:] != values[:-1]]]


def _reset_after_fork() -> None:
    global _pool
    _pool = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)


def _shared_pool() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=max(1, available_cpus() - 1),
                                       thread_name_prefix="faisceau-step")
        return _pool


def run_parts(fn: Callable[[int, P], T], parts: Sequence[P], workers: int | None = None
              ) -> list[T]:
    """[fn(i, parts[i]) for every i], on up to `workers` threads (default: one per part):
    this thread and pool threads, each taking the next part not yet taken. `fn` must only
    write what its part owns (i picks its buffers). Not to be nested: a part must not call
    run_parts.

    Parts are claimed, not assigned: on a shared VM a pool thread often wakes late or is
    descheduled, and with fixed assignments the caller would wait for it. Here the caller
    goes on taking parts, a pool thread that has not started when none are left is
    cancelled, and only parts already running are waited for; with more parts than
    workers the others also take a late thread's share.
    """
    n = len(parts)
    workers = min(n, n if workers is None else workers, available_cpus())
    if workers <= 1:
        return [fn(i, part) for i, part in enumerate(parts)]
    results: list = [None] * n
    remaining = iter(range(n))
    lock = threading.Lock()

    def work() -> None:
        while True:
            with lock:
                i = next(remaining, None)
            if i is None:
                return
            results[i] = fn(i, parts[i])

    pool = _shared_pool()
    futures = [pool.submit(work) for _ in range(workers - 1)]
    try:
        work()
    finally:  # every started part has finished writing before this returns or raises
        wait([f for f in futures if not f.cancel()])
    for f in futures:
        if not f.cancelled():
            f.result()
    return results
