"""Feedback on a goal (``flo/classifier/feedback``): a fooled FLO goal corrected by one labelled image."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.client import AliveWatcher, ServiceError, request
from common.dataset import Dataset
from common.runtime import BAD_REQUEST, NOT_FOUND
from flo.launcher import Mesh, ServiceSpec
from services.actors.datagen.runner import generate
from services.classifier.service import ClassifierConfig

COUNTS = {
    "train_tasks": 1,
    "val_tasks": 1,
    "test_tasks": 2,
    "positives": 12,
    "path_negatives": 4,
    "pool_negatives": 4,
    "val_pool_negatives": 4,
    "test_pool_negatives": 30,
}


@pytest.fixture(scope="module")
def rope(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    out = tmp_path_factory.mktemp("feedback") / "rope"
    return Dataset.open(generate("rope", out, counts=COUNTS, seed=505, progress=False))


def _start(router, tmp_path: Path) -> Mesh:
    config = ClassifierConfig(checkpoint_dir=str(tmp_path / "none"), goals_dir=str(tmp_path / "goals"))
    mesh = Mesh([ServiceSpec("classifier", config)], connect=router.listen).start()
    with zenoh.open(mesh.client_bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, mesh.client_bus.keys)
        assert watcher.wait_for(["classifier"], timeout=30)
        watcher.close()
    return mesh


def test_feedback_makes_a_fooled_goal_reject_its_false_positive(
    router, rope: Dataset, tmp_path: Path
) -> None:
    task = rope.tasks("test")[0]
    examples, held_out = rope.images[task.positives[:5]], rope.images[task.positives[5:]]
    negatives = rope.images[rope.negatives(task)]
    mesh = _start(router, tmp_path)
    try:
        with zenoh.open(mesh.client_bus.to_zenoh()) as s:
            keys = mesh.client_bus.keys
            probe = request(s, keys.endpoint("classifier", "adapt"), {"domain": "rope", "images": examples})
            score = request(
                s, keys.endpoint("classifier", "score"), {"goal_id": probe["goal_id"], "images": negatives}
            )
            p_pos = request(
                s, keys.endpoint("classifier", "score"), {"goal_id": probe["goal_id"], "images": examples}
            )
            # The false positive: the negative the goal likes best among those below its examples; a goal whose
            # threshold sits just under it is fooled by it and still fires on every example.
            below = np.where(score["probs"] < p_pos["probs"].min())[0]
            fp = int(below[np.argmax(score["probs"][below])])
            threshold = float(score["probs"][fp]) * 0.999
            goal = request(
                s,
                keys.endpoint("classifier", "adapt"),
                {"domain": "rope", "images": examples, "threshold": threshold, "name": "fooled"},
            )["goal_id"]
            fooled = negatives[fp : fp + 1]

            def probs(images: np.ndarray) -> tuple[np.ndarray, int]:
                reply = request(s, keys.endpoint("classifier", "score"), {"goal_id": goal, "images": images})
                return reply["probs"], reply["version"]

            assert probs(fooled)[0][0] >= threshold  # fooled
            held_before = np.mean(probs(held_out)[0] >= threshold)
            reply = request(
                s,
                keys.endpoint("classifier", "feedback"),
                {"goal_id": goal, "images": fooled, "labels": [0]},
            )
            assert reply["version"] == 2 and reply["settled"], reply
            assert reply["probs_before"][0] >= threshold > reply["probs_after"][0]
            after, version = probs(fooled)
            assert after[0] < threshold and version == 2
            assert (probs(examples)[0] >= threshold).all()  # still fires on its examples ...
            assert (
                np.mean(probs(held_out)[0] >= threshold) >= held_before - 0.25
            )  # ... and on most other positives
            (info,) = [
                g for g in request(s, keys.endpoint("classifier", "goals"))["goals"] if g["goal_id"] == goal
            ]
            assert info["version"] == 2 and info["feedback"] == 1

            for bad in (
                {"goal_id": goal, "images": fooled, "labels": [0, 1]},
                {"goal_id": goal, "images": fooled, "labels": [2]},
                {"goal_id": goal, "images": fooled, "labels": "no"},
                {"goal_id": goal, "images": fooled[:, :32], "labels": [0]},
                {"goal_id": goal, "images": fooled, "labels": [0], "subgoal": 3},
                {"goal_id": goal, "labels": [0]},
            ):
                with pytest.raises(ServiceError) as err:
                    request(s, keys.endpoint("classifier", "feedback"), bad)
                assert err.value.code == BAD_REQUEST, bad
            pixel = request(
                s,
                keys.endpoint("classifier", "adapt"),
                {"domain": "rope", "method": "pixel", "images": examples},
            )
            with pytest.raises(ServiceError) as err:
                request(
                    s,
                    keys.endpoint("classifier", "feedback"),
                    {"goal_id": pixel["goal_id"], "images": fooled, "labels": [0]},
                )
            assert err.value.code == BAD_REQUEST
            with pytest.raises(ServiceError) as err:
                request(
                    s,
                    keys.endpoint("classifier", "feedback"),
                    {"goal_id": "nope", "images": fooled, "labels": [0]},
                )
            assert err.value.code == NOT_FOUND
            assert probs(fooled)[0][0] < threshold  # still serving, the correction kept
    finally:
        mesh.close()
    # A restarted classifier re-adapts the goal with its feedback.
    mesh = _start(router, tmp_path)
    try:
        with zenoh.open(mesh.client_bus.to_zenoh()) as s:
            reply = request(
                s, mesh.client_bus.keys.endpoint("classifier", "score"), {"goal_id": goal, "images": fooled}
            )
            assert reply["probs"][0] < threshold and reply["version"] == 2
    finally:
        mesh.close()


def test_one_classifier_scores_and_adapts_from_several_threads_at_once() -> None:
    """The service's loop, adapter and bulk worker share one FloClassifier: each must compute with its own
    goal's parameters (functional_call swaps parameters into the module while it runs)."""
    import threading

    from services.classifier.flo import load_classifier
    from services.classifier.service import PRETRAINED

    clf = load_classifier(PRETRAINED / "rope" / "flo.safetensors")
    rng = np.random.default_rng(9)
    goals = [clf.adapt(rng.integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)) for _ in range(2)]
    images = rng.integers(0, 256, (96, 64, 64, 3), dtype=np.uint8)
    alone = [clf.score(goal, images) for goal in goals]
    results: list[list[np.ndarray]] = [[], []]

    def work(i: int) -> None:
        for _ in range(15):
            results[i].append(clf.score(goals[i], images))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(2):
        for got in results[i]:
            np.testing.assert_allclose(got, alone[i], rtol=1e-5, atol=1e-6)


def test_a_correction_with_many_labels_keeps_the_goal_on_its_held_out_positives(rope: Dataset) -> None:
    # What a learner's queries send: dozens of labels at once, most of them images the goal should reject.
    from services.classifier.service import load_flo

    _path, clf = load_flo("rope", None)
    task = rope.tasks("test")[0]
    examples, positives = rope.images[task.positives[:5]], rope.images[task.positives[5:]]
    negatives = rope.images[rope.negatives(task)]
    goal = clf.adapt(examples)
    labelled = np.concatenate([negatives[:20], positives[:3]])
    labels = np.array([0] * 20 + [1] * 3)
    refined, steps, _probs = clf.refine(goal, examples, labelled, labels, clf.threshold)
    assert 0 <= steps <= 200

    def fired(params: object, images: np.ndarray) -> np.ndarray:
        return clf.score(params, images) >= clf.threshold

    assert fired(refined, examples).all()
    assert fired(refined, positives[3:]).mean() >= fired(goal, positives[3:]).mean() - 0.25
    assert fired(refined, negatives[20:]).mean() <= fired(goal, negatives[20:]).mean() + 0.1


def test_a_margin_pushes_what_was_labelled_wrong_that_far_below_the_threshold(rope: Dataset) -> None:
    from services.classifier.flo import _logit
    from services.classifier.service import load_flo

    _path, clf = load_flo("rope", None)
    task = rope.tasks("test")[0]
    examples = rope.images[task.positives[:5]]
    goal = clf.adapt(examples)
    # the negatives this goal likes best: the ones an optimiser would have found
    negatives = rope.images[rope.negatives(task)]
    wrong = negatives[np.argsort(-clf.score(goal, negatives))[:4]]
    labels = np.zeros(len(wrong), np.int64)
    _plain, _steps, p_plain = clf.refine(goal, examples, wrong, labels, clf.threshold)
    _far, _steps, p_far = clf.refine(goal, examples, wrong, labels, clf.threshold, margin=2.0)
    assert (p_far[:5] >= clf.threshold).all()  # the goal's own examples still fire
    assert (_logit(p_far[5:]) < _logit(clf.threshold) - 2.0).all()
    assert _logit(p_far[5:]).max() < _logit(p_plain[5:]).max()


def test_a_whole_net_domain_that_does_not_exist_stops_the_service_at_start(tmp_path: Path) -> None:
    """A misspelt domain in ``feedback_whole_net`` would otherwise leave that domain's corrections head-only
    without a word."""
    import threading

    from services.classifier.service import ClassifierService

    config = ClassifierConfig(
        checkpoint_dir=str(tmp_path / "none"),
        goals_dir=str(tmp_path / "goals"),
        feedback_whole_net="rope,arange",
    )
    service = ClassifierService(None, config, threading.Event())  # the check comes before any bus use
    with pytest.raises(ValueError, match="arange"):
        service.setup()
