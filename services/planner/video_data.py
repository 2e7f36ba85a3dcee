"""Rollouts for the video model: random and aimed pushes from arrangement actors, kept as one ``.npz``.

A dataset is a set of *clips*, each ``clip_steps`` pushes long (``clip_steps + 1`` frames), with the
episode it was cut from, so the held-out split is by episode: no held-out frame was seen in training, not
even as a neighbour in the same episode.

Why aimed pushes. Uniform random pushes, which the actors stream under their default policy (version 0),
moved an object (by more than ``MOVED``) in 16% of 800 pushes (40 random scenes x 20 pushes, measured
in-process); the rest only move the arm. The planner's CEM will concentrate its samples on pushes that hit,
so a model trained on mostly misses would know least about what matters most. So ``aimed_share`` of the
clips (default half) are episodes in which each push is, with probability ``aim_prob`` (0.8), aimed: it
starts 4-8 cm behind a random object, on a random side, and sweeps through it (up to the full 10 cm);
the rest are uniform, so these episodes mix hits and misses as CEM's candidates will. Aimed pushes are
planned open loop from the episode's start state (each push moves its object's estimated position to
where the push leaves it), because an actor's ``evaluate`` takes whole push sequences: 87% of aimed pushes
moved an object that way in-process (98% closed loop). The default dataset, collected over the bus, has 45%
of its pushes moving an object: 86% of the aimed ones, 18% of the random ones.

Over the bus (:func:`collect_over_bus`, what ``flo train-video-model`` does):

- random clips: subscribe to ``flo/rollouts/<instance>`` of every arrangement actor and cut their
  streamed episodes (50 pushes each) into clips; rows under any policy but version 0 are not used;
- aimed clips: ``flo/actors/<instance>/evaluate`` from a seeded random scene, one worker per actor: a
  one-push request gives the start state, a second rolls out the planned pushes and returns the frames.

:func:`collect_in_process` steps an env in this process with the same pushes, for tests.

File: ``rollouts.npz`` (``np.savez_compressed``, read with ``allow_pickle=False``): ``images`` uint8
[N, T+1, 64, 64, 3], ``actions`` float32 [N, T, 4], ``states`` float32 [N, T+1, 14], ``aimed`` bool [N, T],
``episode`` int64 [N], ``held_out`` bool [N] and ``meta``, a JSON string (settings, source, hit rates).
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from tqdm import tqdm

from common.client import request, request_all
from common.domains.arrange import N_SLOTS
from common.files import atomic_path
from common.keys import Keys
from common.messages import MAX_EVAL_STEPS, EvaluateReply, EvaluateRequest
from common.records import RolloutChunk

DOMAIN = "arrange"
DATA_FILE = "rollouts.npz"
PUSH_REACH = 0.24
"""m: a push starts at ``action[:2] * PUSH_REACH`` (``services/actors/envs/arrange.py``)."""
PUSH_LENGTH = 0.1
"""m: and sweeps by ``action[2:] * PUSH_LENGTH`` (the env's default ``push_length``)."""
MOVED = 0.005
"""m: a push that displaced an object by more than this hit it (settling moves objects ~1 mm)."""
AIM_BEHIND = (0.04, 0.08)
"""m: an aimed push starts this far behind its object's centre (object footprints: 2.7-4.8 cm)."""
CONTACT = 0.035
"""m: an object ends about this far ahead of the pusher that pushed it (open-loop position estimate)."""
EVALUATE_TIMEOUT_S = 60.0
ARRAYS = ("images", "actions", "states", "aimed", "episode", "held_out")


class CollectError(RuntimeError):
    """The rollouts could not be collected (no arrangement actor, no data in time)."""


@dataclass(frozen=True)
class CollectConfig:
    """What to collect."""

    clips: int = 3000
    """Clips in all (train and held out)."""
    clip_steps: int = 10
    """Pushes per clip."""
    aimed_share: float = 0.5
    """Share of the clips from aimed episodes (the rest: the actors' streamed random pushes)."""
    aim_prob: float = 0.8
    """In an aimed episode, the chance that a push is aimed (else uniform)."""
    held_out: float = 0.1
    """Share of episodes held out for evaluation."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.clips < 2 or not 1 <= self.clip_steps < MAX_EVAL_STEPS:
            raise ValueError(f"need >= 2 clips of 1 to {MAX_EVAL_STEPS - 1} pushes")
        if not (0 <= self.aimed_share <= 1 and 0 <= self.aim_prob <= 1 and 0 < self.held_out < 1):
            raise ValueError("aimed_share and aim_prob must be in [0, 1], held_out in (0, 1)")


@dataclass(frozen=True)
class Clips:
    """A video dataset (see the module docstring for the arrays)."""

    images: np.ndarray
    actions: np.ndarray
    states: np.ndarray
    aimed: np.ndarray
    episode: np.ndarray
    held_out: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.images)

    @property
    def steps(self) -> int:
        return int(self.actions.shape[1])

    @property
    def version(self) -> str:
        """Names the content (pushes and states), so a run can tell it resumes on the same data."""
        digest = hashlib.sha256(self.actions.tobytes() + self.states.tobytes()).hexdigest()[:8]
        return f"{DOMAIN}-video-{len(self)}x{self.steps}-{digest}"

    def split(self, held_out: bool) -> Clips:
        keep = self.held_out == held_out
        return Clips(**{name: getattr(self, name)[keep] for name in ARRAYS}, meta=self.meta)

    def moved(self) -> np.ndarray:
        """bool [N, T]: whether each push displaced some object by more than ``MOVED``."""
        xy = self.states[..., : 2 * N_SLOTS].reshape(*self.states.shape[:2], N_SLOTS, 2)
        return np.asarray((np.linalg.norm(np.diff(xy, axis=1), axis=-1) > MOVED).any(axis=-1))

    def hit_rates(self) -> dict[str, float | None]:
        """Share of pushes that moved an object: all, aimed ones, the others."""
        moved = self.moved()

        def rate(mask: np.ndarray) -> float | None:
            return round(float(moved[mask].mean()), 4) if mask.any() else None

        return {"all": rate(np.ones_like(moved)), "aimed": rate(self.aimed), "random": rate(~self.aimed)}

    def save(self, path: str | Path) -> Path:
        meta = {**self.meta, "version": self.version, "hit_rate": self.hit_rates()}
        arrays = {name: getattr(self, name) for name in ARRAYS}
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez_compressed(tmp, **arrays, meta=np.array(json.dumps(meta)))
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> Clips:
        with np.load(Path(path), allow_pickle=False) as f:
            missing = [name for name in (*ARRAYS, "meta") if name not in f]
            if missing:
                raise ValueError(f"{path}: not a video dataset (missing {missing})")
            return cls(**{name: f[name] for name in ARRAYS}, meta=json.loads(str(f["meta"])))

    def __repr__(self) -> str:
        held = int(self.held_out.sum())
        return (
            f"Clips({len(self)} of {self.steps} pushes, {held} held out, hit rate {self.hit_rates()}, "
            f"version {self.version})"
        )


# ---- pushes ----------------------------------------------------------------------------------------------


def uniform_push(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, 4).astype(np.float32)


def aimed_pushes(
    state: np.ndarray, steps: int, aim_prob: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` pushes from a start ``state`` [14], planned open loop (see the module docstring): float32
    actions [steps, 4] and whether each was aimed [steps]."""
    n = 2 + round(float(state[-1]))
    aimed = rng.random(steps) < aim_prob
    return pushes_at_objects(np.asarray(state[: 2 * n], np.float64).reshape(n, 2), aimed, rng), aimed


def pushes_at_objects(xy: np.ndarray, aimed: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Pushes [len(aimed), 4] from objects at table ``xy`` [n, 2] (m): where ``aimed``, from behind a random
    object on a random side through it, its estimated place moved on to where the push leaves it; else
    uniform."""
    xy = np.array(xy, np.float64).reshape(-1, 2)
    actions = np.empty((len(aimed), 4), np.float32)
    for t, aim in enumerate(aimed):
        if not aim or not len(xy):
            actions[t] = uniform_push(rng)
            continue
        i = int(rng.integers(len(xy)))
        angle = rng.uniform(0.0, 2 * np.pi)
        direction = np.array([np.cos(angle), np.sin(angle)])
        behind = rng.uniform(*AIM_BEHIND)
        length = rng.uniform(behind, PUSH_LENGTH)
        start = np.clip(xy[i] - behind * direction, -PUSH_REACH, PUSH_REACH)
        end = np.clip(start + length * direction, -PUSH_REACH, PUSH_REACH)
        if np.linalg.norm(end - start) > behind - CONTACT:  # the push reaches the object and carries it on
            xy[i] = end + CONTACT * direction
        actions[t, :2] = start / PUSH_REACH
        actions[t, 2:] = direction * length / PUSH_LENGTH
    return np.clip(actions, -1.0, 1.0)


# ---- assembling clips ------------------------------------------------------------------------------------


@dataclass
class _Builder:
    """Clips as they are collected, each with an episode id and that episode's split."""

    steps: int
    rng: np.random.Generator
    held_out_share: float
    rows: dict[str, list[np.ndarray]] = field(default_factory=lambda: {name: [] for name in ARRAYS})
    episodes: dict[Any, tuple[int, bool]] = field(default_factory=dict)

    def add(
        self, key: Any, images: np.ndarray, actions: np.ndarray, states: np.ndarray, aimed: np.ndarray
    ) -> None:
        if key not in self.episodes:
            self.episodes[key] = (len(self.episodes), bool(self.rng.random() < self.held_out_share))
        episode, held_out = self.episodes[key]
        for name, value in zip(
            ARRAYS, (images, actions, states, aimed, np.int64(episode), np.bool_(held_out)), strict=True
        ):
            self.rows[name].append(np.asarray(value))

    def __len__(self) -> int:
        return len(self.rows["images"])

    def build(self, meta: dict[str, Any]) -> Clips:
        arrays = {name: np.stack(rows) for name, rows in self.rows.items()}
        held = arrays["held_out"]
        if held.all() or not held.any():  # a tiny set: make sure both splits exist
            last = arrays["episode"] == arrays["episode"].max()
            arrays["held_out"] = last if not held.any() else ~last
        return Clips(
            images=arrays["images"].astype(np.uint8),
            actions=arrays["actions"].astype(np.float32),
            states=arrays["states"].astype(np.float32),
            aimed=arrays["aimed"].astype(bool),
            episode=arrays["episode"].astype(np.int64),
            held_out=arrays["held_out"].astype(bool),
            meta=meta,
        )


class ClipCutter:
    """Cuts the streamed episodes of :class:`RolloutChunk` s into clips of ``steps`` pushes. Consecutive
    clips of an episode share their boundary frame; a gap (a lost chunk, rows under another policy) starts
    a new clip at the next good row, since any frame can open one."""

    def __init__(self, steps: int) -> None:
        self.steps = steps
        self.open: dict[tuple[str, int], list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = {}

    def add(self, chunk: RolloutChunk) -> list[tuple[tuple[str, int], np.ndarray, np.ndarray, np.ndarray]]:
        """The clips this chunk completes: (actor, episode), images, actions, states."""
        done = []
        for i in range(len(chunk)):
            key = (chunk.actor, int(chunk.episode[i]))
            step = int(chunk.step[i])
            if int(chunk.policy_version[i]) != 0:
                self.open.pop(key, None)
                continue
            rows = self.open.setdefault(key, [])
            if rows and rows[-1][0] != step - 1:
                rows.clear()
            rows.append((step, chunk.image[i], chunk.action[i], chunk.state[i]))
            if len(rows) == self.steps + 1:
                images = np.stack([r[1] for r in rows])
                actions = np.stack([r[2] for r in rows[1:]]).astype(np.float32)
                states = np.stack([r[3] for r in rows]).astype(np.float32)
                done.append((key, images, actions, states))
                del rows[:-1]
            if bool(chunk.terminated[i] or chunk.truncated[i]):
                self.open.pop(key, None)
        return done


# ---- over the bus ----------------------------------------------------------------------------------------


def arrange_actors(session: zenoh.Session, keys: Keys, wait_s: float = 30.0) -> list[str]:
    """Instances of the arrangement actors on the bus (from their info replies), waiting up to ``wait_s``
    for the first."""
    deadline = time.monotonic() + wait_s
    while True:
        infos = [r for r in request_all(session, keys.info_all("actors")) if r.get("ok")]
        found = sorted(r["instance"] for r in infos if r.get("config", {}).get("domain") == DOMAIN)
        if found or time.monotonic() >= deadline:
            return found
        time.sleep(0.5)


def collect_over_bus(
    session: zenoh.Session,
    keys: Keys,
    config: CollectConfig = CollectConfig(),
    stop: threading.Event | None = None,
    progress: bool = False,
    wait_s: float = 30.0,
) -> Clips:
    """Random clips from the streams of the arrangement actors on the bus, aimed clips from their
    ``evaluate``; see the module docstring. CollectError when there is no such actor or a stream stalls."""
    actors = arrange_actors(session, keys, wait_s)
    if not actors:
        raise CollectError(f"no {DOMAIN} actor answered on {keys.info_all('actors')} within {wait_s:.0f} s")
    stop = stop or threading.Event()
    builder = _Builder(config.clip_steps, np.random.default_rng(config.seed), config.held_out)
    aimed_count = round(config.clips * config.aimed_share)
    bar = tqdm(total=config.clips, desc="collect rollouts", disable=not progress)
    try:
        _stream_clips(session, keys, actors, config.clips - aimed_count, builder, stop, bar)
        _aimed_clips(session, keys, actors, config, aimed_count, builder, stop, bar)
    finally:
        bar.close()
    if stop.is_set():
        raise CollectError("stopped before the rollouts were collected")
    return builder.build({"domain": DOMAIN, "source": "bus", "actors": actors, "collect": asdict(config)})


def _stream_clips(
    session: zenoh.Session,
    keys: Keys,
    actors: list[str],
    count: int,
    builder: _Builder,
    stop: threading.Event,
    bar: tqdm,
    stall_s: float = 60.0,
) -> None:
    if count <= 0:
        return
    cutter = ClipCutter(builder.steps)
    target = len(builder) + count
    subscribers = [
        session.declare_subscriber(keys.rollouts(a), zenoh.handlers.FifoChannel(64)) for a in actors
    ]
    try:
        last_data = time.monotonic()
        while len(builder) < target and not stop.is_set():
            got = False
            for sub in subscribers:
                sample = sub.try_recv()
                if sample is None:
                    continue
                got = True
                chunk = RolloutChunk.decode(sample.payload.to_bytes())
                if chunk.domain != DOMAIN:
                    continue
                for key, images, actions, states in cutter.add(chunk):
                    if len(builder) < target:
                        builder.add(("stream", *key), images, actions, states, np.zeros(builder.steps, bool))
                        bar.update(1)
            if got:
                last_data = time.monotonic()
            elif time.monotonic() - last_data > stall_s:
                raise CollectError(f"no rollouts from {actors} for {stall_s:.0f} s")
            else:
                time.sleep(0.002)
    finally:
        for sub in subscribers:
            sub.undeclare()


def _aimed_clips(
    session: zenoh.Session,
    keys: Keys,
    actors: list[str],
    config: CollectConfig,
    count: int,
    builder: _Builder,
    stop: threading.Event,
    bar: tqdm,
) -> None:
    if count <= 0:
        return
    seeds = np.random.default_rng([config.seed, 1]).integers(1 << 31, size=count)
    todo: list[int] = list(range(count))
    lock = threading.Lock()
    results: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}

    def work(actor: str) -> None:
        key = keys.instance_endpoint("actors", actor, "evaluate")

        def evaluate(actions: np.ndarray, seed: int, images: bool) -> EvaluateReply:
            message = EvaluateRequest(actions=actions, domain=DOMAIN, seed=seed, images=images)
            return EvaluateReply.from_wire(request(session, key, message, timeout=EVALUATE_TIMEOUT_S))

        while not stop.is_set():
            with lock:
                if not todo:
                    return
                k = todo.pop(0)
            seed = int(seeds[k])
            start = evaluate(np.zeros((1, 4), np.float32), seed, images=False).states[0, 0]
            actions, aimed = aimed_pushes(
                start, config.clip_steps, config.aim_prob, np.random.default_rng([config.seed, 2, k])
            )
            reply = evaluate(actions, seed, images=True)
            assert reply.images is not None
            with lock:
                results[k] = (reply.images[0], actions, reply.states[0], aimed)
                bar.update(1)

    with concurrent.futures.ThreadPoolExecutor(len(actors), thread_name_prefix="flo-collect") as pool:
        for future in [pool.submit(work, a) for a in actors]:
            future.result()  # an actor's error (ServiceError) ends the collection with it
    for k in sorted(results):  # in seed order, whichever actor answered
        builder.add(("aimed", k), *results[k])


# ---- in this process -------------------------------------------------------------------------------------


def collect_in_process(config: CollectConfig, progress: bool = False) -> Clips:
    """The same kinds of clips from an env stepped here: each episode is one clip; random episodes take
    uniform pushes (as the streams do), aimed ones :func:`aimed_pushes`. For tests and quick trials."""
    import gymnasium

    import services.actors.envs  # noqa: F401  (registers the domains with gymnasium)

    env = gymnasium.make("flo/Arrange-v0").unwrapped
    rng = np.random.default_rng(config.seed)
    builder = _Builder(config.clip_steps, np.random.default_rng(config.seed), config.held_out)
    aimed_count = round(config.clips * config.aimed_share)
    try:
        for k in tqdm(range(config.clips), desc="collect rollouts", disable=not progress):
            image, info = env.reset(seed=int(rng.integers(1 << 31)))
            if k < aimed_count:
                actions, aimed = aimed_pushes(info["state"], config.clip_steps, config.aim_prob, rng)
            else:
                actions = np.stack([uniform_push(rng) for _ in range(config.clip_steps)])
                aimed = np.zeros(config.clip_steps, bool)
            images, states = [image], [info["state"]]
            for action in actions:
                image, _r, _term, _trunc, info = env.step(action)
                images.append(image)
                states.append(info["state"])
            builder.add(("local", k), np.stack(images), actions, np.stack(states), aimed)
    finally:
        env.close()
    return builder.build({"domain": DOMAIN, "source": "in-process", "collect": asdict(config)})
