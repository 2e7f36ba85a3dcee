"""The job book's claim on a runs directory: one live service at a time takes over its ``active/`` requests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from common.jobs import JobBook


def test_a_second_service_on_the_same_runs_dir_does_not_claim_it_until_the_first_lets_go(
    tmp_path: Path,
) -> None:
    first, second = JobBook(tmp_path), JobBook(tmp_path)
    assert first.claim()
    assert not second.claim()  # the first one's running jobs are not the second's to resume or fail
    first.release()
    assert second.claim()
    second.release()


def test_a_claim_dies_with_its_process(tmp_path: Path) -> None:
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from common.jobs import JobBook; "
            f"assert JobBook(Path({str(tmp_path)!r})).claim(); print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        assert not JobBook(tmp_path).claim()
    finally:
        holder.kill()
        holder.wait()
    assert JobBook(tmp_path).claim()  # a killed service's restart takes its jobs over
