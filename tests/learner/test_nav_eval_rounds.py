"""``flo eval nav``'s exploitation by round of live queries: what the reward fired on between two queries."""

from __future__ import annotations

import numpy as np

from common.dataset import Task
from services.learner.evaluate_nav import _exploited_by_round, _rounds, format_table, summarise


def test_rounds_are_the_counters_between_queries() -> None:
    # queries at 100 rewarded (40 wrong) and 250 (50 wrong); the job ended at 400 (55 wrong)
    assert _rounds([(100, 40), (250, 50)], (400, 55)) == [[100, 40], [150, 10], [150, 5]]
    assert _rounds([], (30, 3)) == [[30, 3]]


def test_exploitation_by_round_is_pooled_over_trials_and_shown_in_the_table() -> None:
    trials = [[[100, 40], [150, 10]], [[300, 60], [0, 0], [50, 5]]]
    shares = _exploited_by_round(trials)
    assert shares == [100 / 400, 10 / 150, 5 / 50]
    assert _exploited_by_round([]) is None
    row = {
        "success_rate": 0.5,
        "tasks_solved": 1,
        "start_fires": 0.0,
        "fooled": 0.0,
        "exploited": 0.2,
        "labels": 32.0,
        "done": 2,
        "trials": 2,
        "steps_per_s": 900.0,
        "dropped_stale": 0,
        "gaps": 0,
        "paper": None,
        "exploited_by_round": shares,
    }
    table = format_table({"tasks": 1, "methods": {"flo-queried": row}})
    assert (
        "flo-queried, exploited by round (before the first query, then after each): 25.0%, 6.7%, 10.0%"
        in table
    )


def test_the_final_weights_success_is_summarised_beside_the_chosen_snapshots() -> None:
    # two trials: the chosen snapshot succeeded in both, the final weights in one; an older file has neither
    runs = {
        "t0/flo/0": {"state": "done", "success": True, "final_weights_success": False, **_COUNTS},
        "t0/flo/1": {"state": "done", "success": True, "final_weights_success": True, **_COUNTS},
        "t0/pixel/0": {"state": "done", "success": False, **_COUNTS},
    }
    none = np.zeros(0, np.int64)
    task = Task(task_id="t0", split="test", name="t0", positives=none, negatives=none)
    table = summarise(runs, [task], ["flo", "pixel"], trials=2)
    assert table["methods"]["flo"]["success_rate"] == 1.0
    assert table["methods"]["flo"]["final_weights_success_rate"] == 0.5
    assert table["methods"]["pixel"]["final_weights_success_rate"] is None
    lines = format_table(table).splitlines()
    assert any(line.startswith("| flo | 100.0% | 50.0% |") for line in lines)
    assert any(line.startswith("| pixel | 0.0% | — |") for line in lines)


_COUNTS = {"start_fires": 0.0, "steps_per_s": 900.0, "dropped_stale": 0, "gaps": 0}
