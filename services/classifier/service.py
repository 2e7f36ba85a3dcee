"""The goal-classifier service: adapts few-shot goals and scores images on request."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.service import Service


@dataclass
class ClassifierConfig:
    """Classifier service settings."""

    checkpoint_dir: str = field(
        default="runs/classifier", metadata={"help": "meta-trained checkpoints, one per domain"}
    )
    goals_dir: str = field(default="runs/goals", metadata={"help": "where adapted goals are persisted"})


class ClassifierService(Service):
    """Few-shot goal classifier: adapt a goal from K positive images, then score images against it."""

    name = "classifier"
    Config = ClassifierConfig


SERVICE = ClassifierService
