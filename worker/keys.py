"""Redis key names of Faisceau's data, defined once for the sync and async sides."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Keys:
    """Key names under one prefix (the queue name, so deployments can share a Redis)."""

    prefix: str = "faisceau"

    def job(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}"

    def input(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}:input"

    def problem(self, job_id: str) -> str:
        """The input's parsed problem (an npz), stored by its first reader."""
        return f"{self.prefix}:job:{job_id}:problem"

    def events(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}:events"

    def result(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}:result"

    def snapshot(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}:snapshot"

    def checkpoint(self, job_id: str) -> str:
        """The last checkpoint of a running job: where a later attempt resumes."""
        return f"{self.prefix}:job:{job_id}:checkpoint"

    def points_wanted(self, job_id: str) -> str:
        """Set (with a short TTL) while a websocket client wants the live points."""
        return f"{self.prefix}:job:{job_id}:points-wanted"

    def cancel(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}:cancel"

    def heartbeat(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}:heartbeat"

    def reap_lock(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}:reap"

    def per_job(self, job_id: str) -> list[str]:
        """Every key that belongs to one job."""
        return [self.job(job_id), self.input(job_id), self.problem(job_id),
                self.events(job_id), self.result(job_id), self.snapshot(job_id),
                self.checkpoint(job_id), self.points_wanted(job_id), self.cancel(job_id),
                self.heartbeat(job_id)]

    @property
    def jobs(self) -> str:
        """Sorted set of job ids scored by creation time."""
        return f"{self.prefix}:jobs"

    @property
    def running(self) -> str:
        """Set of ids of jobs whose status is `running` (what the watchdog scans)."""
        return f"{self.prefix}:running"

    def owner_jobs(self, owner: str) -> str:
        """Sorted set of one owner's job ids scored by creation time (`GET /v1/jobs`)."""
        return f"{self.prefix}:owner:{owner}:jobs"

    def owner_active(self, owner: str) -> str:
        """Sorted set of one owner's queued or running job ids, scored by admission time."""
        return f"{self.prefix}:owner:{owner}:active"

    def owner_submissions(self, owner: str) -> str:
        """Sorted set of one owner's submission times in the last minute (rate limit)."""
        return f"{self.prefix}:owner:{owner}:submissions"

    @property
    def stats(self) -> str:
        return f"{self.prefix}:stats"

    @property
    def workers(self) -> str:
        """Sorted set of worker names scored by their last presence beat."""
        return f"{self.prefix}:workers"

    def worker(self, name: str) -> str:
        return f"{self.prefix}:worker:{name}"
