"""One replanning step and one MPC episode on an arrangement actor, over the bus (no service loop).

The planner service runs each job's episode on a thread of its own with these functions, so planning,
which takes about a second a step, never holds up its loop. What talks to the bus is :class:`Mesh`: the
actors' ``evaluate`` (execute pushes; the ``sim`` model) and the classifier's ``score``.

An episode (``run_episode``): observe the start scene, score it against the active subgoal (a start that
already fires moves the cascade on), then until ``steps`` pushes are spent: plan (CEM over pushes, cost
from the goal's scores on the frames the model predicts), execute the plan's first push, observe, score the
observation. A subgoal that fires hands over to the next; the last one ends the episode when it fires and
still fires after ``settle`` more pushes (``stop_on_goal``, the default) or stays active to the end, the
planner raising its probability further; the final frame is what counts. A scene is not something an
actor can hand back, so "execute" replays every push so far from the start scene: MuJoCo is deterministic,
and a push costs about a millisecond.

Ground truth is judged from the executed states (``relation_holds``), never from the classifier. Each step
records what the classifier said of the observation and what was true, which is what the evaluation's
failure breakdown reads.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import zenoh

from common.client import ServiceError, request
from common.domains.arrange import colour_of, looks_alike, relation_distance, relation_holds
from common.keys import Keys
from common.messages import MAX_EVAL_ROLLOUTS, MAX_SCORE_IMAGES, EvaluateReply, EvaluateRequest
from services.planner.mpc import MpcSettings, PushCem, distance_cost, probability_cost, shifted

EVALUATE_TIMEOUT_S = 120.0
SCORE_TIMEOUT_S = 60.0
CONFIRM_POLL_S = 0.2
"""How often a firing that waits for its verdict scores its frame again (to see a new goal version)."""
PIPELINE_PARTS = 4
"""CEM's population is predicted and scored in this many parts, each part's frames scored (in the
classifier's process) while the next part is predicted (in this one): on two cores a step costs about the
larger of the two instead of their sum. 1: predict everything, then score it."""


class Predictor(Protocol):
    """A video model as the planner uses it."""

    def predict(self, context: np.ndarray, context_actions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """uint8 context frames [C, 64, 64, 3] (oldest first), the C - 1 pushes between them [C - 1, 4],
        and candidate pushes float32 [N, H, 4] -> the frames after each push, uint8 [N, H, 64, 64, 3]."""
        ...


class Cancelled(Exception):
    """The job was cancelled or the planner is stopping."""


@dataclass
class Scored:
    """A goal's scores of some frames: probabilities (FLO) or distances (pixel, AE, oracle)."""

    values: np.ndarray
    is_probability: bool
    reply: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    """Spent waiting for the classifier."""

    def cost(self, horizon: int) -> np.ndarray:
        per_frame = self.values.reshape(-1, horizon)
        return probability_cost(per_frame) if self.is_probability else distance_cost(per_frame)


class Mesh:
    """The planner's requests to the actors and the classifier, from any thread."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        actors: Callable[[], list[str]],
        candidate_precision: str = "float32",
        pipeline_parts: int = PIPELINE_PARTS,
    ) -> None:
        self.session = session
        self.keys = keys
        self.actors = actors
        """The alive arrangement actors, in a stable order."""
        self.candidate_precision = candidate_precision
        """How the classifier scores the frames of CEM's candidates (``ScoreRequest.precision``);
        observations, which decide whether a goal fired, are always scored in float32."""
        self.pipeline_parts = pipeline_parts
        """Parts each CEM population is predicted and scored in, overlapping (``PIPELINE_PARTS``)."""

    def evaluate(
        self, init: dict[str, Any], actions: np.ndarray, seed: int, frames_from: int = 0
    ) -> EvaluateReply:
        """Roll out push sequences [B, T, 4] from ``init``, split over the alive actors (at most
        ``MAX_EVAL_ROLLOUTS`` each), in parallel; frames from step ``frames_from`` on."""
        actors = self.actors()
        if not actors:
            raise ServiceError("unavailable", "no arrangement actor is alive")
        shares = max(len(actors), math.ceil(len(actions) / MAX_EVAL_ROLLOUTS))
        bounds = np.linspace(0, len(actions), min(shares, len(actions)) + 1).astype(int)
        parts = [actions[a:b] for a, b in itertools.pairwise(bounds.tolist())]

        def run(i: int) -> EvaluateReply:
            key = self.keys.instance_endpoint("actors", actors[i % len(actors)], "evaluate")
            message = EvaluateRequest(
                actions=parts[i], init=init, seed=seed, domain="arrange", frames_from=frames_from
            )
            return EvaluateReply.from_wire(request(self.session, key, message, timeout=EVALUATE_TIMEOUT_S))

        if len(parts) == 1:
            replies = [run(0)]
        else:
            with concurrent.futures.ThreadPoolExecutor(len(parts)) as pool:
                replies = list(pool.map(run, range(len(parts))))
        if any(r.images is None for r in replies):
            raise ServiceError("internal", "an actor replied without images")
        return EvaluateReply(
            states=np.concatenate([r.states for r in replies]),
            metrics={k: np.concatenate([r.metrics[k] for r in replies]) for k in replies[0].metrics},
            policy_version=replies[0].policy_version,
            images=np.concatenate([r.images for r in replies if r.images is not None]),
        )

    def score(self, goal_id: str, images: np.ndarray, active: int, candidates: bool = False) -> Scored:
        """The goal's scores of ``images`` at cascade position ``active`` (CEM's ``candidates`` at
        ``candidate_precision``); the reply of the last chunk (its ``advanced`` and ``done`` are about the
        last image)."""
        started = time.monotonic()
        values, reply = [], {}
        message: dict[str, Any] = {"goal_id": goal_id, "active": active}
        if candidates and self.candidate_precision != "float32":
            message["precision"] = self.candidate_precision
        for start in range(0, len(images), MAX_SCORE_IMAGES):
            chunk = np.ascontiguousarray(images[start : start + MAX_SCORE_IMAGES])
            reply = request(
                self.session,
                self.keys.endpoint("classifier", "score"),
                message | {"images": chunk},
                timeout=SCORE_TIMEOUT_S,
            )
            values.append(np.asarray(reply["probs"] if "probs" in reply else reply["distances"]))
        values_all = np.concatenate(values).astype(np.float64)
        return Scored(values_all, "probs" in reply, reply, time.monotonic() - started)


@dataclass
class Plan:
    actions: np.ndarray
    """float32 [H, 4]."""
    predicted: np.ndarray
    """uint8 [H, 64, 64, 3]: what the model expects the plan to show."""
    scores: np.ndarray
    """float32 [H]: the goal's scores of ``predicted``."""
    cost: float


def plan_pushes(
    settings: MpcSettings,
    rng: np.random.Generator,
    rollout: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]],
    score: Callable[[np.ndarray, np.ndarray | None], Scored],
    warm_start: np.ndarray | None = None,
    check: Callable[[], None] = lambda: None,
    parts: int = PIPELINE_PARTS,
    observation: np.ndarray | None = None,
) -> Plan:
    """CEM over push sequences. ``rollout(actions [N, H, 4])`` gives the frames after each push, uint8
    [N, H, 64, 64, 3], and, from the simulator, the true distances to the goal [N, H]; ``score(frames
    [N*H, 64, 64, 3], distances)`` scores them (the oracle scores by the distances). Each population goes
    through both in ``parts`` (see ``PIPELINE_PARTS``); ``score`` is called from a worker thread.
    ``observation`` (the newest frame) gives the objects that ``settings.aimed`` candidates aim at."""
    proposals = None
    if settings.aimed and observation is not None:
        proposals = aimed_candidates(observation, settings.aimed, settings.horizon, rng)
    cem = PushCem(settings, rng, warm_start, proposals)
    h = settings.horizon
    best: Plan | None = None
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="plan-score") as scorer:
        for _ in range(settings.iterations):
            check()
            actions = cem.sample()
            frames, scored = _rollout_and_score(actions, rollout, score, parts, scorer)
            costs = scored.cost(h)
            cem.refit(actions, costs)
            i = int(np.argmin(costs))
            if best is None or costs[i] < best.cost:
                values = scored.values.reshape(-1, h)[i]
                best = Plan(actions[i].copy(), frames[i].copy(), values.astype(np.float32), float(costs[i]))
    assert best is not None
    return best


def aimed_candidates(
    observation: np.ndarray, count: int, horizon: int, rng: np.random.Generator
) -> np.ndarray | None:
    """float32 [count, horizon, 4]: push sequences each aimed, push by push, at an object the frame shows
    (``video_data.pushes_at_objects``, found by ``objects.find_objects``); None where it shows none."""
    from services.planner.objects import find_objects
    from services.planner.video_data import pushes_at_objects

    places = np.array([blob.xy for blob in find_objects(observation)]).reshape(-1, 2)
    if not len(places):
        return None
    aimed = np.ones(horizon, bool)
    return np.stack([pushes_at_objects(places, aimed, rng) for _ in range(count)])


def _rollout_and_score(
    actions: np.ndarray,
    rollout: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]],
    score: Callable[[np.ndarray, np.ndarray | None], Scored],
    parts: int,
    scorer: concurrent.futures.Executor,
) -> tuple[np.ndarray, Scored]:
    """Frames [N, H, ...] of ``actions`` and their scores, part by part, each part scored on ``scorer``
    while the next is rolled out. ``seconds`` is the sum of the parts' (time spent in the classifier)."""
    bounds = np.linspace(0, len(actions), max(1, min(parts, len(actions))) + 1).astype(int)
    frames, pending = [], []
    try:
        for a, b in itertools.pairwise(bounds.tolist()):
            part, distances = rollout(actions[a:b])
            frames.append(part)
            pending.append(scorer.submit(score, part.reshape(-1, *part.shape[2:]), distances))
        results = [f.result() for f in pending]
    finally:
        for f in pending:  # a failed rollout or score: nothing of this population is scored on after it
            f.cancel()
    last = results[-1]
    values = np.concatenate([r.values for r in results])
    return np.concatenate(frames), Scored(
        values, last.is_probability, last.reply, sum(r.seconds for r in results)
    )


def object_xy(init: dict[str, Any], state: np.ndarray, object_id: str) -> np.ndarray:
    """Table xy of a scene object in an arrangement state (slots follow the scene's object order)."""
    ids = [o["id"] for o in init["objects"]]
    i = ids.index(object_id)
    return np.asarray(state[2 * i : 2 * i + 2], np.float64)


def goal_holds(init: dict[str, Any], state: np.ndarray, goal: dict[str, Any]) -> bool:
    return relation_holds(
        goal["relation"], object_xy(init, state, goal["a"]), object_xy(init, state, goal["b"])
    )


def goal_distance(init: dict[str, Any], state: np.ndarray, goal: dict[str, Any]) -> float:
    a, b = object_xy(init, state, goal["a"]), object_xy(init, state, goal["b"])
    return relation_distance(goal["relation"], a, b)


def lookalike_pairs(init: dict[str, Any], goal: dict[str, Any]) -> list[tuple[str, str]]:
    """The scene's ordered pairs other than the goal's own, each object the goal's or one of its colour or
    shape (a swapped one-colour pair counts): what a goal that reads objects by their colour or shape alone
    can take for its pair."""
    ids = [o["id"] for o in init["objects"]]
    like_a = [i for i in ids if i == goal["a"] or looks_alike(i, goal["a"])]
    like_b = [i for i in ids if i == goal["b"] or looks_alike(i, goal["b"])]
    return [(x, y) for x in like_a for y in like_b if x != y and (x, y) != (goal["a"], goal["b"])]


def lookalike_holds(init: dict[str, Any], state: np.ndarray, goal: dict[str, Any]) -> bool:
    """The goal's relation holds between one of its look-alike pairs (``lookalike_pairs``)."""
    return any(
        relation_holds(goal["relation"], object_xy(init, state, x), object_xy(init, state, y))
        for x, y in lookalike_pairs(init, goal)
    )


def midpoint_holds(init: dict[str, Any], state: np.ndarray, goal: dict[str, Any]) -> bool:
    """The goal's relation holds between the mean place of the scene's objects of a's colour and that of b's,
    and some object other than a and b is of one of those colours: where a goal that reads one point per
    colour sees its pair. Never for a pair of one colour, whose two means are one."""
    ids = [o["id"] for o in init["objects"]]
    ca, cb = colour_of(goal["a"]), colour_of(goal["b"])
    if ca == cb or all(colour_of(i) not in (ca, cb) for i in ids if i not in (goal["a"], goal["b"])):
        return False

    def mean_of(colour: str) -> np.ndarray:
        return np.mean([object_xy(init, state, i) for i in ids if colour_of(i) == colour], axis=0)

    return relation_holds(goal["relation"], mean_of(ca), mean_of(cb))


def reached_in_order(holds: Sequence[Sequence[bool]]) -> bool:
    """Success by the ground truth: each goal held at some observation, in order (at or after the one where
    the goal before it held), and the last one holds at the end. A single goal: it holds at the end. Two
    relations of the same pair cannot hold at once, so a sequence of them is judged this way, not by all
    holding at the end."""
    t = 0
    for j in range(len(holds[0]) - 1):
        t = next((i for i in range(t, len(holds)) if holds[i][j]), -1)
        if t < 0:
            return False
    return bool(holds[-1][-1])


@dataclass
class EpisodeSpec:
    init: dict[str, Any]
    goals: list[dict[str, Any]]
    """One per subgoal, in cascade order (what success is judged by)."""
    goal_id: str | None
    """The classifier's goal (compound for several subgoals); None: the oracle."""
    settings: MpcSettings
    model: str
    """``learned`` (``predictor``) or ``sim`` (the actors' evaluate)."""
    seed: int = 0


@dataclass
class Episode:
    """What an episode did, step by step (index 0 is the start observation)."""

    actions: list[np.ndarray] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    active: list[int] = field(default_factory=list)
    """The subgoal each observation was scored against."""
    fired: list[bool] = field(default_factory=list)
    """The classifier said the active subgoal was reached in that observation (after the verdict, where the
    firing waited for one)."""
    holds: list[list[bool]] = field(default_factory=list)
    """Per observation, whether each goal's relation truly holds."""
    costs: list[float] = field(default_factory=list)
    predicted: list[np.ndarray] = field(default_factory=list)
    """Per replanning step, the frames the model predicted for the chosen plan."""
    plan_seconds: list[float] = field(default_factory=list)
    score_seconds: list[float] = field(default_factory=list)
    position: int = 0
    """The active subgoal after the last observation."""
    done: bool = False
    """The last subgoal fired in the last observation."""
    firing_run: int = 0
    """Observations in a row, up to the last, in which the last subgoal fired (``MpcSettings.settle``)."""
    confirmations: list[dict[str, Any]] = field(default_factory=list)
    """Firings that waited for a verdict (``MpcSettings.confirm``): ``{step, subgoal, verdict, holds}``,
    the verdict ``confirmed``, ``rejected`` or ``unanswered``; ``holds`` is the ground truth, for the
    evaluation (the person answering may be wrong)."""
    awaiting: dict[str, Any] | None = None
    """The firing waiting for its verdict now: ``{step, subgoal, version, image}``."""

    def outcome(self, spec: EpisodeSpec) -> dict[str, Any]:
        """The result: success by the ground truth, and whose fault a failure was (paper Sec. 5.1)."""
        final = self.holds[-1]
        success = reached_in_order(self.holds)
        # the paper's rule: a firing the episode acted on (a hand-over, or the end) where the goal did not
        # hold; with the last subgoal planned on to the end, that is its firing in the final frame
        last = len(spec.goals) - 1
        acted_on = [a < last or i == len(self.fired) - 1 for i, a in enumerate(self.active)]
        false_steps = [
            i
            for i, (f, h, a, c) in enumerate(zip(self.fired, self.holds, self.active, acted_on, strict=True))
            if f and not h[a] and c
        ]
        false_firings = [(self.states[i], spec.goals[self.active[i]]) for i in false_steps]
        false_positive = bool(false_firings)
        # a miss: the active subgoal truly held in an observation, and the classifier did not say so
        missed = any((not f) and h[a] for f, h, a in zip(self.fired, self.holds, self.active, strict=True))
        # of the false firings, one where another pair that looks like the goal's stood in its relation
        lookalike = any(lookalike_holds(spec.init, state, goal) for state, goal in false_firings)
        # or one where the mean places of the goal's two colours stood in it
        midpoint = any(midpoint_holds(spec.init, state, goal) for state, goal in false_firings)
        fault = None if success else ("classifier" if false_positive or missed else "planner")
        distances = [goal_distance(spec.init, self.states[-1], g) for g in spec.goals]
        return {
            "success": success,
            "goals_hold": final,
            "fault": fault,
            "false_positive": false_positive,
            "false_firings": false_steps,
            "missed": missed,
            "lookalike": lookalike,
            "midpoint": midpoint,
            "final_state": np.asarray(self.states[-1], np.float64).tolist(),
            "states": np.stack(self.states).astype(np.float32),
            "classifier_done": self.done,
            "steps": len(self.actions),
            "final_distances": distances,
            "active": self.active,
            "fired": self.fired,
            "holds": self.holds,
            "actions": np.asarray(self.actions, np.float32).reshape(-1, 4),
            "final_image": self.frames[-1],
            "frames": np.stack(self.frames),
            "predicted": np.stack(self.predicted)
            if self.predicted
            else np.zeros((0, 0, 64, 64, 3), np.uint8),
            "plan_seconds": float(np.median(self.plan_seconds)) if self.plan_seconds else None,
            "score_seconds": float(np.median(self.score_seconds)) if self.score_seconds else None,
            "confirmations": self.confirmations,
        }


def run_episode(
    spec: EpisodeSpec,
    mesh: Mesh,
    predictor: Predictor | None,
    check: Callable[[], None],
    progress: Callable[[Episode], None],
) -> Episode:
    """Plan, execute, observe until the steps are spent (or, with ``stop_on_goal``, the last subgoal
    fired in ``settle`` + 1 observations in a row). ``check`` raises :class:`Cancelled` to stop between
    requests; ``progress`` is called after each observation."""
    return _Runner(spec, mesh, predictor, check, progress).run()


class _Runner:
    def __init__(
        self,
        spec: EpisodeSpec,
        mesh: Mesh,
        predictor: Predictor | None,
        check: Callable[[], None],
        progress: Callable[[Episode], None],
    ) -> None:
        self.spec, self.mesh, self.predictor = spec, mesh, predictor
        self.check, self.progress = check, progress
        self.rng = np.random.default_rng(spec.seed)
        self.episode = Episode()
        self.history = np.zeros((0, 4), np.float32)
        """The pushes executed so far."""
        self.scored_s = 0.0  # of the current replanning step (each job has its own runner)
        self.confirm_left = spec.settings.confirm if spec.goal_id is not None else 0

    def run(self) -> Episode:
        spec, episode = self.spec, self.episode
        plan: np.ndarray | None = None
        self.observe()
        stop_on_goal, settle = bool(spec.settings.stop_on_goal), spec.settings.settle
        while len(episode.actions) < spec.settings.steps and not (
            stop_on_goal and episode.firing_run > settle
        ):
            self.check()
            started, self.scored_s = time.monotonic(), 0.0
            active = episode.position
            warm = None if plan is None else shifted(plan)
            chosen = plan_pushes(
                spec.settings,
                self.rng,
                self.rollout,
                self.score,
                warm,
                self.check,
                self.mesh.pipeline_parts,
                observation=episode.frames[-1],
            )
            plan = chosen.actions
            episode.costs.append(chosen.cost)
            episode.predicted.append(chosen.predicted)
            episode.plan_seconds.append(time.monotonic() - started)
            episode.score_seconds.append(self.scored_s)
            self.history = np.concatenate([self.history, plan[:1]])
            episode.actions.append(plan[0])
            self.observe()
            if episode.position > active:
                plan = None  # a new subgoal: the old plan's tail aimed at the last one
        return episode

    def observe(self) -> None:
        """Execute the pushes so far from the start scene and score the observation."""
        spec, episode = self.spec, self.episode
        t = len(self.history)
        # a rollout of no push is not a request the actors take: the start is frame 0 of one push
        pushes = self.history if t else np.zeros((1, 4), np.float32)
        reply = self.mesh.evaluate(spec.init, pushes[None], spec.seed, frames_from=t)
        assert reply.images is not None
        frame, state = reply.images[0, 0], reply.states[0, t]
        active = episode.position
        version = 0
        if spec.goal_id is None:
            fired = goal_holds(spec.init, state, spec.goals[active])
        else:
            # `fired`, not `advanced`: a single goal has no cascade to advance, and still fires
            scored = self.mesh.score(spec.goal_id, frame[None], episode.position).reply
            fired, version = bool(scored.get("fired")), int(scored.get("version", 1))
        episode.frames.append(frame)
        episode.states.append(state)
        episode.active.append(active)
        episode.fired.append(fired)
        episode.holds.append([goal_holds(spec.init, state, g) for g in spec.goals])
        last = active == len(spec.goals) - 1
        # with settle, the last subgoal's firings before the one that would end the episode are not acted on,
        # so they do not spend a person's verdict
        settling = last and bool(spec.settings.stop_on_goal) and episode.firing_run < spec.settings.settle
        if fired and self.confirm_left > 0 and not settling:
            self.confirm_left -= 1
            fired = episode.fired[-1] = self.confirm(frame, version)
        episode.done = fired and last
        episode.firing_run = episode.firing_run + 1 if episode.done else 0
        if fired and not episode.done:
            episode.position += 1
        self.progress(episode)

    def confirm(self, frame: np.ndarray, version: int) -> bool:
        """Wait for a verdict on the firing in the latest observation: a new goal version (someone sent
        feedback) and the frame scored again under it. True: acted on (confirmed, or no verdict in time)."""
        spec, episode = self.spec, self.episode
        assert spec.goal_id is not None
        step, active = len(episode.actions), episode.position
        episode.awaiting = {"step": step, "subgoal": active, "version": version, "image": frame}
        self.progress(episode)
        deadline = time.monotonic() + spec.settings.confirm_wait_s
        verdict, fired = "unanswered", True
        try:
            while time.monotonic() < deadline:
                self.check()
                time.sleep(CONFIRM_POLL_S)
                scored = self.mesh.score(spec.goal_id, frame[None], active).reply
                if int(scored.get("version", 1)) > version:
                    fired = bool(scored.get("fired"))
                    verdict = "confirmed" if fired else "rejected"
                    break
        finally:
            episode.awaiting = None
        if verdict == "unanswered":
            self.confirm_left = 0  # nobody is answering: later firings do not wait for it again
        holds = episode.holds[-1][active]
        episode.confirmations.append({"step": step, "subgoal": active, "verdict": verdict, "holds": holds})
        return fired

    def rollout(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The frames after each candidate push (and, from the simulator, the true distances)."""
        spec, h = self.spec, actions.shape[1]
        if spec.model == "sim":
            past = np.broadcast_to(self.history, (len(actions), *self.history.shape))
            # the executed prefix is replayed without rendering: only the candidates' frames come back
            full = np.concatenate([past, actions], axis=1)
            reply = self.mesh.evaluate(spec.init, full, spec.seed, frames_from=len(self.history) + 1)
            assert reply.images is not None
            goal = spec.goals[self.episode.position]
            distances = np.array([[goal_distance(spec.init, s, goal) for s in r[-h:]] for r in reply.states])
            return reply.images, distances
        assert self.predictor is not None
        context = np.stack(self.episode.frames[-2:])
        return self.predictor.predict(
            context, self.history[len(self.history) - len(context) + 1 :], actions
        ), None

    def score(self, frames: np.ndarray, distances: np.ndarray | None) -> Scored:
        if self.spec.goal_id is None:  # the oracle: jobs refuse it without the simulator
            assert distances is not None
            return Scored(distances.reshape(-1), is_probability=False)
        scored = self.mesh.score(self.spec.goal_id, frames, self.episode.position, candidates=True)
        self.scored_s += scored.seconds
        return scored


def check_goals(goals: Sequence[Any], init: dict[str, Any]) -> list[dict[str, Any]]:
    """A task's goal(s) as a list of ``{relation, a, b}`` naming objects of the scene; ValueError if not."""
    from common.domains.arrange import RELATIONS

    ids = [o.get("id") for o in init.get("objects", []) if isinstance(o, dict)]
    checked = []
    for goal in goals:
        if not isinstance(goal, dict) or goal.get("relation") not in RELATIONS:
            raise ValueError(f"a goal is {{relation, a, b}} with a relation of {RELATIONS}; got {goal!r}")
        if goal.get("a") not in ids or goal.get("b") not in ids or goal["a"] == goal["b"]:
            raise ValueError(f"goal {goal} names objects not in the scene {ids}")
        checked.append({"relation": goal["relation"], "a": goal["a"], "b": goal["b"]})
    if not checked:
        raise ValueError("a task needs at least one goal")
    return checked
