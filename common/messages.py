"""Requests and replies of the service endpoints, as typed records (``docs/protocol.md`` is the contract).

Each record validates its own values, so a service handler receives a request that is already known to be
well-formed, and a client that builds one learns of a mistake before sending it. Error messages are the
documented ones. Requests and replies are plain maps on the wire (no ``type`` field).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from common.codec import CodecError
from common.domains import IMAGE_SHAPE, domain
from common.records import Record

METHODS = ("flo", "pixel", "ae")
MAX_K = 64
MAX_SUBGOALS = 16
MAX_SCORE_IMAGES = 1024
MAX_STEPS = 100
MAX_NAME = 200
MAX_EVAL_ROLLOUTS = 256
MAX_EVAL_STEPS = 64
MAX_KEEP = 64
MAX_FEEDBACK = 256  # labelled images a goal keeps per subgoal (the oldest go first)
FEEDBACK_WHOLE_NET = "arrange"  # domains whose feedback corrects every layer (the classifier's default)

IMAGES = "a uint8 array [N,64,64,3]"


def check_images(name: str, value: Any, low: int, high: int) -> np.ndarray:
    """``value`` as uint8 RGB images [N, 64, 64, 3] with ``low <= N <= high``; CodecError otherwise."""
    if not isinstance(value, np.ndarray):
        raise CodecError(f"{name} must be {IMAGES}, got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise CodecError(f"{name} must be uint8 RGB, got dtype {value.dtype}")
    if value.ndim != 4 or tuple(value.shape[1:]) != IMAGE_SHAPE:
        raise CodecError(f"{name} must have shape [N,64,64,3], got {list(value.shape)}")
    if not low <= len(value) <= high:
        raise CodecError(f"{name} must hold {low} to {high} images, got {len(value)}")
    return value


def _check_int(name: str, value: int | None, low: int, high: int) -> None:
    if value is not None and not low <= value <= high:
        raise CodecError(f"{name} must be an int in [{low}, {high}], got {value!r}")


def _check_domain(name: str | None) -> None:
    try:
        domain(name)
    except ValueError as exc:
        raise CodecError(str(exc)) from exc


def _check_name(name: str | None) -> None:
    if name is not None and len(name) > MAX_NAME:
        raise CodecError(f"name must be a string of at most {MAX_NAME} characters")


def _check_finite(name: str, value: float | None) -> None:
    if value is not None and not math.isfinite(value):
        raise CodecError(f"{name} must be a finite number, got {value!r}")


class Message(Record):
    """A request or reply record: a plain map of its fields."""

    tagged: ClassVar[bool] = False


# ---- classifier ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AdaptRequest(Message):
    """``flo/classifier/adapt``: a goal from K examples of success (a list of such arrays: a compound goal)."""

    type_name: ClassVar[str] = "adapt_request"
    images: np.ndarray | list[Any] = field(metadata={"expect": IMAGES})
    domain: str | None = field(default=None, metadata={"expect": "a domain name"})
    method: str = field(default="flo", metadata={"expect": f"one of {METHODS}"})
    name: str | None = field(default=None, metadata={"expect": f"a string of at most {MAX_NAME} characters"})
    steps: int | None = field(default=None, metadata={"expect": f"an int in [0, {MAX_STEPS}]"})
    threshold: float | None = field(default=None, metadata={"expect": "a finite number"})

    def __post_init__(self) -> None:
        _check_domain(self.domain)
        if self.method not in METHODS:
            raise CodecError(f"unknown method {self.method!r}; expected one of {METHODS}")
        _check_name(self.name)
        subgoals = self.images if isinstance(self.images, list) else [self.images]
        if not 1 <= len(subgoals) <= MAX_SUBGOALS:
            raise CodecError(f"a compound goal has 1 to {MAX_SUBGOALS} subgoals")
        for images in subgoals:
            check_images("images", images, 1, MAX_K)
        _check_int("steps", self.steps, 0, MAX_STEPS)
        _check_finite("threshold", self.threshold)

    @property
    def subgoals(self) -> list[np.ndarray]:
        """The examples of each subgoal, in cascade order (one entry for a single goal)."""
        return list(self.images) if isinstance(self.images, list) else [self.images]


@dataclass(frozen=True)
class AdaptReply(Message):
    type_name: ClassVar[str] = "adapt_reply"
    goal_id: str
    threshold: float | None
    """The threshold in force: a probability (flo, fires at >=) or a distance (pixel, ae, fires at <=)."""
    k: int
    """The first subgoal's K."""
    method: str
    subgoals: int


SCORE_PRECISIONS = ("float32", "bfloat16")


@dataclass(frozen=True)
class ScoreRequest(Message):
    """``flo/classifier/score``: images against a goal, at the caller's position in the goal's cascade."""

    type_name: ClassVar[str] = "score_request"
    images: np.ndarray = field(metadata={"expect": IMAGES})
    goal_id: Any = None
    """A goal id; anything that is not one of this instance's goals (missing, not a string) is ``not_found``."""
    active: int = field(default=0, metadata={"expect": "an int (the episode's cascade position)"})
    """The episode's cascade position: the subgoal to score against (0 at the start of an episode)."""
    precision: str = field(default="float32", metadata={"expect": f"one of {SCORE_PRECISIONS}"})
    """``bfloat16``: a FLO goal's net runs under bfloat16 autocast (about 2x faster on CPUs with bf16
    units, probabilities within a few thousandths): for ranking many candidates, not for deciding a reward."""

    def __post_init__(self) -> None:
        check_images("images", self.images, 1, MAX_SCORE_IMAGES)
        _check_int("active", self.active, 0, MAX_SUBGOALS)
        if self.precision not in SCORE_PRECISIONS:
            raise CodecError(f"precision must be one of {SCORE_PRECISIONS}, got {self.precision!r}")


@dataclass(frozen=True)
class ScoreReply(Message):
    type_name: ClassVar[str] = "score_reply"
    rewards: np.ndarray
    """float32 [N]: what a learner maximises (0 once the cascade is done)."""
    active: int
    """The subgoal these images were scored against."""
    next_active: int
    """The episode's position for its next request: ``active + 1`` when the last image fired it."""
    subgoals: int
    advanced: bool
    """The last image (the current observation) fired the active subgoal of a compound goal."""
    done: bool
    """Every subgoal of a compound goal has fired (``next_active == subgoals``)."""
    probs: np.ndarray | None = field(default=None, metadata={"omit_none": True})
    """float32 [N], flo goals: P(goal)."""
    distances: np.ndarray | None = field(default=None, metadata={"omit_none": True})
    """float32 [N], pixel and ae goals: the distance to the nearest example."""
    version: int = 1
    """The goal's version these images were scored with (each feedback request makes a new one)."""
    fired: bool = False
    """The last image passed the active subgoal's threshold (a single goal too: it has no cascade to
    advance)."""
    hits: np.ndarray | None = field(default=None, metadata={"omit_none": True})
    """bool [N]: which images pass the active subgoal's threshold (what a learner's reward fires on; a
    distance reward is never positive, so its sign does not say). None for a goal without a threshold."""


def score_hits(reply: dict[str, Any]) -> np.ndarray:
    """The images a score reply's goal fires on: its ``hits``, else (a goal without a threshold) the images
    rewarded above 0. Pixel and AE rewards are minus a distance and never above 0, so only ``hits`` says it."""
    if reply.get("hits") is not None:
        return np.asarray(reply["hits"], bool)
    return np.asarray(reply["rewards"]) > 0


@dataclass(frozen=True)
class GoalInfo(Message):
    type_name: ClassVar[str] = "goal_info"
    goal_id: str
    name: str
    domain: str
    method: str
    k: int
    subgoals: int
    created: float
    threshold: float | None
    checkpoint: str | None = None
    """The checkpoint file the goal was adapted with (None for pixel goals, and until a restored goal is
    first scored)."""
    version: int = 1
    """1 when adapted; one more with each feedback request."""
    feedback: int = 0
    """Labelled images it was re-adapted with (all subgoals)."""


@dataclass(frozen=True)
class FeedbackRequest(Message):
    """``flo/classifier/feedback``: images of a learner's candidate successes, marked right (1) or wrong (0).
    The goal is re-adapted with them and every earlier label, as a new version under the same id."""

    type_name: ClassVar[str] = "feedback_request"
    images: np.ndarray = field(metadata={"expect": IMAGES})
    labels: np.ndarray | list[Any] = field(metadata={"expect": "0 or 1 per image"})
    goal_id: Any = None
    subgoal: int = field(default=0, metadata={"expect": "an int (which subgoal of a compound goal)"})

    def __post_init__(self) -> None:
        check_images("images", self.images, 1, MAX_FEEDBACK)
        try:
            labels = np.asarray(self.labels)
        except (TypeError, ValueError) as exc:
            raise CodecError("labels must be 0 or 1 per image") from exc
        if labels.shape != (len(self.images),) or not np.isin(labels, (0, 1)).all():
            raise CodecError(f"labels must be 0 or 1 per image: {len(self.images)} of them")
        _check_int("subgoal", self.subgoal, 0, MAX_SUBGOALS - 1)


@dataclass(frozen=True)
class FeedbackReply(Message):
    type_name: ClassVar[str] = "feedback_reply"
    goal_id: str
    version: int
    """The goal's new version."""
    steps: int
    """Gradient steps the re-adaptation took."""
    probs_before: np.ndarray
    """float32 [N]: P(goal) of the labelled images before, and after, the re-adaptation."""
    probs_after: np.ndarray
    settled: bool
    """Every labelled image and the goal's examples ended on their side of the threshold."""
    seconds: float


@dataclass(frozen=True)
class GoalsReply(Message):
    """``flo/classifier/goals``: the instance's goals, oldest first."""

    type_name: ClassVar[str] = "goals_reply"
    goals: list[Any]
    """:class:`GoalInfo` maps."""


@dataclass(frozen=True)
class ForgetRequest(Message):
    """``flo/classifier/forget``: drop a goal and its file."""

    type_name: ClassVar[str] = "forget_request"
    goal_id: Any = None
    """As in :class:`ScoreRequest`: anything that is not one of this instance's goals is ``not_found``."""


# ---- actors --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EvaluateRequest(Message):
    """``flo/actors/evaluate``: roll out action sequences from a scene (the actor checks their shape against
    its action space), or, with ``policy`` instead of ``actions``, one episode of ``steps`` steps acting
    greedily with that policy (a :class:`~common.records.PolicyUpdate` map; its epsilon is ignored)."""

    type_name: ClassVar[str] = "evaluate_request"
    actions: np.ndarray | None = field(
        default=None, metadata={"expect": "an array [B, T, action dims] or [T, action dims]"}
    )
    domain: str | None = field(default=None, metadata={"expect": "a domain name"})
    init: dict[str, Any] | None = field(default=None, metadata={"expect": "a scene map"})
    goal: dict[str, Any] | None = field(default=None, metadata={"expect": "a goal map"})
    seed: int = field(default=0, metadata={"expect": "an int"})
    images: bool = field(default=True, metadata={"expect": "a bool"})
    policy: dict[str, Any] | None = field(
        default=None, metadata={"expect": "a policy_update map", "omit_none": True}
    )
    steps: int = field(default=0, metadata={"expect": "an int"})
    frames_from: int = field(default=0, metadata={"expect": "an int"})
    """Only the frames from this step on come back (``images`` [B, T + 1 - frames_from, ...]); the steps
    before are simulated without rendering where the domain can (arrangement): replaying a known prefix."""

    def __post_init__(self) -> None:
        if not isinstance(self.frames_from, int) or not 0 <= self.frames_from <= MAX_EVAL_STEPS:
            raise CodecError(f"frames_from must be an int in [0, {MAX_EVAL_STEPS}]")
        if (self.actions is None) == (self.policy is None):
            raise CodecError(
                "give either actions (an array [B, T, action dims] or [T, action dims]) or a policy"
            )
        if (
            self.actions is not None
            and self.actions.dtype.kind == "f"
            and not np.all(np.isfinite(self.actions))
        ):
            raise CodecError("actions contain NaN or infinity")
        if self.policy is not None and not 0 < self.steps <= MAX_EVAL_STEPS:
            raise CodecError(f"a policy rollout needs steps in [1, {MAX_EVAL_STEPS}]")

    @property
    def options(self) -> dict[str, Any] | None:
        """The env's ``reset`` options for this request's scene and goal."""
        options = {k: v for k, v in (("init", self.init), ("goal", self.goal)) if v is not None}
        return options or None


@dataclass(frozen=True)
class EvaluateReply(Message):
    type_name: ClassVar[str] = "evaluate_reply"
    states: np.ndarray
    """float32 [B, T+1, D]."""
    metrics: dict[str, Any]
    """Metric name -> float32 [B, T+1] (NaN where a step did not report it)."""
    policy_version: int
    images: np.ndarray | None = field(default=None, metadata={"omit_none": True})
    """uint8 [B, T+1 - frames_from, 64, 64, 3], unless the request asked for none."""
    actions: np.ndarray | None = field(default=None, metadata={"omit_none": True})
    """[1, T, action dims]: the actions a policy rollout took."""


# ---- learner -------------------------------------------------------------------------------------------
ALGORITHMS = ("cem", "dqn", "mpc")
MPC_BUDGET = ("iterations", "population", "elites", "horizon", "aimed_percent")
MODELS = ("learned", "sim")
BUDGET_KEYS = {
    "cem": ("iterations", "population", "elites", "horizon"),
    "mpc": (*MPC_BUDGET, "steps", "stop_on_goal", "settle", "confirm", "confirm_wait_s"),
    "dqn": (
        "steps",
        "learning_starts",
        "train_freq",
        "target_update_interval",
        "exploration_fraction",
        "final_epsilon",
        "explore_mu",
        "learning_rate",
        "gamma",
        "n_steps",
        "publish_every",
        "max_policy_lag",
        "checkpoint_every",
        "keep_false_positives",
        "snapshots",
        "snapshot_every",
    ),
}
"""What a job's ``budget`` may set, per algorithm (the learner's ``CemSettings`` and ``DqnSettings``, the
planner's ``MpcSettings``)."""
REWARD_METHODS = (*METHODS, "oracle")
JOB_STATES = ("running", "done", "failed", "cancelled")


@dataclass(frozen=True)
class JobRequest(Message):
    """``flo/learner/jobs`` (CEM, DQN) and ``flo/planner/jobs`` (MPC): start a job; the reply (a
    :class:`JobStarted`) comes at once."""

    type_name: ClassVar[str] = "job_request"
    domain: str = field(metadata={"expect": "a domain name"})
    reward: dict[str, Any] = field(metadata={"expect": "a map {method, goal_id? | images?}"})
    """``{method: flo | pixel | ae | oracle, goal_id?, images?}``: a goal the classifier holds, or K images
    of success the learner adapts a goal from (``oracle`` needs neither: the task's true distance)."""
    task: dict[str, Any] = field(metadata={"expect": "a map {init, goal} or {data, task_id}"})
    """The start scene and the goal state, inline (``{init, goal}``) or a dataset task (``{data, task_id}``).
    MPC: ``goal`` may be a list of goals, one per subgoal of a compound goal, in cascade order."""
    algorithm: str = field(default="cem", metadata={"expect": f"one of {ALGORITHMS}"})
    budget: dict[str, Any] = field(default_factory=dict, metadata={"expect": "a map of budget settings"})
    """CEM: ``{iterations, population, elites, horizon}`` (defaults 5, 128, 10, 3). DQN: ``{steps, ...}``
    (:data:`BUDGET_KEYS`; default 50,000 env steps)."""
    seed: int = field(default=0, metadata={"expect": "an int"})
    name: str = field(default="", metadata={"expect": f"a string of at most {MAX_NAME} characters"})
    keep: int = field(default=0, metadata={"expect": f"an int from 0 to {MAX_KEEP}"})
    """CEM: the ``keep`` best-scored candidates of every iteration come back in the result as
    ``candidates`` (their final frames, states, scores and true distances): what the reward accepted,
    for mining the classifier's false positives."""
    model: str = field(default="learned", metadata={"expect": f"one of {MODELS}"})
    """MPC: what predicts a candidate's frames: the planner's video model, or the simulator itself (the
    actors' ``evaluate``), which tells planner and model faults from classifier faults."""

    def __post_init__(self) -> None:
        _check_domain(self.domain)
        if self.algorithm not in ALGORITHMS:
            raise CodecError(f"unknown algorithm {self.algorithm!r}; expected one of {ALGORITHMS}")
        method = self.reward.get("method")
        if method not in REWARD_METHODS:
            raise CodecError(f"unknown reward method {method!r}; expected one of {REWARD_METHODS}")
        goal_id, images = self.reward.get("goal_id"), self.reward.get("images")
        if method != "oracle" and (goal_id is None) == (images is None):
            raise CodecError(f"a {method} reward needs exactly one of goal_id and images")
        if goal_id is not None and not isinstance(goal_id, str):
            raise CodecError("reward.goal_id must be a string")
        if images is not None:
            check_images("reward.images", images, 1, MAX_K)
        inline = "init" in self.task and "goal" in self.task
        stored = isinstance(self.task.get("data"), str) and isinstance(self.task.get("task_id"), str)
        if inline == stored:
            raise CodecError("task must be either {init, goal} or {data, task_id}")
        keys = BUDGET_KEYS[self.algorithm]
        unknown = set(self.budget) - set(keys)
        numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.budget.values())
        if unknown or not numbers:
            raise CodecError(f"a {self.algorithm} budget takes numbers {', '.join(keys)}; got {self.budget}")
        _check_name(self.name)
        if not isinstance(self.keep, int) or isinstance(self.keep, bool) or not 0 <= self.keep <= MAX_KEEP:
            raise CodecError(f"keep must be an int from 0 to {MAX_KEEP}")
        if self.keep and self.algorithm != "cem":
            raise CodecError("keep is for CEM jobs: a DQN job has no candidates")
        if self.model not in MODELS:
            raise CodecError(f"unknown model {self.model!r}; expected one of {MODELS}")
        if self.model == "sim" and self.algorithm != "mpc":
            raise CodecError("model is for MPC jobs")
        if method == "oracle" and self.algorithm == "mpc" and self.model != "sim":
            raise CodecError("an oracle cost needs the simulator's states: model sim")


@dataclass(frozen=True)
class JobStarted(Message):
    type_name: ClassVar[str] = "job_started"
    job_id: str


@dataclass(frozen=True)
class JobQuery(Message):
    """``flo/learner/status`` and ``flo/learner/cancel``: one job by id."""

    type_name: ClassVar[str] = "job_query"
    job_id: str = field(metadata={"expect": "a job id (a string)"})


MAX_CANDIDATES = 64


@dataclass(frozen=True)
class CandidatesQuery(Message):
    """``flo/learner/candidates``: a running DQN job's candidate successes, for a person to label."""

    type_name: ClassVar[str] = "candidates_query"
    job_id: str = field(metadata={"expect": "a job id (a string)"})
    n: int = field(default=16, metadata={"expect": f"an int in [1, {MAX_CANDIDATES}]"})

    def __post_init__(self) -> None:
        _check_int("n", self.n, 1, MAX_CANDIDATES)


@dataclass(frozen=True)
class CandidatesReply(Message):
    """A uniform sample of the frames the job's reward fired on since the last such query (each frame is in
    at most one reply)."""

    type_name: ClassVar[str] = "candidates_reply"
    job_id: str
    images: np.ndarray
    """uint8 [n, 64, 64, 3]."""
    obs: np.ndarray
    """float32 [n, obs_dim]: the agent's observation (pose) at each frame."""
    true_success: np.ndarray
    """bool [n]: the simulator's own judgement of each frame's state (what a person's label stands in for)."""
    fired: int
    """Frames the reward fired on since the last query; the sample is drawn from them."""
    env_steps: int
    goal_version: int
    """The newest goal version the job has scored with."""


@dataclass(frozen=True)
class JobStatus(Message):
    """A job as the learner holds it; ``result`` once it is done."""

    type_name: ClassVar[str] = "job_status"
    job_id: str
    name: str
    domain: str
    algorithm: str
    method: str
    state: str
    """``running``, ``done``, ``failed`` or ``cancelled``."""
    progress: dict[str, Any]
    """The latest progress (as published on ``flo/events/learner``)."""
    created: float
    elapsed_s: float
    result: dict[str, Any] | None = field(default=None, metadata={"omit_none": True})
    """``{start_distance, final_distance, final_over_start, best_score, actions, final_image, evaluations,
    seconds}`` (rope CEM)."""
    error: str | None = field(default=None, metadata={"omit_none": True})


@dataclass(frozen=True)
class JobsReply(Message):
    """``flo/learner/list``: every job the learner holds, oldest first."""

    type_name: ClassVar[str] = "jobs_reply"
    jobs: list[Any]
    """:class:`JobStatus` maps without ``result``."""


# ---- planner -------------------------------------------------------------------------------------------
MAX_CONTEXT = 2


@dataclass(frozen=True)
class PlanRequest(Message):
    """``flo/planner/plan``: the next pushes toward a goal from the latest observations, with the video model."""

    type_name: ClassVar[str] = "plan_request"
    images: np.ndarray = field(metadata={"expect": f"{IMAGES} of 1 or {MAX_CONTEXT} context frames"})
    """The latest observations, oldest first."""
    goal_id: str = field(metadata={"expect": "a goal id (a string)"})
    context_actions: np.ndarray | None = field(
        default=None, metadata={"expect": "a float array [C - 1, 4]", "omit_none": True}
    )
    """With two context frames: the push that led from the first to the second."""
    active: int = field(default=0, metadata={"expect": "an int (the episode's cascade position)"})
    budget: dict[str, Any] = field(default_factory=dict, metadata={"expect": "a map of budget settings"})
    """``{iterations, population, elites, horizon}`` (defaults 3, 200, 10, 3)."""
    seed: int = field(default=0, metadata={"expect": "an int"})

    def __post_init__(self) -> None:
        check_images("images", self.images, 1, MAX_CONTEXT)
        _check_int("active", self.active, 0, MAX_SUBGOALS)
        pushes = np.zeros((0, 4)) if self.context_actions is None else self.context_actions
        if (
            pushes.shape != (len(self.images) - 1, 4)
            or pushes.dtype.kind != "f"
            or not np.isfinite(pushes).all()
        ):
            raise CodecError(
                f"context_actions must be the {len(self.images) - 1} pushes [C - 1, 4] between the frames"
            )
        unknown = set(self.budget) - set(MPC_BUDGET)
        numbers = all(isinstance(v, int) and not isinstance(v, bool) for v in self.budget.values())
        if unknown or not numbers:
            raise CodecError(f"a plan budget takes whole numbers {', '.join(MPC_BUDGET)}; got {self.budget}")


@dataclass(frozen=True)
class PlanReply(Message):
    type_name: ClassVar[str] = "plan_reply"
    actions: np.ndarray
    """float32 [H, 4]: the cheapest push sequence found; execute the first and plan again."""
    predicted: np.ndarray
    """uint8 [H, 64, 64, 3]: the frames the video model predicts for it."""
    scores: np.ndarray
    """float32 [H]: the goal's probability (FLO) or distance (pixel, AE) on each predicted frame."""
    cost: float
    seconds: float
    score_seconds: float
    """The part of ``seconds`` spent waiting for the classifier."""


REQUESTS: dict[str, type[Message]] = {
    "flo/classifier/adapt": AdaptRequest,
    "flo/classifier/score": ScoreRequest,
    "flo/classifier/forget": ForgetRequest,
    "flo/classifier/feedback": FeedbackRequest,
    "flo/actors/evaluate": EvaluateRequest,
    "flo/learner/jobs": JobRequest,
    "flo/learner/status": JobQuery,
    "flo/learner/cancel": JobQuery,
    "flo/learner/candidates": CandidatesQuery,
    "flo/planner/plan": PlanRequest,
    "flo/planner/jobs": JobRequest,
    "flo/planner/status": JobQuery,
    "flo/planner/cancel": JobQuery,
}
REPLIES: dict[str, type[Message]] = {
    "flo/classifier/adapt": AdaptReply,
    "flo/classifier/score": ScoreReply,
    "flo/classifier/goals": GoalsReply,
    "flo/classifier/feedback": FeedbackReply,
    "flo/actors/evaluate": EvaluateReply,
    "flo/learner/jobs": JobStarted,
    "flo/learner/status": JobStatus,
    "flo/learner/cancel": JobStatus,
    "flo/learner/list": JobsReply,
    "flo/learner/candidates": CandidatesReply,
    "flo/planner/plan": PlanReply,
    "flo/planner/jobs": JobStarted,
    "flo/planner/status": JobStatus,
    "flo/planner/cancel": JobStatus,
    "flo/planner/list": JobsReply,
}
"""Each documented endpoint's records, by its key under the default prefix (for the protocol doc's test)."""
