"""The planner service: visual MPC on object arrangement, with a learned video-prediction model or the
simulator itself, against the classifier's goals (paper Sec. 5.1; docs/protocol.md).

- ``flo/planner/plan``: :class:`~common.messages.PlanRequest` -> :class:`~common.messages.PlanReply`: the
  next pushes toward a goal from the latest one or two observations, planned with the video model.
- ``flo/planner/jobs``: a :class:`~common.messages.JobRequest` with ``algorithm: mpc`` -> ``{job_id}`` at
  once: an MPC episode on an arrangement actor (:mod:`services.planner.episode`); ``status``, ``cancel``
  and ``list`` as the learner's. Progress (the step, the active subgoal, the plan's cost) on
  ``flo/events/planner``; finished jobs in ``<runs_dir>/<job_id>.json``.

Planning takes about a second a step, so each job runs on a thread of its own and ``plan`` requests on a
worker: the loop only answers. A job's request stays under ``<runs_dir>/active/`` while it runs; a planner
that starts and finds one there was killed mid-episode, and marks it failed with that reason (an episode
is not resumed: its start scene would have moved on under the replayed pushes anyway).
"""

from __future__ import annotations

import concurrent.futures
import json
import re
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from common.client import ServiceError
from common.files import atomic_write_bytes
from common.jobs import JobBook
from common.keys import TELEMETRY
from common.messages import (
    BUDGET_KEYS,
    MAX_EVAL_STEPS,
    SCORE_PRECISIONS,
    JobQuery,
    JobRequest,
    JobStarted,
    JobStatus,
    PlanReply,
    PlanRequest,
)
from common.runtime import BAD_REQUEST, UNAVAILABLE, RequestError, Service
from services.planner.episode import (
    PIPELINE_PARTS,
    Cancelled,
    Episode,
    EpisodeSpec,
    Mesh,
    Predictor,
    check_goals,
    plan_pushes,
)
from services.planner.mpc import MpcSettings

PRETRAINED = Path(__file__).resolve().parent / "pretrained"


@dataclass
class PlannerConfig:
    """Planner service settings."""

    model_dir: str = field(
        default="runs/planner/video",
        metadata={"help": "a trained video model (<dir>/arrange/video.safetensors); else the shipped one"},
    )
    runs_dir: str = field(default="runs/planner", metadata={"help": "job records and the requests running"})
    num_threads: int = field(default=1, metadata={"help": "torch threads for the video model"})
    candidate_precision: str = field(
        default="auto",
        metadata={
            "help": "how the video model predicts CEM's candidate frames and the classifier scores them: "
            "float32, bfloat16 (about 1.5-2x faster on CPUs with bf16 units) or auto (bfloat16 where this "
            "CPU has them)"
        },
    )
    pipeline_parts: int = field(
        default=PIPELINE_PARTS,
        metadata={
            "help": "parts each CEM population is predicted and scored in, each part scored while the next "
            "is predicted (1: predict all, then score)"
        },
    )


class VideoPredictor:
    """The trained video model (:mod:`services.planner.video_model`) as the planner's :class:`Predictor`;
    ``precision`` bfloat16 computes its predictions in bfloat16 (about 1.5x faster on CPUs with bf16 units)."""

    def __init__(self, path: Path, precision: str = "float32") -> None:
        from services.planner.video_model import load_video_model

        self.model, self.meta = load_video_model(path)
        if precision == "bfloat16":
            self.model = self.model.with_pixel_dtype(torch.bfloat16)

    def predict(self, context: np.ndarray, context_actions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        from services.planner.video_model import predict_images

        n = len(actions)
        frames = np.broadcast_to(context, (n, *context.shape))
        past = np.broadcast_to(np.asarray(context_actions, np.float32), (n, *np.shape(context_actions)))
        return predict_images(self.model, frames, np.concatenate([past, actions], axis=1))


class PlanJob:
    """One MPC episode, run on its own thread; the service loop reads its fields under ``lock``."""

    algorithm = "mpc"

    def __init__(self, service: PlannerService, job_id: str, request: JobRequest, spec: EpisodeSpec) -> None:
        self.service = service
        self.job_id = job_id
        self.request = request
        self.spec = spec
        self.method = str(request.reward["method"])
        self.state = "running"
        self.error: str | None = None
        self.result: dict[str, Any] | None = None
        self.created = time.time()
        self.started = time.monotonic()
        self.lock = threading.Lock()
        self.latest: dict[str, Any] = {"step": 0, "steps": spec.settings.steps, "subgoals": len(spec.goals)}
        self.cancelled = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"plan-{job_id}", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def cancel(self) -> None:
        self.cancelled.set()
        with self.lock:
            if self.state != "running":
                return
            self.state = "cancelled"
        self.service.job_ended(self)

    def _check(self) -> None:
        if self.cancelled.is_set() or self.service.stop.is_set():
            raise Cancelled

    def _progress(self, episode: Episode) -> None:
        with self.lock:
            self.latest = {
                "step": len(episode.actions),
                "steps": self.spec.settings.steps,
                "active": episode.active[-1],
                "subgoals": len(self.spec.goals),
                "fired": episode.fired[-1],
                "holds": episode.holds[-1],
                "cost": episode.costs[-1] if episode.costs else None,
                "plan_seconds": episode.plan_seconds[-1] if episode.plan_seconds else None,
                "confirmations": len(episode.confirmations),
            }
            if episode.awaiting is not None:  # a person (or a notebook) answers with feedback on the goal
                self.latest["awaiting"] = dict(episode.awaiting)
        self.service.publish_progress(self)

    def _run(self) -> None:
        predictor = self.service.predictor if self.spec.model == "learned" else None
        try:
            episode = self.service.run_episode(self.spec, predictor, self._check, self._progress)
            result = {**episode.outcome(self.spec), "seconds": time.monotonic() - self.started}
        except Cancelled:
            if not self.cancelled.is_set():  # the planner is stopping
                self._end("failed", "the planner stopped mid-episode")
            return
        except ServiceError as exc:
            self._end("failed", f"a request of the episode failed: {exc}")
            return
        except Exception as exc:  # noqa: BLE001 - a job's bug ends the job, not the service
            self.service._count_error("job", f"job {self.job_id}", exc)
            self._end("failed", f"internal error: {exc}")
            return
        self._end("done", None, result)

    def _end(self, state: str, error: str | None, result: dict[str, Any] | None = None) -> None:
        with self.lock:
            if self.state != "running":
                return
            self.state, self.error, self.result = state, error, result
        self.service.job_ended(self)

    def status(self, with_result: bool = True) -> JobStatus:
        with self.lock:
            return JobStatus(
                job_id=self.job_id,
                name=self.request.name,
                domain=self.request.domain,
                algorithm=self.algorithm,
                method=self.method,
                state=self.state,
                progress=dict(self.latest),
                created=self.created,
                elapsed_s=time.monotonic() - self.started,
                result=self.result if with_result else None,
                error=self.error,
            )


class PlannerService(Service[PlannerConfig]):
    """Plans push sequences toward goals the classifier scores, on predicted or simulated frames."""

    name = "planner"
    Config = PlannerConfig

    def setup(self) -> None:
        torch.set_num_threads(max(1, self.config.num_threads))
        self.runs_dir = Path(self.config.runs_dir)
        self.book: JobBook[PlanJob] = JobBook(self.runs_dir)
        self.jobs = self.book.jobs
        self.candidate_precision = resolve_precision(self.config.candidate_precision)
        self.predictor, self.model_path = self._load_predictor()
        self.events = self.publisher(self.keys.events("planner"), TELEMETRY)
        self._actor_domains: dict[str, str | None] = {}
        self._actors_lock = threading.Lock()
        token_sub = self.session.liveliness().declare_subscriber(
            self.keys.alive_all("actors"), self._on_actor_token, history=True
        )
        self.resources.callback(token_sub.undeclare)
        if not 1 <= self.config.pipeline_parts <= 64:
            raise ValueError(f"pipeline_parts is 1-64, got {self.config.pipeline_parts}")
        self.mesh = Mesh(
            self.session, self.keys, self.arrange_actors, self.candidate_precision, self.config.pipeline_parts
        )
        self.worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="plan")
        self.resources.callback(lambda: self.worker.shutdown(wait=False, cancel_futures=True))
        self.queryable(self.keys.endpoint("planner", "plan"), self.plan, request=PlanRequest)
        self.queryable(self.keys.endpoint("planner", "jobs"), self.start_job, request=JobRequest)
        self.queryable(self.keys.endpoint("planner", "status"), self.book.status, request=JobQuery)
        self.queryable(self.keys.endpoint("planner", "cancel"), self.book.cancel, request=JobQuery)
        self.queryable(self.keys.endpoint("planner", "list"), self.book.list)
        if self.book.claim():
            self.resources.callback(self.book.release)
            self._fail_interrupted()
        else:  # what active/ holds is that planner's, running now
            self.log.warning("another planner uses %s: its running jobs are left alone", self.runs_dir)

    def summary(self) -> dict[str, Any]:
        running = sum(job.state == "running" for job in list(self.jobs.values()))
        model = None if self.model_path is None else str(self.model_path)
        return {
            **super().summary(),
            "video_model": model,
            "candidate_precision": self.candidate_precision,
            "jobs": len(self.jobs),
            "running": running,
        }

    def _load_predictor(self) -> tuple[Predictor | None, Path | None]:
        for root in (Path(self.config.model_dir), PRETRAINED):
            path = root / "arrange" / "video.safetensors"
            if path.is_file():
                return VideoPredictor(path, self.candidate_precision), path
        self.log.warning(
            "no video model under %s or %s: only model sim plans", self.config.model_dir, PRETRAINED
        )
        return None, None

    def finish(self) -> None:
        # the stop event ends each job at its next check, as failed with the reason (not as cancelled)
        for job in list(self.jobs.values()):
            job.thread.join(timeout=5)

    # ---- actors -----------------------------------------------------------------------------------
    def _on_actor_token(self, sample: zenoh.Sample) -> None:  # a Zenoh thread
        _service, instance = self.keys.parse_alive(str(sample.key_expr))
        with self._actors_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._actor_domains.setdefault(instance, None)
            else:
                self._actor_domains.pop(instance, None)

    def arrange_actors(self) -> list[str]:
        """The alive arrangement actors (each new one is asked its domain once, from the calling thread)."""
        with self._actors_lock:
            unknown = [a for a, d in self._actor_domains.items() if d is None]
        for instance in unknown:
            from common.client import request

            try:
                domain = str(request(self.session, self.keys.info("actors", instance))["config"]["domain"])
            except (ServiceError, KeyError, TypeError):
                continue
            with self._actors_lock:
                if instance in self._actor_domains:
                    self._actor_domains[instance] = domain
        with self._actors_lock:
            return sorted(a for a, d in self._actor_domains.items() if d == "arrange")

    # ---- plan -------------------------------------------------------------------------------------
    def plan(self, request: PlanRequest) -> concurrent.futures.Future[PlanReply]:
        if self.predictor is None:
            raise RequestError(
                UNAVAILABLE, "this planner has no video model (train one: flo train-video-model)"
            )
        settings = _settings(request.budget)
        predictor = self.predictor
        return self.worker.submit(self._plan, request, settings, predictor)

    def _plan(self, request: PlanRequest, settings: MpcSettings, predictor: Predictor) -> PlanReply:
        started, waited = time.monotonic(), [0.0]
        context = request.images

        context_actions = (
            np.zeros((0, 4), np.float32) if request.context_actions is None else request.context_actions
        )

        def rollout(actions: np.ndarray) -> tuple[np.ndarray, None]:
            return predictor.predict(context, context_actions, actions), None

        def score(frames: np.ndarray, _distances: object) -> Any:
            scored = self.mesh.score(request.goal_id, frames, request.active, candidates=True)
            waited[0] += scored.seconds
            return scored

        try:
            chosen = plan_pushes(
                settings,
                np.random.default_rng(request.seed),
                rollout,
                score,
                parts=self.config.pipeline_parts,
                observation=context[-1],
            )
        except ServiceError as exc:
            raise RequestError(exc.code, f"the classifier could not score: {exc}") from exc
        return PlanReply(
            actions=chosen.actions,
            predicted=chosen.predicted,
            scores=chosen.scores,
            cost=chosen.cost,
            seconds=time.monotonic() - started,
            score_seconds=waited[0],
        )

    def run_episode(
        self, spec: EpisodeSpec, predictor: Predictor | None, check: Any, progress: Any
    ) -> Episode:
        from services.planner.episode import run_episode

        return run_episode(spec, self.mesh, predictor, check, progress)

    # ---- jobs -------------------------------------------------------------------------------------
    def start_job(self, request: JobRequest) -> JobStarted:
        spec = self._spec(request)
        job = PlanJob(self, uuid.uuid4().hex[:12], request, spec)
        atomic_write_bytes(self.runs_dir / "active" / f"{job.job_id}.job", request.encode())
        self.jobs[job.job_id] = job
        self.log.info("job %s: %s reward, model %s, %s", job.job_id, job.method, spec.model, spec.settings)
        job.start()
        return JobStarted(job_id=job.job_id)

    def _spec(self, request: JobRequest) -> EpisodeSpec:
        if request.algorithm != "mpc" or request.domain != "arrange":
            raise RequestError(
                UNAVAILABLE, f"{request.algorithm} on {request.domain}: this planner runs mpc on arrange"
            )
        if request.model == "learned" and self.predictor is None:
            raise RequestError(UNAVAILABLE, "this planner has no video model: use model sim, or train one")
        if request.reward.get("images") is not None:
            raise RequestError(BAD_REQUEST, "a planning job takes a goal_id (adapt the goal first)")
        if "init" not in request.task:
            raise RequestError(BAD_REQUEST, "a planning job's task is {init, goal}")
        init, goal = request.task["init"], request.task["goal"]
        try:
            goals = check_goals(
                goal if isinstance(goal, list) else [goal], init if isinstance(init, dict) else {}
            )
        except ValueError as exc:
            raise RequestError(BAD_REQUEST, f"task: {exc}") from exc
        budget = dict(request.budget)
        steps = budget.pop("steps", None)
        settings = _settings(budget, steps)
        longest = settings.steps + (settings.horizon if request.model == "sim" else 0)
        if longest > MAX_EVAL_STEPS:  # every push so far is replayed from the start scene
            raise RequestError(
                BAD_REQUEST,
                f"steps (+ horizon with model sim) must be at most {MAX_EVAL_STEPS}, got {longest}",
            )
        goal_id = None if request.reward["method"] == "oracle" else str(request.reward["goal_id"])
        return EpisodeSpec(init, goals, goal_id, settings, request.model, request.seed)

    def _fail_interrupted(self) -> None:
        """Jobs a previous planner left running end as failed, with the reason, not as forever running."""
        for path in sorted((self.runs_dir / "active").glob("*.job")):
            try:
                request = JobRequest.decode(path.read_bytes())
            except ValueError:
                path.rename(path.with_suffix(".unreadable"))
                continue
            status = JobStatus(
                job_id=path.stem,
                name=request.name,
                domain=request.domain,
                algorithm=request.algorithm,
                method=str(request.reward.get("method")),
                state="failed",
                progress={},
                created=path.stat().st_mtime,
                elapsed_s=0.0,
                error="the planner stopped mid-episode (killed or restarted); an episode is not resumed",
            )
            atomic_write_bytes(
                self.runs_dir / f"{path.stem}.json", json.dumps(status.to_wire(), indent=1).encode()
            )
            path.unlink()
            self.log.warning("job %s was running when the planner stopped: marked failed", path.stem)

    # ---- reports ----------------------------------------------------------------------------------
    def publish_progress(self, job: PlanJob) -> None:
        self.events.put(job.status(with_result=False).encode())

    def job_ended(self, job: PlanJob) -> None:
        """From the job's thread or the loop: publish, keep the record (without frames), drop the request."""
        self.publish_progress(job)
        self.log.info("job %s %s%s", job.job_id, job.state, f": {job.error}" if job.error else "")
        self.book.record(job)


def cpu_has_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU computes bfloat16 natively (AMX or AVX-512 BF16, Linux's flags); else autocast to
    bf16 only converts, and is slower than float32."""
    try:
        flags = Path(cpuinfo).read_text()
    except OSError:
        return False
    return bool(re.search(r"\b(amx_bf16|avx512_bf16)\b", flags))


def resolve_precision(setting: str) -> str:
    if setting == "auto":
        return "bfloat16" if cpu_has_bf16() else "float32"
    if setting not in SCORE_PRECISIONS:
        raise ValueError(f"candidate_precision is auto or one of {SCORE_PRECISIONS}, got {setting!r}")
    return setting


def _settings(budget: dict[str, Any], steps: Any = None) -> MpcSettings:
    try:
        values = {k: int(v) for k, v in budget.items() if k in BUDGET_KEYS["mpc"]}
        if steps is not None:
            values["steps"] = int(steps)
        return MpcSettings(**values)
    except (TypeError, ValueError) as exc:
        raise RequestError(BAD_REQUEST, f"budget: {exc}") from exc


SERVICE = PlannerService
