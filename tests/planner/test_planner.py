"""The planner over a real bus: MPC episodes on arrangement actors (MuJoCo), goals from the classifier."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from common.bus import BusConfig
from common.client import AliveWatcher, ServiceError, request
from common.domains.arrange import relation_holds
from common.runtime import BAD_REQUEST
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig
from services.classifier.service import ClassifierConfig
from services.planner.mpc import LAST_WEIGHT, MpcSettings, PushCem, probability_cost
from services.planner.service import PlannerConfig

# a left of b is one short push away: a sits 0.13 m left of b and 0.07 m too far behind it (28 degrees off)
EASY = {
    "init": {
        "objects": [
            {"id": "red_cube", "pos": [-0.06, 0.05], "yaw": 0.0},
            {"id": "blue_disc", "pos": [0.07, -0.02], "yaw": 0.0},
        ],
        "pusher": [0.0, -0.2, 0.09],
    },
    "goal": {"relation": "left", "a": "red_cube", "b": "blue_disc"},
}
SIM_BUDGET = {"iterations": 3, "population": 100, "elites": 8, "horizon": 1, "steps": 4}


@pytest.fixture
def mesh(router: Any, tmp_path: Path) -> Iterator[tuple[Mesh, BusConfig, zenoh.Session]]:
    specs = [
        ServiceSpec(
            "classifier", ClassifierConfig(checkpoint_dir=str(tmp_path / "c"), goals_dir=str(tmp_path / "g"))
        ),
        ServiceSpec("actors", ActorConfig(domain="arrange", stream=False), instance="a1"),
        ServiceSpec("planner", PlannerConfig(model_dir=str(tmp_path / "none"), runs_dir=str(tmp_path / "p"))),
    ]
    with Mesh(specs, connect=router.listen) as m, zenoh.open(m.client_bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, m.client_bus.keys)
        assert watcher.wait_for(["classifier", "actors", "planner"], timeout=60)
        watcher.close()
        yield m, m.client_bus, s


def _run(s: zenoh.Session, bus: BusConfig, job: dict[str, Any], timeout: float = 180) -> dict[str, Any]:
    job_id = request(s, bus.keys.endpoint("planner", "jobs"), job)["job_id"]
    deadline = time.monotonic() + timeout
    while (status := request(s, bus.keys.endpoint("planner", "status"), {"job_id": job_id}))[
        "state"
    ] == "running":
        assert time.monotonic() < deadline, f"job still running: {status['progress']}"
        time.sleep(0.2)
    return status


def _sim_job(
    task: dict[str, Any], reward: dict[str, Any], budget: dict[str, int], **more: Any
) -> dict[str, Any]:
    """An MPC job planning with the simulator as its model."""
    return {
        "domain": "arrange",
        "algorithm": "mpc",
        "model": "sim",
        "task": task,
        "reward": reward,
        "budget": budget,
        **more,
    }


def _start_frame(s: zenoh.Session, bus: BusConfig) -> np.ndarray:
    """What the camera sees of ``EASY``'s start scene."""
    message = {"domain": "arrange", "actions": np.zeros((1, 1, 4), np.float32), "init": EASY["init"]}
    return request(s, bus.keys.endpoint("actors", "evaluate"), message, timeout=60)["images"][0, 0]


def test_costs_weight_the_last_frame_and_cem_refits_to_the_cheapest() -> None:
    probs = np.array([[0.9, 0.1], [0.1, 0.9]])
    cost = probability_cost(probs)
    assert cost[1] < cost[0]  # ending at the goal beats passing it
    assert cost[0] == pytest.approx((-math.log(0.9 + 1e-5) - LAST_WEIGHT * math.log(0.1 + 1e-5)) / 2)
    settings = MpcSettings(iterations=1, population=50, elites=5, horizon=2)
    cem = PushCem(settings, np.random.default_rng(0), warm_start=np.full((2, 4), 0.5))
    actions = cem.sample()
    assert actions.shape == (50, 2, 4) and np.all(np.abs(actions) <= 1)
    assert np.allclose(actions[0], 0.5)  # the previous plan's tail is a candidate
    costs = np.linalg.norm(actions - 0.3, axis=(1, 2))
    cem.refit(actions, costs)
    assert np.linalg.norm(cem.mean - 0.3) < np.linalg.norm(actions.mean(axis=0) - 0.3)
    assert cem.best_cost == pytest.approx(costs.min())


def test_aimed_candidates_move_objects_that_random_ones_mostly_miss() -> None:
    """``MpcSettings.aimed``: candidates aimed at the objects a real frame shows (MuJoCo) take the places
    after the warm start, and their pushes move an object far more often than CEM's Gaussian ones."""
    from services.actors.envs.arrange import ArrangeEnv
    from services.planner.episode import aimed_candidates

    env = ArrangeEnv()
    try:
        frame, info = env.reset(seed=4, options={"init": EASY["init"]})
        rng = np.random.default_rng(0)
        settings = MpcSettings(population=60, aimed_percent=50, horizon=1)
        proposals = aimed_candidates(frame, settings.aimed, settings.horizon, rng)
        assert proposals is not None and proposals.shape == (30, 1, 4)
        cem = PushCem(settings, rng, warm_start=np.zeros((1, 4)), proposals=proposals)
        population = cem.sample()
        np.testing.assert_array_equal(population[1:31], proposals.astype(np.float32))

        def moved(action: np.ndarray) -> bool:
            env.reset(seed=4, options={"init": EASY["init"]})
            _, _, _, _, after = env.step(action)
            return bool(np.abs(after["state"][:4] - info["state"][:4]).max() > 0.005)

        aimed = np.mean([moved(a[0]) for a in population[1:31]])
        drawn = np.mean([moved(a[0]) for a in population[31:]])
    finally:
        env.close()
    assert aimed >= 0.7 and aimed > drawn + 0.3, (aimed, drawn)


def test_a_population_in_overlapping_parts_gives_the_plan_of_one_part() -> None:
    """Each part is scored on a worker thread while the next is rolled out; the plan is the same."""
    import threading

    from services.planner.episode import Scored, plan_pushes

    settings = MpcSettings(iterations=3, population=50, elites=5, horizon=2)
    target = np.array([0.4, -0.2, 0.1, 0.3])
    scorers: set[str] = set()

    def rollout(actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # a frame per push whose pixels encode the action, and the distance of the action to the target
        frames = np.broadcast_to(
            ((actions + 1) * 100).astype(np.uint8)[..., None, None, :3], (*actions.shape[:2], 4, 4, 3)
        )
        return np.ascontiguousarray(frames), np.linalg.norm(actions - target, axis=2)

    def score(frames: np.ndarray, distances: np.ndarray | None) -> Scored:
        scorers.add(threading.current_thread().name)
        assert distances is not None and len(frames) == distances.size
        return Scored(distances.reshape(-1), is_probability=False, seconds=0.01)

    plans = [plan_pushes(settings, np.random.default_rng(3), rollout, score, parts=k) for k in (1, 4)]
    np.testing.assert_array_equal(plans[0].actions, plans[1].actions)
    np.testing.assert_array_equal(plans[0].predicted, plans[1].predicted)
    assert plans[0].cost == plans[1].cost
    assert all(name.startswith("plan-score") for name in scorers)


def test_mpc_with_the_simulator_solves_an_easy_task(mesh: tuple[Mesh, BusConfig, zenoh.Session]) -> None:
    _m, bus, s = mesh
    a, b = (np.array(o["pos"]) for o in EASY["init"]["objects"])
    assert not relation_holds("left", a, b)
    status = _run(s, bus, _sim_job(EASY, {"method": "oracle"}, SIM_BUDGET, name="easy"))
    assert status["state"] == "done", status.get("error")
    result = status["result"]
    assert result["success"] and result["goals_hold"] == [True], result["final_distances"]
    assert result["fault"] is None and 1 <= result["steps"] <= SIM_BUDGET["steps"]
    # settle (1 by default): the push after the first firing is planned too, and a second firing ends it
    fired = result["fired"]
    assert fired == [False] * (len(fired) - 2) + [True, True], fired
    assert result["frames"].shape == (result["steps"] + 1, 64, 64, 3)
    assert status["progress"]["step"] == result["steps"]


def test_a_cascade_moves_from_its_first_subgoal_to_its_second(
    mesh: tuple[Mesh, BusConfig, zenoh.Session],
) -> None:
    """A compound pixel goal whose first subgoal is the start frame itself (it fires there) and whose second
    is the goal frame: the planner moves on to the second and reports it as the active subgoal."""
    _m, bus, s = mesh
    start = _start_frame(s, bus)
    other = np.ascontiguousarray(np.flip(start, axis=1))  # anything far from the start
    goal = request(
        s,
        bus.keys.endpoint("classifier", "adapt"),
        {
            "domain": "arrange",
            "method": "pixel",
            "images": [np.stack([start] * 5), np.stack([other] * 5)],
            "threshold": 1e-3,
        },
        timeout=60,
    )
    assert goal["subgoals"] == 2
    single = request(
        s,
        bus.keys.endpoint("classifier", "adapt"),
        {"domain": "arrange", "method": "pixel", "images": np.stack([start] * 5), "threshold": 1e-3},
        timeout=60,
    )
    budget = {"iterations": 1, "population": 8, "elites": 2, "horizon": 1, "steps": 3}
    reward = {"method": "pixel", "goal_id": single["goal_id"]}
    # a single goal has no cascade to advance: its firing at the start ends the episode there with
    # stop_on_goal (the default) and settle 0; without, the planner plans on, and only the final frame's
    # firing counts. This goal fires on the exact start frame alone, and every push moves the arm, so nothing
    # fires after it: with settle 1 (the default) the push after the firing ends its run, and planning goes on.
    stopped = _run(s, bus, _sim_job(EASY, reward, budget | {"stop_on_goal": 1, "settle": 0}))["result"]
    assert stopped["steps"] == 0 and stopped["classifier_done"]
    assert stopped["false_positive"] and stopped["fault"] == "classifier"
    settling = _run(s, bus, _sim_job(EASY, reward, budget | {"stop_on_goal": 1}))["result"]
    assert settling["steps"] == 3 and settling["fired"] == [True, False, False, False]
    planned_on = _run(s, bus, _sim_job(EASY, reward, budget | {"stop_on_goal": 0}))["result"]
    assert planned_on["steps"] == 3 and planned_on["fired"] == [True, False, False, False]
    assert not planned_on["classifier_done"] and not planned_on["false_positive"]
    assert planned_on["fault"] == "planner"
    task = {"init": EASY["init"], "goal": [EASY["goal"], EASY["goal"]]}
    budget = {"iterations": 1, "population": 8, "elites": 2, "horizon": 1, "steps": 1}
    status = _run(s, bus, _sim_job(task, {"method": "pixel", "goal_id": goal["goal_id"]}, budget))
    assert status["state"] == "done", status.get("error")
    result = status["result"]
    assert result["active"][:2] == [0, 1] and result["fired"][0]
    assert status["progress"]["active"] == 1 and status["progress"]["subgoals"] == 2


def test_a_firing_waits_for_its_verdict_and_a_rejection_plans_on_against_the_corrected_goal(
    mesh: tuple[Mesh, BusConfig, zenoh.Session],
) -> None:
    """A FLO goal taught on the start frame fires there. With ``confirm`` the job shows the frame and waits:
    feedback marking it wrong makes a new goal version that no longer fires on it, and the episode plans on
    instead of stopping. A firing nobody answers is acted on when its wait runs out."""
    _m, bus, s = mesh
    start = _start_frame(s, bus)

    def start_goal(name: str) -> str:  # goals are content-addressed: a name keeps two apart
        message = {"domain": "arrange", "method": "flo", "images": np.stack([start] * 5), "name": name}
        goal_id = str(request(s, bus.keys.endpoint("classifier", "adapt"), message, timeout=60)["goal_id"])
        scored = request(
            s, bus.keys.endpoint("classifier", "score"), {"goal_id": goal_id, "images": start[None]}
        )
        assert scored["fired"], "the goal must fire on its own example for this test"
        return goal_id

    budget = {
        "iterations": 1,
        "population": 8,
        "elites": 2,
        "horizon": 1,
        "steps": 2,
        "confirm": 1,
        "settle": 0,
    }
    goal_id = start_goal("rejected")
    job = _sim_job(EASY, {"method": "flo", "goal_id": goal_id}, budget)
    job_id = request(s, bus.keys.endpoint("planner", "jobs"), job)["job_id"]
    deadline = time.monotonic() + 60
    while (
        "awaiting"
        not in (status := request(s, bus.keys.endpoint("planner", "status"), {"job_id": job_id}))["progress"]
    ):
        assert status["state"] == "running" and time.monotonic() < deadline, status
        time.sleep(0.1)
    awaiting = status["progress"]["awaiting"]
    assert awaiting["step"] == 0 and awaiting["subgoal"] == 0 and np.array_equal(awaiting["image"], start)
    assert status["progress"]["holds"] == [False]  # what a person would see: not the goal yet
    feedback = {"goal_id": goal_id, "images": start[None], "labels": [0]}
    assert request(s, bus.keys.endpoint("classifier", "feedback"), feedback, timeout=60)["version"] == 2
    deadline = time.monotonic() + 120
    while (status := request(s, bus.keys.endpoint("planner", "status"), {"job_id": job_id}))[
        "state"
    ] == "running":
        assert time.monotonic() < deadline, status["progress"]
        time.sleep(0.2)
    result = status["result"]
    assert result["confirmations"] == [{"step": 0, "subgoal": 0, "verdict": "rejected", "holds": False}]
    assert result["fired"][0] is False and result["steps"] >= 1  # not acted on: it planned on from the start

    unanswered = _sim_job(
        EASY, {"method": "flo", "goal_id": start_goal("unanswered")}, budget | {"confirm_wait_s": 1}
    )
    result = _run(s, bus, unanswered)["result"]
    assert result["confirmations"] == [{"step": 0, "subgoal": 0, "verdict": "unanswered", "holds": False}]
    assert result["steps"] == 0 and result["classifier_done"] and result["fault"] == "classifier"

    # with settle, a firing that would not end the episode asks nobody: the start's is not asked about
    settling = _sim_job(
        EASY,
        {"method": "flo", "goal_id": start_goal("settling")},
        budget | {"confirm_wait_s": 1, "settle": 1},
    )
    result = _run(s, bus, settling)["result"]
    assert result["fired"][0] and result["steps"] >= 1
    assert all(c["step"] > 0 for c in result["confirmations"]), result["confirmations"]


def test_bad_plan_and_job_requests_get_bad_request_and_the_planner_serves_on(
    mesh: tuple[Mesh, BusConfig, zenoh.Session],
) -> None:
    _m, bus, s = mesh
    plan = bus.keys.endpoint("planner", "plan")
    bad_plans = [
        {"goal_id": "x", "images": np.zeros((3, 64, 64, 3), np.uint8)},  # three context frames
        {"goal_id": "x", "images": np.zeros((1, 64, 64, 3), np.float32)},
        {"goal_id": "x", "images": np.zeros((2, 64, 64, 3), np.uint8)},  # no push between the two
        {"goal_id": "x", "images": np.zeros((1, 64, 64, 3), np.uint8), "budget": {"population": "big"}},
        {"images": np.zeros((1, 64, 64, 3), np.uint8)},
    ]
    for message in bad_plans:
        with pytest.raises(ServiceError) as err:
            request(s, plan, message)
        assert err.value.code == BAD_REQUEST, message
    jobs = bus.keys.endpoint("planner", "jobs")
    base = {"domain": "arrange", "algorithm": "mpc", "model": "sim", "reward": {"method": "oracle"}}
    bad_jobs = [
        {
            **base,
            "task": {"init": EASY["init"], "goal": {"relation": "over", "a": "red_cube", "b": "blue_disc"}},
        },
        {
            **base,
            "task": {"init": EASY["init"], "goal": {"relation": "left", "a": "red_cube", "b": "green_bar"}},
        },
        {**base, "task": EASY, "budget": {"population": 1}},
        {**base, "task": EASY, "model": "learned"},  # an oracle needs the simulator
        {**base, "task": EASY, "model": "dream"},
        {**base, "task": EASY, "budget": {"steps": 63, "horizon": 3}},  # past the actors' 64-push rollouts
        {**base, "task": EASY, "budget": {"confirm": 21}},
        {**base, "task": EASY, "budget": {"confirm": 1, "confirm_wait_s": 0}},
    ]
    for message in bad_jobs:
        with pytest.raises(ServiceError) as err:
            request(s, jobs, message)
        assert err.value.code == BAD_REQUEST, message
    assert request(s, bus.keys.endpoint("planner", "list"), {})["jobs"] == []


def test_a_planner_killed_mid_episode_leaves_its_job_failed_with_a_reason(
    router: Any, tmp_path: Path
) -> None:
    runs = tmp_path / "planner"
    bus = router.client_config()
    env = os.environ | {"FLO_ZENOH_MODE": "client", "FLO_ZENOH_CONNECT": router.listen[0], "MUJOCO_GL": "egl"}

    def planner() -> subprocess.Popen[bytes]:
        cmd = [
            sys.executable,
            "-m",
            "services.planner",
            "--runs-dir",
            str(runs),
            "--model-dir",
            str(tmp_path),
        ]
        return subprocess.Popen(cmd, env=env, stderr=subprocess.DEVNULL)

    specs = [ServiceSpec("actors", ActorConfig(domain="arrange", stream=False), instance="a1")]
    with Mesh(specs, connect=router.listen), zenoh.open(bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, bus.keys)
        proc = planner()
        try:
            assert watcher.wait_for(["actors", "planner"], timeout=60)
            budget = {"iterations": 20, "population": 400, "elites": 8, "horizon": 3, "steps": 50}
            job = _sim_job(EASY, {"method": "oracle"}, budget, name="killed")
            job_id = request(s, bus.keys.endpoint("planner", "jobs"), job)["job_id"]
            time.sleep(1.0)
            assert (
                request(s, bus.keys.endpoint("planner", "status"), {"job_id": job_id})["state"] == "running"
            )
            proc.kill()
            proc.wait(timeout=10)
            proc = planner()
            deadline = time.monotonic() + 60
            while True:
                try:
                    status = request(s, bus.keys.endpoint("planner", "status"), {"job_id": job_id})
                    break
                except ServiceError:
                    assert time.monotonic() < deadline, "the restarted planner never answered"
                    time.sleep(0.5)
            assert status["state"] == "failed" and "stopped mid-episode" in status["error"]
        finally:
            proc.kill()
            proc.wait(timeout=10)
            watcher.close()


def test_a_sequence_succeeds_when_its_goals_held_in_order_and_the_last_holds_at_the_end() -> None:
    from services.planner.episode import reached_in_order

    assert reached_in_order([[False], [True]])
    assert not reached_in_order([[True], [False]])  # a single goal must hold at the end
    assert reached_in_order([[False, False], [True, False], [False, True]])
    assert not reached_in_order([[False, True], [True, False], [False, False]])
    assert not reached_in_order([[False, True], [False, False], [False, True]])  # the first never held
    assert not reached_in_order([[False, False], [False, True], [True, False], [False, False]])


def test_a_lookalike_is_another_pair_of_the_goals_colours_or_shapes_in_its_relation() -> None:
    from services.planner.episode import lookalike_holds

    goal = {"relation": "left", "a": "blue_cylinder", "b": "yellow_cube"}
    ids = ["blue_cylinder", "yellow_cube", "blue_prism", "red_disc"]
    init = {"objects": [{"id": i} for i in ids]}

    def state(*xy: tuple[float, float]) -> np.ndarray:
        return np.array([c for p in xy for c in p], np.float64)

    far = (0.0, 0.3)
    # a far from b; the blue prism (a's colour) stands left of b
    assert lookalike_holds(init, state(far, (0.0, 0.0), (-0.15, 0.0), (0.3, 0.3)), goal)
    # the red disc (neither colour nor shape of a or b) left of b is no look-alike
    assert not lookalike_holds(init, state(far, (0.0, 0.0), (0.3, -0.3), (-0.15, 0.0)), goal)
    # the goal's own pair in its relation is the goal, not a look-alike
    assert not lookalike_holds(init, state((-0.15, 0.0), (0.0, 0.0), (0.3, -0.3), (-0.3, 0.3)), goal)
    # a pair of one colour swapped: b left of a
    same = {"relation": "left", "a": "blue_cylinder", "b": "blue_prism"}
    pair = {"objects": [{"id": "blue_cylinder"}, {"id": "blue_prism"}]}
    assert lookalike_holds(pair, state((0.0, 0.0), (-0.15, 0.0)), same)


def test_a_colour_midpoint_is_where_the_mean_places_of_the_goals_two_colours_stand_in_its_relation() -> None:
    from services.planner.episode import goal_holds, midpoint_holds

    goal = {"relation": "left", "a": "blue_cylinder", "b": "yellow_cube"}
    init = {"objects": [{"id": i} for i in ("blue_cylinder", "yellow_cube", "blue_prism")]}
    straddling = np.array([-0.15, 0.12, 0.0, 0.0, -0.15, -0.12])  # cylinder and prism either side of "left"
    assert midpoint_holds(init, straddling, goal) and not goal_holds(init, straddling, goal)
    apart = np.array([-0.15, 0.12, 0.0, 0.0, 0.2, 0.2])
    assert not midpoint_holds(init, apart, goal)
    # nothing else of a's or b's colour: the means are the pair itself
    other = {"objects": [{"id": i} for i in ("blue_cylinder", "yellow_cube", "red_disc")]}
    assert not midpoint_holds(other, straddling, goal)
    # a pair of one colour has one mean for both
    same = {"relation": "left", "a": "blue_cylinder", "b": "blue_prism"}
    assert not midpoint_holds(init, straddling, same)


def test_an_episode_lists_the_false_firings_it_acted_on() -> None:
    from common.domains.arrange import STATE_DIM
    from services.planner.episode import Episode, EpisodeSpec

    goals = [
        {"relation": "left", "a": "red_disc", "b": "green_bar"},
        {"relation": "right", "a": "red_disc", "b": "green_bar"},
    ]
    init = {"objects": [{"id": "red_disc"}, {"id": "green_bar"}]}
    spec = EpisodeSpec(init=init, goals=goals, goal_id="g", settings=MpcSettings(), model="sim")
    episode = Episode(
        frames=[np.zeros((64, 64, 3), np.uint8)] * 5,
        states=[np.zeros(STATE_DIM)] * 5,
        active=[0, 0, 1, 1, 1],
        # subgoal 0 fires falsely and hands over at 1; subgoal 1 (the last, planned on) fires falsely at 3,
        # which is not acted on, and truly in the final frame
        fired=[False, True, False, True, True],
        holds=[[False, False], [False, False], [False, False], [False, False], [False, True]],
    )
    result = episode.outcome(spec)
    assert result["false_firings"] == [1] and result["false_positive"] and result["fault"] == "classifier"
    episode.fired[1] = False
    assert episode.outcome(spec)["false_firings"] == []
