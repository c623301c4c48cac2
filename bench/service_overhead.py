"""The service's overhead, side by side in one run: upload-to-result time through
HTTP (embedded service, and Redis + one worker) against `read_bal` + `solver.solve` called
directly on the same file; the time from a job's start to its first websocket event; and
the throughput of many small jobs with 1, 2 and 4 workers. Run:

    .venv/bin/python -m bench.service_overhead [--small-jobs 40] [--write-docs]
"""

from __future__ import annotations

import argparse
import json
import time

import httpx
import numpy as np
from websockets.sync.client import connect

from bench.load import PROBLEM as SMALL
from bench.load import ROOT, Stack
from bench.markdown import machine_info, write_block
from solver import read_bal, solve
from worker.store import parse_time

LADYBUG = ROOT / "tests" / "data" / "ladybug-problem-49-7776-pre.txt.bz2"
RAW = {"Content-Type": "application/octet-stream"}


def direct(path) -> dict:
    started = time.perf_counter()
    summary = solve(read_bal(path))
    return {"total_s": time.perf_counter() - started, "final_cost": summary.final_cost,
            "iterations": summary.iterations}


def through_http(url: str, data: bytes) -> dict:
    """Upload, follow the websocket to the solution; times measured by this client."""
    with httpx.Client(base_url=url, timeout=120) as http:
        started = time.perf_counter()
        job_id = http.post("/v1/jobs", content=data, headers=RAW).json()["id"]
        first_event_at, done = None, None
        ws_url = url.replace("http://", "ws://") + f"/v1/jobs/{job_id}/stream"
        with connect(ws_url, open_timeout=30, max_size=None) as ws:
            for raw in ws:
                message = json.loads(raw)
                if message["type"] == "iteration" and first_event_at is None:
                    first_event_at = time.time()
                if message["type"] == "end":
                    done = time.perf_counter()
        record = http.get(f"/v1/jobs/{job_id}").json()
    return {"total_s": done - started, "final_cost": record["progress"]["cost"]
            if record.get("progress") else None,
            "start_to_first_event_s": first_event_at - parse_time(record["started_at"])}


def throughput(workers: int, jobs: int) -> float:
    data = SMALL.read_bytes()
    with Stack(workers) as stack, httpx.Client(base_url=stack.url, timeout=60) as http:
        started = time.perf_counter()
        ids = [http.post("/v1/jobs", content=data, headers=RAW).json()["id"]
               for _ in range(jobs)]
        pending = set(ids)
        while pending:
            for job_id in list(pending):
                if http.get(f"/v1/jobs/{job_id}").json()["status"] in {"succeeded", "failed"}:
                    pending.discard(job_id)
            time.sleep(0.05)
        return jobs / (time.perf_counter() - started)


def run(small_jobs: int) -> dict:
    data = LADYBUG.read_bytes()
    out: dict = {"direct": direct(LADYBUG)}
    with Stack(0) as stack:
        out["embedded"] = through_http(stack.url, data)
    with Stack(1) as stack:
        out["redis_1_worker"] = through_http(stack.url, data)
    out["direct_again"] = direct(LADYBUG)
    out["throughput"] = {k: throughput(k, small_jobs) for k in (1, 2, 4)}
    out["small_jobs"] = small_jobs
    return out


def markdown(r: dict, command: str) -> str:
    base = float(np.mean([r["direct"]["total_s"], r["direct_again"]["total_s"]]))
    rows = []
    for name in ("embedded", "redis_1_worker"):
        m = r[name]
        over = m["total_s"] - base
        target = 0.10 * base + 0.5
        rows.append(f"| {name.replace('_', ' + ', 1).replace('_', ' ')} | {m['total_s']:.2f} s "
                    f"| {over:+.2f} s ({100 * over / base:+.0f} %) | "
                    f"{'met' if over <= target else 'missed'} (≤ {target:.2f} s) | "
                    f"{1e3 * m['start_to_first_event_s']:.0f} ms |")
    t = r["throughput"]
    return "\n".join([
        "## Service overhead (`bench/service_overhead.py`)", "",
        f"Command: `{command}`. Ladybug 49-7776, default options. *Direct* is `read_bal` + "
        f"`solver.solve` in this process: {r['direct']['total_s']:.2f} s and "
        f"{r['direct_again']['total_s']:.2f} s (before and after the HTTP runs; mean "
        f"{base:.2f} s). *Through HTTP* counts from the start of the upload to the websocket's "
        "`end` message (the solution received). First event: from the job's `started_at` to "
        "the arrival of its first iteration message at the client.", "",
        "| path | upload → result | overhead vs direct | target 10 % + 0.5 s | "
        "start → first event |", "| --- | --- | --- | --- | --- |", *rows, "",
        f"Throughput of {r['small_jobs']} Dubrovnik 3-7 jobs submitted at once (Redis, API and "
        "workers on this 2-core machine):", "",
        "| workers | jobs/s | vs 1 worker |", "| --- | --- | --- |",
        *[f"| {k} | {t[k]:.2f} | {t[k] / t[1]:.2f}× |" for k in (1, 2, 4)], "",
        machine_info()])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--small-jobs", type=int, default=40)
    parser.add_argument("--write-docs", action="store_true",
                        help="record the result in docs/benchmarks.md (block `service`)")
    args = parser.parse_args()
    result = run(args.small_jobs)
    print(json.dumps(result, indent=2, default=str))
    if args.write_docs:
        command = (f".venv/bin/python -m bench.service_overhead --small-jobs "
                   f"{args.small_jobs} --write-docs")
        write_block(ROOT / "docs" / "benchmarks.md", "service", markdown(result, command))


if __name__ == "__main__":
    main()
