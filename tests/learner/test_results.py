"""An evaluation's results file resumes only under the settings it was started with."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest

from services.learner.dqn import DqnSettings
from services.learner.results import open_results

SETTINGS = {"dataset": "nav-x", "seed": 0, "budget": None, "checkpoints": "runs/nav-p1"}


def test_a_new_file_starts_with_its_settings_and_no_runs(tmp_path: Path) -> None:
    said: list[str] = []
    assert open_results(tmp_path / "r.json", SETTINGS, said.append) == {**SETTINGS, "runs": {}}
    assert said == []


def test_a_file_resumes_under_the_same_settings(tmp_path: Path) -> None:
    path = tmp_path / "r.json"
    path.write_text(json.dumps({**SETTINGS, "runs": {"t/flo/0": {"success": True}}}))
    said: list[str] = []
    state = open_results(path, SETTINGS, said.append)
    assert state["runs"] == {"t/flo/0": {"success": True}}
    assert said and "1 runs already" in said[0]


@pytest.mark.parametrize(
    ("key", "value"), [("checkpoints", "runs/classifier"), ("budget", {"steps": 20000}), ("seed", 1)]
)
def test_a_different_setting_is_refused(tmp_path: Path, key: str, value: object) -> None:
    path = tmp_path / "r.json"
    path.write_text(json.dumps({**SETTINGS, "runs": {}}))
    with pytest.raises(ValueError, match=f"was run with {key}"):
        open_results(path, {**SETTINGS, key: value}, print)


def test_a_file_from_before_checkpoints_were_recorded_ran_with_the_default(tmp_path: Path) -> None:
    old = {k: v for k, v in SETTINGS.items() if k != "checkpoints"}
    path = tmp_path / "r.json"
    path.write_text(json.dumps({**old, "runs": {}}))
    assert (
        open_results(path, {**old, "checkpoints": "runs/classifier"}, print)["checkpoints"]
        == "runs/classifier"
    )
    with pytest.raises(ValueError, match="checkpoints"):
        open_results(path, SETTINGS, print)


def test_a_file_from_before_the_dqn_settings_were_recorded_is_not_resumed_under_new_defaults(
    tmp_path: Path,
) -> None:
    """``budget: None`` meant the defaults of the day; gamma's default has changed since (0.99 -> 0.9), and
    jobs then played only their final weights (``snapshots`` 1)."""
    path = tmp_path / "r.json"
    path.write_text(json.dumps({**SETTINGS, "runs": {}}))
    with pytest.raises(ValueError, match="was run with dqn"):
        open_results(path, {**SETTINGS, "dqn": asdict(DqnSettings())}, print)
    old = asdict(DqnSettings(gamma=0.99, snapshots=1))
    assert open_results(path, {**SETTINGS, "dqn": old}, print)["dqn"] == old
