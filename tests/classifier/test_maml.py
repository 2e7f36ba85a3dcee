"""The CAML inner loop and meta-gradients against hand-computed values on tiny networks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from services.classifier.flo import fast_adapt
from services.classifier.maml import (
    InnerConfig,
    MetaBatch,
    augment,
    inner_adapt,
    meta_loss,
    permute_channels,
    query_loss,
)
from services.classifier.model import GoalNet, NetConfig, build, params_of, to_input


class Tiny(nn.Module):
    """Linear 4 -> 3, tanh, linear 3 -> 2: small enough to differentiate by hand, nonlinear enough that
    second-order terms do not vanish."""

    def __init__(self) -> None:
        super().__init__()
        self.a = nn.Linear(4, 3)
        self.b = nn.Linear(3, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.b(torch.tanh(self.a(x.flatten(1))))


def _tiny() -> tuple[Tiny, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    net = Tiny().double()
    return net, {k: v.detach().clone().requires_grad_(True) for k, v in params_of(net).items()}


def test_inner_step_equals_hand_computed_gradient_step() -> None:
    torch.manual_seed(1)
    w = torch.randn(2, 4, dtype=torch.float64)
    b = torch.randn(2, dtype=torch.float64)
    net = nn.Linear(4, 2).double()
    params = {"weight": w, "bias": b}
    x = torch.randn(5, 4, dtype=torch.float64)
    lr = 0.3
    # d/dlogits of mean cross-entropy against label 1 is (softmax - onehot(1)) / K.
    p = torch.softmax(x @ w.T + b, dim=1)
    dlogits = (p - torch.tensor([0.0, 1.0], dtype=torch.float64)) / len(x)
    expected_w = w - lr * dlogits.T @ x
    expected_b = b - lr * dlogits.sum(0)
    out = inner_adapt(net, params, x, 1, InnerConfig(lr=lr, reduction="mean", clip=0))
    torch.testing.assert_close(out["weight"], expected_w)
    torch.testing.assert_close(out["bias"], expected_b)
    # Summed loss = K x the mean gradient; clipping clamps each entry of the gradient.
    out = inner_adapt(net, params, x, 1, InnerConfig(lr=lr, reduction="sum", clip=0.05))
    torch.testing.assert_close(out["weight"], w - lr * (len(x) * dlogits.T @ x).clamp(-0.05, 0.05))
    # Two steps = two single steps.
    cfg = InnerConfig(lr=lr, reduction="mean", clip=0)
    twice = inner_adapt(net, inner_adapt(net, params, x, 1, cfg), x, 1, cfg)
    torch.testing.assert_close(inner_adapt(net, params, x, 2, cfg), twice)


def _batch(seed: int = 2, tasks: int = 3) -> MetaBatch:
    g = torch.Generator().manual_seed(seed)
    return MetaBatch(
        support=torch.randn(tasks, 5, 4, generator=g, dtype=torch.float64),
        query=torch.randn(tasks, 6, 4, generator=g, dtype=torch.float64),
        query_labels=torch.randint(0, 2, (tasks, 6), generator=g),
    )


def _flat(grads: tuple[torch.Tensor, ...]) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in grads])


def test_second_order_meta_gradient_matches_autograd_through_the_inner_step() -> None:
    net, params = _tiny()
    batch = _batch()
    inner = InnerConfig(lr=0.5, reduction="mean", clip=0)
    loss, _ = meta_loss(net, params, batch, 1, inner, first_order=False)
    got = _flat(torch.autograd.grad(loss, list(params.values())))
    # Reference: classic autograd MAML with create_graph=True, task by task.
    names = list(params)
    total = torch.zeros((), dtype=torch.float64)
    for s, q, y in zip(batch.support, batch.query, batch.query_labels):
        logits = torch.func.functional_call(net, params, (s,))
        inner_loss = F.cross_entropy(logits, torch.ones(len(s), dtype=torch.long))
        grads = torch.autograd.grad(inner_loss, [params[k] for k in names], create_graph=True)
        adapted = {k: params[k] - 0.5 * g for k, g in zip(names, grads)}
        total = total + query_loss(net, adapted, q, y)[0]
    want = _flat(torch.autograd.grad(total / len(batch.support), list(params.values())))
    torch.testing.assert_close(got, want)


def test_first_order_is_the_query_gradient_at_adapted_params_and_differs_from_second_order() -> None:
    net, params = _tiny()
    batch = _batch(tasks=1)
    inner = InnerConfig(lr=0.5, reduction="mean", clip=0)
    fo_loss, _ = meta_loss(net, params, batch, 1, inner, first_order=True)
    so_loss, _ = meta_loss(net, params, batch, 1, inner, first_order=False)
    torch.testing.assert_close(fo_loss, so_loss)  # same forward value, different gradients
    fo = _flat(torch.autograd.grad(fo_loss, list(params.values())))
    so = _flat(torch.autograd.grad(so_loss, list(params.values())))
    adapted = inner_adapt(net, params, batch.support[0], 1, inner)
    leaves = {k: v.detach().requires_grad_(True) for k, v in adapted.items()}
    at_adapted = _flat(
        torch.autograd.grad(
            query_loss(net, leaves, batch.query[0], batch.query_labels[0])[0], list(leaves.values())
        )
    )
    torch.testing.assert_close(fo, at_adapted)
    assert (fo - so).norm() > 1e-3 * so.norm()


@pytest.mark.parametrize(
    "config", [NetConfig("arrange", 4, (8,), 16), NetConfig("sim", 4, (8,), 16, centre=1.5)]
)
def test_vmap_and_loop_agree_on_a_real_goal_net(config: NetConfig) -> None:
    net = build(config, seed=0)
    params = params_of(net)
    g = torch.Generator().manual_seed(0)
    batch = MetaBatch(
        torch.rand(2, 3, 3, 16, 16, generator=g),
        torch.rand(2, 4, 3, 16, 16, generator=g),
        torch.tensor([[1, 1, 0, 0]] * 2),
    )
    inner = InnerConfig()
    a, _ = meta_loss(net, params, batch, 2, inner, use_vmap=True)
    b, _ = meta_loss(net, params, batch, 2, inner, use_vmap=False)
    ga = _flat(torch.autograd.grad(a, list(params.values())))
    gb = _flat(torch.autograd.grad(b, list(params.values())))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(ga, gb, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("arch", ["sim", "arrange"])
def test_fast_test_time_adaptation_equals_the_differentiable_inner_loop(arch: str) -> None:
    net: GoalNet = build(NetConfig(arch, 8, (16,), 32), seed=3)
    params = {k: v.detach() for k, v in params_of(net).items()}
    images = np.random.default_rng(0).integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    inner = InnerConfig(lr=0.2, reduction="mean", clip=80)
    slow = inner_adapt(net, params, to_input(images), 4, inner)
    fast = fast_adapt(net, params, images, 4, inner)
    for k in params:
        torch.testing.assert_close(fast[k], slow[k].detach(), rtol=1e-4, atol=1e-5)
    # The meta parameters are untouched and adaptation raised P(goal) on the positives.
    assert all(not torch.equal(fast[k], params[k]) for k in params)
    with torch.no_grad():
        before = torch.softmax(net(to_input(images)), 1)[:, 1].mean()
        after = torch.softmax(torch.func.functional_call(net, fast, (to_input(images),)), 1)[:, 1].mean()
    assert after > before


def test_per_parameter_step_sizes_scale_each_entry_and_are_meta_learned() -> None:
    net, params = _tiny()
    batch = _batch()
    inner = InnerConfig(lr=0.3, reduction="mean", clip=0)
    x = batch.support[0]
    plain = inner_adapt(net, params, x, 1, inner)
    same = {k: torch.full_like(v, 0.3) for k, v in params.items()}
    for k in params:  # step sizes equal to the scalar rate change nothing
        torch.testing.assert_close(inner_adapt(net, params, x, 1, inner, lrs=same)[k], plain[k])
    # a step size of 0 freezes its entry; doubling one doubles that entry's step
    lrs = {k: torch.full_like(v, 0.3) for k, v in params.items()}
    lrs["a.weight"] = lrs["a.weight"].clone()
    lrs["a.weight"][0, 0], lrs["a.weight"][1, 2] = 0.0, 0.6
    out = inner_adapt(net, params, x, 1, inner, lrs=lrs)
    step = plain["a.weight"] - params["a.weight"]
    assert step[1, 2] != 0
    assert out["a.weight"][0, 0] == params["a.weight"][0, 0]
    torch.testing.assert_close(out["a.weight"][1, 2] - params["a.weight"][1, 2], 2 * step[1, 2])
    # the query loss after adaptation is differentiable w.r.t. the step sizes (what Meta-SGD learns)
    leaves = {k: v.detach().clone().requires_grad_(True) for k, v in same.items()}
    loss, _ = meta_loss(net, params, batch, 1, inner, lrs=leaves)
    grads = torch.autograd.grad(loss, list(leaves.values()))
    assert all(torch.isfinite(g).all() for g in grads) and any(g.abs().sum() > 0 for g in grads)
    # and the test-time loop uses them the same way
    images = np.random.default_rng(0).integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    gnet: GoalNet = build(NetConfig("sim", 8, (16,), 32), seed=3)
    gparams = {k: v.detach() for k, v in params_of(gnet).items()}
    glrs = {k: torch.rand_like(v) for k, v in gparams.items()}
    cfg = InnerConfig(lr=0.2, reduction="mean", clip=80)
    slow = inner_adapt(gnet, gparams, to_input(images), 2, cfg, lrs=glrs)
    fast = fast_adapt(gnet, gparams, images, 2, cfg, glrs)
    for k in gparams:
        torch.testing.assert_close(fast[k], slow[k].detach(), rtol=1e-4, atol=1e-5)


def test_augment_scales_brightness_and_shifts_content_within_range() -> None:
    x = torch.zeros(64, 3, 32, 32)
    x[:, :, 16, 16] = 0.5
    out = augment(x, torch.Generator().manual_seed(0), brightness=(0.5, 1.5), translate=4)
    assert out.shape == x.shape
    peaks = out.amax(dim=(1, 2, 3))
    assert 0.25 <= float(peaks.min()) and float(peaks.max()) <= 0.75
    assert float(peaks.std()) > 0.02
    pos = [np.unravel_index(int(o[0].argmax()), (32, 32)) for o in out]
    offsets = {(int(r) - 16, int(c) - 16) for r, c in pos}
    assert all(abs(dy) <= 4 and abs(dx) <= 4 for dy, dx in offsets)
    assert len(offsets) > 10  # really random, not a fixed shift
    same = augment(x, torch.Generator().manual_seed(0), brightness=(1.0, 1.0), translate=0)
    torch.testing.assert_close(same, x)


def test_permute_channels_gives_each_task_one_channel_order_for_all_its_images() -> None:
    x = torch.rand(40, 6, 3, 4, 4)  # 40 tasks of 6 images
    y = permute_channels(x, torch.Generator().manual_seed(0))
    orders = set()
    for t in range(len(x)):
        # the order that maps task t's first image maps every image of it
        order = next(o for o in _orders() if torch.equal(y[t, 0], x[t, 0, list(o)]))
        assert torch.equal(y[t], x[t][:, list(order)])
        orders.add(order)
    assert len(orders) == 6  # all six orders of RGB occur among 40 tasks


def _orders() -> list[tuple[int, ...]]:
    from itertools import permutations

    return list(permutations(range(3)))
