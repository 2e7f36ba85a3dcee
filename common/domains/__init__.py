"""What each domain is, in one MuJoCo-free place: names, env ids, image shape, streamed metrics, the
negatives rule of its tasks, and (in the submodules) its goal predicates and distances, in pure numpy.

- :mod:`common.domains.rope`: pearls, table, :func:`~common.domains.rope.rope_distance` and rope shapes.
- :mod:`common.domains.arrange`: the eight relations, :func:`~common.domains.arrange.relation_holds` and
  :func:`~common.domains.arrange.relation_distance`, the state layout.
- :mod:`common.domains.nav`: the agent's camera, :func:`~common.domains.nav.target_view_uv` and
  :func:`~common.domains.nav.in_lower_third` (the paper's success), the state layout.

Envs, datagen, the classifier's oracles and the planner's cost all read these; nothing here imports
``mujoco``, ``gymnasium`` or ``torch``, so a service that only checks a domain name stays light.
"""

from __future__ import annotations

from dataclasses import dataclass

IMAGE_SIZE = 64
IMAGE_SHAPE = (IMAGE_SIZE, IMAGE_SIZE, 3)
"""Every image on the bus and in a dataset: uint8 RGB [64, 64, 3]."""


@dataclass(frozen=True)
class Domain:
    name: str
    env_id: str
    """The gymnasium id the actors register (``flo/<Name>-v0``)."""
    metrics: tuple[str, ...]
    """Per-step scalar ``info`` entries worth streaming and returning (rope and arrangement report them only
    while a goal is set)."""
    other_positives_are_negatives: bool
    """Whether a task's failures include the positives of the other tasks of its split (exclusive concepts).
    The default for datasets whose manifest records no ``negatives_rule`` (see :mod:`common.dataset`)."""


DOMAINS: dict[str, Domain] = {
    d.name: d
    for d in (
        # Rope reports no success: a shape is reached by degrees (the paper's distance is the measure).
        Domain("rope", "flo/Rope-v0", ("rope_distance",), True),
        Domain("arrange", "flo/Arrange-v0", ("success", "goal_distance"), False),
        Domain("nav", "flo/Navigate-v0", ("success", "target_distance"), True),
    )
}
NAMES = tuple(DOMAINS)
METRIC_KEYS = tuple(dict.fromkeys(k for d in DOMAINS.values() for k in d.metrics))
"""Every domain's streamed metric names, once each."""


def similar_concepts(domain_name: str, a: str, b: str) -> bool:
    """Whether two of a domain's task concepts are look-alikes (only navigation defines any: kinds sharing a
    colour or a shape)."""
    if domain_name == "nav":
        from common.domains import nav

        return nav.similar_concepts(a, b)
    return False


def domain(name: object) -> Domain:
    """The domain called ``name``; a ValueError naming the known ones otherwise."""
    if not isinstance(name, str) or name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r}; expected one of {list(NAMES)}")
    return DOMAINS[name]
