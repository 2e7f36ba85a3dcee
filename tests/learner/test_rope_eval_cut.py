"""``flo eval rope`` counts the final frames whose rope the view cuts, where a fooled CEM tends to end."""

from __future__ import annotations

import numpy as np

from common.domains.rope import random_straight_rope
from services.actors.datagen.rope import _env, cut_by_edge, render_pearls
from services.learner.evaluate import cut_by_view


def test_a_rope_is_cut_by_the_view_only_where_it_leaves_it() -> None:
    env, rng = _env(), np.random.default_rng(0)
    for _ in range(5):
        pearls = random_straight_rope(rng)
        inside, _ = render_pearls(env, pearls, rng)
        cut, _ = render_pearls(env, cut_by_edge(pearls, rng), rng)
        assert not cut_by_view(inside)
        assert cut_by_view(cut)
