"""common.domains: the registry, and each domain's goal geometry in pure numpy; no MuJoCo on the way in."""

from __future__ import annotations

import math
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from common.domains import DOMAINS, IMAGE_SHAPE, METRIC_KEYS, NAMES, domain
from common.domains.arrange import (
    MAX_DIST,
    MIN_DIST,
    RELATION_ANGLE,
    RELATIONS,
    STATE_DIM,
    relation_distance,
    relation_holds,
    state_pair,
)
from common.domains.nav import in_lower_third, target_distance, target_view_uv
from common.domains.rope import (
    NUM_PEARLS,
    PEARL_SPACING,
    bend,
    perturb_shape,
    random_straight_rope,
    rope_distance,
    state_pearls,
    straight_rope,
)

HEAVY = ("mujoco", "gymnasium")


def _imports_after(statement: str) -> set[str]:
    """Which of HEAVY (and torch) a fresh interpreter has loaded after ``statement``."""
    code = f"import sys\n{statement}\nprint(' '.join(m for m in {(*HEAVY, 'torch')!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return set(out.stdout.split())


# ----- what stays light -----


def test_the_domain_modules_import_neither_mujoco_gymnasium_nor_torch() -> None:
    assert not _imports_after("import common.domains.rope, common.domains.arrange, common.domains.nav")
    assert not _imports_after("import common.dataset")


def test_importing_the_classifier_service_imports_neither_mujoco_nor_gymnasium() -> None:
    assert not _imports_after("import services.classifier.service") & set(HEAVY)


# ----- the registry -----


def test_registry() -> None:
    assert NAMES == ("rope", "arrange", "nav") and IMAGE_SHAPE == (64, 64, 3)
    assert {d.env_id for d in DOMAINS.values()} == {"flo/Rope-v0", "flo/Arrange-v0", "flo/Navigate-v0"}
    assert set(METRIC_KEYS) == {k for d in DOMAINS.values() for k in d.metrics}
    assert len(METRIC_KEYS) == len(set(METRIC_KEYS))
    assert domain("nav") is DOMAINS["nav"]
    for bad in ("vizdoom", None, 3):
        with pytest.raises(ValueError, match="unknown domain"):
            domain(bad)


# ----- rope -----

OFFSETS = (np.arange(NUM_PEARLS) - (NUM_PEARLS - 1) / 2) * PEARL_SPACING


def segment_lengths(pearls: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(np.asarray(pearls)[:, :2], axis=0), axis=1)


def test_rope_distance_ignores_translation_and_end_order() -> None:
    a = straight_rope(np.array([0.1, -0.2]), 0.4)
    bent = perturb_shape(a, np.random.default_rng(0), 0.3)
    assert rope_distance(a, a + np.array([0.3, 0.1])) == pytest.approx(0.0, abs=1e-12)
    assert rope_distance(bent, bent[::-1] - np.array([0.2, 0.2])) == pytest.approx(0.0, abs=1e-12)
    assert rope_distance(bent, a) > 0.01


def test_rope_distance_known_values() -> None:
    along_x = straight_rope(np.zeros(2), 0.0)
    along_y = straight_rope(np.array([0.3, 0.0]), np.pi / 2)
    # Corresponding pearls sit at |offset| on perpendicular axes: sqrt(2) * mean |offset| apart.
    assert rope_distance(along_x, along_y) == pytest.approx(np.sqrt(2) * np.abs(OFFSETS).mean())
    # One pearl moved by d: after re-centring it is off by 11d/12 and the other 11 by d/12.
    d = 0.12
    moved = along_x.copy()
    moved[3, 1] += d
    assert rope_distance(along_x, moved) == pytest.approx(22 * d / 144)


def test_rope_distance_accepts_3d_and_checks_shapes() -> None:
    a = straight_rope(np.zeros(2), 1.0)
    a3 = np.concatenate([a, np.full((NUM_PEARLS, 1), 0.7)], axis=1)
    assert rope_distance(a3, a) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError):
        rope_distance(a, a[:-1])


def test_perturb_shape_keeps_lengths_and_centre_and_is_small() -> None:
    rng = np.random.default_rng(1)
    a = random_straight_rope(rng)
    b = perturb_shape(a, rng, 0.07)
    np.testing.assert_allclose(segment_lengths(b), PEARL_SPACING, atol=1e-9)
    np.testing.assert_allclose(b.mean(axis=0), a.mean(axis=0), atol=1e-12)
    assert 0.0 < rope_distance(a, b) < 0.03


def test_bend_is_zero_for_a_straight_rope_at_any_angle() -> None:
    assert bend(straight_rope(np.array([0.2, 0.1]), 2.0)) == pytest.approx(0.0, abs=1e-12)
    assert bend(perturb_shape(straight_rope(np.zeros(2), 0.0), np.random.default_rng(2), 0.3)) > 0.01


def test_rope_state_layout() -> None:
    pearls = straight_rope(np.array([0.1, 0.2]), 0.3)
    states = np.stack([pearls.reshape(-1), pearls[::-1].reshape(-1)]).astype(np.float32)
    back = state_pearls(states)
    assert back.shape == (2, NUM_PEARLS, 2) and back.dtype == np.float64
    np.testing.assert_allclose(back[0], pearls, atol=1e-7)
    assert state_pearls(states[0]).shape == (NUM_PEARLS, 2)


# ----- arrangement -----


def _at(relation: str, dist: float, off_deg: float = 0.0) -> np.ndarray:
    t = RELATION_ANGLE[relation] + math.radians(off_deg)
    return np.array([dist * math.cos(t), dist * math.sin(t)])


def test_relation_sectors_and_distance_band() -> None:
    b = np.array([0.03, -0.05])
    for rel in RELATIONS:
        a = b + _at(rel, 0.15)
        assert [r for r in RELATIONS if relation_holds(r, a, b)] == [rel]
        assert relation_holds(rel, b + _at(rel, 0.15, 22.0), b)
        assert relation_holds(rel, b + _at(rel, 0.15, -22.0), b)
        assert not relation_holds(rel, b + _at(rel, 0.15, 23.0), b)
        assert not relation_holds(rel, b + _at(rel, MIN_DIST - 0.005), b)
        assert not relation_holds(rel, b + _at(rel, MAX_DIST + 0.005), b)
        assert not relation_holds(rel, b, b + _at(rel, 0.15))  # swapping the objects flips the relation
    # Seen from the camera: +x is right, +y is behind.
    assert relation_holds("left", [-0.1, 0.0], [0.05, 0.0])
    assert relation_holds("front_right", [0.1, -0.1], [0.0, 0.0])


def test_relation_distance_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    for rel in ("right", "behind_left"):
        # Dense samples of the region where the relation holds.
        r = rng.uniform(MIN_DIST, MAX_DIST, 40000)
        t = RELATION_ANGLE[rel] + rng.uniform(-math.pi / 8, math.pi / 8, 40000)
        region = np.stack([r * np.cos(t), r * np.sin(t)], 1)
        for a in rng.uniform(-0.35, 0.35, (30, 2)):
            expected = 0.0 if relation_holds(rel, a, [0, 0]) else np.linalg.norm(region - a, axis=1).min()
            assert relation_distance(rel, a, [0.0, 0.0]) == pytest.approx(expected, abs=4e-3)


def test_arrange_state_layout() -> None:
    states = np.zeros((3, STATE_DIM), np.float32)
    states[:, 0:4] = [0.1, 0.0, 0.22, 0.0]
    a, b = state_pair(states)
    assert a.shape == b.shape == (3, 2)
    np.testing.assert_allclose(b[1], [0.22, 0.0], atol=1e-7)
    assert relation_holds("left", *state_pair(states[0]))


# ----- navigation -----


def facing(distance: float, bearing_deg: float, offset_deg: float = 0.0) -> dict[str, Any]:
    """An agent pose ``distance`` units from the origin at ``bearing_deg``, turned ``offset_deg`` off it."""
    b = math.radians(bearing_deg)
    x, y = distance * math.cos(b), distance * math.sin(b)
    return {"pos": [x, y], "yaw": math.atan2(-y, -x) + math.radians(offset_deg)}


@pytest.mark.parametrize(
    ("distance", "offset", "expected"),
    [
        (80, 0, True),  # the positives' range, straight ahead
        (70, 30, True),
        (90, -30, True),
        (40, 0, True),  # close, still above the bottom edge
        (20, 0, False),  # too close: below the view
        (150, 0, False),  # far: in the middle third
        (200, 10, False),
        (80, 60, False),  # out of view to the side
        (80, 180, False),  # behind
    ],
)
def test_success_is_target_in_lower_third(distance: float, offset: float, expected: bool) -> None:
    pose = facing(distance, 37.0, offset)
    (x, y), yaw = pose["pos"], pose["yaw"]
    assert in_lower_third(x, y, yaw, 0.0, 0.0) is expected
    assert target_distance(x, y, 0.0, 0.0) == pytest.approx(distance)


def test_view_projection_centre_and_sides() -> None:
    # A point at eye height far ahead is near the centre, a little above it (the camera looks down).
    u, v = target_view_uv(0.0, 0.0, 0.0, 1e5, 0.0, 50.0) or (math.nan, math.nan)
    assert u == pytest.approx(0.5) and 0.4 < v < 0.5
    # +y is to the agent's left at yaw 0: it projects left of centre.
    uv = target_view_uv(0.0, 0.0, 0.0, 100.0, 20.0, 12.0)
    assert uv is not None and uv[0] < 0.5
    assert target_view_uv(0.0, 0.0, 0.0, -100.0, 0.0, 12.0) is None  # behind
