"""Supervised pretraining of a goal classifier's conv layers: on concepts, or on where objects stand.

Meta-training alone left the navigation net telling colour better than shape: its goals fired on 26-56 % of
the positives of other kinds of their target's colour and almost never on other colours
(``scripts/nav_concept_confusion.py``; docs/design-notes.md, "Shape, not only colour"). So before
meta-training, the conv layers learn to name each training positive's concept (``meta["concept"]``, else its
task) through a throwaway linear layer, with meta-training's augmentation; the paper starts its real-robot
net from pretrained VGG filters for the same reason. Meta-training then starts from those conv layers, with
the net's own head as it was initialised.

Arrangement goals are relations between two objects, and meta-training alone left them unsure of direction
(docs/design-notes.md, "Mining the arrangement classifier's false positives"). There the conv layers can
instead learn to say *where* each object is (``target="position"``): a throwaway linear layer reads, from what
the conv layers hand the head, the table position of the object of each colour and of each shape in the
image, so that detectors bind what an object looks like to where it stands. Colour and shape are separate
outputs so that they carry over to the held-out objects, which combine seen colours and shapes anew.
They did not: the detectors learned were of colour-and-shape conjunctions, which place no held-out
combination. ``target="shape"`` regresses only the shapes, with every image's channels in a random order,
so that a shape's detector cannot lean on its colour (docs/design-notes.md, "What the features say of
shapes").
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from common.dataset import Dataset
from services.classifier.episodes import gather
from services.classifier.maml import augment, permute_channels
from services.classifier.model import GoalNet, to_input

log = logging.getLogger(__name__)

BATCH = 64
LR = 1e-3
TARGETS = ("concept", "position", "shape", "shape+colour")
POSITION_SCALE = 0.2
"""Table positions (metres, within about +-0.3) are divided by this for the regression."""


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


def position_labels(
    ds: Dataset, split: str = "train"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Arrangement: the ``split``'s images without distractors, and per image the table position of the object
    of each colour and of each shape (``[N, A, 2]``) with a mask of those that are one object's alone.

    A task's images all show its unit's pair (``meta["a"]``, ``meta["b"]``: ``<colour>_<shape>``) at
    ``states[:, 0:2]`` and ``[2:4]``. Distractors are left out: the state does not say what they are, so an
    attribute they share would have no single position."""
    seen: dict[int, tuple[str, str]] = {}
    for task in ds.tasks(split):
        if "a" not in task.meta or "b" not in task.meta:
            raise ValueError(
                f"position pretraining needs meta a and b (arrangement tasks); {task.task_id} has none"
            )
        for i in (*task.positives, *task.negatives):
            seen.setdefault(int(i), (str(task.meta["a"]), str(task.meta["b"])))
    states = np.asarray(ds.states)
    index = [i for i in sorted(seen) if states[i, -1] == 0]  # the last state entry counts the distractors
    attributes = sorted({part for pair in seen.values() for name in pair for part in _colour_shape(name)})
    column = {name: k for k, name in enumerate(attributes)}
    targets = np.zeros((len(index), len(attributes), 2), np.float32)
    mask = np.zeros((len(index), len(attributes)), bool)
    for row, i in enumerate(index):
        a, b = seen[i]
        for part_a, part_b in zip(_colour_shape(a), _colour_shape(b), strict=True):
            if part_a == part_b:
                continue  # two red objects: "the red one" has no single position
            targets[row, column[part_a]] = states[i, 0:2] / POSITION_SCALE
            targets[row, column[part_b]] = states[i, 2:4] / POSITION_SCALE
            mask[row, [column[part_a], column[part_b]]] = True
    return np.asarray(index, np.int64), targets, mask, attributes


def _colour_shape(name: str) -> tuple[str, str]:
    colour, _, shape = name.partition("_")
    if not shape:
        raise ValueError(f"object name {name!r} is not <colour>_<shape>")
    return f"colour:{colour}", f"shape:{shape}"


@dataclass(frozen=True)
class ProbeTarget:
    """What a throwaway linear layer on the conv features learns to read, and from which images."""

    images: np.ndarray
    """Dataset rows the objective is defined on."""
    outputs: int
    """Width of the linear layer's output."""
    objective: Callable[[torch.Tensor, np.ndarray], tuple[torch.Tensor, float]]
    """(its outputs, the picked positions in ``images``) -> (loss, metric)."""
    metric: str
    """What the metric is: 'acc', or 'err_m' (mean error in metres)."""
    translate: int
    """Augmentation's translation in pixels."""
    permuted: np.ndarray
    """bool [outputs]: the outputs read from a copy of each image with its RGB channels in a random order
    (the others from the image as it is)."""


def probe_target(ds: Dataset, target: str, translate: int) -> ProbeTarget:
    """``target``'s objective on ``ds``: name each training positive's concept (``"concept"``), place each
    object's colour and shape (``"position"``), place each shape with every image's RGB channels in a random
    order (``"shape"``: detectors of shapes whatever their colour; docs/design-notes.md, "What the features
    say of shapes"), or both of the last: shapes from the permuted copy, colours from the image as it is
    (``"shape+colour"``)."""
    if target == "concept":
        images, labels, names = concept_labels(ds)
        if len(names) < 2:
            raise ValueError(
                f"feature pretraining needs at least 2 training concepts, {ds.path} has {len(names)}"
            )

        def name_concepts(logits: torch.Tensor, pick: np.ndarray) -> tuple[torch.Tensor, float]:
            y = torch.as_tensor(labels[pick])
            return F.cross_entropy(logits, y), float((logits.argmax(1) == y).float().mean())

        return ProbeTarget(images, len(names), name_concepts, "acc", translate, np.zeros(len(names), bool))
    if target not in ("position", "shape", "shape+colour"):
        raise ValueError(f"unknown pretraining target {target!r}; expected one of {TARGETS}")
    images, targets, mask, attributes = position_labels(ds)
    if len(images) == 0:
        raise ValueError(f"position pretraining found no training image without distractors in {ds.path}")
    if target == "shape":
        columns = [k for k, name in enumerate(attributes) if name.startswith("shape:")]
        targets, mask, attributes = targets[:, columns], mask[:, columns], [attributes[k] for k in columns]

    def place(out: torch.Tensor, pick: np.ndarray) -> tuple[torch.Tensor, float]:
        out = out.view(len(pick), len(attributes), 2)
        y, m = torch.as_tensor(targets[pick]), torch.as_tensor(mask[pick])
        error = float((out.detach() - y).norm(dim=-1)[m].mean()) * POSITION_SCALE
        return ((out - y) ** 2).sum(-1)[m].mean(), error

    shape_columns = np.repeat([name.startswith("shape:") for name in attributes], 2)  # x, y per attribute
    permuted = shape_columns if target != "position" else np.zeros_like(shape_columns)
    # no translation: a shifted image would move every object away from its label
    return ProbeTarget(images, 2 * len(attributes), place, "err_m", 0, permuted)


def new_probe(net: GoalNet, target: ProbeTarget) -> torch.nn.Linear:
    """The throwaway linear layer ``target`` trains on what ``net``'s conv layers hand its head."""
    return torch.nn.Linear(feature_width(net), target.outputs)


def probe_loss(
    net: GoalNet,
    ds: Dataset,
    target: ProbeTarget,
    probe: torch.nn.Linear,
    rng: np.random.Generator,
    gen: torch.Generator,
    brightness: tuple[float, float],
) -> tuple[torch.Tensor, float]:
    """``target``'s loss and metric on a batch of ``BATCH`` of its images, augmented."""
    pick = rng.choice(len(target.images), BATCH, replace=len(target.images) < BATCH)
    x = augment(to_input(gather(ds.images, target.images[pick])), gen, brightness, target.translate)
    permuted = torch.as_tensor(target.permuted)
    if not permuted.any():
        return target.objective(probe(net(x, features_only=True)), pick)
    shuffled = probe(net(permute_channels(x[:, None], gen)[:, 0], features_only=True))
    if permuted.all():
        return target.objective(shuffled, pick)
    return target.objective(torch.where(permuted, shuffled, probe(net(x, features_only=True))), pick)


def pretrain_features(
    net: GoalNet,
    ds: Dataset,
    iterations: int,
    seed: int,
    brightness: tuple[float, float],
    translate: int,
    progress: bool = True,
    target: str = "concept",
    probe: torch.nn.Linear | None = None,
) -> float:
    """Train ``net``'s conv layers for ``iterations`` Adam steps, with a linear layer on what they hand the
    head (``probe``, else a fresh one), on ``target`` (``probe_target``). Returns the metric (concept: the
    accuracy; position, shape: the mean error in metres) over the last 50 batches. The head is left as it
    was."""
    objective = probe_target(ds, target, translate)
    if probe is None:
        # seeded here: torch's global generator starts from a random seed in every process
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            probe = new_probe(net, objective)
    opt = torch.optim.Adam([*net.convs.parameters(), *probe.parameters()], lr=LR)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    recent: list[float] = []
    bar = tqdm(range(iterations), desc=f"pretrain {ds.domain} {target}", disable=not progress)
    for _ in bar:
        loss, value = probe_loss(net, ds, objective, probe, rng, gen, brightness)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        recent = [*recent[-49:], value]
        bar.set_postfix(
            {"loss": f"{loss.item():.3f}", objective.metric: f"{np.mean(recent):.3f}"}, refresh=False
        )
    net.zero_grad(set_to_none=True)
    probe.zero_grad(set_to_none=True)
    metric = float(np.mean(recent)) if recent else float("nan")
    log.info("pretrained %s conv features on %s: %s %.3f", ds.domain, target, objective.metric, metric)
    return metric
