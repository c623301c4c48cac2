"""The client library's and CLI's cancel, delete, restart and list against real processes
(redis-server, `python -m service`, `python -m worker`): each prints what happened."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from conftest import DUBROVNIK, LADYBUG, ROOT, fixed_iterations, wait_until

import client as faisceau

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def run_cli(url: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "client", "--url", url, *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_library_cancel_delete_restart(service_url, workers):
    with faisceau.Client(service_url, reconnect_delay=0.1) as api:
        job = api.submit(LADYBUG, name="ladybug run", **fixed_iterations(100_000))
        assert job.submitted["name"] == "ladybug run"
        assert job.events(after=1, wait=30), "no iteration within 30 s"
        assert job.cancel()["status"] in ("cancelling", "cancelled")
        record = job.wait(progress=False, timeout=60)
        assert record["status"] == "cancelled" and record["partial"] is True
        result = job.result()
        assert result.partial and result.points.shape == (7776, 3)
        assert result.summary["final_cost"] < result.summary["initial_cost"]
        with pytest.raises(faisceau.Conflict, match="already finished"):
            job.cancel()

        again = job.restart(max_iterations=2)
        assert again.id != job.id and again.submitted["name"] == "ladybug run"
        final = again.wait(progress=False, timeout=120)
        assert final["status"] == "succeeded" and final["summary"]["iterations"] == 2
        assert final["options"]["function_tolerance"] == 0
        assert not again.result().partial

        assert job.delete() == {"id": job.id, "status": "deleted"}
        with pytest.raises(faisceau.NotFound):
            job.status()
        assert again.status()["restarted_from"] == job.id


def test_cli_cancel_delete_restart_and_list(service_url, workers):
    submitted = run_cli(service_url, "submit", str(DUBROVNIK), "--name", "cli dubrovnik",
                        "--follow", "-O", "max_iterations=3", "-O", "function_tolerance=0",
                        "-O", "gradient_tolerance=0", "-O", "parameter_tolerance=0")
    assert submitted.returncode == 0, submitted.stderr
    job_id = submitted.stdout.splitlines()[0].strip()

    refused = run_cli(service_url, "cancel", job_id)
    assert refused.returncode == 2 and refused.stdout == ""
    assert f"Job {job_id} already finished (succeeded)" in refused.stderr
    assert "result is kept" in refused.stderr

    restarted = run_cli(service_url, "restart", job_id, "--max-iterations", "2", "--follow")
    assert restarted.returncode == 0, restarted.stderr
    new_id = restarted.stdout.splitlines()[0].strip()
    assert new_id != job_id and f"job {job_id} restarted as {new_id}" in restarted.stderr
    assert any(line.startswith("iterations") and line.split()[-1] == "2"
               for line in restarted.stdout.splitlines())

    with faisceau.Client(service_url) as api:
        final_cost = api.job(new_id).status()["final_cost"]
    listed = run_cli(service_url, "list", "--limit", "200")
    assert listed.returncode == 0, listed.stderr
    rows = {line.split()[0]: line for line in listed.stdout.splitlines()[1:-1]}
    assert listed.stdout.splitlines()[0].split() == [
        "id", "name", "status", "cameras/points/obs", "final_cost", "iterations", "duration"]
    assert rows[new_id].split()[1:7] == ["cli", "dubrovnik", "succeeded", "3/7/19",
                                         f"{final_cost:.6e}", "2"]

    running = run_cli(service_url, "submit", str(LADYBUG), "-O", "max_iterations=100000",
                      "-O", "function_tolerance=0", "-O", "gradient_tolerance=0",
                      "-O", "parameter_tolerance=0")
    running_id = running.stdout.strip()
    with faisceau.Client(service_url) as api:
        assert api.job(running_id).events(after=0, wait=30)
    cancelled = run_cli(service_url, "cancel", running_id)
    assert cancelled.returncode == 0 and cancelled.stdout.split() == [running_id, "cancelling"]
    assert "partial result" in cancelled.stderr
    for gone in (running_id, job_id):
        deleted = run_cli(service_url, "delete", gone)
        assert deleted.returncode == 0 and deleted.stdout.split() == [gone, "deleted"]
        missing = run_cli(service_url, "status", gone)
        assert missing.returncode == 2 and "no job" in missing.stderr


def test_cli_shows_upload_and_queue_position_before_the_table(service_url, workers):
    with faisceau.Client(service_url) as api:
        blockers = [api.submit(LADYBUG, **fixed_iterations(100_000)) for _ in range(2)]
        for blocker in blockers:
            assert blocker.events(after=0, wait=30), "the blockers should run"
        follower = subprocess.Popen(
            [sys.executable, "-m", "client", "--url", service_url, "submit", str(DUBROVNIK),
             "--follow", "--progress", "--max-iterations", "3"], cwd=ROOT,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            queued = wait_until(lambda: (lambda page: [
                j for j in page["jobs"] if j["status"] == "queued"])(api.jobs(limit=5)),
                30, 0.1, "the CLI's job to be queued")
            assert queued[0]["queue_position"] == 0
            time.sleep(2.5)  # the stream sends the position at once, then every 2 s
        finally:
            for blocker in blockers:
                blocker.delete()
        out, err = follower.communicate(timeout=120)
    assert follower.returncode == 0, err
    lines = out.splitlines()
    assert lines[0] == queued[0]["id"] and lines[1].split()[:2] == ["iter", "cost"]
    assert "uploading" in err and "(100 %)" in err
    assert f"job {queued[0]['id']}, queued (next to run)" in err
    assert err.index("queued (next to run)") > err.index("(100 %)")
