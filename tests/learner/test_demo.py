"""``flo demo``, the main job, end to end on a tiny scale: tasks made on the spot, a mesh of processes, CEM
jobs with two rewards, the table and the figure."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def test_demo_runs_cem_jobs_and_prints_the_table(tmp_path: Path) -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "flo.cli",
            "demo",
            "--methods",
            "pixel,oracle",
            "--tasks",
            "1",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        env={**os.environ},
        cwd=tmp_path,  # the services' runs/ folders land here, not in the checkout
    )
    assert result.returncode == 0, result.stdout + result.stderr
    out = result.stdout
    assert "| pixel |" in out and "| oracle |" in out and "1/1" in out, out
    assert (tmp_path / "rope-seed2026.png").is_file() and (tmp_path / "rope-seed2026.json").is_file()
    assert (tmp_path / "rope-seed2026-oracle.mp4").stat().st_size > 0
    # every goal the evaluation adapted was forgotten with its job: none is left to count against max_goals
    assert (tmp_path / "runs" / "goals").is_dir() and not list((tmp_path / "runs" / "goals").glob("*.npz"))
