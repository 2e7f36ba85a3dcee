"""A navigation DQN job over the bus, Ape-X style (docs/protocol.md, "Learner").

The job's actors (the learner shares the alive navigation actors among its running DQN jobs) act epsilon-
greedy with the job's latest weights, every episode from the job's task scene, and stream rollout chunks.
For each chunk the job:

1. checks ``seq`` against the actor's last chunk: a gap is counted and logged, and the step before it is
   not joined to the step after it;
2. pairs consecutive steps of an episode into transitions (the step before a chunk's first step is kept
   from the actor's previous chunk); a step acted with a policy more than ``max_policy_lag`` versions old
   is dropped and counted;
3. asks the classifier to reward the transitions' next frames in one batch (``oracle``: the true success);
4. adds them to SB3's replay buffer and runs the gradient steps SB3's own loop would have by now.

A FLO goal can change while the job runs (``flo/classifier/feedback`` makes a new version). The first score
reply under a new version starts a relabel: the frames the goal fired on so far (kept, up to
``MAX_RELABEL_FRAMES``) are scored again and their transitions' rewards in the replay buffer overwritten, so
the job no longer learns from rewards the correction took back. A reply scored under an older version than
the buffer follows is asked again. ``flo/learner/candidates`` hands out a sample of the frames the reward
fired on, for a person to label and send back as feedback.

Every ``publish_every`` env steps it publishes a new weight version (with the exploration rate), every
``checkpoint_every`` steps it checkpoints, and over its last steps it keeps ``snapshots`` copies of the
weights, ``snapshot_every`` apart. At the budget it stops listening, and an actor plays each snapshot's
greedy policy once from the task's start; the job's reward scores every episode's frames, and the snapshot
whose episode earned the most (the latest of a tie) is the job's policy. Only the job's own reward chooses:
the true success is recorded beside each episode, never used. The job succeeds when the chosen episode visits
a state with the target in the lower third of the view (the paper's criterion).
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium
import numpy as np

from common.client import ServiceError
from common.codec import CodecError
from common.domains import IMAGE_SHAPE
from common.domains.nav import NUM_ACTIONS, OBS_DIM
from common.messages import (
    MAX_CANDIDATES,
    CandidatesReply,
    EvaluateReply,
    EvaluateRequest,
    JobRequest,
    JobStatus,
    ScoreRequest,
    score_hits,
)
from common.records import PolicyUpdate, RolloutChunk
from services.learner.dqn import DqnSettings, QLearner
from services.learner.retry import RETRY_DELAY_S, AdaptsGoal, Transient

if TYPE_CHECKING:
    from services.learner.service import LearnerService

EPISODE_STEPS = 30
EVALUATE_TIMEOUT_S = 60.0
RECENT_EPISODES = 100  # the progress' mean reward and success rate are over this many episodes
WINDOW_VERSIONS = 2
"""Flow control: each update lets the job's actors run, together, this many ``publish_every`` of steps
beyond what the job has received from them, so experience is at most about two versions old when it
arrives. (Not blocking on the bus instead: a learner that stops reading stalls the router's links, its
reward replies included.)"""
STALL_S = 5.0  # no experience for this long while training: publish again (a lost update, a gone actor)
MAX_RELABEL_FRAMES = 16_384
"""Frames a FLO job keeps of those its goal fired on, to score again when the goal is corrected (200 MB at
most; beyond, the rest are counted in ``fired_unkept`` and keep the rewards they were given)."""
RELABEL_BATCH = 512  # frames per score request of a relabel


class FrameSample:
    """A uniform sample of at most ``size`` rows out of all those added (reservoir sampling); a row is one
    entry of each column given to :meth:`add` (a frame, its observation, ...)."""

    def __init__(self, size: int, seed: int) -> None:
        self.size = size
        self.seen = 0
        self._kept: list[tuple[np.ndarray, ...]] = []
        self._rng = np.random.default_rng(seed)

    def add(self, *columns: np.ndarray) -> None:
        for row in zip(*columns, strict=True):
            self.seen += 1
            if len(self._kept) < self.size:
                self._kept.append(tuple(np.array(v) for v in row))
            elif (j := int(self._rng.integers(self.seen))) < self.size:
                self._kept[j] = tuple(np.array(v) for v in row)

    def arrays(self, *empty: np.ndarray) -> tuple[np.ndarray, ...]:
        """The sample, one array per column; ``empty``: each column's array when nothing was kept."""
        if not self._kept:
            return empty
        return tuple(np.stack(column) for column in zip(*self._kept, strict=True))

    def take(self, n: int, *empty: np.ndarray) -> tuple[np.ndarray, ...]:
        """At most ``n`` rows drawn from the sample without replacement; then start a new sample."""
        columns = self.arrays(*empty)
        if self._kept:
            rows = np.sort(self._rng.permutation(len(self._kept))[:n])
            columns = tuple(c[rows] for c in columns)
        self.seen, self._kept = 0, []
        return columns


@dataclass
class _Batch:
    """Transitions of one chunk, waiting for their rewards."""

    actor: str
    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    ends: np.ndarray  # the episode ended at this step (terminated or truncated)
    cuts: np.ndarray  # the next row does not follow this one (an end, a dropped step, the chunk's last)
    episodes: np.ndarray
    success: np.ndarray  # the true success of the next state (the oracle reward, and the progress' metric)
    images: np.ndarray  # the next states' frames, which the classifier rewards


class DqnJob(AdaptsGoal):
    """A navigation DQN job, driven by rollout samples and query callbacks in the service loop."""

    algorithm = "dqn"

    def __init__(
        self,
        service: LearnerService,
        job_id: str,
        request: JobRequest,
        task: dict[str, Any],
        settings: DqnSettings,
    ) -> None:
        self.service = service
        self.job_id = job_id
        self.request = request
        self.method = str(request.reward["method"])
        self.goal_id: str | None = request.reward.get("goal_id")
        self.init, self.goal = task["init"], task["goal"]
        self.settings = settings
        self.source = f"{service.run_id}/{job_id}"
        self.learner = QLearner(
            settings,
            gymnasium.spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32),
            gymnasium.spaces.Discrete(NUM_ACTIONS),
            seed=request.seed,
            log_dir=service.runs_dir / "tensorboard" / job_id,
        )
        self.checkpoints = service.runs_dir / "checkpoints" / job_id
        self.state = "running"
        self.phase = "starting"  # starting -> waiting (for an actor) <-> training -> evaluating -> done
        self.error: str | None = None
        self.created = time.time()
        self.started = time.monotonic()
        self.result: dict[str, Any] | None = None
        self.actors: list[str] = []
        self._unsubscribe: dict[str, Callable[[], None]] = {}
        self._last_seq: dict[str, int] = {}
        self._carry: dict[
            str, tuple[int, int, np.ndarray]
        ] = {}  # actor -> (episode, step, obs) of its last step
        self._returns: dict[
            tuple[str, int], list[float]
        ] = {}  # (actor, episode) -> [return, visited success]
        self.recent: collections.deque[tuple[float, float]] = collections.deque(maxlen=RECENT_EPISODES)
        self.counters: dict[str, int] = {
            "version": 0,  # the last published
            "episodes": 0,
            "chunks": 0,
            "dropped_stale": 0,
            "gaps": 0,
            "foreign": 0,
            "malformed": 0,
            "resumed": 0,
            "stalls": 0,
            "rewarded": 0,  # transitions whose next frame the goal fires on (passes its threshold)
            "rewarded_false": 0,  # of them, those whose state the ground truth calls no success
            "relabels": 0,  # passes that scored the fired frames again under a newer goal version
            "relabelled": 0,  # frames those passes scored
            "fired_unkept": 0,  # fired frames beyond MAX_RELABEL_FRAMES: never relabelled
            "withdrawn": 0,  # rewards a relabel set to 0 (the corrected goal no longer fires there)
        }
        self._published_at = 0
        self._checkpointed_at = 0
        self._train_clock: tuple[float, int] | None = None  # (monotonic, steps) when it first had actors
        self._eval_tries = 0  # the greedy episode runs on another actor each try
        self._snapshots: list[tuple[int, list[np.ndarray]]] = []  # (env steps, weights), oldest first
        self._played: list[dict[str, Any]] = []  # the snapshots' greedy episodes, in the same order
        self.transient = Transient()
        self._scoring_steps = 0  # transitions out for their rewards (so the budget is not overshot)
        self._last_data = time.monotonic()
        self._received: dict[str, int] = {}  # steps received from each actor under this job's source
        self.goal_version = 1  # the newest goal version a score reply came with (feedback makes new ones)
        self.false_positives = FrameSample(settings.keep_false_positives, request.seed)
        self.candidates = FrameSample(MAX_CANDIDATES, request.seed + 1)
        self._fired_rows: list[np.ndarray] = []  # replay rows whose next frame the goal fired on ...
        self._fired_frames: list[np.ndarray] = []  # ... and those frames (FLO goals: what a relabel rescores)
        self._fired_kept = 0
        self._buffer_version: int | None = None  # the goal version the replay buffer's rewards follow
        self._relabelling = False
        self._relabel_version = 0  # the oldest goal version the running relabel's replies came with

    # ---- life -------------------------------------------------------------------------------------
    def start(self) -> None:
        if (self.checkpoints / "latest.json").exists():
            self.counters |= self.learner.load(self.checkpoints)
            self.counters["resumed"] += 1
            self._published_at = self._checkpointed_at = self.learner.steps
            self.service.log.info("job %s: resumed at %d env steps", self.job_id, self.learner.steps)
        if self.method != "oracle" and self.request.reward.get("images") is not None:
            self._adapt()
            return
        self._begin()

    def _goal_ready(self) -> None:
        self._begin()

    def _begin(self) -> None:
        if self.state != "running":
            return
        self.phase = "waiting"
        if self.learner.steps >= self.settings.steps:
            self._end_training()  # killed after its last checkpoint but before it ended
            return
        self.service.assign_actors()

    def wants_actors(self) -> bool:
        return self.state == "running" and self.phase in ("waiting", "training")

    def cancel(self) -> None:
        if self.state == "running":
            self.state = "cancelled"
            self._stop_listening()
            self.service.job_ended(self)

    def _fail(self, message: str) -> None:
        if self.state == "running":
            self.state, self.error = "failed", message
            self._stop_listening()
            self.service.job_ended(self)

    def release(self) -> None:
        """After the job ended: close its TensorBoard writer and let the replay buffer and the fired frames
        kept for relabelling go (up to 200 MB a job, held for as long as the learner keeps the job)."""
        self.learner.logger.close()
        self.learner.model.replay_buffer = None
        self._fired_rows, self._fired_frames = [], []

    def poll(self) -> None:
        """The job moves on chunks and replies; on a clock only when they stop coming."""
        if self.phase == "training" and self.actors and time.monotonic() - self._last_data > STALL_S:
            self.service.log.warning(
                "job %s: no experience for %.0f s; publishing again", self.job_id, STALL_S
            )
            self.counters["stalls"] += 1
            self._publish()

    def actor_gone(self, instance: str) -> None:
        """The learner reassigns actors itself (``assign_actors``); a gone actor's episode carry is dropped."""
        self._carry.pop(instance, None)

    # ---- actors -----------------------------------------------------------------------------------
    def set_actors(self, actors: list[str]) -> None:
        """Act and stream on exactly ``actors`` (the learner's share of the alive navigation actors)."""
        for actor in set(self.actors) - set(actors):
            self._unsubscribe.pop(actor)()
            self._carry.pop(actor, None)
            self._last_seq.pop(actor, None)
            # _received stays: an actor that comes back under the same source has taken those steps
        for actor in set(actors) - set(self.actors):
            self._unsubscribe[actor] = self.service.subscribe(
                self.service.keys.rollouts(actor), self._on_chunk
            )
        self.actors = list(actors)
        if self.wants_actors():
            self.phase = "training" if actors else "waiting"
        if actors:
            if self._train_clock is None:
                self._train_clock = (time.monotonic(), self.learner.steps)
            self._publish()

    def _stop_listening(self) -> None:
        for unsubscribe in self._unsubscribe.values():
            unsubscribe()
        self._unsubscribe.clear()
        self.actors = []
        self.service.assign_actors()

    def _publish(self) -> None:
        """A new version: the current weights and exploration rate, and each actor's step limit moved on."""
        self.counters["version"] += 1
        self._last_data = time.monotonic()
        window = -(-WINDOW_VERSIONS * self.settings.publish_every // max(1, len(self.actors)))
        limits = {actor: self._received.get(actor, 0) + window for actor in self.actors}
        update = PolicyUpdate(
            version=self.counters["version"],
            domain=self.request.domain,
            kind="mlp",
            weights=self.learner.weights(),
            source=self.source,
            epsilon=self.learner.epsilon,
            explore_mu=float(self.settings.explore_mu),
            options={"init": self.init, "goal": self.goal},
            actors=self.actors,
            step_limits=limits,
        )
        self.service.policies.put(update.encode())

    # ---- experience -------------------------------------------------------------------------------
    def _on_chunk(self, message: dict[str, Any], _key: str) -> None:
        if self.state != "running" or self.phase != "training":
            return
        try:
            chunk = RolloutChunk.from_wire(message)
        except (CodecError, ValueError) as exc:
            self.counters["malformed"] += 1
            self.service.log.warning("job %s: malformed rollout chunk: %s", self.job_id, exc)
            return
        actor = chunk.actor
        if actor not in self.actors:
            return
        last = self._last_seq.get(actor)
        if last is not None and chunk.seq <= last:  # the actor restarted: its count begins again
            self._received.pop(actor, None)
            self._carry.pop(actor, None)
        elif last is not None and chunk.seq > last + 1:
            missed = chunk.seq - last - 1
            self.counters["gaps"] += missed
            self._carry.pop(actor, None)
            self.service.log.warning("job %s: %d chunk(s) from %s missing", self.job_id, missed, actor)
        self._last_seq[actor] = chunk.seq
        if chunk.source != self.source:  # acted before the actor took this job's policy
            self.counters["foreign"] += len(chunk)
            return
        self.counters["chunks"] += 1
        self._received[actor] = self._received.get(actor, 0) + len(chunk)
        self._last_data = time.monotonic()
        batch = self._transitions(chunk)
        if batch is None:
            return
        if self.method == "oracle":
            self._add(batch, batch.success.astype(np.float32), batch.success)
            return
        self._score(batch)

    def _score(self, batch: _Batch) -> None:
        if self.state != "running":
            return
        request = ScoreRequest(goal_id=self.goal_id, images=batch.images)
        self.service.query(self.service.score_key(), request).add_done_callback(
            lambda done: self._scored(batch, done)
        )

    def _transitions(self, chunk: RolloutChunk) -> _Batch | None:
        """Pair the chunk's consecutive steps of one episode (and its first step with the previous chunk's
        last); drop the pairs acted with a policy too old."""
        oldest = self.counters["version"] - self.settings.max_policy_lag
        prev = self._carry.get(chunk.actor)
        before, after = [], []
        for i in range(len(chunk)):
            episode, step = int(chunk.episode[i]), int(chunk.step[i])
            if prev is not None and prev[0] == episode and prev[1] + 1 == step:
                if int(chunk.policy_version[i]) < oldest:
                    self.counters["dropped_stale"] += 1
                else:
                    before.append(prev[2])
                    after.append(i)
            prev = (episode, step, chunk.obs[i])
        if prev is not None:
            self._carry[chunk.actor] = prev
        if not after:
            return None
        rows = np.asarray(after)
        room = self.settings.steps - self.learner.steps - self._scoring_steps
        rows = rows[: max(room, 0)]
        if len(rows) == 0:
            return None
        info = chunk.info.get("success")
        success = np.zeros(len(rows), bool) if info is None else np.nan_to_num(info[rows]) > 0.5
        ends = chunk.terminated[rows] | chunk.truncated[rows]
        cuts = ends | np.append(np.diff(rows) != 1, True)
        self._scoring_steps += len(rows)
        return _Batch(
            actor=chunk.actor,
            obs=np.stack(before[: len(rows)]).astype(np.float32),
            actions=chunk.action[rows].astype(np.int64),
            next_obs=chunk.obs[rows].astype(np.float32),
            terminated=chunk.terminated[rows],
            ends=ends,
            cuts=cuts,
            episodes=chunk.episode[rows],
            success=success,
            images=np.ascontiguousarray(chunk.image[rows]),
        )

    def _scored(self, batch: _Batch, done: Future[dict[str, Any]]) -> None:
        if self.state != "running":
            return
        try:
            reply = done.result()
            rewards = np.asarray(reply["rewards"], np.float32)
            hits = score_hits(reply)
            version = int(reply.get("version", 1))
        except (ServiceError, KeyError) as exc:
            if self.transient.should_retry(exc):
                self.service.log.warning("job %s: scoring failed (%s); asking again", self.job_id, exc)
                self.service.retry_later(lambda: self._score(batch), RETRY_DELAY_S)
            else:
                self._fail(f"the classifier could not score: {exc}")
            return
        self.transient.succeeded()
        self.goal_version = max(self.goal_version, version)
        if self._buffer_version is None:
            self._buffer_version = version
        elif version < self._buffer_version:  # scored before a correction the buffer already follows
            self._score(batch)
            return
        elif version > self._buffer_version:
            self._buffer_version = version
            self._relabel()
        self._add(batch, rewards, hits)

    def _add(self, batch: _Batch, rewards: np.ndarray, hits: np.ndarray) -> None:
        """``hits``: the transitions whose next frame the goal fires on (its threshold passed)."""
        self._scoring_steps -= len(batch.actions)
        if self.state != "running" or self.phase == "evaluating":
            return
        first_row = self.learner.next_row
        self.learner.add(batch.obs, batch.actions, rewards, batch.next_obs, batch.terminated, batch.cuts)
        if hits.any() and self.method != "oracle":
            self.candidates.add(batch.images[hits], batch.next_obs[hits], batch.success[hits])
            if self.method == "flo":
                self._keep_fired(first_row + np.flatnonzero(hits), batch.images[hits])
        wrong = hits & ~batch.success
        self.counters["rewarded"] += int(hits.sum())
        self.counters["rewarded_false"] += int(wrong.sum())
        if self.settings.keep_false_positives and wrong.any():
            self.false_positives.add(batch.images[wrong], batch.next_obs[wrong])
        for episode, reward, success, end in zip(
            batch.episodes.tolist(),
            rewards.tolist(),
            batch.success.tolist(),
            batch.ends.tolist(),
            strict=True,
        ):
            totals = self._returns.setdefault((batch.actor, episode), [0.0, 0.0])
            totals[0] += reward
            totals[1] = max(totals[1], float(success))
            if end:
                self.recent.append((totals[0], totals[1]))
                del self._returns[(batch.actor, episode)]
                self.counters["episodes"] += 1
        self.learner.train()
        steps = self.learner.steps
        self._snapshot_if_due()
        if steps - self._published_at >= self.settings.publish_every:
            self._published_at = steps
            self._publish()
            self._log()
            self.service.publish_progress(self)
        if steps - self._checkpointed_at >= self.settings.checkpoint_every and steps < self.settings.steps:
            self._checkpointed_at = steps
            self.learner.save(self.checkpoints, self.counters)
        if steps >= self.settings.steps:
            self.learner.save(self.checkpoints, self.counters)
            self._end_training()

    # ---- a corrected goal ---------------------------------------------------------------------------
    def _keep_fired(self, rows: np.ndarray, frames: np.ndarray) -> None:
        room = MAX_RELABEL_FRAMES - self._fired_kept
        self.counters["fired_unkept"] += max(0, len(rows) - room)
        if room > 0:
            self._fired_rows.append(rows[:room])
            self._fired_frames.append(np.ascontiguousarray(frames[:room]))
            self._fired_kept += min(room, len(rows))

    def _relabel(self) -> None:
        """Score every kept fired frame again (under the goal's version now) and overwrite its reward."""
        if self._relabelling or not self._fired_rows:
            return
        self._relabelling = True
        self.counters["relabels"] += 1
        rows, frames = np.concatenate(self._fired_rows), np.concatenate(self._fired_frames)
        self._fired_rows, self._fired_frames = [rows], [frames]
        self.service.log.info(
            "job %s: goal version %s; relabelling %d frames", self.job_id, self._buffer_version, len(rows)
        )
        self._relabel_version = self._buffer_version or 0
        self._relabel_from(rows, frames, 0)

    def _relabel_from(self, rows: np.ndarray, frames: np.ndarray, start: int) -> None:
        if self.state != "running" or self.phase == "evaluating":
            self._relabelling = False
            return
        if start >= len(rows):
            self._relabelling = False
            if self._relabel_version < (self._buffer_version or 0):  # corrected again meanwhile
                self._relabel()
            return
        part = slice(start, start + RELABEL_BATCH)
        request = ScoreRequest(goal_id=self.goal_id, images=frames[part])
        self.service.query(self.service.score_key(), request).add_done_callback(
            lambda done: self._relabelled(rows, frames, start, done)
        )

    def _relabelled(
        self, rows: np.ndarray, frames: np.ndarray, start: int, done: Future[dict[str, Any]]
    ) -> None:
        if self.state != "running":  # ended meanwhile: its replay buffer is gone
            return
        try:
            reply = done.result()
            rewards = np.asarray(reply["rewards"], np.float32)
            version = int(reply.get("version", 1))
        except (ServiceError, KeyError) as exc:
            if self.transient.should_retry(exc):
                self.service.retry_later(lambda: self._relabel_from(rows, frames, start), RETRY_DELAY_S)
            else:
                self._fail(f"the classifier could not score: {exc}")
            return
        self.transient.succeeded()
        part = slice(start, start + RELABEL_BATCH)
        before = self.learner.set_rewards(rows[part], rewards)
        self.counters["withdrawn"] += int(((before > 0) & (rewards == 0)).sum())
        self.counters["relabelled"] += len(rewards)
        self._relabel_version = min(self._relabel_version, version)
        self._relabel_from(rows, frames, start + RELABEL_BATCH)

    def take_candidates(self, n: int) -> CandidatesReply:
        """Up to ``n`` of the frames the reward fired on since the last call, drawn uniformly."""
        fired = self.candidates.seen
        images, obs, success = self.candidates.take(
            n, np.zeros((0, *IMAGE_SHAPE), np.uint8), np.zeros((0, OBS_DIM), np.float32), np.zeros(0, bool)
        )
        return CandidatesReply(
            job_id=self.job_id,
            images=np.ascontiguousarray(images, np.uint8),
            obs=obs.astype(np.float32),
            true_success=success.astype(bool),
            fired=fired,
            env_steps=self.learner.steps,
            goal_version=self.goal_version,
        )

    def _log(self) -> None:
        progress = self.progress()
        values = {
            "time/steps_per_s": progress["steps_per_s"],
            "bus/dropped_stale": self.counters["dropped_stale"],
            "bus/gaps": self.counters["gaps"],
        }
        if self.recent:
            values["rollout/ep_rew_mean"] = progress["mean_reward"]
            values["rollout/success_rate"] = progress["success_rate"]
        self.learner.log(values)

    # ---- the end ----------------------------------------------------------------------------------
    def _snapshot_if_due(self) -> None:
        """Keep the weights at each ``snapshot_every`` boundary within the last ``snapshots - 1`` of them
        (the final weights are the last snapshot, taken when training ends). A job resumed from a checkpoint
        has only the snapshots taken since."""
        every, steps = self.settings.snapshot_every, self.learner.steps
        first = self.settings.steps - (self.settings.snapshots - 1) * every
        due = steps // every * every
        taken = self._snapshots[-1][0] if self._snapshots else -1
        if max(first, self.settings.learning_starts + 1) <= due < self.settings.steps and due > taken:
            self._snapshots.append((steps, self.learner.weights()))

    def _end_training(self) -> None:
        self.phase = "evaluating"
        self._stop_listening()
        self.service.publish_progress(self)
        self._snapshots.append((self.learner.steps, self.learner.weights()))
        self._evaluate()

    def _evaluate(self) -> None:
        """The greedy episode of the next snapshot not yet played, from the task's start on an alive
        navigation actor."""
        if self.state != "running":
            return
        actors = self.service.actors_for(self.request.domain)
        if not actors:
            self.service.retry_later(self._evaluate)
            return
        _, weights = self._snapshots[len(self._played)]
        policy = PolicyUpdate(
            version=self.counters["version"],
            domain=self.request.domain,
            kind="mlp",
            weights=weights,
            source=self.source,
        )
        request = EvaluateRequest(
            policy=policy.to_wire(),
            steps=EPISODE_STEPS,
            init=self.init,
            goal=self.goal,
            seed=self.request.seed,
        )
        actor = actors[self._eval_tries % len(actors)]
        key = self.service.keys.instance_endpoint("actors", actor, "evaluate")
        self.service.query(key, request, timeout=EVALUATE_TIMEOUT_S).add_done_callback(self._evaluated)

    def _evaluated(self, done: Future[dict[str, Any]]) -> None:
        if self.state != "running":
            return
        try:
            reply = EvaluateReply.from_wire(done.result())
        except (ServiceError, ValueError) as exc:
            if self.transient.should_retry(exc):
                self.service.log.warning(
                    "job %s: greedy evaluation failed (%s); trying again", self.job_id, exc
                )
                self._eval_tries += 1
                self.service.retry_later(self._evaluate, RETRY_DELAY_S)
            else:
                self._fail(f"the greedy evaluation failed: {exc}")
            return
        assert reply.images is not None
        success = np.nan_to_num(reply.metrics.get("success", np.zeros((1, 1)))[0]) > 0.5
        distance = reply.metrics.get("target_distance")
        episode = {
            "frames": reply.images[0],
            "success": success,
            "distance": None if distance is None else distance[0],
            "actions": np.asarray(reply.actions)[0] if reply.actions is not None else None,
        }
        if self.method == "oracle":
            self._judged(episode, float(success.sum()))
        else:
            self._score_episode(episode)

    def _score_episode(self, episode: dict[str, Any]) -> None:
        if self.state != "running":
            return
        request = ScoreRequest(goal_id=self.goal_id, images=episode["frames"])
        self.service.query(self.service.score_key(), request).add_done_callback(
            lambda done: self._episode_scored(episode, done)
        )

    def _episode_scored(self, episode: dict[str, Any], done: Future[dict[str, Any]]) -> None:
        if self.state != "running":
            return
        try:
            rewards = np.asarray(done.result()["rewards"], np.float32)
        except (ServiceError, KeyError) as exc:
            if self.transient.should_retry(exc):
                self.service.retry_later(lambda: self._score_episode(episode), RETRY_DELAY_S)
            else:
                self._fail(f"the classifier could not score the greedy episode: {exc}")
            return
        self.transient.succeeded()
        self._judged(episode, float(rewards.sum()))

    def _judged(self, episode: dict[str, Any], learned_return: float) -> None:
        self._played.append(episode | {"learned_return": learned_return})
        if len(self._played) < len(self._snapshots):
            self._evaluate()
            return
        # max() keeps the first of equals: search from the latest snapshot back
        chosen = max(reversed(range(len(self._played))), key=lambda i: self._played[i]["learned_return"])
        self._finish(chosen)

    def _finish(self, chosen: int) -> None:
        played = self._played[chosen]
        success, distance, frames = played["success"], played["distance"], played["frames"]
        hit = int(np.argmax(success)) if success.any() else None
        elapsed = time.monotonic() - self.started
        self.result = {
            "success": bool(success.any()),
            "first_success_step": hit,
            "final_target_distance": None if distance is None else float(distance[-1]),
            "min_target_distance": None if distance is None else float(np.nanmin(distance)),
            "actions": played["actions"],
            "final_image": frames[hit if hit is not None else -1],
            "frames": frames,
            "policy_env_steps": self._snapshots[chosen][0],
            # every snapshot's greedy episode: what chose (its learned return) beside what it got (success)
            "snapshots": [
                {
                    "env_steps": step,
                    "learned_return": episode["learned_return"],
                    "success": bool(episode["success"].any()),
                }
                for (step, _), episode in zip(self._snapshots, self._played, strict=True)
            ],
            "final_weights_success": bool(self._played[-1]["success"].any()),
            "env_steps": self.learner.steps,
            "updates": self.learner.updates,
            "training_success_rate": self.progress()["success_rate"],
            "seconds": elapsed,
            **{k: v for k, v in self.counters.items() if k != "version"},
            "retries": self.transient.retries,
        }
        if self.settings.keep_false_positives:
            images, poses = self.false_positives.arrays(
                np.zeros((0, *frames.shape[1:]), np.uint8), np.zeros((0, OBS_DIM), np.float32)
            )
            self.result |= {"false_positives": images, "false_positive_obs": poses.astype(np.float32)}
        self._snapshots, self._played = [], []
        self.state = self.phase = "done"
        self.service.job_ended(self)

    # ---- reports ----------------------------------------------------------------------------------
    def progress(self) -> dict[str, Any]:
        rate = 0.0
        if self._train_clock is not None:
            since, at = self._train_clock
            elapsed = time.monotonic() - since
            rate = (self.learner.steps - at) / elapsed if elapsed > 0 else 0.0
        recent = np.asarray(self.recent) if self.recent else None
        return {
            "phase": self.phase,
            "env_steps": self.learner.steps,
            "steps": self.settings.steps,
            "updates": self.learner.updates,
            "version": self.counters["version"],
            "epsilon": self.learner.epsilon,
            "episodes": self.counters["episodes"],
            "mean_reward": None if recent is None else float(recent[:, 0].mean()),
            "success_rate": None if recent is None else float(recent[:, 1].mean()),
            "steps_per_s": rate,
            "actors": list(self.actors),
            **{
                k: self.counters[k]
                for k in (
                    "dropped_stale",
                    "gaps",
                    "foreign",
                    "malformed",
                    "resumed",
                    "stalls",
                    "rewarded",
                    "rewarded_false",
                    "relabels",
                    "relabelled",
                    "fired_unkept",
                    "withdrawn",
                )
            },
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
