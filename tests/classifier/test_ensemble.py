"""FLO ensembles (``flo ensemble``): a goal fires only where every member (or a quorum of them) fires at
its own threshold."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.client import AliveWatcher, request
from common.dataset import Dataset
from flo.launcher import Mesh, ServiceSpec
from services.actors.datagen.runner import generate
from services.classifier.checkpoint import CheckpointError, save_tensors
from services.classifier.flo import FloClassifier, FloEnsemble, load_classifier
from services.classifier.service import FLO_FILE, PRETRAINED, ClassifierConfig

ROPE = PRETRAINED / "rope" / FLO_FILE


COUNTS = {
    "train_tasks": 1,
    "val_tasks": 1,
    "test_tasks": 1,
    "positives": 10,
    "path_negatives": 4,
    "pool_negatives": 4,
    "val_pool_negatives": 4,
    "test_pool_negatives": 40,
}


@pytest.fixture(scope="module")
def rope_net() -> FloClassifier:
    """One meta-trained net: the shipped rope checkpoint's first member."""
    shipped = load_classifier(ROPE)
    return shipped.members[0] if isinstance(shipped, FloEnsemble) else shipped


@pytest.fixture(scope="module")
def rope_task(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, np.ndarray]:
    """A test task's 5 goal images, and its other positives and negatives to score (real renders)."""
    ds = Dataset.open(
        generate("rope", tmp_path_factory.mktemp("ens") / "rope", counts=COUNTS, seed=606, progress=False)
    )
    task = ds.tasks("test")[0]
    scored = np.concatenate([ds.images[task.positives[5:]], ds.images[ds.negatives(task)]])
    return ds.images[task.positives[:5]], scored


def test_an_ensemble_fires_only_where_every_member_fires_at_its_own_threshold(
    rope_net: FloClassifier, rope_task: tuple[np.ndarray, np.ndarray]
) -> None:
    # Two members that differ in their thresholds: the ensemble is their AND, whatever each one's scale.
    goal_images, images = rope_task
    adapted = rope_net.adapt(goal_images)
    p = rope_net.score(adapted, images)
    strict = dataclasses.replace(rope_net, threshold=float(np.quantile(p, 0.7)))
    loose = dataclasses.replace(rope_net, threshold=float(np.quantile(p, 0.3)))
    ensemble = FloEnsemble([loose, strict])
    combined = ensemble.score(ensemble.adapt(goal_images), images)
    fired = ensemble.reward(combined) > 0
    np.testing.assert_array_equal(fired, (p >= loose.threshold) & (p >= strict.threshold))
    assert 0 < fired.sum() < len(images)
    # above the threshold the reward is the least convinced member's: ranked as the strict member ranks
    order = np.argsort(p[fired])
    assert (np.diff(combined[fired][order]) >= -1e-6).all()


def test_a_quorum_fires_where_that_many_members_fire_and_is_kept_in_the_checkpoint(
    rope_net: FloClassifier, rope_task: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    goal_images, images = rope_task
    p = rope_net.score(rope_net.adapt(goal_images), images)
    members = [dataclasses.replace(rope_net, threshold=float(np.quantile(p, q))) for q in (0.2, 0.5, 0.8)]
    votes = sum((p >= m.threshold).astype(int) for m in members)
    for quorum in (1, 2, 3):
        ensemble = FloEnsemble(members, quorum=quorum)
        fired = ensemble.reward(ensemble.score(ensemble.adapt(goal_images), images)) > 0
        np.testing.assert_array_equal(fired, votes >= quorum)
    loaded = load_classifier(FloEnsemble(members, quorum=2).save(tmp_path / "q2.safetensors"))
    assert isinstance(loaded, FloEnsemble) and loaded.quorum == 2
    with pytest.raises(ValueError, match="quorum 4"):
        FloEnsemble(members, quorum=4)


def test_an_ensemble_checkpoint_round_trips_and_a_single_net_loads_as_before(
    rope_net: FloClassifier, rope_task: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    second = dataclasses.replace(rope_net, threshold=0.8)
    path = FloEnsemble([rope_net, second]).save(tmp_path / "ens.safetensors", sources=["a", "b"])
    loaded = load_classifier(path)
    assert isinstance(loaded, FloEnsemble)
    assert [m.threshold for m in loaded.members] == [rope_net.threshold, 0.8]
    assert loaded.meta["domain"] == "rope" and loaded.meta["sources"] == ["a", "b"]
    goal_images, images = rope_task
    np.testing.assert_allclose(
        loaded.score(loaded.adapt(goal_images), images),
        FloEnsemble([rope_net, second]).score(FloEnsemble([rope_net, second]).adapt(goal_images), images),
        rtol=1e-5,
        atol=1e-6,
    )
    single = tmp_path / "single.safetensors"
    meta = {k: v for k, v in rope_net.meta.items() if k not in ("format", "format_version")}
    save_tensors(single, rope_net.params, meta)
    assert isinstance(load_classifier(single), FloClassifier)
    other = save_tensors(tmp_path / "other.safetensors", {}, {}, kind="something-else")
    with pytest.raises(CheckpointError, match="flo-classifier' or 'flo-ensemble"):
        load_classifier(other)


def test_goal_offsets_put_every_member_on_its_own_footing_for_each_goal(
    rope_net: FloClassifier, rope_task: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    # The same net at two validation thresholds: with validation offsets the stricter one decides; with goal
    # offsets both are moved to their median on the goal's examples, so the two votes are one net's.
    goal_images, images = rope_task
    adapted = rope_net.adapt(goal_images)
    p = rope_net.score(adapted, images)
    median = float(np.median(rope_net.score(adapted, goal_images)))
    strict = dataclasses.replace(rope_net, threshold=float(np.quantile(p, 0.9)))
    ensemble = FloEnsemble([rope_net, strict], offsets="goal")
    goal = ensemble.adapt(goal_images)
    assert goal.offsets == pytest.approx([np.log(median / (1 - median))] * 2, abs=1e-4)
    combined = ensemble.score(goal, images)
    np.testing.assert_array_equal(combined >= 0.5, p >= median)
    loaded = load_classifier(ensemble.save(tmp_path / "goal.safetensors"))
    assert isinstance(loaded, FloEnsemble) and loaded.offsets == "goal"
    with pytest.raises(ValueError, match="scores only what its adapt returned"):
        ensemble.score(list(goal), images)  # parameters without their offsets
    with pytest.raises(ValueError, match="offsets 'median'"):
        FloEnsemble([rope_net, strict], offsets="median")
    # refining a goal keeps its offsets
    refined, _steps, _probs = ensemble.refine(goal, goal_images, images[:2], np.array([0, 0]), 0.5)
    assert refined.offsets == goal.offsets


def test_an_ensemble_needs_two_members_of_one_domain(rope_net: FloClassifier) -> None:
    with pytest.raises(ValueError, match="at least two"):
        FloEnsemble([rope_net])


def test_the_service_adapts_scores_and_corrects_ensemble_goals(
    router, rope_net: FloClassifier, rope_task: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    """An ensemble in the checkpoint directory is what ``flo`` goals of that domain use; feedback corrects
    every member, so a false positive of the ensemble stops firing."""
    goal_images, images = rope_task
    second = dataclasses.replace(rope_net, threshold=min(0.95, rope_net.threshold + 0.1))
    FloEnsemble([rope_net, second]).save(tmp_path / "ckpt" / "rope" / FLO_FILE)
    config = ClassifierConfig(checkpoint_dir=str(tmp_path / "ckpt"), goals_dir=str(tmp_path / "goals"))
    mesh = Mesh([ServiceSpec("classifier", config)], connect=router.listen).start()
    try:
        with zenoh.open(mesh.client_bus.to_zenoh()) as s:
            keys = mesh.client_bus.keys
            watcher = AliveWatcher(s, keys)
            assert watcher.wait_for(["classifier"], timeout=30)
            watcher.close()
            goal = request(s, keys.endpoint("classifier", "adapt"), {"domain": "rope", "images": goal_images})
            assert goal["threshold"] == 0.5
            scored = request(
                s, keys.endpoint("classifier", "score"), {"goal_id": goal["goal_id"], "images": images}
            )
            local = FloEnsemble([rope_net, second])
            np.testing.assert_allclose(
                scored["probs"], local.score(local.adapt(goal_images), images), atol=1e-5
            )
            # the image the goal likes best among those below its own examples, as a false positive
            own = request(
                s, keys.endpoint("classifier", "score"), {"goal_id": goal["goal_id"], "images": goal_images}
            )
            below = np.flatnonzero(scored["probs"] < own["probs"].min())
            fp = int(below[np.argmax(scored["probs"][below])])
            threshold = float(scored["probs"][fp]) * 0.999
            fooled = request(
                s,
                keys.endpoint("classifier", "adapt"),
                {"domain": "rope", "images": goal_images, "threshold": threshold, "name": "fooled"},
            )["goal_id"]
            reply = request(
                s,
                keys.endpoint("classifier", "feedback"),
                {"goal_id": fooled, "images": images[fp : fp + 1], "labels": np.array([0])},
            )
            assert reply["probs_after"][0] < threshold <= reply["probs_before"][0]
            info = request(s, keys.endpoint("classifier", "goals"), {})
            assert any(g["checkpoint"].endswith(f"ckpt/rope/{FLO_FILE}") for g in info["goals"])
    finally:
        mesh.close()


def test_flo_ensemble_refuses_members_of_another_domain_or_an_ensemble(tmp_path: Path, capsys) -> None:
    from flo.cli import main

    nav = str(PRETRAINED / "nav" / FLO_FILE)  # itself an ensemble: not a member
    assert main(["ensemble", "nav", "--runs", str(tmp_path), "--members", nav, nav]) == 2
    assert "expected 'flo-classifier'" in capsys.readouterr().err
    one = tmp_path / "one.safetensors"
    shipped = load_classifier(ROPE)
    net = shipped.members[0] if isinstance(shipped, FloEnsemble) else shipped
    save_tensors(
        one, net.params, {k: v for k, v in net.meta.items() if k not in ("format", "format_version")}
    )
    assert main(["ensemble", "nav", "--runs", str(tmp_path), "--members", str(one), str(one)]) == 2
    assert "rope nets, not nav" in capsys.readouterr().err
    assert main(["ensemble", "rope", "--runs", str(tmp_path), "--members", str(one), str(one)]) == 0
    made = load_classifier(tmp_path / "rope" / FLO_FILE)
    assert isinstance(made, FloEnsemble) and made.offsets == "validation"
    args = ["ensemble", "rope", "--runs", str(tmp_path), "--members", str(one), str(one), "--offsets", "goal"]
    assert main(args) == 0 and "each goal's median" in capsys.readouterr().out
    made = load_classifier(tmp_path / "rope" / FLO_FILE)
    assert isinstance(made, FloEnsemble) and made.offsets == "goal"
