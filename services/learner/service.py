"""The learner service: runs learning jobs against rewards from the goal classifier (docs/protocol.md).

- ``flo/learner/jobs``: :class:`~common.messages.JobRequest` -> ``{job_id}`` at once; the job runs in the
  background, beside any others.
- ``flo/learner/status`` / ``flo/learner/cancel``: ``{job_id}``; ``flo/learner/list``: ``{}``.
- ``flo/learner/candidates``: ``{job_id, n}`` -> a running DQN job's candidate successes (frames its reward
  fired on), for a person to label and send to ``flo/classifier/feedback``.
- ``flo/events/learner``: :class:`~common.messages.JobStatus` maps (without ``result``) as jobs progress.

A job never blocks the service loop: every request it makes to actors and to the classifier is
``Service.query``, and it moves on in the callbacks, which run in the loop. So jobs run concurrently and
the learner answers status requests while they run.

Navigation DQN (:mod:`services.learner.dqn_job`): Ape-X style; the alive navigation actors are shared
among the running DQN jobs (round robin in the order the jobs started; a job beyond the number of actors
waits for one), and each job publishes its weights on ``flo/policy`` naming its actors.

Recovery: a job's request is kept under ``<runs_dir>/active/`` until it ends, and a learner that starts
resumes every job found there under its old id. A DQN job resumes from its last checkpoint (weights,
optimiser, replay buffer, counters; every ``checkpoint_every`` env steps); a CEM job, which takes seconds,
starts again from its first iteration.

Rope CEM (:mod:`services.learner.cem`): each iteration splits its population over the rope actors that are
alive, sends each its share through ``evaluate`` (from the task's start scene), scores the final frames of
each reply with the classifier in one batch (or, for the ``oracle`` reward, takes the true distance to the
goal), and refits. CEM ranks candidates by the classifier's confidence (P(goal) for FLO, minus the distance
for pixel and AE): the thresholded reward would tie every candidate below the threshold at 0. A share whose
actor fails or vanishes is sent to another. At the end the best candidate seen is the job's answer; its
final state's distance to the goal is the job's result. Finished jobs are written to
``<runs_dir>/<job_id>.json``.
"""

from __future__ import annotations

import functools
import itertools
import math
import queue
import shutil
import time
import uuid
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from common.client import ServiceError
from common.dataset import Dataset, DatasetError
from common.domains import IMAGE_SHAPE
from common.domains.nav import NUM_DISTRACTORS
from common.domains.rope import NUM_PEARLS, rope_distance, state_pearls
from common.files import atomic_write_bytes
from common.jobs import JobBook
from common.keys import RELIABLE, TELEMETRY
from common.messages import (
    MAX_EVAL_ROLLOUTS,
    CandidatesQuery,
    CandidatesReply,
    EvaluateReply,
    EvaluateRequest,
    JobQuery,
    JobRequest,
    JobStarted,
    JobStatus,
    ScoreRequest,
)
from common.runtime import BAD_REQUEST, NOT_FOUND, UNAVAILABLE, RequestError, Service
from services.learner.cem import CemSettings, RopeCem
from services.learner.dqn import DqnSettings
from services.learner.dqn_job import DqnJob
from services.learner.retry import RETRY_DELAY_S, AdaptsGoal, Transient

EVALUATE_TIMEOUT_S = 120.0
RETRY_S = 1.0  # how soon a share with no actor to run it is tried again


@dataclass
class LearnerConfig:
    """Learner service settings."""

    runs_dir: str = field(
        default="runs/learner",
        metadata={"help": "where jobs are kept: results, active requests, DQN checkpoints, TensorBoard logs"},
    )
    num_threads: int = field(
        default=1, metadata={"help": "torch threads (SGD on a small Q-network gains nothing from more)"}
    )


@dataclass
class _Share:
    """Part of a CEM iteration's population, out on one actor."""

    index: int
    actions: np.ndarray
    tried: set[str] = field(default_factory=set)
    actor: str | None = None
    """The actor it is out on now; a reply from any other (one given up on) is ignored."""


class CemJob(AdaptsGoal):
    """A rope CEM job as a state machine driven by query callbacks in the service loop."""

    algorithm = "cem"

    def __init__(
        self,
        service: LearnerService,
        job_id: str,
        request: JobRequest,
        task: dict[str, Any],
        settings: CemSettings,
    ) -> None:
        self.service = service
        self.job_id = job_id
        self.request = request
        self.method = str(request.reward["method"])
        self.goal_id: str | None = request.reward.get("goal_id")
        self.init, self.goal = task["init"], task["goal"]
        self.settings = settings
        self.cem = RopeCem(
            self.settings, np.asarray(self.init["pearls"]), np.random.default_rng(request.seed)
        )
        self.state = "running"
        self.error: str | None = None
        self.created = time.time()
        self.started = time.monotonic()
        self.iteration = 0
        self.evaluations = 0
        self.result: dict[str, Any] | None = None
        self.mean_score: float | None = None  # of the last finished iteration
        self.goal_version = 1  # the newest goal version a score reply came with (feedback makes new ones)
        self.best_final: tuple[np.ndarray, float] | None = None  # (final image, its distance)
        self._actions: np.ndarray = np.zeros(0)
        self._scores: np.ndarray = np.zeros(0)
        self._distances: np.ndarray = np.zeros(0)
        self._finals: np.ndarray = np.zeros(0)
        self._final_states: np.ndarray = np.zeros(0)
        self._kept: list[dict[str, np.ndarray]] = []  # each iteration's best ``request.keep`` candidates
        self._pending: dict[int, _Share] = {}
        self._retry: list[tuple[float, _Share]] = []
        self.transient = Transient()  # the classifier restarting: asked again for a while

    # ---- life -------------------------------------------------------------------------------------
    def start(self) -> None:
        if self.method != "oracle" and self.request.reward.get("images") is not None:
            self._adapt()
            return
        self._next_iteration()

    def _goal_ready(self) -> None:
        self._next_iteration()

    def cancel(self) -> None:
        if self.state == "running":
            self.state = "cancelled"
            self._pending.clear()
            self._retry.clear()
            self.service.job_ended(self)

    def _fail(self, message: str) -> None:
        if self.state == "running":
            self.state, self.error = "failed", message
            self._pending.clear()
            self._retry.clear()
            self.service.job_ended(self)

    # ---- iterations -------------------------------------------------------------------------------
    def _next_iteration(self) -> None:
        if self.state != "running":
            return
        self._actions = self.cem.sample()
        n = len(self._actions)
        self._scores = np.full(n, np.nan)
        self._distances = np.full(n, np.nan)
        self._finals = np.zeros((n, *IMAGE_SHAPE), np.uint8)
        self._final_states = np.zeros((n, 0), np.float32)
        # One share per alive actor (one for none: it waits for an actor), of at most MAX_EVAL_ROLLOUTS rollouts.
        shares = max(1, len(self.service.actors_for(self.request.domain)), math.ceil(n / MAX_EVAL_ROLLOUTS))
        bounds = np.linspace(0, n, min(shares, n) + 1).astype(int)
        for start, end in itertools.pairwise(bounds.tolist()):
            share = _Share(start, self._actions[start:end])
            self._pending[start] = share
            self._dispatch(share)

    def _dispatch(self, share: _Share) -> None:
        if self.state != "running":
            return
        actors = [a for a in self.service.actors_for(self.request.domain) if a not in share.tried]
        if not actors:
            share.tried.clear()  # every actor failed it once: any that is alive may try again
            share.actor = None
            self._retry.append((time.monotonic() + RETRY_S, share))
            return
        # The least loaded actor of this job takes the share.
        load = {a: sum(other.actor == a for other in self._pending.values()) for a in actors}
        actor = min(actors, key=lambda a: (load[a], a))
        share.tried.add(actor)
        share.actor = actor
        request = EvaluateRequest(
            actions=share.actions, init=self.init, goal=self.goal, seed=self.request.seed
        )
        key = self.service.keys.instance_endpoint("actors", actor, "evaluate")
        future = self.service.query(key, request, timeout=EVALUATE_TIMEOUT_S)
        future.add_done_callback(lambda done: self._evaluated(share, actor, done))

    def poll(self) -> None:
        now = time.monotonic()
        due = [s for t, s in self._retry if t <= now]
        self._retry = [(t, s) for t, s in self._retry if t > now]
        for share in due:
            self._dispatch(share)

    def actor_gone(self, instance: str) -> None:
        """Send the shares out on a vanished actor elsewhere now, not when their requests time out."""
        for share in list(self._pending.values()):
            if share.actor == instance and self.state == "running":
                self.service.log.warning(
                    "job %s: actor %s is gone; sending its share elsewhere", self.job_id, instance
                )
                share.actor = None
                self._dispatch(share)

    def _evaluated(self, share: _Share, actor: str, done: Future[dict[str, Any]]) -> None:
        if self.state != "running" or share.index not in self._pending or share.actor != actor:
            return
        try:
            reply = EvaluateReply.from_wire(done.result())
        except (ServiceError, ValueError) as exc:
            if isinstance(exc, ServiceError) and exc.code == BAD_REQUEST:  # another actor would refuse it too
                self._fail(f"an actor refused the job's evaluation: {exc}")
                return
            self.service.log.warning(
                "job %s: actor %s failed a share (%s); sending it elsewhere", self.job_id, actor, exc
            )
            self._dispatch(share)
            return
        if reply.images is None:
            self._fail("an actor replied without images")
            return
        self.evaluations += len(share.actions)
        end = share.index + len(share.actions)
        finals = reply.images[:, -1]
        self._finals[share.index : end] = finals
        final_states = reply.states[:, -1]
        if self._final_states.shape[1] != final_states.shape[1]:
            self._final_states = np.zeros((len(self._actions), final_states.shape[1]), np.float32)
        self._final_states[share.index : end] = final_states
        goal = np.asarray(self.goal["pearls"])
        self._distances[share.index : end] = [rope_distance(p, goal) for p in state_pearls(final_states)]
        if self.method == "oracle":
            self._scored(share, -self._distances[share.index : end])
            return
        self._score(share, np.ascontiguousarray(finals))

    def _score(self, share: _Share, finals: np.ndarray) -> None:
        if self.state != "running":
            return
        score = ScoreRequest(goal_id=self.goal_id, images=finals)
        self.service.query(self.service.score_key(), score).add_done_callback(
            lambda s: self._classifier_scored(share, finals, s)
        )

    def _classifier_scored(self, share: _Share, finals: np.ndarray, done: Future[dict[str, Any]]) -> None:
        if self.state != "running":
            return
        try:
            reply = done.result()
        except ServiceError as exc:
            if self.transient.should_retry(exc):
                self.service.retry_later(lambda: self._score(share, finals), RETRY_DELAY_S)
            else:
                self._fail(f"the classifier could not score: {exc}")
            return
        self.transient.succeeded()
        self.goal_version = max(self.goal_version, int(reply.get("version", 1)))
        confidence = reply["probs"] if "probs" in reply else -np.asarray(reply["distances"])
        self._scored(share, np.asarray(confidence, np.float64))

    def _scored(self, share: _Share, scores: np.ndarray) -> None:
        self._scores[share.index : share.index + len(share.actions)] = scores
        del self._pending[share.index]
        if self._pending:
            return
        best = int(np.argmax(self._scores))
        if self._scores[best] > self.cem.best_score:
            self.best_final = (self._finals[best].copy(), float(self._distances[best]))
        if self.request.keep:
            top = np.argsort(-self._scores, kind="stable")[: self.request.keep]
            self._kept.append(
                {
                    "images": self._finals[top].copy(),
                    "states": self._final_states[top].copy(),
                    "scores": self._scores[top].astype(np.float32),
                    "distances": self._distances[top].astype(np.float32),
                    "iteration": np.full(len(top), self.iteration, np.int32),
                }
            )
        self.cem.refit(self._actions, self._scores)
        self.iteration += 1
        self.mean_score = float(np.mean(self._scores))
        self.service.publish_progress(self)
        if self.iteration < self.settings.iterations:
            self._next_iteration()
        else:
            self._finish()

    def _finish(self) -> None:
        assert self.best_final is not None and self.cem.best_actions is not None
        start = rope_distance(np.asarray(self.init["pearls"]), np.asarray(self.goal["pearls"]))
        image, final = self.best_final
        self.result = {
            "start_distance": start,
            "final_distance": final,
            "final_over_start": final / start if start > 0 else math.nan,
            "best_score": self.cem.best_score,
            "actions": self.cem.best_actions,
            "final_image": image,
            "evaluations": self.evaluations,
            "seconds": time.monotonic() - self.started,
        }
        if self._kept:
            self.result["candidates"] = {
                k: np.concatenate([part[k] for part in self._kept]) for k in self._kept[0]
            }
        self.state = "done"
        self.service.job_ended(self)

    # ---- reports ----------------------------------------------------------------------------------
    def progress(self) -> dict[str, Any]:
        elapsed = time.monotonic() - self.started
        return {
            "iteration": self.iteration,
            "iterations": self.settings.iterations,
            "evaluations": self.evaluations,
            "best_score": self.cem.best_score if self.iteration else None,
            "mean_score": self.mean_score,
            "oracle_distance": None if self.best_final is None else self.best_final[1],
            "rollouts_per_s": self.evaluations / elapsed if elapsed > 0 else 0.0,
            "retries": self.transient.retries,
            "goal_version": self.goal_version,
        }

    def status(self, with_result: bool = True) -> JobStatus:
        return JobStatus(
            job_id=self.job_id,
            name=self.request.name,
            domain=self.request.domain,
            algorithm=self.request.algorithm,
            method=self.method,
            state=self.state,
            progress=self.progress(),
            created=self.created,
            elapsed_s=time.monotonic() - self.started,
            result=self.result if with_result else None,
            error=self.error,
        )


class LearnerService(Service[LearnerConfig]):
    """Runs learning jobs (rope CEM, navigation DQN) against rewards from the goal classifier."""

    name = "learner"
    Config = LearnerConfig

    def setup(self) -> None:
        torch.set_num_threads(max(1, self.config.num_threads))
        self.run_id = uuid.uuid4().hex[:8]  # this start of the learner: the policy source of its jobs
        self._later: list[tuple[float, Any]] = []
        self.actors: dict[
            str, str | None
        ] = {}  # alive actor instance -> its domain (None until its info came)
        self._alive: queue.Queue[tuple[str, bool]] = queue.Queue()
        self.runs_dir = Path(self.config.runs_dir)
        self.book: JobBook[CemJob | DqnJob] = JobBook(self.runs_dir)
        self.jobs = self.book.jobs
        self.events = self.publisher(self.keys.events("learner"), TELEMETRY)
        self.policies = self.latest_publisher(self.keys.policy(), RELIABLE)
        token_sub = self.session.liveliness().declare_subscriber(
            self.keys.alive_all("actors"), self._on_token, history=True
        )
        self.resources.callback(token_sub.undeclare)
        # score requests go round robin to the classifier instances alive (any of them serves any goal)
        self.classifiers: list[str] = []
        self._classifier_turn = 0
        self._classifier_tokens: queue.Queue[tuple[str, bool]] = queue.Queue()
        classifier_sub = self.session.liveliness().declare_subscriber(
            self.keys.alive_all("classifier"),
            lambda sample: self._classifier_tokens.put(
                (self.keys.parse_alive(str(sample.key_expr))[1], sample.kind == zenoh.SampleKind.PUT)
            ),
            history=True,
        )
        self.resources.callback(classifier_sub.undeclare)
        self.queryable(self.keys.endpoint("learner", "jobs"), self.start_job, request=JobRequest)
        self.queryable(self.keys.endpoint("learner", "status"), self.book.status, request=JobQuery)
        self.queryable(self.keys.endpoint("learner", "cancel"), self.book.cancel, request=JobQuery)
        self.queryable(self.keys.endpoint("learner", "list"), self.book.list)
        self.queryable(self.keys.endpoint("learner", "candidates"), self.candidates, request=CandidatesQuery)
        if self.book.claim():
            self.resources.callback(self.book.release)
            self._resume_jobs()
        else:  # what active/ holds is that learner's, running now: resuming it here would run it twice
            self.log.warning("another learner uses %s: its running jobs are left alone", self.runs_dir)

    def summary(self) -> dict[str, Any]:
        running = sum(job.state == "running" for job in self.jobs.values())
        return {**super().summary(), "jobs": len(self.jobs), "running": running, "actors": len(self.actors)}

    # ---- actors -----------------------------------------------------------------------------------
    def _on_token(self, sample: zenoh.Sample) -> None:  # a Zenoh thread: enqueue only
        _service, instance = self.keys.parse_alive(str(sample.key_expr))
        self._alive.put((instance, sample.kind == zenoh.SampleKind.PUT))

    def _track_actors(self) -> None:
        while not self._alive.empty():
            instance, up = self._alive.get_nowait()
            if not up:
                self.actors.pop(instance, None)
                for job in self.jobs.values():
                    job.actor_gone(instance)
                self.assign_actors()
                continue
            self.actors[instance] = None
            info = self.query(self.keys.info("actors", instance))
            info.add_done_callback(functools.partial(self._actor_info, instance))

    def _actor_info(self, instance: str, done: Future[dict[str, Any]]) -> None:
        try:
            domain = str(done.result()["config"]["domain"])
        except (ServiceError, KeyError, TypeError):
            self.log.warning("actor %s did not say its domain; not using it", instance)
            return
        if instance in self.actors:
            self.actors[instance] = domain
            self.assign_actors()

    def score_key(self) -> str:
        """Where the next score request goes: the alive classifier instances in turn (the shared endpoint
        while none is known)."""
        while not self._classifier_tokens.empty():
            instance, up = self._classifier_tokens.get_nowait()
            if up and instance not in self.classifiers:
                self.classifiers.append(instance)
            elif not up and instance in self.classifiers:
                self.classifiers.remove(instance)
        if not self.classifiers:
            return self.keys.endpoint("classifier", "score")
        self._classifier_turn = (self._classifier_turn + 1) % len(self.classifiers)
        return self.keys.instance_endpoint("classifier", self.classifiers[self._classifier_turn], "score")

    def actors_for(self, domain: str) -> list[str]:
        """The alive actors of ``domain``, in a stable order."""
        return sorted(a for a, d in self.actors.items() if d == domain)

    def assign_actors(self) -> None:
        """Share each domain's alive actors among its DQN jobs that want them, round robin by start."""
        jobs = sorted((j for j in self.jobs.values() if isinstance(j, DqnJob)), key=lambda j: j.created)
        wanting = [j for j in jobs if j.wants_actors()]
        shares: dict[str, list[str]] = {j.job_id: [] for j in wanting}
        for domain in {j.request.domain for j in wanting}:
            mine = [j for j in wanting if j.request.domain == domain]
            for i, actor in enumerate(self.actors_for(domain)):
                shares[mine[i % len(mine)].job_id].append(actor)
        for job in wanting:  # the jobs that lose actors first, so no actor is named by two jobs at once
            if set(shares[job.job_id]) < set(job.actors):
                job.set_actors(shares[job.job_id])
        for job in wanting:
            if shares[job.job_id] != job.actors:
                job.set_actors(shares[job.job_id])

    def retry_later(self, action: Any, delay_s: float = RETRY_S) -> None:
        """Call ``action()`` in the loop after ``delay_s``."""
        self._later.append((time.monotonic() + delay_s, action))

    # ---- loop -------------------------------------------------------------------------------------
    def poll(self) -> bool:
        self._track_actors()
        now = time.monotonic()
        due, self._later = (
            [a for t, a in self._later if t <= now],
            [(t, a) for t, a in self._later if t > now],
        )
        for action in due:
            try:
                action()
            except Exception as exc:  # noqa: BLE001 - the failure policy: counted, logged, go on
                self._count_error("retry", "a job's delayed retry failed", exc)
        for job in list(self.jobs.values()):
            if job.state == "running":
                job.poll()
        return False

    # ---- endpoints --------------------------------------------------------------------------------
    def start_job(self, request: JobRequest) -> JobStarted:
        job = self._new_job(uuid.uuid4().hex[:12], request)
        atomic_write_bytes(self.runs_dir / "active" / f"{job.job_id}.job", request.encode())
        job.start()
        return JobStarted(job_id=job.job_id)

    def _new_job(self, job_id: str, request: JobRequest) -> CemJob | DqnJob:
        supported = {("cem", "rope"), ("dqn", "nav")}
        if (request.algorithm, request.domain) not in supported:
            raise RequestError(
                UNAVAILABLE,
                f"{request.algorithm} on {request.domain} is not available: this learner runs "
                "cem on rope and dqn on nav",
            )
        try:
            budget = {k: int(v) if float(v).is_integer() else v for k, v in request.budget.items()}
            settings = CemSettings(**budget) if request.algorithm == "cem" else DqnSettings(**budget)
        except (TypeError, ValueError) as exc:
            raise RequestError(BAD_REQUEST, f"budget: {exc}") from exc
        task = self._task(request)
        job: CemJob | DqnJob
        if isinstance(settings, CemSettings):
            job = CemJob(self, job_id, request, task, settings)
        else:
            job = DqnJob(self, job_id, request, task, settings)
        self.jobs[job_id] = job
        self.log.info(
            "job %s: %s %s, %s reward, %s", job_id, request.domain, request.algorithm, job.method, settings
        )
        return job

    def _resume_jobs(self) -> None:
        """Start again the jobs a previous learner left unfinished (their requests under ``active/``)."""
        for path in sorted((self.runs_dir / "active").glob("*.job")):
            try:
                job = self._new_job(path.stem, JobRequest.decode(path.read_bytes()))
            except (ValueError, RequestError) as exc:  # CodecError is a ValueError
                self.log.error("cannot resume job %s (%s); leaving it", path.stem, exc)
                path.rename(path.with_suffix(".unresumable"))
                continue
            self.log.info("resuming job %s", path.stem)
            try:
                job.start()
            except Exception as exc:
                self.log.exception("cannot resume job %s; leaving it", path.stem)
                self.jobs.pop(path.stem, None)
                path.rename(path.with_suffix(".unresumable"))
                self._count_error("resume", f"job {path.stem}", exc)

    def _task(self, request: JobRequest) -> dict[str, Any]:
        task = request.task
        if "init" in task:
            if request.domain == "rope":
                _check_rope_task(task)
            elif request.domain == "nav":
                _check_nav_task(task)
            return {"init": task["init"], "goal": task["goal"]}
        try:
            ds = Dataset.open(task["data"])
        except DatasetError as exc:
            raise RequestError(BAD_REQUEST, str(exc)) from exc
        for split in ("test", "val", "train"):
            for t in ds.tasks(split):
                if t.task_id == task["task_id"]:
                    return {"init": t.init, "goal": t.goal}
        raise RequestError(NOT_FOUND, f"no task {task['task_id']!r} in {task['data']}")

    def candidates(self, request: CandidatesQuery) -> CandidatesReply:
        job = self.book.job(request.job_id)
        if not isinstance(job, DqnJob):
            raise RequestError(
                BAD_REQUEST,
                "candidates are a DQN job's; a CEM job returns its best candidates in its result (budget keep)",
            )
        if job.state != "running":
            raise RequestError(
                BAD_REQUEST, f"job {job.job_id} is {job.state}: candidates come from running jobs"
            )
        return job.take_candidates(request.n)

    # ---- reports ----------------------------------------------------------------------------------
    def publish_progress(self, job: CemJob | DqnJob) -> None:
        self.events.put(job.status(with_result=False).encode())

    def job_ended(self, job: CemJob | DqnJob) -> None:
        self.publish_progress(job)
        self.log.info("job %s %s%s", job.job_id, job.state, f": {job.error}" if job.error else "")
        self.book.record(job)  # images and candidates only in status replies
        if isinstance(job, DqnJob):
            shutil.rmtree(job.checkpoints, ignore_errors=True)
            job.release()


def _check_rope_task(task: dict[str, Any]) -> None:
    """A rope scene and goal the actors can set up: 12 pearl positions each."""
    for part in ("init", "goal"):
        value = task[part]
        pearls = value.get("pearls") if isinstance(value, dict) else None
        try:
            shape = np.asarray(pearls, dtype=np.float64).shape
        except (TypeError, ValueError):
            shape = None
        if shape is None or len(shape) != 2 or shape[0] != NUM_PEARLS or shape[1] < 2:
            raise RequestError(BAD_REQUEST, f"task.{part}.pearls must be {NUM_PEARLS} [x, y] positions")


def _check_nav_task(task: dict[str, Any]) -> None:
    """A navigation scene and goal the actors can set up: a target and 4 distractors, each a kind and a
    position, an optional agent pose; a goal kind and position."""

    def place(value: Any) -> bool:
        pos = value.get("pos") if isinstance(value, dict) else None
        return (
            isinstance(value.get("kind") if isinstance(value, dict) else None, str)
            and isinstance(pos, list)
            and len(pos) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pos)
        )

    init, goal = task["init"], task["goal"]
    distractors = init.get("distractors") if isinstance(init, dict) else None
    ok = (
        isinstance(init, dict)
        and place(init.get("target"))
        and isinstance(distractors, list)
        and len(distractors) == NUM_DISTRACTORS
        and all(place(d) for d in distractors)
        and place(goal)
    )
    agent = init.get("agent") if isinstance(init, dict) else None
    if ok and agent is not None:
        ok = place(
            {"kind": "agent", "pos": agent.get("pos")} if isinstance(agent, dict) else None
        ) and isinstance(agent.get("yaw"), (int, float))
    if not ok:
        raise RequestError(
            BAD_REQUEST,
            f"a nav task is {{init: {{target, distractors: [{NUM_DISTRACTORS}], agent?: {{pos, yaw}}}}, "
            "goal: {kind, pos}}, each object {kind, pos: [x, y]}",
        )


SERVICE = LearnerService
