"""The classifier service on a real bus: the bad-request matrix, batching, compound goals, restarts."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from common.bus import BusConfig
from common.client import AliveWatcher, ServiceError, request
from common.runtime import BAD_REQUEST, LIMIT, NOT_FOUND, UNAVAILABLE
from flo.launcher import Mesh, ServiceSpec
from services.classifier.service import ClassifierConfig

RNG = np.random.default_rng(0)


def images(n: int, value: int | None = None) -> np.ndarray:
    if value is not None:
        return np.full((n, 64, 64, 3), value, np.uint8)
    return RNG.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)


class Classifier:
    def __init__(self, router, tmp_path: Path, pretrained: bool = False) -> None:
        self.router = router
        # by default no shipped checkpoints either: the matrix checks the reply for a missing one
        self.config = ClassifierConfig(
            checkpoint_dir=str(tmp_path / "ckpt"), goals_dir=str(tmp_path / "goals"), pretrained=pretrained
        )

    def start(self) -> Mesh:
        mesh = Mesh([ServiceSpec("classifier", self.config)], connect=self.router.listen).start()
        with zenoh.open(mesh.client_bus.to_zenoh()) as s:
            watcher = AliveWatcher(s, mesh.client_bus.keys)
            assert watcher.wait_for(["classifier"], timeout=30)
            watcher.close()
        return mesh


@pytest.fixture
def classifier(router, tmp_path: Path) -> Iterator[tuple[Classifier, BusConfig, zenoh.Session]]:
    c = Classifier(router, tmp_path)
    mesh = c.start()
    with zenoh.open(mesh.client_bus.to_zenoh()) as s:
        yield c, mesh.client_bus, s
    mesh.close()


def key(bus: BusConfig, name: str) -> str:
    return bus.keys.endpoint("classifier", name)


def test_bad_request_matrix_each_followed_by_a_good_request(classifier) -> None:
    _c, bus, s = classifier
    goal = request(s, key(bus, "adapt"), {"domain": "rope", "method": "pixel", "images": images(5, 10)})
    assert goal["k"] == 5 and goal["method"] == "pixel"
    good_score = {"goal_id": goal["goal_id"], "images": images(3)}
    bad_adapts = [
        {"domain": "rope", "method": "pixel", "images": images(5).astype(np.float32)},  # wrong dtype
        {"domain": "rope", "method": "pixel", "images": np.zeros((5, 32, 32, 3), np.uint8)},  # wrong shape
        {"domain": "rope", "method": "pixel", "images": np.zeros((0, 64, 64, 3), np.uint8)},  # K = 0
        {"domain": "chess", "method": "pixel", "images": images(5)},  # unknown domain
        {"domain": "rope", "method": "magic", "images": images(5)},  # unknown method
        {"domain": "rope", "method": "pixel", "images": images(5), "steps": float("nan")},  # NaN
        {"domain": "rope", "method": "pixel", "images": images(5), "threshold": float("nan")},  # NaN
        {"domain": "rope", "method": "pixel", "images": images(65)},  # too many
        {"domain": "rope", "method": "pixel", "images": "five pictures"},
        {"domain": "rope", "method": "pixel", "images": [images(5), images(5)]},  # compound needs a threshold
    ]
    for bad in bad_adapts:
        with pytest.raises(ServiceError) as err:
            request(s, key(bus, "adapt"), bad)
        assert err.value.code == BAD_REQUEST, bad
        assert request(s, key(bus, "score"), good_score)["rewards"].shape == (3,)
    bad_scores = [
        ({"goal_id": "nope", "images": images(2)}, NOT_FOUND),
        ({"images": images(2)}, NOT_FOUND),
        ({"goal_id": goal["goal_id"], "images": images(2)[..., :2]}, BAD_REQUEST),
        ({"goal_id": goal["goal_id"], "images": images(1025, 0)}, BAD_REQUEST),  # oversized
        ({"goal_id": goal["goal_id"], "images": images(2).astype(np.int16)}, BAD_REQUEST),
        ({"goal_id": goal["goal_id"], "images": images(2), "precision": "float16"}, BAD_REQUEST),
    ]
    for bad, code in bad_scores:
        with pytest.raises(ServiceError) as err:
            request(s, key(bus, "score"), bad)
        assert err.value.code == code, bad
        assert request(s, key(bus, "score"), good_score)["rewards"].shape == (3,)
    for garbage in (
        b"\xc1\xc1",
        msgpack.packb({"v": 1, "goal_id": {"dtype": "|O", "shape": [1], "data": b"x"}}),
    ):
        first = next(iter(s.get(key(bus, "score"), payload=garbage, timeout=5)))
        reply = msgpack.unpackb(first.ok.payload.to_bytes())
        assert reply["ok"] is False and reply["error"]["code"] == BAD_REQUEST
        assert request(s, key(bus, "score"), good_score)["rewards"].shape == (3,)
    with pytest.raises(ServiceError) as err:  # no checkpoint in this test's checkpoint dir
        request(s, key(bus, "adapt"), {"domain": "rope", "method": "flo", "images": images(5)})
    assert err.value.code == UNAVAILABLE and "flo meta-train rope" in err.value.message
    with pytest.raises(ServiceError) as err:
        request(s, key(bus, "forget"), {"goal_id": "nope"})
    assert err.value.code == NOT_FOUND


def test_pixel_scores_prefer_the_goal_images(classifier) -> None:
    _c, bus, s = classifier
    goal = request(s, key(bus, "adapt"), {"domain": "nav", "method": "pixel", "images": images(5, 200)})
    reply = request(
        s,
        key(bus, "score"),
        {"goal_id": goal["goal_id"], "images": np.stack([images(1, 200)[0], images(1, 0)[0]])},
    )
    assert reply["distances"][0] == pytest.approx(0.0, abs=1e-4) and reply["distances"][1] > 10
    assert reply["rewards"][0] > reply["rewards"][1]


def test_concurrent_scores_and_goal_listing(classifier) -> None:
    _c, bus, s = classifier
    goals = [
        request(
            s,
            key(bus, "adapt"),
            {"domain": "rope", "method": "pixel", "images": images(5, v), "name": f"g{v}"},
        )["goal_id"]
        for v in (0, 255)
    ]
    results: list[np.ndarray] = []

    def client(i: int) -> None:
        with zenoh.open(bus.to_zenoh()) as cs:
            results.append(
                request(cs, key(bus, "score"), {"goal_id": goals[i % 2], "images": images(4)})["rewards"]
            )

    threads = [threading.Thread(target=client, args=(i,)) for i in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 12 and all(r.shape == (4,) for r in results)
    listed = request(s, key(bus, "goals"))["goals"]
    assert [g["name"] for g in listed] == ["g0", "g255"]
    request(s, key(bus, "forget"), {"goal_id": goals[0]})
    assert [g["goal_id"] for g in request(s, key(bus, "goals"))["goals"]] == [goals[1]]


def _compound_pixel_goal(bus: BusConfig, s: zenoh.Session) -> str:
    first, second = images(5, 50), images(5, 150)
    goal = request(
        s,
        key(bus, "adapt"),
        {"domain": "arrange", "method": "pixel", "images": [first, second], "threshold": 1.0},
    )
    assert goal["subgoals"] == 2
    return str(goal["goal_id"])


def test_compound_goal_advances_through_subgoals(classifier) -> None:
    _c, bus, s = classifier
    goal_id = _compound_pixel_goal(bus, s)

    def score(value: int, active: int) -> dict:
        return request(
            s, key(bus, "score"), {"goal_id": goal_id, "images": images(1, value), "active": active}
        )

    r = score(150, 0)  # the second subgoal is not active yet
    assert r["active"] == 0 and not r["advanced"] and r["next_active"] == 0
    r = score(50, r["next_active"])
    assert r["active"] == 0 and r["advanced"] and r["next_active"] == 1 and not r["done"]
    r = score(50, r["next_active"])  # the first no longer counts
    assert r["active"] == 1 and not r["advanced"]
    r = score(150, r["next_active"])
    assert r["active"] == 1 and r["advanced"] and r["done"] and r["next_active"] == 2
    r = score(150, r["next_active"])  # done: no more reward
    assert r["done"] and not r["advanced"] and float(r["rewards"][0]) == 0.0
    with pytest.raises(ServiceError) as err:
        score(150, 3)
    assert err.value.code == BAD_REQUEST


def test_two_episodes_scoring_one_compound_goal_advance_independently(classifier) -> None:
    _c, bus, s = classifier
    goal_id = _compound_pixel_goal(bus, s)
    position = {"a": 0, "b": 0}

    def score(episode: str, value: int) -> dict:
        r = request(
            s,
            key(bus, "score"),
            {"goal_id": goal_id, "images": images(1, value), "active": position[episode]},
        )
        position[episode] = r["next_active"]
        return r

    # Interleaved: a reaches the first subgoal while b does not; b's position stays where b left it.
    assert score("a", 50)["advanced"] and position == {"a": 1, "b": 0}
    assert not score("b", 150)["advanced"] and position == {"a": 1, "b": 0}
    r = score("b", 50)
    assert r["advanced"] and r["active"] == 0 and position == {"a": 1, "b": 1}
    assert score("a", 150)["done"] and position == {"a": 2, "b": 1}
    r = score("b", 50)  # b is on the second subgoal now; a being done does not make b done
    assert r["active"] == 1 and not r["done"] and position["b"] == 1
    # A new episode starts at 0 whatever the others did: no shared reset.
    fresh = request(s, key(bus, "score"), {"goal_id": goal_id, "images": images(1, 150)})
    assert fresh["active"] == 0 and not fresh["advanced"]


def test_goals_survive_a_restart(router, tmp_path: Path) -> None:
    c = Classifier(router, tmp_path)
    mesh = c.start()
    with zenoh.open(mesh.client_bus.to_zenoh()) as s:
        goal = request(
            s, key(mesh.client_bus, "adapt"), {"domain": "rope", "method": "pixel", "images": images(5, 80)}
        )
        before = request(
            s, key(mesh.client_bus, "score"), {"goal_id": goal["goal_id"], "images": images(2, 90)}
        )
    mesh.close()
    mesh = c.start()
    with zenoh.open(mesh.client_bus.to_zenoh()) as s:
        after = request(
            s, key(mesh.client_bus, "score"), {"goal_id": goal["goal_id"], "images": images(2, 90)}
        )
        assert [g["goal_id"] for g in request(s, key(mesh.client_bus, "goals"))["goals"]] == [goal["goal_id"]]
    mesh.close()
    np.testing.assert_allclose(after["distances"], before["distances"])


@pytest.mark.parametrize("cap", [{"max_goals": 2}, {"max_goal_mb": 0.15}])
def test_a_flood_of_adapts_stops_at_the_cap_and_every_held_goal_stays(router, tmp_path: Path, cap) -> None:
    c = Classifier(router, tmp_path)
    c.config = dataclasses.replace(c.config, **cap)  # 0.15 MB: two 5-image goals of 60 KB
    mesh = c.start()
    try:
        with zenoh.open(mesh.client_bus.to_zenoh()) as s:

            def adapt(value: int) -> dict:  # a new goal each: ids come from the images
                return {"domain": "rope", "method": "pixel", "images": images(5, value)}

            held = [request(s, key(mesh.client_bus, "adapt"), adapt(v))["goal_id"] for v in (80, 81)]
            for v in range(90, 95):
                with pytest.raises(ServiceError) as err:
                    request(s, key(mesh.client_bus, "adapt"), adapt(v))
                assert err.value.code == LIMIT and "forget" in str(err.value)
            assert len(list((tmp_path / "goals").glob("*.npz"))) == 2  # nothing more written
            for goal_id in held:  # the goals held are untouched
                request(s, key(mesh.client_bus, "score"), {"goal_id": goal_id, "images": images(1, 80)})
            request(s, key(mesh.client_bus, "forget"), {"goal_id": held[0]})
            request(s, key(mesh.client_bus, "adapt"), adapt(90))  # room again
    finally:
        mesh.close()


def test_a_trained_checkpoint_comes_before_the_shipped_one(tmp_path: Path, monkeypatch) -> None:
    from services.classifier import service

    shipped, trained = tmp_path / "shipped", tmp_path / "runs"
    for base, domains in ((shipped, ("rope", "nav")), (trained, ("nav",))):
        for d in domains:
            (base / d).mkdir(parents=True)
            (base / d / "flo.safetensors").write_bytes(b"")
    monkeypatch.setattr(service, "PRETRAINED", shipped)
    assert service.checkpoint_path(trained, "nav", "flo") == trained / "nav" / "flo.safetensors"
    assert service.checkpoint_path(trained, "rope", "flo") == shipped / "rope" / "flo.safetensors"
    assert service.checkpoint_path(trained, "rope", "flo", pretrained=False) is None
    assert service.checkpoint_path(trained, "arrange", "flo") is None
    assert service.checkpoint_path(trained, "rope", "ae") is None


def test_bulk_score_requests_are_scored_beside_small_ones(classifier) -> None:
    _c, bus, s = classifier
    goal = request(s, key(bus, "adapt"), {"domain": "rope", "method": "pixel", "images": images(5, 80)})[
        "goal_id"
    ]
    bulk, small = images(200, 80), images(2, 90)
    results: dict[str, dict] = {}

    def ask(name: str, imgs: np.ndarray) -> None:
        results[name] = request(s, key(bus, "score"), {"goal_id": goal, "images": imgs})

    threads = [threading.Thread(target=ask, args=a) for a in (("bulk", bulk), ("small", small))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    near, far = results["bulk"]["distances"], results["small"]["distances"]
    assert near.shape == (200,) and far.shape == (2,)
    assert np.allclose(near, near[0]) and (far > near.max()).all()  # the goal's own image scores nearest
    with pytest.raises(ServiceError) as err:  # an error on the bulk worker is still a reply
        request(s, key(bus, "score"), {"goal_id": "nope", "images": bulk})
    assert err.value.code == NOT_FOUND


def test_bfloat16_scores_stay_close_to_float32_and_leave_distances_exact(router, tmp_path: Path) -> None:
    """The planner's candidates may be scored in bfloat16 (a shipped FLO net); pixel goals ignore it."""
    mesh = Classifier(router, tmp_path, pretrained=True).start()
    bus, shown = mesh.client_bus, images(40)
    try:
        with zenoh.open(bus.to_zenoh()) as s:
            for method, field in (("flo", "probs"), ("pixel", "distances")):
                adapt = {"domain": "arrange", "method": method, "images": images(5)}
                goal_id = request(s, key(bus, "adapt"), adapt)["goal_id"]
                exact, fast = (
                    request(s, key(bus, "score"), {"goal_id": goal_id, "images": shown, "precision": p})
                    for p in ("float32", "bfloat16")
                )
                gap = np.abs(exact[field] - fast[field]).max()
                if method == "flo":
                    assert 0 < gap < 0.02 and fast[field].dtype == np.float32
                else:
                    assert gap == 0
    finally:
        mesh.close()
