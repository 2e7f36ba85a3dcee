"""The learner service: CEM (rope) and DQN (navigation) on rewarded transitions."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.runtime import Service


@dataclass
class LearnerConfig:
    """Learner service settings."""

    algorithm: str = field(default="dqn", metadata={"help": "learning algorithm: cem or dqn"})


class LearnerService(Service[LearnerConfig]):
    """Learns policies from transitions rewarded by the goal classifier."""

    name = "learner"
    Config = LearnerConfig


SERVICE = LearnerService
