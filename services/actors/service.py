"""The actor service: owns MuJoCo environments, runs episodes under the learner's policy and streams them.

Per instance:

- ``flo/rollouts/<instance>``: :class:`~common.records.RolloutChunk` s of consecutive steps, BLOCK, with a
  per-instance ``seq`` that increases by one per chunk, so a consumer can tell a gap. A chunk goes out when
  it holds ``chunk_steps`` steps, when an episode ends, or once its first step is ``chunk_ms`` old (checked
  between steps and before an evaluation), whichever comes first. Episodes run only while someone
  subscribes (Zenoh's matching status), so an idle mesh costs nothing.
- ``flo/policy``: :class:`~common.records.PolicyUpdate` s meant for this actor (its domain, and its instance
  when the update names actors) replace the acting policy when newer than it (or from a new source: another
  learner job or run); every step reports the version it was acted with (version 0 is uniform random
  actions) and every chunk the update's source. An update's ``epsilon`` makes acting epsilon-greedy (ez-greedy with its ``explore_mu``), its
  ``step_limits`` cap the steps this actor takes under its source (the actor idles, its last steps sent,
  until a newer update raises the limit); a new
  source's ``options`` become the scene every episode starts from (a learner job's task), and the episodes
  under way end there, so no chunk mixes two sources. At start the actor asks the learner for its current
  policy, so one that joins late does not act randomly by mistake.
- ``flo/actors/evaluate`` (any instance) and ``flo/actors/<instance>/evaluate``: roll out given action sequences
  from a given initial scene and return frames, states and the domain's metrics (for CEM and for planning);
  :class:`~common.messages.EvaluateRequest` -> :class:`~common.messages.EvaluateReply`; or one greedy
  episode of a given policy (a learner's final evaluation). A stop ends a long evaluation between rollouts
  with ``unavailable``.
"""

from __future__ import annotations

import math
import threading
import zlib
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np

import services.actors.envs  # noqa: F401  (registers the domains with gymnasium)
from common.domains import METRIC_KEYS, domain
from common.explore import Explorer
from common.keys import RELIABLE_BULK
from common.messages import MAX_EVAL_ROLLOUTS, MAX_EVAL_STEPS, EvaluateReply, EvaluateRequest
from common.records import ChunkBuilder, PolicyUpdate
from common.runtime import BAD_REQUEST, RequestError, Service

MAX_CHUNK_STEPS = 1024  # 12.6 MB of 64x64 images, well inside the codec's limits


@dataclass
class ActorConfig:
    """Actor service settings."""

    domain: str = field(default="rope", metadata={"help": "environment domain: rope, arrange or nav"})
    num_envs: int = field(default=1, metadata={"help": "environments this actor steps in turn"})
    seed: int = field(default=0, metadata={"help": "base seed of this actor's episodes"})
    stream: bool = field(
        default=True, metadata={"help": "run episodes and stream them while someone subscribes"}
    )
    chunk_steps: int = field(default=32, metadata={"help": "most steps in one rollout message"})
    chunk_ms: float = field(
        default=50.0,
        metadata={"help": "a chunk goes out once its first step is this old (checked between steps)"},
    )


@dataclass
class _Slot:
    """One environment and where its current episode stands."""

    env: gymnasium.Env[Any, Any]
    episode: int = -1
    step: int = 0
    needs_reset: bool = True
    seeded: bool = False
    obs: Any = None
    explorer: Explorer | None = None
    """The slot's ez-greedy state (discrete actions), reset when an episode starts."""


def instance_rng(seed: int, instance: str) -> np.random.Generator:
    """An actor instance's generator: the same in every process for the same seed and instance name."""
    # crc32, not hash(): str hashes are salted per process, and actors run as processes
    return np.random.default_rng([seed, zlib.crc32(instance.encode())])


class Policy:
    """What the actor acts with: random until the learner publishes weights."""

    def __init__(self, space: gymnasium.Space[Any], rng: np.random.Generator) -> None:
        self.space = space
        self.rng = rng
        self.version = 0
        self.source = ""
        self.epsilon = 0.0
        self.explore_mu = 0.0
        self.step_limit: int | None = None  # of steps under this source (None: no limit)
        self.layers: list[tuple[np.ndarray, np.ndarray]] = []

    def update(self, update: PolicyUpdate) -> None:
        if update.kind == "random":
            layers: list[tuple[np.ndarray, np.ndarray]] = []
        elif update.kind == "mlp":
            weights = [np.asarray(w, dtype=np.float32) for w in update.weights]
            if len(weights) % 2 or not weights:
                raise ValueError("mlp weights must be [W0, b0, W1, b1, ...]")
            layers = list(zip(weights[0::2], weights[1::2], strict=True))
        else:
            raise ValueError(f"unknown policy kind {update.kind!r}")
        self.layers = layers
        self.version = update.version
        self.source = update.source
        self.epsilon = update.epsilon
        self.explore_mu = update.explore_mu

    def act(self, obs: np.ndarray, explorer: Explorer | None = None) -> Any:
        """The action for ``obs``: epsilon-greedy, or ez-greedy through ``explorer`` when the update asks."""
        if self.layers and explorer is not None and self.explore_mu > 0:
            explorer.mu = self.explore_mu
            return np.int64(explorer.choose(self.epsilon, lambda: int(self.greedy(obs))))
        if not self.layers or (self.epsilon > 0 and self.rng.random() < self.epsilon):
            return self.space.sample()
        return self.greedy(obs)

    def greedy(self, obs: np.ndarray) -> Any:
        x = np.asarray(obs, dtype=np.float32).reshape(-1)
        if np.asarray(obs).dtype == np.uint8:
            x = x / 255.0
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0.0)
        if isinstance(self.space, gymnasium.spaces.Discrete):
            return np.int64(int(np.argmax(x)))
        return np.tanh(x).astype(np.float32).reshape(self.space.shape)


class ActorService(Service[ActorConfig]):
    """Runs episodes in MuJoCo environments, streams rollouts, evaluates action sequences on request."""

    name = "actors"
    Config = ActorConfig

    def setup(self) -> None:
        cfg = self.config
        env_id = domain(cfg.domain).env_id  # a clear ValueError for an unknown domain
        if not (1 <= cfg.chunk_steps <= MAX_CHUNK_STEPS) or cfg.chunk_ms < 0:
            # a larger chunk's image column would exceed the codec's size limits: every consumer would refuse it
            raise ValueError(f"chunk_steps must be in [1, {MAX_CHUNK_STEPS}] and chunk_ms >= 0")
        # Environments are built here, in the thread that runs them: a GL context is current on one thread.
        self.slots = []
        for _ in range(max(1, cfg.num_envs)):
            self.slots.append(_Slot(gymnasium.make(env_id).unwrapped))
            self.resources.callback(self.slots[-1].env.close)
        self.eval_env = gymnasium.make(env_id).unwrapped
        self.resources.callback(self.eval_env.close)
        self.rng = instance_rng(cfg.seed, self.instance)
        self.policy = Policy(self.slots[0].env.action_space, self.rng)
        for slot in self.slots:
            slot.env.action_space.seed(int(self.rng.integers(1 << 31)))
            if isinstance(slot.env.action_space, gymnasium.spaces.Discrete):
                slot.explorer = Explorer(int(slot.env.action_space.n), self.rng)
        self.seq = 0
        self.scene: dict[str, Any] | None = None  # reset options of every episode (a learner job's task)
        self.source_steps = 0  # steps taken under the policy's source (its update may limit them)
        self.pending = ChunkBuilder(self.instance, cfg.domain, cfg.chunk_steps)
        self.episodes = 0
        self.next_slot = 0
        space = self.slots[0].env.action_space
        self.no_action = np.zeros(space.shape or (), space.dtype)  # the action row of a reset step
        self.no_obs = np.zeros(0, np.float32)  # the obs column where the image is the observation
        self.obs_is_image = isinstance(self.slots[0].env.observation_space, gymnasium.spaces.Box) and (
            self.slots[0].env.observation_space.dtype == np.uint8
        )
        self.listened = threading.Event()  # someone subscribes to this actor's rollouts
        self.rollouts = self.publisher(
            self.keys.rollouts(self.instance),
            RELIABLE_BULK,
            on_matching=lambda matching: self.listened.set() if matching else self.listened.clear(),
        )
        self.subscribe(self.keys.policy(), self.on_policy, latest=True)
        self.queryable(self.keys.endpoint("actors", "evaluate"), self.evaluate, request=EvaluateRequest)
        self.queryable(
            self.keys.instance_endpoint("actors", self.instance, "evaluate"),
            self.evaluate,
            request=EvaluateRequest,
        )

    def finish(self) -> None:
        self._flush()

    def summary(self) -> dict[str, Any]:
        return {**super().summary(), "policy_version": self.policy.version}

    # ---- streaming ----------------------------------------------------------------------------------
    def poll(self) -> bool:
        if self._chunk_due():
            self._flush()  # also when the last step was long ago (an evaluation ran in between)
        limit = self.policy.step_limit
        if (
            not self.config.stream
            or not self.listened.is_set()
            or (limit is not None and self.source_steps >= limit)
        ):
            self._flush()
            return False
        slot = self.slots[self.next_slot]
        self.next_slot = (self.next_slot + 1) % len(self.slots)
        self.source_steps += 1
        if slot.needs_reset:
            slot.episode = self.episodes
            self.episodes += 1
            slot.step = 0
            # Seeded once per slot: the env's own generator then carries on from episode to episode, still
            # reproducible, without re-seeding a generator (~70 us, 1% of a navigation step) every episode.
            seed = None if slot.seeded else int(self.rng.integers(1 << 31))
            try:
                obs, info = slot.env.reset(seed=seed, options=self.scene)
            except (KeyError, TypeError, ValueError, IndexError) as exc:  # a scene this env cannot set up
                self._count_error(
                    "policy", "the policy's scene cannot be set up; acting in random scenes", exc
                )
                self.scene = None
                obs, info = slot.env.reset(seed=seed)
            slot.seeded = True
            slot.obs = obs
            slot.needs_reset = False
            if slot.explorer is not None:
                slot.explorer.reset()
            self._publish(slot, obs, info, self.no_action, False, False)
            return True
        action = self.policy.act(slot.obs, slot.explorer)
        obs, _reward, terminated, truncated, info = slot.env.step(action)
        slot.step += 1
        slot.obs = obs
        slot.needs_reset = bool(terminated or truncated)
        action = np.asarray(action, dtype=self.no_action.dtype)
        self._publish(slot, obs, info, action, bool(terminated), bool(truncated))
        return True

    def _publish(
        self, slot: _Slot, obs: Any, info: dict[str, Any], action: np.ndarray, term: bool, trunc: bool
    ) -> None:
        self.pending.add(
            episode=slot.episode,
            step=slot.step,
            image=self._image(obs, info),
            obs=self.no_obs if self.obs_is_image else obs,
            action=action,
            state=info["state"],
            terminated=term,
            truncated=trunc,
            policy_version=self.policy.version,
            info=_metrics(info),
        )
        if len(self.pending) >= self.config.chunk_steps or term or trunc or self._chunk_due():
            self._flush()

    def _chunk_due(self) -> bool:
        """Steps are waiting and the first of them is ``chunk_ms`` old."""
        return bool(len(self.pending)) and self.pending.age_s() * 1000 >= self.config.chunk_ms

    def _flush(self) -> None:
        if not len(self.pending):
            return
        payload = self.pending.encode(self.seq, self.policy.source)
        self.seq += 1  # before the put: a chunk that fails to go out shows as a gap, not as nothing
        self.rollouts.put(payload)

    def on_policy(self, message: dict[str, Any], _key: str) -> None:
        try:
            update = PolicyUpdate.from_wire(message)
            if not update.for_actor(self.instance, self.config.domain):
                return
            if update.source == self.policy.source and update.version <= self.policy.version:
                return  # older than ours: a late reply to the start-up request
            new_source = update.source != self.policy.source
            if new_source:
                self._flush()  # the steps so far belong to the old source
            self.policy.update(update)
            self.policy.step_limit = update.step_limits.get(self.instance)
            if new_source:
                self.source_steps = 0
                self.scene = update.options or None
                for slot in self.slots:
                    slot.needs_reset = True
        except ValueError as exc:  # CodecError is a ValueError
            self.log.warning("ignoring malformed policy update: %s", exc)
            return
        self.log.debug("acting with policy version %d", update.version)

    # ---- evaluation ---------------------------------------------------------------------------------
    def evaluate(self, request: EvaluateRequest) -> EvaluateReply:
        """Roll out each of ``actions`` [B,T,...] (or one [T,...]) from the request's scene."""
        self._flush()  # an evaluation may take seconds: do not hold streamed steps back meanwhile
        if request.domain is not None and request.domain != self.config.domain:
            raise RequestError(BAD_REQUEST, f"this actor runs {self.config.domain!r}, not {request.domain!r}")
        if request.policy is not None:
            return self._evaluate_policy(request)
        actions = request.actions
        assert actions is not None  # the record refuses a request with neither
        space = self.eval_env.action_space
        action_shape = tuple(space.shape or ())
        if actions.ndim == len(action_shape) + 1:
            actions = actions[None]
        if actions.ndim != len(action_shape) + 2 or tuple(actions.shape[2:]) != action_shape:
            raise RequestError(
                BAD_REQUEST, f"actions shape {list(actions.shape)} does not fit action space {space}"
            )
        batch, steps = actions.shape[:2]
        if not (0 < batch <= MAX_EVAL_ROLLOUTS and 0 < steps <= MAX_EVAL_STEPS):
            raise RequestError(BAD_REQUEST, f"at most {MAX_EVAL_ROLLOUTS} rollouts of {MAX_EVAL_STEPS} steps")
        if request.frames_from > steps:
            raise RequestError(BAD_REQUEST, f"frames_from {request.frames_from} is past the {steps} steps")
        # an env that can skip rendering (arrangement: render_frames) does so for the frames not sent back
        env: Any = self.eval_env
        skips = hasattr(env, "render_frames")
        images, states, metrics = [], [], []
        try:
            for b in range(batch):
                self.check_stop()  # a maximal request is ~16k steps: a stop must not wait for all of them
                if skips:
                    env.render_frames = request.frames_from == 0
                try:
                    obs, info = self.eval_env.reset(seed=request.seed, options=request.options)
                except (KeyError, TypeError, ValueError, IndexError) as exc:
                    raise RequestError(BAD_REQUEST, f"cannot restore the scene: {exc}") from exc
                frames, st, mt = [self._image(obs, info)], [info["state"]], [_metrics(info)]
                for t in range(steps):
                    if skips:
                        env.render_frames = t + 1 >= request.frames_from
                    action = actions[b, t]
                    if isinstance(space, gymnasium.spaces.Discrete):
                        action = np.int64(action)
                        if not space.contains(action):
                            raise RequestError(BAD_REQUEST, f"action {int(action)} outside {space}")
                    elif isinstance(space, gymnasium.spaces.Box):
                        action = np.clip(action.astype(np.float32), space.low, space.high)
                    obs, _r, _term, _trunc, info = self.eval_env.step(action)
                    frames.append(self._image(obs, info))
                    st.append(info["state"])
                    mt.append(_metrics(info))
                if request.images:
                    images.append(np.stack(frames[request.frames_from :]))
                states.append(np.stack(st).astype(np.float32))
                metrics.append(mt)
        finally:
            if skips:  # also after a failed rollout: the next request renders again
                env.render_frames = True
        names = sorted({k for per_rollout in metrics for m in per_rollout for k in m})
        return EvaluateReply(
            states=np.stack(states),
            metrics={
                k: np.array([[m.get(k, math.nan) for m in r] for r in metrics], np.float32) for k in names
            },
            policy_version=self.policy.version,
            images=np.stack(images) if request.images else None,
        )

    def _evaluate_policy(self, request: EvaluateRequest) -> EvaluateReply:
        """One episode of ``request.steps`` steps from the request's scene, acting greedily with its policy."""
        try:
            update = PolicyUpdate.from_wire(request.policy or {})
            policy = Policy(self.eval_env.action_space, self.rng)
            policy.update(update)
        except ValueError as exc:
            raise RequestError(BAD_REQUEST, f"policy: {exc}") from exc
        policy.epsilon = 0.0
        try:
            obs, info = self.eval_env.reset(seed=request.seed, options=request.options)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise RequestError(BAD_REQUEST, f"cannot restore the scene: {exc}") from exc
        frames, states, metrics, actions = [self._image(obs, info)], [info["state"]], [_metrics(info)], []
        for _ in range(request.steps):
            try:
                action = policy.act(obs)
                obs, _r, _term, _trunc, info = self.eval_env.step(action)
            except ValueError as exc:  # weights that do not fit the observation or the action space
                raise RequestError(BAD_REQUEST, f"policy: {exc}") from exc
            actions.append(action)
            frames.append(self._image(obs, info))
            states.append(info["state"])
            metrics.append(_metrics(info))
        names = sorted({k for m in metrics for k in m})
        return EvaluateReply(
            states=np.stack(states).astype(np.float32)[None],
            metrics={k: np.array([[m.get(k, math.nan) for m in metrics]], np.float32) for k in names},
            policy_version=update.version,
            images=np.stack(frames)[None] if request.images else None,
            actions=np.asarray(actions)[None],
        )

    def _image(self, obs: Any, info: dict[str, Any]) -> np.ndarray:
        return np.asarray(obs if self.obs_is_image else info["image"], dtype=np.uint8)


_SCALARS = (float, int, bool, np.floating, np.integer, np.bool_)


def _metrics(info: dict[str, Any]) -> dict[str, float]:
    # isinstance, not np.ndim: this runs every step, and np.ndim costs ~1% of a navigation step
    return {
        k: float(v)
        for k in METRIC_KEYS
        if isinstance(v := info.get(k), _SCALARS) or (isinstance(v, np.ndarray) and v.ndim == 0)
    }


SERVICE = ActorService
