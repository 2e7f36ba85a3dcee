"""CAML (MAML from positives only) as pure functions of a parameter dict, with torch.func.

The inner loop takes gradient steps on the K support positives alone (label 1, cross-entropy); the outer
loss is cross-entropy on the same task's held-out query positives and negatives (paper Sec. 4.1). Nothing
is mutated: ``inner_adapt`` returns a new dict, ``meta_loss`` is differentiable w.r.t. the initial
parameters by ordinary autograd (second order through ``torch.func.grad``, or first order when the inner
gradients are detached), and tasks of a meta-batch are batched with ``vmap``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from services.classifier.model import Params


@dataclass(frozen=True)
class InnerConfig:
    """How a classifier is adapted to K positives."""

    lr: float = 0.2
    """Inner step size. The authors use 1.0 on a summed loss, about 0.2 on a mean loss; with our nets 1.0 on
    the sum diverged on a toy dataset (query loss 13 at the first step, then chance) while 0.2 on the mean
    learned, so the mean form is the default (docs/design-notes.md, "Goal classifier")."""
    reduction: str = "mean"
    """'sum' or 'mean' over the support images of the inner cross-entropy."""
    clip: float = 80.0
    """Inner gradients are clamped element-wise to [-clip, clip] (authors: 80); 0 disables."""


def support_loss(net: nn.Module, params: Params, x: Tensor, reduction: str) -> Tensor:
    """Cross-entropy of support images [K,3,H,W] against label 1 (goal)."""
    logits = functional_call(net, params, (x,))
    target = torch.ones(x.shape[0], dtype=torch.long, device=x.device)
    return F.cross_entropy(logits, target, reduction=reduction)


def inner_adapt(
    net: nn.Module,
    params: Params,
    x_support: Tensor,
    steps: int,
    inner: InnerConfig,
    first_order: bool = False,
    lrs: Params | None = None,
) -> Params:
    """``steps`` clipped gradient steps on the support positives.

    Second order (default): the returned params stay a differentiable function of ``params`` through
    the inner gradients. First order: the inner gradients are treated as constants, so the meta-gradient
    is the query-loss gradient at the adapted params. ``lrs``, when given, holds a step size per parameter
    element (Meta-SGD; meta-learned like the parameters) in place of ``inner.lr``.
    """
    grad_fn = grad(partial(support_loss, net), argnums=0)
    for _ in range(steps):
        g = grad_fn(params, x_support, inner.reduction)
        new: Params = {}
        for k, p in params.items():
            gk = g[k].detach() if first_order else g[k]
            if inner.clip > 0:
                gk = gk.clamp(-inner.clip, inner.clip)
            new[k] = p - (inner.lr if lrs is None else lrs[k]) * gk
        params = new
    return params


def query_loss(net: nn.Module, params: Params, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Mean cross-entropy and accuracy on labelled query images."""
    logits = functional_call(net, params, (x,))
    loss = F.cross_entropy(logits, y)
    acc = (logits.argmax(dim=1) == y).float().mean()
    return loss, acc


def task_loss(
    net: nn.Module,
    steps: int,
    inner: InnerConfig,
    first_order: bool,
    params: Params,
    lrs: Params | None,
    x_support: Tensor,
    x_query: Tensor,
    y_query: Tensor,
) -> tuple[Tensor, Tensor]:
    """Query loss and accuracy of one task after adapting on its support positives."""
    adapted = inner_adapt(net, params, x_support, steps, inner, first_order, lrs)
    return query_loss(net, adapted, x_query, y_query)


@dataclass(frozen=True)
class MetaBatch:
    """A meta-batch of T tasks; images already preprocessed (and augmented) floats."""

    support: Tensor
    """[T,K,3,H,W] positives the classifier adapts to."""
    query: Tensor
    """[T,Q,3,H,W] held-out positives and negatives of the same tasks."""
    query_labels: Tensor
    """[T,Q] int64, 1 = goal."""


def meta_loss(
    net: nn.Module,
    params: Params,
    batch: MetaBatch,
    steps: int,
    inner: InnerConfig,
    first_order: bool = False,
    use_vmap: bool = True,
    lrs: Params | None = None,
) -> tuple[Tensor, Tensor]:
    """Mean over tasks of the post-adaptation query loss, and the mean query accuracy."""
    fn = partial(task_loss, net, steps, inner, first_order)
    if use_vmap:
        losses, accs = vmap(fn, in_dims=(None, None, 0, 0, 0))(
            params, lrs, batch.support, batch.query, batch.query_labels
        )
    else:
        pairs = [
            fn(params, lrs, s, q, y)
            for s, q, y in zip(batch.support, batch.query, batch.query_labels, strict=True)
        ]
        losses = torch.stack([p[0] for p in pairs])
        accs = torch.stack([p[1] for p in pairs])
    return losses.mean(), accs.mean()


def permute_channels(x: Tensor, gen: torch.Generator) -> Tensor:
    """``x`` float [T, N, C, H, W] with each task's N images in one random channel order, its own."""
    orders = torch.stack([torch.randperm(x.shape[2], generator=gen) for _ in range(x.shape[0])])
    return x[torch.arange(x.shape[0])[:, None], :, orders].transpose(1, 2)


def augment(
    x: Tensor,
    gen: torch.Generator,
    brightness: tuple[float, float] = (0.5, 1.5),
    translate: int = 8,
) -> Tensor:
    """Per-image brightness x U(lo, hi) and integer translation by up to +-``translate`` px.

    ``x`` is float [N,3,H,W] in [0, 1]; edges are replicated into the uncovered border so a shift does not
    paint a black frame the classifier could key on.
    """
    n, c, h, w = x.shape
    lo, hi = brightness
    if hi > lo:
        scale = torch.empty(n, 1, 1, 1).uniform_(lo, hi, generator=gen)
        x = (x * scale).clamp_(0.0, 1.0)
    if translate > 0:
        t = translate
        padded = F.pad(x, (t, t, t, t), mode="replicate")
        dy = torch.randint(0, 2 * t + 1, (n,), generator=gen)
        dx = torch.randint(0, 2 * t + 1, (n,), generator=gen)
        rows = (torch.arange(h)[None, :] + dy[:, None])[:, None, :, None]
        cols = (torch.arange(w)[None, :] + dx[:, None])[:, None, None, :]
        x = padded[torch.arange(n)[:, None, None, None], torch.arange(c)[None, :, None, None], rows, cols]
    return x
