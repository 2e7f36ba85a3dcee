"""``flo eval rope`` counts the final frames whose rope the view cuts, where a fooled CEM tends to end."""

from __future__ import annotations

import numpy as np

from common.dataset import Task
from common.domains.rope import cut_by_view, random_straight_rope
from services.actors.datagen.rope import _env, cut_by_edge, render_pearls
from services.learner.evaluate import format_table, summarise


def test_a_rope_is_cut_by_the_view_only_where_it_leaves_it() -> None:
    env, rng = _env(), np.random.default_rng(0)
    for _ in range(5):
        pearls = random_straight_rope(rng)
        inside, _ = render_pearls(env, pearls, rng)
        cut, _ = render_pearls(env, cut_by_edge(pearls, rng), rng)
        assert not cut_by_view(inside)
        assert cut_by_view(cut)


def test_the_table_shows_the_worst_task_and_the_finals_cut_by_the_view() -> None:
    goal = {"pearls": [[0.05 * j, 0.0] for j in range(12)]}
    init = {"pearls": [[0.0, 0.05 * j] for j in range(12)]}
    tasks = [Task(f"test-task-{i}", "test", "", np.arange(5), np.arange(0), goal, init) for i in range(2)]
    runs = {
        f"test-task-{i}/flo": {
            "state": "done",
            "start_fires": 0.0,
            "final_distance": 0.01 + 0.04 * i,
            "final_over_start": ratio,
            "final_cut_by_view": bool(i),
        }
        for i, ratio in enumerate((0.3, 1.7))
    }
    table = summarise(runs, tasks, ["flo"])
    assert table["methods"]["flo"]["final_over_start_worst"] == 1.7
    assert table["methods"]["flo"]["final_cut_by_view"] == 0.5
    assert "| 1.00 | 1.70 | 0% | 50% | 2/2 |" in format_table(table)
