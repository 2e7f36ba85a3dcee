"""``flo eval rope --methods flo-queried``: each round's final/start and how much of what a query labels is
wrong, so that the exploitation a round of mining should bring down is on record."""

from __future__ import annotations

import numpy as np

from common.domains.rope import NEGATIVE_MARGIN
from services.learner.evaluate import _by_round, _round_record, format_table


def test_a_round_records_its_final_and_the_wrong_share_of_its_best_candidates() -> None:
    far, near = NEGATIVE_MARGIN * 2, NEGATIVE_MARGIN / 2
    result = {
        "final_over_start": 1.2,
        "candidates": {
            "scores": np.array([0.9, 0.1, 0.8, 0.7]),
            "distances": np.array([far, near, near, far]),
        },
    }
    assert _round_record(result, 2) == [1.2, 0.5]  # the two best: one far (wrong), one near
    assert _round_record(result, 3) == [1.2, 2 / 3]


def test_rounds_are_summarised_over_tasks_and_shown() -> None:
    summary = _by_round([[[1.0, 1.0], [0.8, 0.5]], [[2.0, 0.8], [1.0, 0.3], [0.5, 0.1]]])
    assert summary["final_over_start_by_round"] == [1.5, 0.9, 0.5]
    assert np.allclose(summary["exploited_by_round"], [0.9, 0.4, 0.1])
    assert _by_round([]) == {}
    row = {
        "final_median": 0.05,
        "final_q25": 0.04,
        "final_q75": 0.06,
        "final_over_start_median": 1.0,
        "start_fires": 0.0,
        "done": 2,
        "tasks": 2,
        "paper": None,
        **summary,
    }
    table = format_table({"start_median": 0.04, "methods": {"flo-queried": row}})
    assert (
        "final/start, median 1.50, 0.90, 0.50; of its best-scored candidates, the share the true shape rejects 90%, 40%, 10%"
        in table
    )
