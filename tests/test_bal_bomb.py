"""Memory bounded by the header: a BAL body longer than its header allows is refused while
it streams (the parser, the API and a real worker), parsing memory follows the declared
sizes rather than the text's length, and indices are integers as the header's are."""

from __future__ import annotations

import bz2
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import accepted_id, free_port, start_service, stop_process, submit_raw, wait_terminal

import solver.bal
from solver.bal import (
    BALFormatError,
    BALReader,
    Decompressor,
    bal_bytes,
    iter_decompressed,
    read_bal,
    text_budget,
)
from solver.synthetic import make_synthetic

DATA = Path(__file__).parent / "data"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"
MIB = 1 << 20
HEAD = b"1 1 1\n0 0 1.5 2.5\n"  # header and the one observation: 9 + 3 values declared
VALID = HEAD + b"0.1\n" * 12


def zeros_bomb(lines: int) -> bytes:
    """bz2 of HEAD then `lines` lines "0": the attack's shape, under any size cap."""
    stream = bz2.compress(HEAD + b"0\n" * min(lines, 8 * MIB))
    rest = bz2.compress(b"0\n" * (8 * MIB))
    return stream + rest * max(0, (lines - 8 * MIB) // (8 * MIB))


def declared_bytes(ncam: int, npts: int, nobs: int) -> int:
    """The parsed arrays' size: 9n + 3m + 2k floats and 2k ints."""
    return 8 * (9 * ncam + 3 * npts + 2 * nobs + 2 * nobs)


def peak_of(run) -> int:
    tracemalloc.start()
    try:
        run()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# ------------------------------------------------------------------ the parser


def test_extra_data_is_refused_before_the_rest_is_read() -> None:
    """An endless body after a 1-camera header: the error, with its line, comes after at
    most a few MiB have been taken from the stream."""
    taken = 0

    def endless() -> Iterator[bytes]:
        nonlocal taken
        yield VALID
        while True:
            taken += MIB
            yield b"0 \n" * (MIB // 3)

    with pytest.raises(BALFormatError) as info:
        read_bal(endless())
    assert info.value.line == 15  # header, observation, 12 values, then the first extra
    assert "extra data after the last point" in info.value.reason
    assert taken <= 4 * MIB


def test_a_bomb_under_the_cap_costs_a_block_not_its_text() -> None:
    bomb = zeros_bomb(64 * MIB)  # 128 MiB of text, in about 40 KB
    assert len(bomb) < 100_000
    start = time.process_time()
    peak = peak_of(lambda: pytest.raises(BALFormatError, read_bal, bomb,
                                         max_decompressed_bytes=2048 * MIB))
    assert peak < 24 * MIB, peak
    assert time.process_time() - start < 2.0
    with pytest.raises(BALFormatError, match="line 15: extra data after the last point"):
        read_bal(bomb)


def test_parsing_memory_follows_the_declared_size() -> None:
    """A valid problem padded with blank space (within the text budget), compressed: the
    parser's peak stays within 3x the arrays the header declares, whatever the text."""
    problem = make_synthetic(50, 40000, seed=3).problem  # 7.4 MB of arrays
    need = declared_bytes(problem.num_cameras, problem.num_points, problem.num_observations)
    values = 4 * problem.num_observations + 9 * problem.num_cameras + 3 * problem.num_points
    text = bal_bytes(problem)
    padded = text.replace(b"\n", b" " * 40 + b"\n")
    assert len(text) < len(padded) < text_budget(values)
    packed = bz2.compress(padded, 1)
    peak = peak_of(lambda: read_bal(packed))
    assert peak < 3 * need + 8 * MIB, (peak, need, len(padded))  # the old parser: 7x
    parsed = read_bal(packed)
    assert np.array_equal(parsed.observations, problem.observations)
    assert np.array_equal(parsed.points, problem.points)


def test_text_longer_than_the_header_allows_is_refused() -> None:
    budget = text_budget(16)
    with pytest.raises(BALFormatError, match="longer than its header allows") as info:
        read_bal(HEAD + b"\n" * (budget + 10) + b"0.1\n" * 12)
    assert info.value.line == budget - len(HEAD) + 3  # the line holding the byte past it
    assert read_bal(HEAD + b"\n" * 1000 + b"0.1\n" * 12).num_observations == 1


@pytest.mark.parametrize(("index", "refused"), [
    ("0.0", "index must be an integer"), ("1e0", "index must be an integer"),
    ("1e2", "index must be an integer"), ("1.", "index must be an integer"),
    ("0x0", "is not a number"), ("+0", None), ("-0", None), ("00", None), ("1", None),
])
def test_indices_are_integers_as_in_the_header(index: str, refused: str | None) -> None:
    for field, what in ((0, "camera"), (1, "point")):
        row = ["0", "0", "1.5", "2.5"]
        row[field] = index
        text = ("2 2 2\n0 1 1.0 1.0\n" + " ".join(row) + "\n" + "0.5\n" * 24).encode()
        if refused is None:
            assert read_bal(text).num_observations == 2
            continue
        with pytest.raises(BALFormatError) as info:
            read_bal(text)
        assert info.value.line == 3
        assert refused in info.value.reason and f"'{index}'" in info.value.reason
        if "integer" in refused:
            assert info.value.reason.startswith(what)


def test_a_token_past_the_longest_number_is_refused() -> None:
    with pytest.raises(BALFormatError, match="longer than 1024 characters") as info:
        read_bal(b"1 1 1\n0 0 " + b"1" * 5000 + b" 2\n")
    assert info.value.line == 2
    with pytest.raises(BALFormatError, match="longer than 1024 characters") as info:
        read_bal(HEAD + b"0" * (3 * MIB))
    assert info.value.line == 3


def test_a_header_line_without_end_is_refused() -> None:
    with pytest.raises(BALFormatError, match="header line is longer than 4096 bytes"):
        read_bal(b"\n\n1 1 1" + b" " * (2 * MIB))


@pytest.mark.parametrize("block", [7, 64, 1000])
def test_blocks_of_any_size_give_the_same_problem_and_errors(monkeypatch, block: int) -> None:
    """Cut at every kind of place (mid-line, mid-token): the same arrays, the same lines."""
    reference = read_bal(LADYBUG)
    text = bz2.decompress(LADYBUG.read_bytes())[:400_000]
    text = text[: text.rfind(b"\n") + 1]
    bad = {
        b"0 7 1.0 2.0\n0 1 1.0 2.0 9\n": (3, "found 5"),
        b"0 7 1.0 2.0\n0 1 1.0\n1 1 1.0 2.0\n": (3, "found 3"),
        b"0 7 1.0 2.0\n0 1 1e0 2.0\n": None,
        b"0 7 1.0 2.0\n1e0 1 1.0 2.0\n": (3, "camera index must be an integer"),
        b"0 7 1.0 2.0\n0 1 1.0 nan\n": (3, "observation 1 y is not finite"),
        b"0 7 1.0 2.0\n0 9 1.0 2.0\n": (3, "point index 9 is out of range"),
    }
    expected = {}
    for body, outcome in bad.items():
        data = b"2 9 2\n" + body + b"0.5\n" * 45
        if outcome is None:
            expected[body] = read_bal(data).observations.tolist()
        else:
            with pytest.raises(BALFormatError) as info:
                read_bal(data)
            expected[body] = (info.value.line, info.value.reason)
            assert info.value.line == outcome[0] and outcome[1] in info.value.reason
    monkeypatch.setattr(solver.bal, "_BLOCK", block)
    if block >= 64:
        small = read_bal(LADYBUG)
        for name in ("cameras", "points", "camera_index", "point_index", "observations"):
            assert np.array_equal(getattr(small, name), getattr(reference, name)), name
    with pytest.raises(BALFormatError, match="truncated"):
        read_bal(text)
    for body, outcome in bad.items():
        data = b"2 9 2\n" + body + b"0.5\n" * 45
        if outcome is None:
            assert read_bal(data).observations.tolist() == expected[body]
        else:
            with pytest.raises(BALFormatError) as info:
                read_bal(data)
            assert (info.value.line, info.value.reason) == expected[body]


def test_a_reader_that_keeps_nothing_checks_layout_and_size() -> None:
    checked = BALReader(keep=False)
    checked.feed(bz2.decompress(LADYBUG.read_bytes()))
    checked.finish()
    assert checked.header == (49, 7776, 31843)
    with pytest.raises(ValueError, match="keeps the values"):
        checked.problem()
    layout_only = BALReader(keep=False, convert=False)
    layout_only.feed(HEAD.replace(b"1.5", b"abc") + b"0.1\n" * 12)
    layout_only.finish()  # numbers unchecked
    layout_only = BALReader(keep=False, convert=False)
    with pytest.raises(BALFormatError, match="extra data"):
        layout_only.feed(VALID + b"0\n" * MIB)
        layout_only.finish()


def test_decompressor_takes_pushed_pieces_like_the_iterator() -> None:
    packed = LADYBUG.read_bytes() + bz2.compress(b"\n")
    decompressor = Decompressor(None)
    pushed = b"".join(piece for i in range(0, len(packed), 5000)
                      for piece in decompressor.feed(packed[i : i + 5000]))
    pushed += b"".join(decompressor.close())
    assert pushed == b"".join(iter_decompressed([packed], None))
    capped = Decompressor(1000)
    with pytest.raises(BALFormatError, match="exceeds the limit of 1000 bytes"):
        list(capped.feed(packed))
    cut = Decompressor(None)
    list(cut.feed(packed[:1000]))
    with pytest.raises(BALFormatError, match="truncated bz2 stream"):
        list(cut.close())


# ------------------------------------------------------------------ real processes

def rss_peak_kib(pid: int) -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines()
                    if line.startswith("VmHWM:")))


def reset_rss_peak(pid: int) -> None:
    Path(f"/proc/{pid}/clear_refs").write_text("5")  # VmHWM := VmRSS


@pytest.mark.integration
def test_api_refuses_a_bomb_under_the_cap_naming_the_line(api, workers) -> None:
    """15 MiB of text under the 16 MiB cap, past the 256 KiB fully-parsed size: refused
    with the line of the first extra token, not accepted."""
    response = submit_raw(api, zeros_bomb(7_500_000))
    assert response.status_code == 400, response.text
    body = response.json()
    assert body["line"] == 15 and "extra data after the last point" in body["detail"]
    assert response.headers["content-type"] == "application/problem+json"


@pytest.mark.integration
def test_worker_memory_stays_small_on_a_bomb_it_is_handed(api, workers, redis_url) -> None:
    """The bomb written straight to the job store (as if an API had let it through): the
    real worker fails the job with the parser's line, its peak RSS barely moves."""
    import redis

    from worker.queue import enqueue, rq_queue
    from worker.settings import Settings
    from worker.store import JobStore

    settings = Settings(redis_url=redis_url, queue="faisceau-test")
    connection = redis.Redis.from_url(redis_url)
    store = JobStore(connection, settings.queue)
    bomb = zeros_bomb(7_500_000)
    pids = [p.pid for p in workers.alive()]
    for pid in pids:
        reset_rss_peak(pid)
    before = {pid: rss_peak_kib(pid) for pid in pids}
    job_id = store.new_id()
    for i in range(0, len(bomb), 64 * 1024):
        store.append_input(job_id, bomb[i : i + 64 * 1024])
    store.create_job(job_id, {"num_cameras": 1, "num_points": 1, "num_observations": 1},
                     {}, len(bomb))
    enqueue(rq_queue(connection, settings), store, job_id, settings)
    job = wait_terminal(api, job_id, timeout=60)
    assert job["status"] == "failed"
    assert "line 15: extra data after the last point" in job["error"]
    grown_mib = max(rss_peak_kib(pid) - before[pid] for pid in pids) / 1024
    assert grown_mib < 48, grown_mib  # the text alone is 15 MiB; the old parser took ~10x


@pytest.mark.integration
def test_an_over_cap_bomb_costs_the_api_little_cpu(integration_env, tmp_path) -> None:
    """With the default caps (2 GiB decompressed, 64 MiB parsed in full): a 1 GiB-of-text
    bomb is refused after its first block, in well under a second of the API's CPU."""
    import httpx

    port = free_port()
    env = {k: v for k, v in integration_env.items()
           if k not in ("FAISCEAU_MAX_DECOMPRESSED_BYTES", "FAISCEAU_VALIDATE_MAX_BYTES",
                        "FAISCEAU_MAX_UPLOAD_BYTES")}
    proc = start_service(env, port, tmp_path / "service.log")
    try:
        bomb = zeros_bomb(512 * MIB)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120) as client:
            cpu = Path(f"/proc/{proc.pid}/stat").read_text().split()
            before = int(cpu[13]) + int(cpu[14])
            response = submit_raw(client, bomb)
            cpu = Path(f"/proc/{proc.pid}/stat").read_text().split()
            used_s = (int(cpu[13]) + int(cpu[14]) - before) / 100
        assert response.status_code == 400, response.text
        assert "extra data after the last point" in response.json()["detail"]
        assert used_s < 1.0, used_s
    finally:
        stop_process(proc)


@pytest.mark.integration
def test_a_padded_valid_upload_still_solves(api, workers) -> None:
    problem = make_synthetic(3, 40, observations_per_point=2, seed=1).problem
    text = bal_bytes(problem).replace(b"\n", b"   \n")
    job = wait_terminal(api, accepted_id(submit_raw(api, bz2.compress(text), max_iterations=2)))
    assert job["status"] == "succeeded", job
