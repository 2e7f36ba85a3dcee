"""The hard-negative scenes of ``scripts/arrange_lookalike_negatives.py``: the geometry they promise."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from common.domains.arrange import colour_of, relation_holds


@pytest.fixture
def negatives_script(monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2] / "scripts"))
    import arrange_lookalike_negatives

    return arrange_lookalike_negatives


@pytest.mark.parametrize("stand_in_for", ["a", "b"])
def test_a_midpoint_scene_straddles_the_relation_with_a_lookalike_and_neither_stands_in_it(
    negatives_script: ModuleType, stand_in_for: str
) -> None:
    goal = {"relation": "front_left", "a": "yellow_bar", "b": "purple_bar"}
    rng = np.random.default_rng(0)
    for _ in range(20):
        scene = negatives_script.midpoint_scene(rng, goal, stand_in_for)
        assert scene is not None
        (a, pa), (b, pb), (double, pd) = ((o["id"], np.array(o["pos"])) for o in scene["objects"])
        assert (a, b) == (goal["a"], goal["b"])
        assert colour_of(double) == colour_of(goal[stand_in_for]) and double not in (a, b)
        moved = pa if stand_in_for == "a" else pb
        middle = (moved + pd) / 2
        if stand_in_for == "a":
            assert relation_holds(goal["relation"], middle, pb)
            assert not relation_holds(goal["relation"], pa, pb) and not relation_holds(
                goal["relation"], pd, pb
            )
        else:
            assert relation_holds(goal["relation"], pa, middle)
            assert not relation_holds(goal["relation"], pa, pb) and not relation_holds(
                goal["relation"], pa, pd
            )
        assert 0.12 <= np.linalg.norm(moved - pd) <= 0.28


def test_no_lookalike_in_the_pool_gives_no_midpoint_scene(negatives_script: ModuleType) -> None:
    goal = {"relation": "left", "a": "blue_cylinder", "b": "yellow_cube"}
    assert negatives_script.midpoint_scene(np.random.default_rng(0), goal, "a", pool=("red_disc",)) is None
