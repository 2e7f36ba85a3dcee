"""The test-time FLO classifier: adapt meta-learned parameters to K goal images, then score images.

This is what the classifier service calls. ``adapt`` runs the inner loop without building a
meta-gradient graph: plain ``torch.autograd.grad`` on ``functional_call``, the input standardised once up
front and channels-last tensors. Same arithmetic as the differentiable ``torch.func`` loop of
meta-training, about 2-3x faster on CPU (10 steps on 5 images, sim net, one thread: ~25 ms vs ~65 ms).
Adapted parameters are a fresh dict; the meta parameters are never modified, so one ``FloClassifier`` can
serve many goals and threads.
"""

from __future__ import annotations

import copy
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.func import functional_call

from services.classifier.checkpoint import load_tensors
from services.classifier.maml import InnerConfig
from services.classifier.model import GoalNet, NetConfig, Params, to_input
from services.classifier.reward import thresholded_reward
from services.classifier.views import (
    GoalParams,
    GoalShapes,
    best_views,
    colours_of,
    goal_colours,
    goal_shapes,
    paint_examples,
    score_views,
    shapes_of,
)

INNER_LR_PREFIX = "inner_lr/"
"""Checkpoint tensors named ``inner_lr/<parameter>`` are that parameter's meta-learned inner step sizes."""


def _fast(t: Tensor) -> Tensor:
    return t.contiguous(memory_format=torch.channels_last) if t.ndim == 4 else t


def fast_adapt(
    net: GoalNet,
    params: Params,
    images: np.ndarray | Tensor,
    steps: int,
    inner: InnerConfig,
    lrs: Params | None = None,
) -> Params:
    """``steps`` clipped gradient steps on the positives ``images`` (uint8 [K,H,W,3]); no meta-graph.
    ``lrs``: meta-learned per-element step sizes in place of ``inner.lr`` (see ``maml.inner_adapt``)."""
    x = _fast(net.prepare(to_input(images)))  # standardised once, in NCHW where its reductions are fast
    target = torch.ones(x.shape[0], dtype=torch.long)
    names = list(params)
    cur = [_fast(params[k].detach()) for k in names]
    step_sizes = [inner.lr if lrs is None else _fast(lrs[k].detach()) for k in names]
    for _ in range(steps):
        leaves = [p.requires_grad_(True) for p in cur]
        with torch.enable_grad():
            logits = functional_call(net, dict(zip(names, leaves, strict=True)), (x,), {"prepared": True})
            loss = F.cross_entropy(logits, target, reduction=inner.reduction)
            grads = torch.autograd.grad(loss, leaves)
        with torch.no_grad():
            if inner.clip > 0:
                grads = tuple(g.clamp_(-inner.clip, inner.clip) for g in grads)
            cur = [p.detach() - lr * g for p, g, lr in zip(leaves, grads, step_sizes, strict=True)]
    return {k: p.detach() for k, p in zip(names, cur, strict=True)}


REFINE_MAX_STEPS = 200
"""Corrective steps a feedback re-adaptation may take (head only: each well under the cost of an inner step)."""
REFINE_STEP_SCALE = 0.1
"""A corrective step is this fraction of an inner step. At the inner loop's own step size, 50 steps over 64
labelled frames a navigation goal fired on wrecked goals (recall 1.00 -> 0.00 on one test room, false-positive
rate 0.007 -> 0.88 on another); a tenth of it kept recall on every room, 0.95 at worst (``python
scripts/nav_reward_map.py --poses 2000 --feedback 64``)."""

SCORE_BATCH = 48
"""Images per forward pass when scoring: larger batches fall out of cache (the first layer's output is
64x32x32 floats an image at 64 filters). ``make bench BENCH=planner`` times 48 against 256."""


def goal_probs(net: GoalNet, params: Params, images: np.ndarray | Tensor) -> np.ndarray:
    """P(goal) for uint8 images [N,H,W,3] as float32 [N]."""
    n = len(images)
    out = np.empty(n, dtype=np.float32)
    with torch.inference_mode():
        for i in range(0, n, SCORE_BATCH):
            x = _fast(net.prepare(to_input(images[i : i + SCORE_BATCH])))
            logits = functional_call(net, params, (x,), {"prepared": True})
            # .float(): under bfloat16 autocast (a score request's precision) the logits are bf16
            out[i : i + SCORE_BATCH] = torch.softmax(logits, dim=1)[:, 1].float().numpy()
    return out


@dataclass
class FloClassifier:
    """Meta-learned parameters plus how to adapt them, the reward threshold and provenance."""

    net: GoalNet
    params: Params
    inner: InnerConfig = field(default_factory=InnerConfig)
    test_steps: int = 1
    """Inner steps at test time (the checkpoint's; see ``MetaTrainConfig.test_steps``)."""
    threshold: float = 0.5
    """Reward threshold chosen on validation tasks."""
    meta: dict[str, Any] = field(default_factory=dict)
    """The checkpoint's metadata (dataset version, training config, ...)."""
    lrs: Params | None = None
    """Meta-learned per-element inner step sizes (``MetaTrainConfig.learn_inner_lr``); None: ``inner.lr``."""
    views: str | None = None
    """An arrangement goal's views ("colours", "pairs" or "strict"): a frame is scored with the objects that are
    not the goal's painted out (:mod:`services.classifier.views`); None: whole frames."""
    shapes: bool = False
    """With views: a goal whose pair is of one colour tells its two objects apart by outline and scores the
    second painted in another colour (:func:`services.classifier.views.goal_shapes`)."""

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> FloClassifier:
        tensors, meta = load_tensors(path)
        return cls.from_tensors(path, tensors, meta)

    @classmethod
    def from_tensors(
        cls, path: str | Path, tensors: dict[str, Tensor], meta: dict[str, Any]
    ) -> FloClassifier:
        """From a checkpoint's tensors and metadata (``path`` names it in errors)."""
        # Checkpoints written before input standardisation existed have no such field: they were raw-input nets.
        net_cfg = NetConfig.from_json(meta["net"])
        net = GoalNet(net_cfg)
        lrs = {k[len(INNER_LR_PREFIX) :]: v for k, v in tensors.items() if k.startswith(INNER_LR_PREFIX)}
        tensors = {k: v for k, v in tensors.items() if not k.startswith(INNER_LR_PREFIX)}
        expected = set(dict(net.named_parameters()))
        if set(tensors) != expected:
            raise ValueError(
                f"{path}: parameter names {sorted(tensors)} do not match the net {sorted(expected)}"
            )
        if lrs and set(lrs) != expected:
            raise ValueError(f"{path}: step sizes for {sorted(lrs)}, but the net has {sorted(expected)}")
        bad = [k for k, v in lrs.items() if v.shape != tensors[k].shape]
        if bad:
            raise ValueError(f"{path}: step sizes of {bad} are not shaped like their parameters")
        net.load_state_dict(tensors, strict=False)
        net.eval().requires_grad_(False)
        return cls(
            net=net,
            params={k: v for k, v in tensors.items()},
            inner=InnerConfig(**meta["inner"]),
            test_steps=int(meta["test_steps"]),
            lrs=lrs or None,
            threshold=float(meta["threshold"]),
            meta=meta,
            views=meta.get("views"),
            shapes=bool(meta.get("shapes", False)),
        )

    def _own_net(self) -> GoalNet:
        """This thread's copy of the net. ``functional_call`` swaps the given tensors into the module while it
        runs, so two threads calling it on one module (the classifier's loop, its adapter and its bulk scorer)
        would each compute with a mix of the other's parameters."""
        local = self.__dict__.setdefault("_threads", threading.local())
        net = getattr(local, "net", None)
        if net is None:
            net = local.net = copy.deepcopy(self.net)
        return net

    def adapt(self, images: np.ndarray, steps: int | None = None) -> Params:
        """Adapted parameters for the goal shown by ``images`` (uint8 [K,64,64,3])."""
        if len(images) == 0:
            raise ValueError("adapt needs at least one goal image")
        colours = goal_colours(images) if self.views else None
        shapes = goal_shapes(images, colours) if colours is not None and self.shapes else None
        adapted = fast_adapt(
            self._own_net(),
            self.params,
            paint_examples(images, shapes)[0],
            self.test_steps if steps is None else steps,
            self.inner,
            self.lrs,
        )
        if self.views is None:
            return adapted
        goal = GoalParams(adapted)
        goal.colours, goal.shapes = colours, shapes
        return goal

    def refine(
        self,
        adapted: Params,
        positives: np.ndarray,
        images: np.ndarray,
        labels: np.ndarray,
        threshold: float,
        max_steps: int = REFINE_MAX_STEPS,
        margin: float = 0.0,
        whole_net: bool = False,
    ) -> tuple[Params, int, np.ndarray]:
        """Correct an adapted goal with labelled images (feedback). Gradient steps on the goal's
        ``positives`` and the labelled ``images`` (label 1: success, 0: not), the positive and the negative
        cross-entropy averaged apart so that one correction weighs as much as the examples, until every
        image is on its side of ``threshold`` or after ``max_steps``; a step that raised the loss is taken
        back and the step size halved. ``margin`` (logit units): a non-success must fall that far below the
        threshold's logit, not only under it, so that an optimiser's next candidate beside it is rejected
        too. By default only the fully connected head moves, on conv features computed once: a step is a
        small MLP's (well under a millisecond), where a full inner step costs several. ``whole_net``: every
        layer moves, a full forward and backward pass a step, for goals whose conv features do not tell the
        false positive from the examples, which no head can then separate (arrangement). With ``views``, each
        image (the positives too) is taken as the goal scores it: its view the goal likes best. Returns (params,
        steps taken, P(goal) of ``positives`` then ``images`` under the returned params)."""
        labels = np.asarray(labels, dtype=np.int64)
        net = self._own_net()
        # with views, each frame as the goal scores it: the view of it that it likes best
        positives, images = (
            best_views(
                lambda f: goal_probs(net, adapted, f), x, self.views, colours_of(adapted), shapes_of(adapted)
            )
            for x in (positives, images)
        )
        x = _fast(net.prepare(to_input(np.concatenate([positives, images]))))
        features = None  # the head's input, fixed while only the head moves
        if not whole_net:
            with torch.no_grad():
                features = functional_call(net, adapted, (x,), {"prepared": True, "features_only": True})
        y = torch.from_numpy(np.concatenate([np.ones(len(positives), np.int64), labels]))
        pos, neg = y == 1, y == 0
        below = float(_sigmoid(_logit(threshold) - margin))  # where a non-success must end
        names = [k for k in adapted if whole_net or k.startswith("head.")]
        cur = [adapted[k].detach() for k in names]
        scale = REFINE_STEP_SCALE
        step_sizes = [self.inner.lr if self.lrs is None else self.lrs[k].detach() for k in names]
        step, last_loss, last = 0, math.inf, cur
        for step in range(max_steps + 1):
            leaves = [p.detach().requires_grad_(True) for p in cur]
            with torch.enable_grad():
                if whole_net:
                    params = dict(zip(names, leaves, strict=True))
                    logits = functional_call(net, params, (x,), {"prepared": True})
                else:
                    head = {k[len("head.") :]: v for k, v in zip(names, leaves, strict=True)}
                    logits = functional_call(net.head, head, (features,))
                p_goal = torch.softmax(logits.detach(), dim=1)[:, 1]
                settled = bool((p_goal[pos] >= threshold).all()) and bool((p_goal[neg] < below).all())
                if settled or step == max_steps:
                    break
                ce = F.cross_entropy(logits, y, reduction="none")
                loss = ce[pos].mean() + (ce[neg].mean() if bool(neg.any()) else 0.0)
                if float(loss.detach()) > last_loss:  # overshot: back to the last point, with half the step
                    cur, scale = last, scale / 2
                    continue
                grads = torch.autograd.grad(loss, leaves)
            with torch.no_grad():
                if self.inner.clip > 0:
                    grads = tuple(g.clamp_(-self.inner.clip, self.inner.clip) for g in grads)
                last, last_loss = [p.detach() for p in leaves], float(loss.detach())
                cur = [
                    p.detach() - scale * lr * g for p, g, lr in zip(leaves, grads, step_sizes, strict=True)
                ]
        refined = copy.copy(adapted)  # a GoalParams keeps its colours and shapes
        refined.update({k: p.detach() for k, p in zip(names, cur, strict=True)})
        return refined, step, p_goal.numpy().astype(np.float32)

    def score(self, adapted: Params, images: np.ndarray) -> np.ndarray:
        """P(goal) under ``adapted`` for uint8 images [N,64,64,3] (float32 [N])."""
        net = self._own_net()
        return score_views(
            lambda f: goal_probs(net, adapted, f), images, self.views, colours_of(adapted), shapes_of(adapted)
        )

    def reward(self, probs: np.ndarray) -> np.ndarray:
        """Sec. 4.2: 0 below the threshold, the probability above it."""
        return thresholded_reward(probs, self.threshold)


ENSEMBLE_FORMAT = "flo-ensemble"
"""Checkpoint format of a :class:`FloEnsemble`: each member's tensors under ``m<i>/``, their metadata in a list."""


def _logit(p: np.ndarray | float) -> np.ndarray:
    q = np.clip(np.asarray(p, np.float64), 1e-7, 1 - 1e-7)
    return np.log(q) - np.log1p(-q)


def _sigmoid(z: np.ndarray | float) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(z, np.float64)))


@dataclass
class FloEnsemble:
    """Several independently meta-trained FLO nets that vote: a goal fires only where at least ``quorum``
    members (by default all of them) fire at their own validation thresholds. An optimiser turns any one
    net's rare false positives into its objective; nets trained from other seeds rarely share them, so the
    vote keeps most true successes and few exploits.

    Each member's probability is moved in logit space so that its own threshold lands on 0.5, and the
    ensemble's P(goal) is the ``quorum``-th largest of those: at the threshold 0.5 that fires exactly where
    ``quorum`` members fire (all of them: the AND, and the reward is the least convinced member's). The same
    interface as :class:`FloClassifier`, so ``FloMetric``, the service and the scripts take either.

    With ``offsets="goal"`` each member's logit is moved per goal instead: by its median logit on the goal's
    own examples, where that member puts this goal's success. Members whose scales differ from goal to goal
    (a net that knows shapes and one that knows edges) then vote on one footing for every goal, as if each were
    calibrated on its own; a validation threshold is one number for all goals. The ensemble's threshold is
    then set per goal as a single net's is (``--flo-threshold calibrated``)."""

    members: list[FloClassifier]
    meta: dict[str, Any] = field(default_factory=dict)
    threshold: float = 0.5
    quorum: int | None = None
    offsets: str | None = None
    """"validation" (each member's own threshold, the default) or "goal" (see the class)."""
    views: str | None = None
    """As :attr:`FloClassifier.views`, applied to the ensemble's P(goal); its members take whole frames."""
    shapes: bool | None = None
    """As :attr:`FloClassifier.shapes` (None: the checkpoint's, else off)."""

    def __post_init__(self) -> None:
        if len(self.members) < 2:
            raise ValueError("an ensemble needs at least two members")
        if self.quorum is None:
            self.quorum = int(self.meta.get("quorum", len(self.members)))
        if not 1 <= self.quorum <= len(self.members):
            raise ValueError(f"quorum {self.quorum} is not between 1 and the {len(self.members)} members")
        if self.offsets is None:
            self.offsets = str(self.meta.get("offsets", "validation"))
        if self.offsets not in OFFSETS:
            raise ValueError(f"offsets {self.offsets!r} is not one of {OFFSETS}")
        if self.views is None:
            self.views = self.meta.get("views")
        if self.shapes is None:
            self.shapes = bool(self.meta.get("shapes", False))
        if any(m.views is not None for m in self.members):
            raise ValueError("an ensemble's members take whole frames: views are the ensemble's setting")
        self.meta = {
            **self.meta,
            "quorum": self.quorum,
            "offsets": self.offsets,
            "views": self.views,
            "shapes": self.shapes,
        }
        self._offsets = [float(_logit(m.threshold)) for m in self.members]

    @classmethod
    def from_members(
        cls, paths: list[str | Path], quorum: int | None = None, offsets: str = "validation"
    ) -> FloEnsemble:
        members = [FloClassifier.from_checkpoint(p) for p in paths]
        domains = {m.meta.get("domain") for m in members}
        if len(domains) > 1:
            raise ValueError(f"the members were trained on different domains: {sorted(map(str, domains))}")
        meta = _ensemble_meta(members, [str(p) for p in paths])
        return cls(members, meta=meta, quorum=quorum, offsets=offsets)

    @classmethod
    def from_tensors(cls, path: str | Path, tensors: dict[str, Tensor], meta: dict[str, Any]) -> FloEnsemble:
        members = []
        for i, member_meta in enumerate(meta["members"]):
            prefix = f"m{i}/"
            own = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
            members.append(FloClassifier.from_tensors(f"{path} member {i}", own, member_meta))
        return cls(members, meta=meta)

    def save(self, path: str | Path, sources: list[str] | None = None) -> Path:
        """One file holding every member (float32, as each member's own file)."""
        from services.classifier.checkpoint import save_tensors

        tensors: dict[str, Tensor] = {}
        for i, m in enumerate(self.members):
            # copies: members may share tensors (one net at two thresholds), and a file holds each once
            tensors.update({f"m{i}/{k}": v.clone() for k, v in m.params.items()})
            tensors.update({f"m{i}/{INNER_LR_PREFIX}{k}": v.clone() for k, v in (m.lrs or {}).items()})
        meta = {
            **_ensemble_meta(self.members, sources or self.meta.get("sources", [])),
            "quorum": self.quorum,
            "offsets": self.offsets,
            "views": self.views,
            "shapes": self.shapes,
        }
        return save_tensors(path, tensors, meta, kind=ENSEMBLE_FORMAT)

    @property
    def test_steps(self) -> int:
        """The first member's inner steps at test time (each member adapts with its own)."""
        return self.members[0].test_steps

    def adapt(self, images: np.ndarray, steps: int | None = None) -> Any:
        """One adaptation per member (a list of their parameters), with the offsets its votes take."""
        colours = goal_colours(images) if self.views else None
        shapes = goal_shapes(images, colours) if colours is not None and self.shapes else None
        images = paint_examples(images, shapes)[0]  # the members take whole frames, as the views make them
        adapted = [m.adapt(images, steps) for m in self.members]
        if self.offsets == "goal":
            offsets = [
                float(np.median(_logit(m.score(a, images))))
                for m, a in zip(self.members, adapted, strict=True)
            ]
        else:
            offsets = list(self._offsets)
        return MemberGoals(adapted, offsets, colours, shapes)

    def _shifted(self, member_probs: list[np.ndarray], offsets: list[float]) -> np.ndarray:
        """Each member's logit with its offset moved to 0 (members x images)."""
        return np.stack([_logit(p) - off for p, off in zip(member_probs, offsets, strict=True)])

    def combine(self, member_probs: list[np.ndarray], offsets: list[float]) -> np.ndarray:
        """The ensemble's P(goal) from each member's, at a goal's ``offsets`` (see the class)."""
        assert self.quorum is not None
        shifted = self._shifted(member_probs, offsets)
        voted = np.sort(shifted, axis=0)[len(self.members) - self.quorum]
        return _sigmoid(voted).astype(np.float32)

    def score(self, adapted: Any, images: np.ndarray) -> np.ndarray:
        return score_views(
            self._frame_probs(adapted, self._offsets_of(adapted)),
            images,
            self.views,
            colours_of(adapted),
            shapes_of(adapted),
        )

    def _frame_probs(self, adapted: Any, offsets: list[float]) -> Callable[[np.ndarray], np.ndarray]:
        """The ensemble's P(goal) of frames as they are, for a goal's views."""
        return lambda frames: self.combine(
            [m.score(a, frames) for m, a in zip(self.members, adapted, strict=True)], offsets
        )

    def _offsets_of(self, adapted: Any) -> list[float]:
        offsets = getattr(adapted, "offsets", None)
        if offsets is None:
            if self.offsets == "goal":
                raise ValueError("an ensemble with per-goal offsets scores only what its adapt returned")
            return self._offsets
        return list(offsets)

    def member_threshold(self, i: int, threshold: float, offsets: list[float]) -> float:
        """Member ``i``'s own threshold that ``threshold`` on the ensemble's probability stands for, at a
        goal's ``offsets``."""
        return float(_sigmoid(_logit(threshold) + offsets[i]))

    def refine(
        self,
        adapted: Any,
        positives: np.ndarray,
        images: np.ndarray,
        labels: np.ndarray,
        threshold: float,
        max_steps: int = REFINE_MAX_STEPS,
        margin: float = 0.0,
        whole_net: bool = False,
    ) -> tuple[Any, int, np.ndarray]:
        """The least correction that puts each image on its side: a success (label 1) must reach the quorum,
        so every member is corrected with it; a non-success is rejected once ``members - quorum + 1``
        members reject it, so it goes to those that already like it least. Each member is corrected at its
        own threshold (see :meth:`FloClassifier.refine`) with the goal's positives and its share of the
        labels; a member given none stays as it was. Returns the steps of the slowest and the ensemble's P(goal) of
        ``positives`` then ``images``."""
        labels = np.asarray(labels, dtype=np.int64)
        offsets = self._offsets_of(adapted)
        frame_probs = self._frame_probs(adapted, offsets)
        positives, images = (
            best_views(frame_probs, x, self.views, colours_of(adapted), shapes_of(adapted))
            for x in (positives, images)
        )
        member_probs = [m.score(a, images) for m, a in zip(self.members, adapted, strict=True)]
        assert self.quorum is not None
        # rank of each member among the members, by how little it likes each image (0: least)
        rank = np.argsort(np.argsort(self._shifted(member_probs, offsets), axis=0), axis=0)
        rejecters = len(self.members) - self.quorum + 1
        both = np.concatenate([positives, images])
        out, probs, steps = [], [], 0
        for i, (m, a) in enumerate(zip(self.members, adapted, strict=True)):
            mine = (labels == 1) | (rank[i] < rejecters)
            if not mine.any():
                out.append(a)
                probs.append(m.score(a, both))
                continue
            params, taken, _own = m.refine(
                a,
                positives,
                images[mine],
                labels[mine],
                self.member_threshold(i, threshold, offsets),
                max_steps,
                margin,
                whole_net,
            )
            out.append(params)
            probs.append(m.score(params, both))
            steps = max(steps, taken)
        return (
            MemberGoals(out, offsets, colours_of(adapted), shapes_of(adapted)),
            steps,
            self.combine(probs, offsets),
        )

    def reward(self, probs: np.ndarray) -> np.ndarray:
        return thresholded_reward(probs, self.threshold)


OFFSETS = ("validation", "goal")


class MemberGoals(list):  # type: ignore[type-arg]
    """An ensemble's adapted goal: each member's parameters, and the logit offset each member's vote is
    taken from for this goal (``FloEnsemble.offsets``)."""

    def __init__(
        self,
        adapted: list[Any],
        offsets: list[float],
        colours: frozenset[str] | None = None,
        shapes: GoalShapes | None = None,
    ) -> None:
        super().__init__(adapted)
        self.offsets = offsets
        self.colours = colours  # the ensemble's views keep these (``FloEnsemble.views``)
        self.shapes = shapes


def _ensemble_meta(members: list[FloClassifier], sources: list[str]) -> dict[str, Any]:
    """An ensemble's metadata: the first member's domain, dataset and training recipe (what readers of a
    checkpoint's metadata look for), the ensemble's threshold, and every member's own metadata."""
    first = members[0].meta
    shared: dict[str, Any] = {k: first[k] for k in ("domain", "dataset_version", "train") if k in first}
    own = [{**m.meta, "threshold": m.threshold} for m in members]
    return {**shared, "threshold": 0.5, "members": own, "sources": sources}


def load_classifier(path: str | Path) -> FloClassifier | FloEnsemble:
    """The FLO checkpoint at ``path``: one meta-trained net, or an ensemble of them."""
    from services.classifier.checkpoint import FORMAT

    tensors, meta = load_tensors(path, kind=(FORMAT, ENSEMBLE_FORMAT))
    if meta["format"] == ENSEMBLE_FORMAT:
        return FloEnsemble.from_tensors(path, tensors, meta)
    return FloClassifier.from_tensors(path, tensors, meta)
