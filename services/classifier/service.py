"""The goal-classifier service: adapts few-shot goals and scores images on request (docs/protocol.md).

- ``flo/classifier/adapt``: :class:`~common.messages.AdaptRequest` -> :class:`~common.messages.AdaptReply`.
  A list of image arrays is a compound goal: its subgoals are scored in order (a cascade, Sec. 4.3).
- ``flo/classifier/score``: :class:`~common.messages.ScoreRequest` -> :class:`~common.messages.ScoreReply`.
  Scoring is stateless: the request carries the episode's cascade position (``active``), the reply the next
  one (``next_active``), so episodes scoring one goal never disturb each other. Requests waiting together
  are batched, one forward pass per goal and subgoal.
- ``flo/classifier/feedback``: :class:`~common.messages.FeedbackRequest` -> :class:`~common.messages.FeedbackReply`.
  Images a person (or the simulator's truth) marked as success or not re-adapt a FLO goal: its inner-loop
  adaptation, then :meth:`FloClassifier.refine` on its examples and every label so far. The goal keeps its id
  and gets a new ``version``, which score replies carry and ``flo/events/classifier`` announces (a
  :class:`~common.messages.GoalInfo`); jobs scoring by goal id use it from their next request on.
- ``flo/classifier/goals``: ``{}`` -> :class:`~common.messages.GoalsReply`;
  ``flo/classifier/forget``: :class:`~common.messages.ForgetRequest` -> ``{}``.

Adaptation runs on a worker thread, so scoring other goals goes on meanwhile. Goals (their example images and
settings) are written to ``goals_dir`` before the adapt reply, so a restarted classifier re-adapts them and a
running learner keeps its objective.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import hashlib
import json
import re
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from common import codec
from common.client import ServiceError
from common.domains import DOMAINS
from common.files import atomic_path
from common.keys import RELIABLE
from common.messages import (
    FEEDBACK_WHOLE_NET,
    MAX_FEEDBACK,
    MAX_K,
    AdaptReply,
    AdaptRequest,
    FeedbackReply,
    FeedbackRequest,
    ForgetRequest,
    GoalInfo,
    GoalsReply,
    ScoreReply,
    ScoreRequest,
    check_images,
)
from common.runtime import BAD_REQUEST, LIMIT, NOT_FOUND, UNAVAILABLE, RequestError, Service
from services.classifier.baselines import AEMetric, FloMetric, GoalMetric, GoalScores, PixelMetric
from services.classifier.cascade import advance, cascade_rewards, fires, goal_rewards, hits, scoring_subgoal
from services.classifier.score_cache import ScoreCache

if TYPE_CHECKING:
    from services.classifier.flo import FloClassifier, FloEnsemble

GOAL_ID = re.compile(r"[0-9a-f]{1,64}")
"""What a goal id looks like (a content hash, or a random id of older goals): only such ids are looked up
on the bus, and they are safe as key chunks and file names."""
BULK_IMAGES = 64
"""Score requests with more images than this are scored on a worker thread of their own (torch computes
outside the GIL, so the service loop goes on answering the small ones meanwhile)."""
FLO_FILE = "flo.safetensors"
AE_FILE = "ae.safetensors"
PRETRAINED = Path(__file__).resolve().parent / "pretrained"
"""The shipped checkpoints: ``<domain>/flo.safetensors``, ``ae.safetensors`` and ``card.json`` (how each was
made and what it scored)."""


def checkpoint_path(
    checkpoint_dir: str | Path, domain: str, method: str, pretrained: bool = True
) -> Path | None:
    """Where the ``method`` checkpoint of ``domain`` is: a trained one under ``checkpoint_dir`` first, else the
    shipped one (when ``pretrained``); None when there is neither."""
    name = FLO_FILE if method == "flo" else AE_FILE
    for base in (Path(checkpoint_dir), *((PRETRAINED,) if pretrained else ())):
        if (base / domain / name).is_file():
            return base / domain / name
    return None


def whole_net_domains(text: str) -> set[str]:
    """The domains a ``feedback_whole_net`` value names (comma-separated); ValueError for one that is not."""
    domains = {d.strip() for d in text.split(",") if d.strip()}
    if unknown := sorted(domains - set(DOMAINS)):
        raise ValueError(f"unknown domains {unknown}; choose from {', '.join(DOMAINS)}")
    return domains


def load_flo(
    domain: str, path: str | Path | None = None, checkpoint_dir: str | Path = "runs/classifier"
) -> tuple[Path, FloClassifier | FloEnsemble]:
    """The FLO checkpoint ``path`` (default: the one the service would use for ``domain``) and the
    :class:`FloClassifier` loaded from it, for scripts that score as the service does."""
    from services.classifier.flo import load_classifier

    found = Path(path) if path else checkpoint_path(checkpoint_dir, domain, "flo")
    if found is None:
        raise SystemExit(f"no {domain} FLO checkpoint under {checkpoint_dir} and none shipped")
    return found, load_classifier(found)


@dataclass
class ClassifierConfig:
    """Classifier service settings."""

    checkpoint_dir: str = field(
        default="runs/classifier",
        metadata={"help": "holds <domain>/flo.safetensors and <domain>/ae.safetensors"},
    )
    pretrained: bool = field(
        default=True,
        metadata={"help": "use the shipped checkpoint of a domain that checkpoint_dir has none for"},
    )
    goals_dir: str = field(default="runs/goals", metadata={"help": "where adapted goals are persisted"})
    num_threads: int = field(default=1, metadata={"help": "torch threads for scoring and for adaptation"})
    max_goals: int = field(default=1000, metadata={"help": "goals held at once; more adapts get `limit`"})
    max_goal_mb: float = field(
        default=256.0,
        metadata={
            "help": "MB of goal images (examples and feedback) held and stored at once; beyond: `limit`"
        },
    )
    feedback_margin: float = field(
        default=0.0,
        metadata={
            "help": "feedback: how far (in logits) below the threshold a frame labelled wrong is pushed "
            "(0: just under it)"
        },
    )
    feedback_whole_net: str = field(
        default=FEEDBACK_WHOLE_NET,
        metadata={
            "help": "feedback: domains (comma-separated) whose corrections move every layer, not the head "
            "alone: about 0.05-1 s instead of milliseconds, and an arrangement goal's head alone cannot "
            "separate its false positive from its examples ('' : the head everywhere)"
        },
    )
    score_cache: int = field(
        default=131_072,
        metadata={
            "help": "scores of images already scored against a goal, kept and looked up by content "
            "(about 210 bytes each; 0: off)"
        },
    )


MAX_FEEDBACK_MARGIN = 10.0  # logits: p 0.5 -> 0.00005
FORGOTTEN_KEPT = 1024
"""Goal ids an instance remembers as forgotten (``forget`` answers ok for them, not ``not_found``)."""


@dataclass
class Goal:
    """A goal as the service holds it: its examples (persisted) and their adapted form (recomputed)."""

    goal_id: str
    name: str
    domain: str
    method: str
    examples: list[np.ndarray]
    steps: int | None
    threshold: float | None
    created: float
    checkpoint: str | None = None
    """The checkpoint file it was adapted with (None for pixel goals)."""
    adapted: list[Any] | None = None
    version: int = 1
    feedback: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """Subgoal -> (images, labels) it was corrected with (persisted)."""
    uncorrected: dict[int, Any] = field(default_factory=dict)
    """Subgoal -> its adaptation from the examples alone, kept for the next correction."""
    stale: bool = False
    """Another instance announced a newer version: fetch it on the next score."""

    @property
    def nbytes(self) -> int:
        """Bytes of its images (examples and feedback), in memory and in its goal file."""
        return sum(ex.nbytes for ex in self.examples) + sum(i.nbytes for i, _ in list(self.feedback.values()))

    def describe(self) -> GoalInfo:
        return GoalInfo(
            goal_id=self.goal_id,
            name=self.name,
            domain=self.domain,
            method=self.method,
            k=len(self.examples[0]),
            subgoals=len(self.examples),
            created=self.created,
            threshold=self.threshold,
            checkpoint=self.checkpoint,
            version=self.version,
            feedback=sum(len(labels) for _, labels in self.feedback.values()),
        )


class ClassifierService(Service[ClassifierConfig]):
    """Few-shot goal classifier: adapt a goal from K positive images, then score images against it."""

    name = "classifier"
    Config = ClassifierConfig

    def setup(self) -> None:
        import torch

        self.whole_net_domains = whole_net_domains(self.config.feedback_whole_net)
        if not 0.0 <= self.config.feedback_margin <= MAX_FEEDBACK_MARGIN:
            raise ValueError(f"feedback_margin must be in [0, {MAX_FEEDBACK_MARGIN}] logits")
        torch.set_num_threads(max(1, self.config.num_threads))
        self.metrics: dict[tuple[str, str], GoalMetric] = {}
        self.metrics_lock = threading.Lock()
        self.checkpoints: dict[tuple[str, str], str] = {}  # (domain, method) -> the file its metric came from
        self.goals: dict[str, Goal] = {}
        self.goals_dir = Path(self.config.goals_dir)
        self.goals_dir.mkdir(parents=True, exist_ok=True)
        self._load_goals()
        self.adapter = ThreadPoolExecutor(max_workers=1, thread_name_prefix="classifier-adapt")
        self.bulk = ThreadPoolExecutor(max_workers=1, thread_name_prefix="classifier-bulk")
        self.resources.callback(self.bulk.shutdown, wait=True, cancel_futures=True)
        self._pending_lock = threading.Lock()
        self._pending = (0, 0)  # (goals, bytes) queued on the adapter: counted against the caps
        self.resources.callback(self.adapter.shutdown, wait=True, cancel_futures=True)
        self.queryable(self.keys.endpoint("classifier", "adapt"), self.adapt, request=AdaptRequest)
        self.batch_queryable(
            self.keys.endpoint("classifier", "score"), self.score_batch, request=ScoreRequest
        )
        # this instance's own score endpoint, so that a learner can spread its requests over the instances
        self.batch_queryable(
            self.keys.instance_endpoint("classifier", self.instance, "score"),
            self.score_batch,
            request=ScoreRequest,
        )
        # goals are shared: any instance hands out the goals it holds, and drops one any instance forgot
        self.queryable(self.keys.goal(), self.hand_out, with_key=True)
        self.forgotten = self.publisher(self.keys.forgotten(), RELIABLE)
        self.subscribe(self.keys.forgotten(), self._on_forgotten)
        self.subscribe(self.keys.events("classifier"), self._on_goal_event)
        self.scored = 0  # score requests answered (the share of each instance shows in info)
        self.score_cache = ScoreCache(self.config.score_cache)
        self._fetching: dict[str, list[tuple[ScoreRequest, Future[ScoreReply]]]] = {}
        self._adapting: dict[str, Future[AdaptReply]] = {}  # goal id -> its adaptation under way
        self._forgotten: collections.OrderedDict[str, None] = collections.OrderedDict()
        """Goal ids forgotten lately, here or by another instance (``forget`` is idempotent for them)."""
        self.queryable(self.keys.endpoint("classifier", "feedback"), self.feedback, request=FeedbackRequest)
        self.events = self.publisher(self.keys.events("classifier"), RELIABLE)
        self.queryable(self.keys.endpoint("classifier", "goals"), self.list_goals)
        self.queryable(self.keys.endpoint("classifier", "forget"), self.forget, request=ForgetRequest)

    def summary(self) -> dict[str, Any]:
        loaded = {f"{d}/{m}": path for (d, m), path in self.checkpoints.items()}
        return {
            **super().summary(),
            "goals": len(self.goals),
            "checkpoints": loaded,
            "scored": self.scored,
            "cached_scores": self.score_cache.stats(),
        }

    # ---- metrics ------------------------------------------------------------------------------------
    def metric(self, domain: str, method: str) -> GoalMetric:
        with self.metrics_lock:
            if (domain, method) not in self.metrics:
                self.metrics[(domain, method)] = self._load_metric(domain, method)
            return self.metrics[(domain, method)]

    def _load_metric(self, domain: str, method: str) -> GoalMetric:
        if method == "pixel":
            return PixelMetric()
        path = checkpoint_path(self.config.checkpoint_dir, domain, method, self.config.pretrained)
        if path is None:
            hint = f"flo meta-train {domain}" if method == "flo" else f"flo train-ae {domain}"
            missing = Path(self.config.checkpoint_dir) / domain / (FLO_FILE if method == "flo" else AE_FILE)
            raise RequestError(
                UNAVAILABLE, f"no {method} checkpoint for {domain!r} at {missing}; create it with `{hint}`"
            )
        self.log.info("%s %s: %s", domain, method, path)
        self.checkpoints[(domain, method)] = str(path)
        if method == "flo":
            from services.classifier.flo import load_classifier

            return FloMetric(load_classifier(path))
        from services.classifier.autoencoder import load_autoencoder

        return AEMetric(load_autoencoder(path)[0])

    # ---- adapt --------------------------------------------------------------------------------------
    def adapt(self, request: AdaptRequest) -> Future[AdaptReply]:
        domain = str(request.domain)  # checked by the record
        metric = self.metric(domain, request.method)  # fails fast (checkpoint missing) before queuing
        threshold = request.threshold
        if threshold is None and isinstance(metric, FloMetric):
            threshold = float(metric.classifier.threshold)
        examples = request.subgoals
        if threshold is None and len(examples) > 1:
            raise RequestError(
                BAD_REQUEST, f"a compound {request.method} goal needs a threshold (a distance bound)"
            )
        goal_id = content_id(domain, request.method, request.steps, threshold, request.name or "", examples)
        held = self.goals.get(goal_id)
        if held is not None:  # the same goal again: nothing to adapt
            done: Future[AdaptReply] = Future()
            done.set_result(_adapt_reply(held))
            return done
        if goal_id in self._adapting:  # the same goal already on its way (a client asking again)
            return self._adapting[goal_id]
        nbytes = sum(ex.nbytes for ex in examples)
        self._check_room(nbytes)
        goal = Goal(
            goal_id,
            request.name or "",
            domain,
            request.method,
            examples,
            request.steps,
            threshold,
            time.time(),
        )
        with self._pending_lock:
            self._pending = (self._pending[0] + 1, self._pending[1] + nbytes)
        future = self.adapter.submit(self._adapt_and_keep, goal, metric)
        self._adapting[goal_id] = future
        future.add_done_callback(lambda _done: self._settle(1, nbytes))
        future.add_done_callback(lambda _done: self._adapting.pop(goal_id, None))
        return future

    def _settle(self, goals: int, nbytes: int) -> None:
        """An adapt or feedback queued on the worker has ended (its goal held now, or refused)."""
        with self._pending_lock:
            self._pending = (self._pending[0] - goals, self._pending[1] - nbytes)

    def _adapt_and_keep(self, goal: Goal, metric: GoalMetric) -> AdaptReply:
        adapted = []
        for index in range(len(goal.examples)):
            self.check_stop()  # a goal whose adapt reply said `unavailable` must not be saved and restored
            adapted.append(self._adapt_one(metric, goal, index))
        self.check_stop()
        goal.adapted = adapted
        goal.checkpoint = self.checkpoints.get((goal.domain, goal.method))
        held = self.goals.get(goal.goal_id)
        if held is not None:  # fetched from another instance meanwhile: that one (maybe corrected) stays
            return _adapt_reply(held)
        self._save_goal(goal)
        self.goals[goal.goal_id] = goal
        self.log.info(
            "adapted goal %s (%s, %s, %d subgoals)",
            goal.goal_id,
            goal.domain,
            goal.method,
            len(goal.examples),
        )
        return _adapt_reply(goal)

    def _adapt_one(self, metric: GoalMetric, goal: Goal, index: int) -> Any:
        """Subgoal ``index`` adapted from its examples, then corrected with its feedback (if any)."""
        examples = goal.examples[index]
        if isinstance(metric, FloMetric) and goal.steps is not None:
            adapted = metric.classifier.adapt(examples, steps=goal.steps)
        else:
            adapted = metric.adapt(examples)
        if isinstance(metric, FloMetric):
            goal.uncorrected[index] = adapted
        if index in goal.feedback and isinstance(metric, FloMetric) and goal.threshold is not None:
            images, labels = goal.feedback[index]
            adapted, _steps, _probs = self._refine(metric, goal, adapted, examples, images, labels)
        return adapted

    def _goal_bytes(self) -> int:
        return sum(g.nbytes for g in list(self.goals.values()))

    def _check_room(self, adding: int, new_goal: bool = True) -> None:
        """Refuse (``limit``) what would take the held goals past ``max_goals`` or ``max_goal_mb``: a client
        flooding ``adapt`` cannot fill memory or the disk, and every goal already held stays."""
        with self._pending_lock:  # goals queued for adaptation count as held
            queued, queued_bytes = self._pending
        if new_goal and len(self.goals) + queued >= self.config.max_goals:
            raise RequestError(
                LIMIT,
                f"{len(self.goals) + queued} goals held or being adapted, the most this classifier keeps "
                "(max_goals); forget some",
            )
        cap = int(self.config.max_goal_mb * 2**20)
        held = self._goal_bytes() + queued_bytes
        if held + adding > cap:
            raise RequestError(
                LIMIT,
                f"goal images would take {(held + adding) / 2**20:.1f} MB, over max_goal_mb "
                f"{self.config.max_goal_mb:g}; forget some goals",
            )

    # ---- feedback -----------------------------------------------------------------------------------
    def feedback(self, request: FeedbackRequest) -> Future[FeedbackReply]:
        goal = self.goals.get(request.goal_id) if isinstance(request.goal_id, str) else None
        if goal is None:
            raise RequestError(NOT_FOUND, f"unknown goal {request.goal_id!r}")
        if goal.method != "flo" or goal.threshold is None:
            raise RequestError(
                BAD_REQUEST, f"feedback re-adapts flo goals; {goal.goal_id} is a {goal.method} goal"
            )
        if request.subgoal >= len(goal.examples):
            raise RequestError(BAD_REQUEST, f"subgoal must be below the goal's {len(goal.examples)}")
        metric = self.metric(goal.domain, goal.method)
        assert isinstance(metric, FloMetric)
        nbytes = request.images.nbytes
        self._check_room(nbytes, new_goal=False)
        with self._pending_lock:
            self._pending = (self._pending[0], self._pending[1] + nbytes)
        future = self.adapter.submit(self._refine_and_keep, goal, metric, request)
        future.add_done_callback(lambda _done: self._settle(0, nbytes))
        return future

    def _refine(
        self,
        metric: FloMetric,
        goal: Goal,
        adapted: Any,
        examples: np.ndarray,
        images: np.ndarray,
        labels: np.ndarray,
    ) -> tuple[Any, int, np.ndarray]:
        """A goal's adaptation corrected with its labelled images, as this service's settings say."""
        assert goal.threshold is not None
        whole_net = goal.domain in self.whole_net_domains
        return metric.classifier.refine(
            adapted,
            examples,
            images,
            labels,
            goal.threshold,
            margin=self.config.feedback_margin,
            whole_net=whole_net,
        )

    def _refine_and_keep(self, goal: Goal, metric: FloMetric, request: FeedbackRequest) -> FeedbackReply:
        started = time.perf_counter()
        index, clf = request.subgoal, metric.classifier
        if goal.adapted is None:  # restored from disk and not scored yet
            goal.adapted = [self._adapt_one(metric, goal, i) for i in range(len(goal.examples))]
            goal.checkpoint = self.checkpoints.get((goal.domain, goal.method))
        before = clf.score(goal.adapted[index], request.images)
        labels = np.asarray(request.labels, np.int64)
        if index in goal.feedback:  # every label so far, the newest kept when there are too many
            old_images, old_labels = goal.feedback[index]
            images = np.concatenate([old_images, request.images])[-MAX_FEEDBACK:]
            labels = np.concatenate([old_labels, labels])[-MAX_FEEDBACK:]
        else:
            images = np.ascontiguousarray(request.images)
        examples = goal.examples[index]
        params, steps, p_all = self._refine(metric, goal, goal.uncorrected[index], examples, images, labels)
        after = p_all[-len(request.images) :]
        want = np.concatenate([np.ones(len(examples), bool), labels == 1])
        self.check_stop()
        if self.goals.get(goal.goal_id) is not goal:  # forgotten (or replaced) while it was being corrected
            raise RequestError(NOT_FOUND, f"goal {goal.goal_id!r} was forgotten meanwhile")
        goal.feedback[index] = (images, labels)
        adapted = list(goal.adapted)
        adapted[index] = params
        goal.adapted = adapted  # one assignment: scoring sees the old version or the new, never a mix
        goal.version += 1
        self._save_goal(goal)
        self.events.put(goal.describe().encode())
        self.log.info(
            "goal %s: version %d after feedback on %d images", goal.goal_id, goal.version, len(labels)
        )
        return FeedbackReply(
            goal_id=goal.goal_id,
            version=goal.version,
            steps=steps,
            probs_before=before.astype(np.float32),
            probs_after=after.astype(np.float32),
            settled=bool(((p_all >= goal.threshold) == want).all()),
            seconds=time.perf_counter() - started,
        )

    # ---- score --------------------------------------------------------------------------------------
    def score_batch(self, requests: list[ScoreRequest]) -> list[ScoreReply | Exception | Future[ScoreReply]]:
        """One forward pass per (goal, scoring subgoal) over the images of every waiting request; a bulk
        request (more than ``BULK_IMAGES``) is scored on the bulk worker instead, so that clients sending the
        largest requests in a loop do not hold up everyone's small ones (``make bench BENCH=flood``)."""
        replies: list[Any] = [RequestError(BAD_REQUEST, "not scored")] * len(requests)
        small = []
        self.scored += len(requests)
        for i, request in enumerate(requests):
            goal_id = request.goal_id
            held = self.goals.get(goal_id) if isinstance(goal_id, str) else None
            if isinstance(goal_id, str) and GOAL_ID.fullmatch(goal_id) and (held is None or held.stale):
                replies[i] = self._fetch_then_score(request)
            elif len(request.images) > BULK_IMAGES:
                replies[i] = self.bulk.submit(self._score_one, request)
            else:
                small.append(i)
        for i, reply in zip(small, self._score_requests([requests[i] for i in small]), strict=True):
            replies[i] = reply
        return replies

    # ---- goals shared between instances ---------------------------------------------------------------
    def hand_out(self, _request: dict[str, Any], key: str) -> dict[str, Any]:
        """``flo/goals/<goal_id>``: a goal this instance holds, whole (examples, settings, feedback),
        for another instance to re-adapt; ``not_found`` when it holds none by that id."""
        goal_id = key.rsplit("/", 1)[-1]
        goal = self.goals.get(goal_id)
        if goal is None:
            raise RequestError(NOT_FOUND, f"{self.instance} holds no goal {goal_id!r}")
        return goal_to_wire(goal)

    def _fetch_then_score(self, request: ScoreRequest) -> Future[ScoreReply]:
        """A goal another instance adapted: ask every instance for it (the newest version wins), keep it,
        then score. Requests for the same goal wait on one fetch."""
        goal_id = str(request.goal_id)
        future: Future[ScoreReply] = Future()
        waiting = self._fetching.setdefault(goal_id, [])
        waiting.append((request, future))
        if len(waiting) == 1:
            asked = self.query_all(self.keys.goal(goal_id))
            asked.add_done_callback(functools.partial(self._fetched, goal_id))
        return future

    def _fetched(self, goal_id: str, done: Future[list[Any]]) -> None:  # the service loop
        waiting = self._fetching.pop(goal_id, [])
        error: RequestError | None = None
        try:
            replies = done.result()
            held = self.goals.get(goal_id)
            found = [r for r in replies if isinstance(r, dict) and isinstance(r.get("version"), int)]
            newest = max(found, key=lambda r: int(r["version"]), default=None)
            if newest is not None and (held is None or newest["version"] > held.version):
                goal = goal_from_wire(newest, goal_id)
                if held is None:
                    self._check_room(goal.nbytes)
                self.goals[goal_id] = goal
                self._save_goal(goal)
                self.log.info("goal %s (version %d) fetched from another instance", goal_id, goal.version)
            elif held is not None:
                held.stale = False  # nobody has a newer one: the copy held is the newest there is
            elif any(isinstance(r, ServiceError) and r.code != NOT_FOUND for r in replies):
                error = RequestError(
                    UNAVAILABLE, f"goal {goal_id!r}: an instance that may hold it did not answer"
                )
            else:
                error = RequestError(
                    NOT_FOUND, f"unknown goal {goal_id!r}; adapt one first (flo/classifier/adapt)"
                )
        except RequestError as exc:
            error = exc
        except Exception as exc:  # noqa: BLE001 - a peer's unusable reply, a full disk: every waiter is answered
            error = RequestError(UNAVAILABLE, f"goal {goal_id!r} could not be fetched: {exc}")
        for request, future in waiting:
            if error is not None:
                future.set_exception(error)
                continue
            try:
                future.set_result(self._score_one(request))
            except Exception as exc:  # noqa: BLE001 - the request's error reply
                future.set_exception(exc)

    def _on_forgotten(self, message: dict[str, Any], _key: str) -> None:
        goal_id = message.get("goal_id")
        if not isinstance(goal_id, str):
            return
        self._remember_forgotten(goal_id)
        if self.goals.pop(goal_id, None) is not None:
            (self.goals_dir / f"{goal_id}.npz").unlink(missing_ok=True)
            self.log.info("goal %s forgotten (by another instance)", goal_id)

    def _remember_forgotten(self, goal_id: str) -> None:
        self._forgotten[goal_id] = None
        self._forgotten.move_to_end(goal_id)
        while len(self._forgotten) > FORGOTTEN_KEPT:
            self._forgotten.popitem(last=False)

    def _on_goal_event(self, message: dict[str, Any], _key: str) -> None:
        """Another instance made a new version (feedback): the copy held is stale, and the next score fetches
        the newest (the stale copy, file included, stays until then, and serves if the fetch finds none)."""
        goal_id = message.get("goal_id")
        goal = self.goals.get(goal_id) if isinstance(goal_id, str) else None
        version = message.get("version")
        if goal is not None and isinstance(version, int) and version > goal.version:
            goal.stale = True

    def _score_one(self, request: ScoreRequest) -> ScoreReply:
        reply = self._score_requests([request])[0]
        if isinstance(reply, Exception):
            raise reply
        return reply

    def _score_requests(self, requests: list[ScoreRequest]) -> list[ScoreReply | Exception]:
        replies: list[ScoreReply | Exception] = [RequestError(BAD_REQUEST, "not scored")] * len(requests)
        groups: dict[tuple[str, int, str], list[int]] = {}
        for i, request in enumerate(requests):
            goal = self.goals.get(request.goal_id) if isinstance(request.goal_id, str) else None
            if goal is None:
                replies[i] = RequestError(
                    NOT_FOUND, f"unknown goal {request.goal_id!r}; adapt one first (flo/classifier/adapt)"
                )
            elif request.active > len(goal.examples):
                replies[i] = RequestError(
                    BAD_REQUEST, f"active must be at most the goal's {len(goal.examples)} subgoals"
                )
            else:
                index = scoring_subgoal(request.active, len(goal.examples))
                groups.setdefault((goal.goal_id, index, request.precision), []).append(i)
        for (goal_id, index, precision), members in groups.items():
            try:
                scored = self._score_group(
                    self.goals[goal_id], index, [requests[i] for i in members], precision
                )
                for i, reply in zip(members, scored, strict=True):
                    replies[i] = reply
            except RequestError as exc:
                for i in members:
                    replies[i] = exc
        return replies

    def _score_group(
        self, goal: Goal, index: int, requests: list[ScoreRequest], precision: str = "float32"
    ) -> list[ScoreReply]:
        metric = self.metric(goal.domain, goal.method)
        if goal.adapted is None:  # a goal loaded from disk: adapt on first use
            goal.adapted = [self._adapt_one(metric, goal, i) for i in range(len(goal.examples))]
            goal.checkpoint = self.checkpoints.get((goal.domain, goal.method))
        n_sub = len(goal.examples)
        # bfloat16 for FLO nets only: a pixel or AE distance is a sum over thousands of terms, which bf16
        # would round away
        bf16 = precision == "bfloat16" and goal.method == "flo"
        adapted = goal.adapted[index]
        with _bfloat16() if bf16 else contextlib.nullcontext():
            scores = self.score_cache.score(
                (goal.goal_id, goal.version, index, bf16),
                np.concatenate([r.images for r in requests]),
                lambda images: metric.score(adapted, images),
            )
        replies = []
        offset = 0
        for request in requests:
            part = _rows(scores, offset, offset + len(request.images))
            offset += len(request.images)
            # Probabilities are cut at the goal's threshold: the checkpoint's unless adapt was given one.
            reward = goal_rewards(part, goal.threshold)
            # The last image is the current observation: the episode's cascade advances when it fires.
            fired = goal.threshold is not None and fires(part, goal.threshold)
            step = advance(request.active, n_sub, fired)
            replies.append(
                ScoreReply(
                    rewards=cascade_rewards(request.active, n_sub, reward),
                    active=step.active,
                    next_active=step.next_active,
                    subgoals=n_sub,
                    advanced=step.advanced,
                    done=step.done,
                    probs=None if part.distance is not None else np.asarray(part.confidence, np.float32),
                    distances=None if part.distance is None else np.asarray(part.distance, np.float32),
                    version=goal.version,
                    fired=bool(fired),
                    hits=None if goal.threshold is None else hits(part, goal.threshold),
                )
            )
        return replies

    # ---- goals --------------------------------------------------------------------------------------
    def list_goals(self, _request: dict[str, Any]) -> GoalsReply:
        ordered = sorted(
            list(self.goals.values()), key=lambda g: g.created
        )  # a copy: adapt adds from its thread
        return GoalsReply(goals=[g.describe().to_wire() for g in ordered])

    def forget(self, request: ForgetRequest) -> dict[str, Any] | Future[dict[str, Any]]:
        """Drops the goal here and, through ``flo/forgotten``, in every other instance; known to
        none of them: ``not_found``."""
        if not isinstance(request.goal_id, str):
            raise RequestError(NOT_FOUND, f"unknown goal {request.goal_id!r}")
        goal_id = request.goal_id
        if self.goals.pop(goal_id, None) is not None:
            (self.goals_dir / f"{goal_id}.npz").unlink(missing_ok=True)
            self._remember_forgotten(goal_id)
            self.forgotten.put(codec.encode({"goal_id": goal_id}))
            return {}
        reply: Future[dict[str, Any]] = Future()

        def asked(done: Future[list[Any]]) -> None:
            if any(isinstance(r, dict) for r in done.result()):
                self.forgotten.put(codec.encode({"goal_id": goal_id}))
                reply.set_result({})
            elif goal_id in self._forgotten:
                # a forget query reaches every instance: the one that held the goal may have dropped it
                # (and said so) before this one looked, which is a goal forgotten, not an unknown one
                reply.set_result({})
            else:
                reply.set_exception(RequestError(NOT_FOUND, f"unknown goal {goal_id!r}"))

        self.query_all(self.keys.goal(goal_id)).add_done_callback(asked)
        return reply

    def _save_goal(self, goal: Goal) -> None:
        info = goal.describe()
        meta = {
            "goal_id": info.goal_id,
            "name": info.name,
            "domain": info.domain,
            "method": info.method,
            "created": info.created,
            "threshold": info.threshold,
            "steps": goal.steps,
            "version": goal.version,
        }
        arrays = {f"examples_{i}": ex for i, ex in enumerate(goal.examples)}
        for i, (images, labels) in goal.feedback.items():
            arrays[f"feedback_images_{i}"], arrays[f"feedback_labels_{i}"] = images, labels
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        with atomic_path(self.goals_dir / f"{goal.goal_id}.npz", suffix=".npz") as tmp:
            np.savez(tmp, **arrays)  # type: ignore[arg-type]

    def _load_goals(self) -> None:
        for path in sorted(self.goals_dir.glob("*.npz")):
            if path.name.startswith("."):
                continue
            try:
                with np.load(path, allow_pickle=False) as z:
                    meta = json.loads(z["meta"].tobytes().decode())
                    count = len([k for k in z.files if k.startswith("examples_")])
                    examples = [z[f"examples_{i}"] for i in range(count)]
                    feedback = {
                        i: (z[f"feedback_images_{i}"], z[f"feedback_labels_{i}"])
                        for i in range(count)
                        if f"feedback_images_{i}" in z.files
                    }
            except (OSError, ValueError, KeyError) as exc:
                self.log.warning("skipping unreadable goal file %s: %s", path, exc)
                continue
            self.goals[meta["goal_id"]] = Goal(
                meta["goal_id"],
                meta["name"],
                meta["domain"],
                meta["method"],
                examples,
                meta["steps"],
                meta["threshold"],
                meta["created"],
                version=int(meta.get("version", 1)),
                feedback=feedback,
            )
        if self.goals:
            self.log.info("restored %d goals from %s", len(self.goals), self.goals_dir)


def content_id(
    domain: str,
    method: str,
    steps: int | None,
    threshold: float | None,
    name: str,
    examples: list[np.ndarray],
) -> str:
    """A goal's id from what defines it, so every instance (and a second adapt of the same images under the
    same name) agrees. The name is part of it: two users' goals from the same images stay apart, each with
    its own feedback."""
    digest = hashlib.sha256(json.dumps([domain, method, steps, threshold, name]).encode())
    for ex in examples:
        digest.update(str(ex.shape).encode())
        digest.update(np.ascontiguousarray(ex).tobytes())
    return digest.hexdigest()[:16]


def _adapt_reply(goal: Goal) -> AdaptReply:
    info = goal.describe()
    return AdaptReply(
        goal_id=info.goal_id, threshold=info.threshold, k=info.k, method=info.method, subgoals=info.subgoals
    )


def goal_to_wire(goal: Goal) -> dict[str, Any]:
    return {
        "goal_id": goal.goal_id,
        "name": goal.name,
        "domain": goal.domain,
        "method": goal.method,
        "examples": list(goal.examples),
        "steps": goal.steps,
        "threshold": goal.threshold,
        "created": goal.created,
        "version": goal.version,
        "feedback": [[i, images, labels] for i, (images, labels) in sorted(goal.feedback.items())],
    }


def goal_from_wire(m: dict[str, Any], goal_id: str) -> Goal:
    """A goal another instance handed out, under the id it was asked for (never a name from the reply)."""
    examples = [check_images("examples", ex, 1, MAX_K) for ex in m["examples"]]
    return Goal(
        goal_id,
        str(m["name"]),
        str(m["domain"]),
        str(m["method"]),
        examples,
        None if m["steps"] is None else int(m["steps"]),
        None if m["threshold"] is None else float(m["threshold"]),
        float(m["created"]),
        version=int(m["version"]),
        feedback={int(i): (np.asarray(images), np.asarray(labels)) for i, images, labels in m["feedback"]},
    )


def _bfloat16() -> Any:
    import torch  # as in setup: this module imports torch only where it computes

    return torch.autocast("cpu", dtype=torch.bfloat16)


def _rows(scores: GoalScores, start: int, stop: int) -> GoalScores:
    """One request's share of a batch's scores."""
    distance = None if scores.distance is None else scores.distance[start:stop]
    return GoalScores(scores.confidence[start:stop], scores.reward[start:stop], distance)


SERVICE = ClassifierService
