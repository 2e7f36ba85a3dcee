"""``flo eval arrange``: each method's threshold as the classifier service holds it, and flo-queried's answers and corrections."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh

from common.client import AliveWatcher, request
from common.dataset import Dataset, Task
from flo.launcher import Mesh, ServiceSpec
from services.actors.datagen.runner import generate
from services.classifier.flo import FloClassifier
from services.classifier.service import FLO_FILE, PRETRAINED, ClassifierConfig
from services.planner.evaluate import ArrangeEval, _adapt, _goal_images, fault_figure

# one held-out pair, two relations; 16 success images a task: the 5 shots and the 10 that calibrate
COUNTS = {"train_tasks": 1, "val_tasks": 1, "test_tasks": 2, "test_pairs": 1, "relations_per_pair": 2}
COUNTS |= {"positives": 16, "negatives": 10}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    out = tmp_path_factory.mktemp("arrange")
    return Dataset.open(generate("arrange", out / "data", counts=COUNTS, seed=31, progress=False))


def _threshold(session: zenoh.Session, keys, goal_id: str) -> float:
    goals = request(session, keys.endpoint("classifier", "goals"), {})["goals"]
    return float(next(g for g in goals if g["goal_id"] == goal_id)["threshold"])


@pytest.mark.parametrize(("rule", "fires"), [("checkpoint", 0.5), ("calibrated", 0.5), ("calibrated", 0.8)])
def test_flo_goals_fire_at_the_checkpoint_threshold_or_at_the_held_out_positives_median(
    router, dataset: Dataset, tmp_path: Path, rule: str, fires: float
) -> None:
    """``--flo-threshold calibrated`` fires on ``--calibration-fires`` of the held-out positives (0.5: at
    their median p)."""
    clf = FloClassifier.from_checkpoint(PRETRAINED / "arrange" / FLO_FILE)
    task = dataset.tasks("test")[0]
    shots, held_out = _goal_images(dataset, task, seed=0)
    assert len(shots) == 5 and len(held_out) == 10
    held_out_p = clf.score(clf.adapt(shots), held_out)
    expected = clf.threshold if rule == "checkpoint" else float(np.quantile(held_out_p, 1.0 - fires))
    if fires == 0.5:
        assert rule == "checkpoint" or expected == pytest.approx(float(np.median(held_out_p)))
    config = ClassifierConfig(checkpoint_dir=str(tmp_path / "none"), goals_dir=str(tmp_path / "goals"))
    spec = ArrangeEval(data=dataset.path, out=tmp_path / "eval", flo_threshold=rule, calibration_fires=fires)
    with (
        Mesh([ServiceSpec("classifier", config)], connect=router.listen) as mesh,
        zenoh.open(mesh.client_bus.to_zenoh()) as s,
    ):
        keys = mesh.client_bus.keys
        watcher = AliveWatcher(s, keys)
        assert watcher.wait_for(["classifier"], timeout=30)
        watcher.close()
        goal_id = _adapt(s, keys, dataset, [task], "flo", spec, "test")
        assert goal_id is not None
        assert _threshold(s, keys, goal_id) == pytest.approx(expected, abs=1e-4)
        # the calibration goal is forgotten: only the goal the episode uses is left
        goals = request(s, keys.endpoint("classifier", "goals"), {})["goals"]
        assert [g["goal_id"] for g in goals] == [goal_id]


def test_the_driver_answers_a_waiting_firing_with_the_truth_of_its_frame_once(
    router, dataset: Dataset, tmp_path: Path
) -> None:
    """``flo-queried``: a goal taught on a test task's start fires there, where the relation does not hold;
    the driver labels the frame the job waits on as wrong, once, and the episode does not act on it."""
    from services.actors.service import ActorConfig
    from services.planner.evaluate import _answer, scene
    from services.planner.service import PlannerConfig

    specs = [
        ServiceSpec(
            "classifier",
            ClassifierConfig(checkpoint_dir=str(tmp_path / "none"), goals_dir=str(tmp_path / "goals")),
        ),
        ServiceSpec("actors", ActorConfig(domain="arrange", stream=False), instance="a1"),
        ServiceSpec("planner", PlannerConfig(model_dir=str(tmp_path / "none"), runs_dir=str(tmp_path / "p"))),
    ]
    tasks = dataset.tasks("test")
    episode = scene(dataset, tasks, tasks[0], "single", seed=0)
    with Mesh(specs, connect=router.listen) as mesh, zenoh.open(mesh.client_bus.to_zenoh()) as s:
        keys = mesh.client_bus.keys
        watcher = AliveWatcher(s, keys)
        assert watcher.wait_for(["classifier", "actors", "planner"], timeout=60)
        watcher.close()
        evaluate = {"domain": "arrange", "actions": np.zeros((1, 1, 4), np.float32), "init": episode["init"]}
        start = request(s, keys.endpoint("actors", "evaluate"), evaluate, timeout=60)["images"][0, 0]
        adapt = {"domain": "arrange", "method": "flo", "images": np.stack([start] * 5)}
        goal_id = request(s, keys.endpoint("classifier", "adapt"), adapt, timeout=60)["goal_id"]
        job = {
            "domain": "arrange",
            "algorithm": "mpc",
            "model": "sim",
            "task": {"init": episode["init"], "goal": episode["goals"]},
            "reward": {"method": "flo", "goal_id": goal_id},
            # settle 0: the start's firing would end the episode, so it waits for its verdict
            "budget": {
                "iterations": 1,
                "population": 8,
                "elites": 2,
                "horizon": 1,
                "steps": 1,
                "confirm": 1,
                "settle": 0,
            },
        }
        job_id = request(s, keys.endpoint("planner", "jobs"), job)["job_id"]
        answered: dict[tuple[int, int], dict[str, object]] = {}
        said: list[str] = []
        deadline = time.monotonic() + 120
        while (status := request(s, keys.endpoint("planner", "status"), {"job_id": job_id}))[
            "state"
        ] == "running":
            assert time.monotonic() < deadline, status["progress"]
            if "awaiting" in status["progress"]:
                _answer(s, keys, goal_id, status["progress"], answered, said.append)
                _answer(s, keys, goal_id, status["progress"], answered, said.append)  # the same firing: no-op
            time.sleep(0.1)
        assert list(answered) == [(0, 0)] and not said
        # the goal's own examples are this very frame, so no correction puts both on their side
        assert answered[(0, 0)]["label"] == 0 and answered[(0, 0)]["settled"] is False
        assert answered[(0, 0)]["p_after"] < answered[(0, 0)]["p_before"]
        goals = request(s, keys.endpoint("classifier", "goals"), {})["goals"]
        assert next(g for g in goals if g["goal_id"] == goal_id)["version"] == 2  # one label, one version
        result = status["result"]
        assert result["confirmations"] == [{"step": 0, "subgoal": 0, "verdict": "rejected", "holds": False}]
        assert result["fired"][0] is False and result["steps"] == 1


def test_the_table_counts_labels_and_the_wrong_share_of_each_confirmation() -> None:
    from services.planner.evaluate import format_table, summarise

    def record(*holds: bool) -> dict[str, object]:
        asked = [{"step": i, "subgoal": 0, "verdict": "x", "holds": h} for i, h in enumerate(holds)]
        outcome = {"state": "done", "success": bool(holds) and holds[-1], "fault": None, "start_fires": False}
        return outcome | {"plan_seconds": 1.0, "confirmations": asked}

    tasks = [Task(f"t{i}", "test", f"t{i}", np.zeros(0, int), np.zeros(0, int)) for i in range(3)]
    runs = {
        "t0/single/flo-queried": record(False, True),
        "t1/single/flo-queried": record(False, False, False),
        "t2/single/flo-queried": record(),
    }
    spec = ArrangeEval(data=Path("x"), out=Path("y"), methods=("flo-queried",), settings=("single",))
    row = summarise(runs, tasks, spec)["settings"]["single"]["flo-queried"]
    assert row["labels"] == pytest.approx(5 / 3)
    assert row["false_by_confirmation"] == [[2, 2], [2, 1], [1, 1]]
    assert "- single, flo-queried: 2/2, 1/2, 1/1" in format_table(summarise(runs, tasks, spec))
    assert row["lookalikes"] is None  # written before look-alikes were judged: not counted as none
    for i, name in enumerate(runs):
        runs[name] |= {"success": False, "fault": "classifier", "lookalike": i < 2}
    assert summarise(runs, tasks, spec)["settings"]["single"]["flo-queried"]["lookalikes"] == 2
    assert "| single | flo-queried | 0 % | 3/3 | 3 | 2 | 0 |" in format_table(summarise(runs, tasks, spec))


def test_a_whole_net_correction_rejects_an_arrangement_false_positive_and_keeps_the_examples(
    dataset: Dataset,
) -> None:
    """What ``feedback_whole_net`` buys arrangement goals (``scripts/arrange_feedback_check.py`` measures
    it on the test tasks): every layer moves, the false positive falls under the threshold and the goal's
    examples stay above it."""
    clf = FloClassifier.from_checkpoint(PRETRAINED / "arrange" / FLO_FILE)
    task, other = dataset.tasks("test")
    shots, _held_out = _goal_images(dataset, task, seed=0)
    adapted = clf.adapt(shots)
    negatives = dataset.images[other.positives]  # the same pair in the other relation
    p_neg = clf.score(adapted, negatives)
    fooling = int(np.argmax(p_neg))
    threshold = float(p_neg[fooling]) * 0.999  # the negative fires
    image = negatives[fooling : fooling + 1]
    refined, _steps, probs = clf.refine(adapted, shots, image, np.array([0]), threshold, whole_net=True)
    assert (probs[:-1] >= threshold).all() and probs[-1] < threshold
    assert probs == pytest.approx(clf.score(refined, np.concatenate([shots, image])), abs=1e-4)
    conv = next(k for k in adapted if not k.startswith("head."))
    assert not torch.equal(refined[conv], adapted[conv])


def test_the_false_firings_figure_draws_every_one(tmp_path: Path) -> None:
    frame = np.zeros((64, 64, 3), np.uint8)
    faults = {
        "single": [{"name": "t0/single/flo", "goal": frame, "frame": frame}],
        "distractors": [{"name": f"t{i}/distractors/flo", "goal": frame, "frame": frame} for i in range(5)],
    }
    fault_figure(faults, tmp_path / "all.png")
    fault_figure({"single": faults["single"]}, tmp_path / "one.png")
    from PIL import Image

    rows = Image.open(tmp_path / "all.png").height / Image.open(tmp_path / "one.png").height
    assert 2.5 < rows < 3.5  # one row for single, two for the five of distractors


def test_an_episode_replays_from_its_actions_and_its_scene_can_be_taken_apart(
    dataset: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``scripts/arrange_false_firing_ablation.py``: the pushes an evaluation records bring the simulator back
    to the episode's state, and taking an object off or the arm away leaves the scene as it was."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2] / "scripts"))
    import arrange_false_firing_ablation as ablation

    from services.actors.envs.arrange import ArrangeEnv
    from services.planner.evaluate import scene

    tests = dataset.tasks("test")
    task = tests[0]
    assert task.goal is not None
    episode = scene(dataset, tests, task, "distractors", 0)
    actions = np.random.default_rng(0).uniform(-1, 1, (4, 4))
    env = ArrangeEnv(distractor_prob=0.0)
    try:
        env.reset(options={"init": episode["init"], "goal": task.goal})
        for action in actions:
            *_rest, info = env.step(action.astype(np.float32))
        pushed = info["state"]
        replayed = ablation.replay(env, episode, task.goal, actions)
        np.testing.assert_allclose(replayed, pushed, atol=1e-6)
        frame = env.render()
        distractor = episode["init"]["objects"][2]["id"]
        assert not np.array_equal(ablation.without(env, [distractor]), frame)
        assert not np.array_equal(ablation.arm_away(env), frame)
        np.testing.assert_array_equal(env.render(), frame)  # put back as it was
        np.testing.assert_allclose(env.state(), pushed, atol=1e-9)
    finally:
        env.close()
