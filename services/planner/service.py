"""The planner service: visual MPC with a learned video-prediction model and cascaded goals."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.runtime import Service


@dataclass
class PlannerConfig:
    """Planner service settings."""

    horizon: int = field(default=10, metadata={"help": "planning horizon in actions"})


class PlannerService(Service[PlannerConfig]):
    """Plans action sequences against classifier rewards on predicted frames."""

    name = "planner"
    Config = PlannerConfig


SERVICE = PlannerService
