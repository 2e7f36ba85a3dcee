"""``FloReward``: any gymnasium env's reward replaced by a few-shot goal's, so an SB3 or CleanRL script gets
five images of success as its objective in two lines::

    env = FloReward(gymnasium.make("flo/Navigate-v0"), images=goal_images, endpoint="tcp/127.0.0.1:7447")
    model = stable_baselines3.DQN("MlpPolicy", env).learn(50_000)

The frame scored each step is ``info["image"]`` when the env reports one (navigation: the first-person view),
else the observation. The goal is adapted once, either by the classifier service on the bus (``endpoint``)
or in this process by a :class:`~services.classifier.baselines.GoalMetric` (``metric``: e.g.
``FloMetric(FloClassifier.from_checkpoint(path))`` or ``PixelMetric()``). The reward is the classifier's
(Sec. 4.2: the probability where it passes the goal's threshold, else 0; minus the distance for pixel and
AE goals); the env's own reward stays in ``info["env_reward"]``.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium
import numpy as np

from common.bus import BusConfig, open_session
from common.client import request
from common.domains import IMAGE_SHAPE


class FloReward(gymnasium.Wrapper[Any, Any, Any, Any]):
    def __init__(
        self,
        env: gymnasium.Env[Any, Any],
        images: np.ndarray,
        method: str = "flo",
        domain: str | None = None,
        endpoint: str | None = None,
        metric: Any = None,
        threshold: float | None = None,
        prefix: str = "flo",
    ) -> None:
        """``images``: uint8 [K, 64, 64, 3] examples of success. ``domain`` (for the service's checkpoint)
        defaults to the one whose env id ``env`` has. Exactly one of ``endpoint`` and ``metric``."""
        super().__init__(env)
        if (endpoint is None) == (metric is None):
            raise ValueError("FloReward needs exactly one of endpoint (the bus) and metric (in-process)")
        images = np.ascontiguousarray(images, dtype=np.uint8)
        if images.ndim != 4 or images.shape[1:] != IMAGE_SHAPE:
            raise ValueError(f"images must be uint8 [K, 64, 64, 3], got {list(images.shape)}")
        self.threshold = threshold
        self._metric = metric
        self._session: Any = None
        if metric is not None:
            self._goal = metric.adapt(images)
            classifier = getattr(metric, "classifier", None)
            if self.threshold is None and classifier is not None:
                self.threshold = float(classifier.threshold)
            return
        self._bus = BusConfig(mode="client", connect=(endpoint,), prefix=prefix)  # type: ignore[arg-type]
        self._session = open_session(self._bus)
        fields: dict[str, Any] = {"domain": domain or _domain_of(env), "images": images, "method": method}
        if threshold is not None:
            fields["threshold"] = threshold
        goal = request(self._session, self._bus.keys.endpoint("classifier", "adapt"), fields, timeout=60)
        self.goal_id = str(goal["goal_id"])
        self.threshold = goal["threshold"]

    def goal_reward(self, frame: np.ndarray) -> float:
        """The goal's reward for one uint8 [64, 64, 3] frame."""
        frame = np.ascontiguousarray(frame, dtype=np.uint8)[None]
        if self._metric is not None:
            from services.classifier.cascade import goal_rewards

            return float(goal_rewards(self._metric.score(self._goal, frame), self.threshold)[0])
        key = self._bus.keys.endpoint("classifier", "score")
        return float(request(self._session, key, {"goal_id": self.goal_id, "images": frame})["rewards"][0])

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        info = {**info, "env_reward": env_reward}
        frame = info.get("image", obs)
        return obs, self.goal_reward(frame), terminated, truncated, info

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None
        super().close()


class FixedScene(gymnasium.Wrapper[Any, Any, Any, Any]):
    """Every episode starts from ``options`` (a task's ``{init, goal}``), as a learner job's actors do."""

    def __init__(self, env: gymnasium.Env[Any, Any], options: dict[str, Any]) -> None:
        super().__init__(env)
        self.options = options

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        return self.env.reset(seed=seed, options=self.options)


def _domain_of(env: gymnasium.Env[Any, Any]) -> str:
    from common.domains import DOMAINS

    env_id = env.spec.id if env.spec is not None else None
    for name, d in DOMAINS.items():
        if d.env_id == env_id:
            return name
    raise ValueError(f"cannot tell the domain of env {env_id!r}; pass domain=")
