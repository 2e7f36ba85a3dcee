"""The actor service: owns MuJoCo environments and streams image rollouts on the bus."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.service import Service


@dataclass
class ActorConfig:
    """Actor service settings."""

    domain: str = field(default="rope", metadata={"help": "environment domain: rope, arrange or nav"})
    num_envs: int = field(default=1, metadata={"help": "environments owned by this actor"})


class ActorService(Service):
    """Runs episodes in MuJoCo environments and streams rollouts."""

    name = "actors"
    Config = ActorConfig


SERVICE = ActorService
