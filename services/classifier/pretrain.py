"""Supervised pretraining of a goal classifier's conv layers on the training tasks' concepts.

Meta-training alone left the navigation net telling colour better than shape: its goals fired on 26-56 % of
the positives of other kinds of their target's colour and almost never on other colours
(``scripts/nav_concept_confusion.py``; docs/design-notes.md, "Shape, not only colour"). So before
meta-training, the conv layers learn to name each training positive's concept (``meta["concept"]``, else its
task) through a throwaway linear layer, with meta-training's augmentation; the paper starts its real-robot
net from pretrained VGG filters for the same reason. Meta-training then starts from those conv layers, with
the net's own head as it was initialised.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from common.dataset import Dataset
from services.classifier.episodes import gather
from services.classifier.maml import augment
from services.classifier.model import GoalNet, to_input

log = logging.getLogger(__name__)

BATCH = 64
LR = 1e-3


def feature_width(net: GoalNet) -> int:
    """Width of what the conv layers hand the head (the head's first layer's input)."""
    first = net.head[0]
    assert isinstance(first, torch.nn.Linear)
    return first.in_features


def concept_labels(ds: Dataset) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Every training positive with the index of its concept, and the concepts' names."""
    images: list[int] = []
    labels: list[int] = []
    names: dict[str, int] = {}
    for task in ds.tasks("train"):
        concept = str(task.meta.get("concept", task.task_id))
        label = names.setdefault(concept, len(names))
        images += [int(i) for i in task.positives]
        labels += [label] * len(task.positives)
    return np.asarray(images, np.int64), np.asarray(labels, np.int64), list(names)


def pretrain_features(
    net: GoalNet,
    ds: Dataset,
    iterations: int,
    seed: int,
    brightness: tuple[float, float],
    translate: int,
    progress: bool = True,
) -> float:
    """Train ``net``'s conv layers for ``iterations`` Adam steps to name each training positive's concept;
    returns the accuracy over the last 50 batches. The head is left as it was."""
    images, labels, names = concept_labels(ds)
    if len(names) < 2:
        raise ValueError(
            f"feature pretraining needs at least 2 training concepts, {ds.path} has {len(names)}"
        )
    probe = torch.nn.Linear(feature_width(net), len(names))
    opt = torch.optim.Adam([*net.convs.parameters(), *probe.parameters()], lr=LR)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    correct: list[float] = []
    bar = tqdm(range(iterations), desc=f"pretrain {ds.domain} features", disable=not progress)
    for _ in bar:
        pick = rng.choice(len(images), BATCH, replace=len(images) < BATCH)
        x = augment(to_input(gather(ds.images, images[pick])), gen, brightness, translate)
        y = torch.as_tensor(labels[pick])
        logits = probe(net(x, features_only=True))
        loss = F.cross_entropy(logits, y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        correct = [*correct[-49:], float((logits.argmax(1) == y).float().mean())]
        bar.set_postfix(loss=f"{loss.item():.3f}", acc=f"{np.mean(correct):.2f}", refresh=False)
    net.zero_grad(set_to_none=True)
    accuracy = float(np.mean(correct)) if correct else float("nan")
    log.info("pretrained %s conv features on %d concepts: accuracy %.3f", ds.domain, len(names), accuracy)
    return accuracy
