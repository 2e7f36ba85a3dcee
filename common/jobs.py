"""The job endpoints the learner and the planner share (``status``, ``cancel``, ``list``) and the record each
ended job leaves, ``<runs_dir>/<job_id>.json`` (docs/protocol.md, "Learner service").

A service holds its jobs in a :class:`JobBook` while it runs; a job that ended under an earlier run of the
service is answered from its record. A running job's request waits under ``<runs_dir>/active/`` (each
service decides what a start does with those: the learner resumes them, the planner marks them failed).
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from common.files import atomic_write_bytes
from common.messages import JobQuery, JobsReply, JobStatus
from common.runtime import NOT_FOUND, RequestError

IMAGE_RESULTS = ("final_image", "frames", "predicted", "candidates", "false_positives", "false_positive_obs")
"""Result fields that status replies carry and records leave out (images: megabytes of them)."""


class Job(Protocol):
    job_id: str
    created: float

    def cancel(self) -> None: ...

    def status(self, with_result: bool = True) -> JobStatus: ...


J = TypeVar("J", bound=Job)


class JobBook(Generic[J]):
    """A service's jobs by id, the endpoints that read them, and the records of those that ended."""

    def __init__(self, runs_dir: Path) -> None:
        self.runs_dir = runs_dir
        self.jobs: dict[str, J] = {}
        self._lock_fd: int | None = None

    def claim(self) -> bool:
        """Whether this service may take over what ``active/`` holds: True unless another live service (of
        this process or another) uses the same ``runs_dir``, whose running jobs those requests are. Held
        until :meth:`release`; a process that dies lets go of it with its files."""
        active = self.runs_dir / "active"
        active.mkdir(parents=True, exist_ok=True)
        fd = os.open(active / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        self._lock_fd = fd
        return True

    def release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def job(self, job_id: str) -> J:
        job = self.jobs.get(job_id)
        if job is None:
            raise RequestError(NOT_FOUND, f"unknown job {job_id!r}")
        return job

    def status(self, request: JobQuery) -> JobStatus:
        if request.job_id not in self.jobs:  # ended under an earlier run of the service: its record
            record = self.runs_dir / f"{request.job_id}.json"
            if request.job_id.isalnum() and record.is_file():
                return JobStatus.from_wire(json.loads(record.read_text()))
        return self.job(request.job_id).status()

    def cancel(self, request: JobQuery) -> JobStatus:
        job = self.job(request.job_id)
        job.cancel()
        return job.status(with_result=False)

    def list(self, _request: dict[str, Any]) -> JobsReply:
        ordered = sorted(list(self.jobs.values()), key=lambda j: j.created)
        return JobsReply(jobs=[j.status(with_result=False).to_wire() for j in ordered])

    def record(self, job: J) -> None:
        """Write the ended job's status as JSON (arrays such as actions and states as lists, no images) and drop
        its active request."""
        status = job.status().to_wire()
        if status.get("result"):
            result = {k: v for k, v in status["result"].items() if k not in IMAGE_RESULTS}
            status["result"] = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in result.items()}
        atomic_write_bytes(self.runs_dir / f"{job.job_id}.json", json.dumps(status, indent=1).encode())
        (self.runs_dir / "active" / f"{job.job_id}.job").unlink(missing_ok=True)
