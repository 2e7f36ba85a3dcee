"""The goal-classifier service: adapts few-shot goals and scores images on request (docs/protocol.md).

- ``flo/classifier/adapt``: ``{domain, images [K,64,64,3] uint8 | [array, ...], method?, name?, steps?,
  threshold?}`` -> ``{goal_id, threshold, k, method, subgoals}``. A list of image arrays is a compound goal: its
  subgoals are scored in order (a cascade, Sec. 4.3).
- ``flo/classifier/score``: ``{goal_id, images [N,64,64,3] uint8, reset?}`` -> ``{probs | distances, rewards,
  active, subgoals, advanced, done}``. Requests waiting together are batched, one forward pass per goal.
- ``flo/classifier/goals``: ``{}`` -> ``{goals: [{goal_id, name, domain, method, k, created, subgoals,
  threshold}]}``;
  ``flo/classifier/forget``: ``{goal_id}`` -> ``{}``.

Adaptation runs on a worker thread, so scoring other goals goes on meanwhile. Goals (their example images and
settings) are written to ``goals_dir`` before the adapt reply, so a restarted classifier re-adapts them and a
running learner keeps its objective.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
import uuid
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.service import BAD_REQUEST, NOT_FOUND, UNAVAILABLE, RequestError, Service
from services.actors.envs import DOMAINS
from services.classifier.baselines import AEMetric, FloMetric, GoalMetric, PixelMetric
from services.classifier.reward import thresholded_reward

METHODS = ("flo", "pixel", "ae")
MAX_K = 64
MAX_SUBGOALS = 16
MAX_SCORE_IMAGES = 1024
MAX_STEPS = 100
IMAGE_SHAPE = (64, 64, 3)
FLO_FILE = "flo.safetensors"
AE_FILE = "ae.safetensors"


@dataclass
class ClassifierConfig:
    """Classifier service settings."""

    checkpoint_dir: str = field(
        default="runs/classifier",
        metadata={"help": "holds <domain>/flo.safetensors and <domain>/ae.safetensors"},
    )
    goals_dir: str = field(default="runs/goals", metadata={"help": "where adapted goals are persisted"})
    num_threads: int = field(default=1, metadata={"help": "torch threads for scoring and for adaptation"})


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
    adapted: list[Any] | None = None
    active: int = 0

    def describe(self) -> dict[str, Any]:
        return {
            "goal_id": self.goal_id,
            "name": self.name,
            "domain": self.domain,
            "method": self.method,
            "k": len(self.examples[0]),
            "subgoals": len(self.examples),
            "created": self.created,
            "threshold": self.threshold,
        }


class ClassifierService(Service):
    """Few-shot goal classifier: adapt a goal from K positive images, then score images against it."""

    name = "classifier"
    Config = ClassifierConfig

    def setup(self) -> None:
        import torch

        torch.set_num_threads(max(1, self.config.num_threads))
        self.metrics: dict[tuple[str, str], GoalMetric] = {}
        self.metrics_lock = threading.Lock()
        self.goals: dict[str, Goal] = {}
        self.goals_dir = Path(self.config.goals_dir)
        self.goals_dir.mkdir(parents=True, exist_ok=True)
        self._load_goals()
        self.adapter = ThreadPoolExecutor(max_workers=1, thread_name_prefix="classifier-adapt")
        self.queryable(self.keys.endpoint("classifier", "adapt"), self.adapt)
        self.batch_queryable(self.keys.endpoint("classifier", "score"), self.score_batch)
        self.queryable(self.keys.endpoint("classifier", "goals"), self.list_goals)
        self.queryable(self.keys.endpoint("classifier", "forget"), self.forget)

    def teardown(self) -> None:
        if hasattr(self, "adapter"):
            self.adapter.shutdown(wait=True, cancel_futures=True)

    def summary(self) -> dict[str, Any]:
        return {**super().summary(), "goals": len(getattr(self, "goals", {}))}

    # ---- metrics ------------------------------------------------------------------------------------
    def metric(self, domain: str, method: str) -> GoalMetric:
        with self.metrics_lock:
            if (domain, method) not in self.metrics:
                self.metrics[(domain, method)] = self._load_metric(domain, method)
            return self.metrics[(domain, method)]

    def _load_metric(self, domain: str, method: str) -> GoalMetric:
        if method == "pixel":
            return PixelMetric()
        path = Path(self.config.checkpoint_dir) / domain / (FLO_FILE if method == "flo" else AE_FILE)
        if not path.is_file():
            hint = f"flo meta-train {domain}" if method == "flo" else f"flo train-ae {domain}"
            raise RequestError(
                UNAVAILABLE, f"no {method} checkpoint for {domain!r} at {path}; create it with `{hint}`"
            )
        if method == "flo":
            from services.classifier.flo import FloClassifier

            return FloMetric(FloClassifier.from_checkpoint(path))
        from services.classifier.autoencoder import load_autoencoder

        return AEMetric(load_autoencoder(path)[0])

    def _default_threshold(self, metric: GoalMetric) -> float | None:
        classifier = getattr(metric, "classifier", None)
        return float(classifier.threshold) if classifier is not None else None

    # ---- adapt --------------------------------------------------------------------------------------
    def adapt(self, request: dict[str, Any]) -> Future[dict[str, Any]]:
        domain = request.get("domain")
        if domain not in DOMAINS:
            raise RequestError(BAD_REQUEST, f"unknown domain {domain!r}; expected one of {sorted(DOMAINS)}")
        method = request.get("method", "flo")
        if method not in METHODS:
            raise RequestError(BAD_REQUEST, f"unknown method {method!r}; expected one of {METHODS}")
        raw = request.get("images")
        examples = [_images(x, "images", 1, MAX_K) for x in (raw if isinstance(raw, list) else [raw])]
        if not 1 <= len(examples) <= MAX_SUBGOALS:
            raise RequestError(BAD_REQUEST, f"a compound goal has 1 to {MAX_SUBGOALS} subgoals")
        steps = _optional_int(request, "steps", 0, MAX_STEPS)
        threshold = _optional_float(request, "threshold")
        name = request.get("name") or ""
        if not isinstance(name, str) or len(name) > 200:
            raise RequestError(BAD_REQUEST, "name must be a string of at most 200 characters")
        metric = self.metric(domain, method)  # fails fast (checkpoint missing) before queuing work
        if threshold is None:
            threshold = self._default_threshold(metric)
        if threshold is None and len(examples) > 1:
            raise RequestError(BAD_REQUEST, f"a compound {method} goal needs a threshold (a distance bound)")
        goal = Goal(uuid.uuid4().hex[:12], name, domain, method, examples, steps, threshold, time.time())
        return self.adapter.submit(self._adapt_and_keep, goal, metric)

    def _adapt_and_keep(self, goal: Goal, metric: GoalMetric) -> dict[str, Any]:
        goal.adapted = [self._adapt_one(metric, goal, ex) for ex in goal.examples]
        self._save_goal(goal)
        self.goals[goal.goal_id] = goal
        self.log.info(
            "adapted goal %s (%s, %s, %d subgoals)",
            goal.goal_id,
            goal.domain,
            goal.method,
            len(goal.examples),
        )
        d = goal.describe()
        return {k: d[k] for k in ("goal_id", "threshold", "k", "method", "subgoals")}

    @staticmethod
    def _adapt_one(metric: GoalMetric, goal: Goal, examples: np.ndarray) -> Any:
        if goal.method == "flo" and goal.steps is not None:
            return metric.classifier.adapt(examples, steps=goal.steps)  # type: ignore[attr-defined]
        return metric.adapt(examples)

    # ---- score --------------------------------------------------------------------------------------
    def score_batch(self, requests: list[dict[str, Any]]) -> list[dict[str, Any] | Exception]:
        parsed: list[tuple[Goal, np.ndarray, bool] | Exception] = []
        for request in requests:
            try:
                parsed.append(self._parse_score(request))
            except RequestError as exc:
                parsed.append(exc)
        # One forward pass per (goal, active subgoal) over every waiting request's images.
        groups: dict[tuple[str, int], list[int]] = {}
        for i, item in enumerate(parsed):
            if not isinstance(item, Exception):
                goal, _images, reset = item
                if reset:
                    goal.active = 0
                groups.setdefault((goal.goal_id, goal.active), []).append(i)
        replies: list[dict[str, Any] | Exception] = [p if isinstance(p, Exception) else {} for p in parsed]
        for (goal_id, active), members in groups.items():
            goal = self.goals[goal_id]
            try:
                self._score_group(goal, active, members, parsed, replies)
            except RequestError as exc:
                for i in members:
                    replies[i] = exc
        return replies

    def _parse_score(self, request: dict[str, Any]) -> tuple[Goal, np.ndarray, bool]:
        goal_id = request.get("goal_id")
        goal = self.goals.get(goal_id) if isinstance(goal_id, str) else None
        if goal is None:
            raise RequestError(NOT_FOUND, f"unknown goal {goal_id!r}; adapt one first (flo/classifier/adapt)")
        images = _images(request.get("images"), "images", 1, MAX_SCORE_IMAGES)
        return goal, images, bool(request.get("reset", False))

    def _score_group(
        self, goal: Goal, active: int, members: list[int], parsed: list[Any], replies: list[Any]
    ) -> None:
        metric = self.metric(goal.domain, goal.method)
        if goal.adapted is None:  # a goal loaded from disk: adapt on first use
            goal.adapted = [self._adapt_one(metric, goal, ex) for ex in goal.examples]
        n_sub = len(goal.examples)
        index = min(active, n_sub - 1)
        images = np.concatenate([parsed[i][1] for i in members])
        scores = metric.score(goal.adapted[index], images)
        offset = 0
        for i in members:
            n = len(parsed[i][1])
            conf = scores.confidence[offset : offset + n]
            if scores.distance is None and goal.threshold is not None:
                # Probabilities are cut at the goal's threshold: the checkpoint's unless adapt was given one.
                reward = thresholded_reward(conf, goal.threshold)
            else:
                reward = np.asarray(scores.reward[offset : offset + n], np.float32)
            values: dict[str, Any] = {"rewards": reward if active < n_sub else np.zeros(n, np.float32)}
            if scores.distance is not None:
                values["distances"] = np.asarray(scores.distance[offset : offset + n], np.float32)
            else:
                values["probs"] = np.asarray(conf, np.float32)
            advanced = False
            if n_sub > 1 and goal.active < n_sub and goal.threshold is not None:
                # The last image is the current observation: the cascade advances when it fires.
                last = (
                    float(scores.distance[offset + n - 1]) if scores.distance is not None else float(conf[-1])
                )
                fired = last <= goal.threshold if scores.distance is not None else last >= goal.threshold
                if fired:
                    goal.active += 1
                    advanced = True
            values.update(
                active=index, subgoals=n_sub, advanced=advanced, done=goal.active >= n_sub and n_sub > 1
            )
            replies[i] = values
            offset += n

    # ---- goals --------------------------------------------------------------------------------------
    def list_goals(self, _request: dict[str, Any]) -> dict[str, Any]:
        return {"goals": [g.describe() for g in sorted(self.goals.values(), key=lambda g: g.created)]}

    def forget(self, request: dict[str, Any]) -> dict[str, Any]:
        goal_id = request.get("goal_id")
        if not isinstance(goal_id, str) or goal_id not in self.goals:
            raise RequestError(NOT_FOUND, f"unknown goal {goal_id!r}")
        del self.goals[goal_id]
        (self.goals_dir / f"{goal_id}.npz").unlink(missing_ok=True)
        return {}

    def _save_goal(self, goal: Goal) -> None:
        meta = {k: v for k, v in goal.describe().items() if k not in ("k", "subgoals")} | {
            "steps": goal.steps
        }
        arrays = {f"examples_{i}": ex for i, ex in enumerate(goal.examples)}
        target = self.goals_dir / f"{goal.goal_id}.npz"
        tmp = self.goals_dir / f".{goal.goal_id}.tmp.npz"
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        np.savez(tmp, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, target)

    def _load_goals(self) -> None:
        for path in sorted(self.goals_dir.glob("*.npz")):
            if path.name.startswith("."):
                continue
            try:
                with np.load(path, allow_pickle=False) as z:
                    meta = json.loads(z["meta"].tobytes().decode())
                    examples = [
                        z[f"examples_{i}"]
                        for i in range(len([k for k in z.files if k.startswith("examples_")]))
                    ]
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
            )
        if self.goals:
            self.log.info("restored %d goals from %s", len(self.goals), self.goals_dir)


def _images(value: Any, name: str, low: int, high: int) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise RequestError(
            BAD_REQUEST, f"{name} must be a uint8 array [N,64,64,3], got {type(value).__name__}"
        )
    if value.dtype != np.uint8:
        raise RequestError(BAD_REQUEST, f"{name} must be uint8 RGB, got dtype {value.dtype}")
    if value.ndim != 4 or tuple(value.shape[1:]) != IMAGE_SHAPE:
        raise RequestError(BAD_REQUEST, f"{name} must have shape [N,64,64,3], got {list(value.shape)}")
    if not low <= len(value) <= high:
        raise RequestError(BAD_REQUEST, f"{name} must hold {low} to {high} images, got {len(value)}")
    return value


def _optional_int(request: dict[str, Any], key: str, low: int, high: int) -> int | None:
    value = request.get(key)
    if value is None:
        return None
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise RequestError(BAD_REQUEST, f"{key} must be an int in [{low}, {high}], got {value!r}")
    return value


def _optional_float(request: dict[str, Any], key: str) -> float | None:
    value = request.get(key)
    if value is None:
        return None
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise RequestError(BAD_REQUEST, f"{key} must be a finite number, got {value!r}")
    return float(value)


SERVICE = ClassifierService
