"""Appendix A's networks: shapes, the spatial soft-argmax, VGG first-layer initialisation from local files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.numpy import save_file

from common.domains.rope import view_ring
from services.classifier.model import (
    NetConfig,
    PairHead,
    build,
    centre_silhouette,
    load_vgg_conv1,
    params_of,
    soft_argmax_peaks,
    spatial_soft_argmax,
    standardize_images,
    to_input,
    windowed_soft_argmax,
)


@pytest.mark.parametrize("domain", ["rope", "nav", "arrange"])
def test_domain_nets_map_uint8_images_to_two_logits(domain: str) -> None:
    cfg = NetConfig.for_domain(domain)
    net = build(cfg, seed=0)
    images = np.random.default_rng(0).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    logits = net(to_input(images))
    assert logits.shape == (3, 2) and logits.dtype == torch.float32
    assert net.first_conv.out_channels == (32 if domain == "arrange" else 16)
    linears = [m for m in net.head if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == ([50, 2] if domain == "arrange" else [50, 50, 50, 2])
    # Same seed, same net; the global RNG is left alone.
    state = torch.random.get_rng_state()
    again = build(cfg, seed=0)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert all(torch.equal(a, b) for a, b in zip(params_of(net).values(), params_of(again).values()))


def test_spatial_soft_argmax_finds_a_peak() -> None:
    x = torch.full((1, 2, 5, 9), -50.0)
    x[0, 0, 0, 8] = 50.0  # top right: x = +1, y = -1
    x[0, 1, 2, 4] = 50.0  # centre
    out = spatial_soft_argmax(x)
    torch.testing.assert_close(out, torch.tensor([[1.0, 0.0, -1.0, 0.0]]), atol=1e-4, rtol=0)


def test_soft_argmax_peaks_places_two_objects_of_one_channel_where_one_point_lands_between() -> None:
    x = torch.full((1, 1, 8, 8), 0.0)
    x[0, 0, 1, 1] = 6.0  # the stronger blob, top left
    x[0, 0, 6, 6] = 5.0  # the weaker one, bottom right
    mean = spatial_soft_argmax(x)[0]
    assert mean.abs().max() < 0.6  # one expected position lands between the two
    out = soft_argmax_peaks(x, 2)[0]
    (x1, x2, y1, y2, a1, a2) = out.tolist()
    cell = 2 / 7  # grid spacing in [-1, 1]
    assert x1 == pytest.approx(-1 + cell, abs=0.1) and y1 == pytest.approx(-1 + cell, abs=0.1)
    assert x2 == pytest.approx(-1 + 6 * cell, abs=0.1) and y2 == pytest.approx(-1 + 6 * cell, abs=0.1)
    assert 0.5 < a1 < 1 and 0 < a2 < a1  # the share of the channel's softmax at each
    # a blob spread over two cells gives a point between them: sub-cell precision is kept
    x = torch.zeros((1, 1, 8, 8))
    x[0, 0, 3, 3] = x[0, 0, 3, 4] = 6.0
    (px,) = soft_argmax_peaks(x, 1)[0, :1].tolist()
    assert px == pytest.approx(-1 + 3.5 * cell, abs=0.05)
    # the second peak is not a neighbour of the first
    (_, qx, _, qy, _, _) = soft_argmax_peaks(x, 2)[0].tolist()
    assert abs(qx - px) > 1.5 * cell or abs(qy - (-1 + 3 * cell)) > 1.5 * cell
    x.requires_grad_(True)
    soft_argmax_peaks(x, 2).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


def test_a_windowed_point_is_not_pulled_by_a_far_object_its_channel_sees_a_little() -> None:
    x = torch.zeros((1, 1, 8, 8))
    x[0, 0, 1, 1] = 6.0  # the channel's object, top left
    cell = 2 / 7
    alone = windowed_soft_argmax(x, 1.0)[0].tolist()
    assert alone == pytest.approx([-1 + cell, -1 + cell], abs=0.05)  # at its object
    # (the whole-map mean is pulled toward the centre by the background alone: a net trained on it reads
    # points a little off these, which is why the window is meta-trained, not only switched on)
    before = spatial_soft_argmax(x)[0].tolist()
    x[0, 0, 6, 5] = 4.0  # a far object that lights it a little
    pulled = spatial_soft_argmax(x)[0].tolist()
    kept = windowed_soft_argmax(x, 1.0)[0].tolist()
    assert abs(pulled[0] - before[0]) > 0.2 * cell  # the whole-map mean moves toward it
    assert kept == pytest.approx(alone, abs=0.02)
    net = build(NetConfig("arrange", 4, (8,), 32, window=1.0), seed=0)
    images = to_input(np.random.default_rng(1).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8))
    plain = dataclasses.replace(net.config, window=0.0)
    assert (
        net.head[0].in_features == build(plain, seed=0).head[0].in_features
    )  # the same features, read locally
    assert net(images).shape == (2, 2)
    for bad in (
        NetConfig("sim", 4, (8,), 32, window=1.0),
        NetConfig("arrange", 4, (8,), 32, window=1.0, peaks=1),
    ):
        with pytest.raises(ValueError, match="window"):
            build(bad)


@pytest.mark.parametrize("pool", ["mean", "max"])
def test_pair_head_reads_each_object_where_one_soft_argmax_point_lands_between(pool: str) -> None:
    """Channel 0 sees object a, channel 1 object b. Weights set by hand: a pair fires by how far its
    b cell lies right of its a cell, less 0.25, and only where both are seen (a left of b)."""
    head = PairHead(channels=2, width=1, side=8, pool=pool)
    with torch.no_grad():
        for layer in (head.offset, head.first, head.second, head.mix):
            for t in layer.parameters():
                t.zero_()
        head.first.weight[0] = torch.tensor([10.0, 0.0, -1.0, 0.0])  # a seen, its x
        head.first.bias[0] = -20.25
        head.second.weight[0] = torch.tensor([0.0, 10.0, 1.0, 0.0])  # b seen, its x
        head.mix.weight[0, 0] = 1.0
    cell = 2 / 7
    one_left = torch.zeros((1, 2, 8, 8))
    one_left[0, 0, 3, 0] = 1.0  # a at x = -1
    one_left[0, 1, 3, 4] = 1.0  # b at x = -1 + 4 cells
    two = one_left.clone()
    two[0, 0, 3, 7] = 1.0  # a look-alike at x = +1, right of b
    one_right = two.clone()
    one_right[0, 0, 3, 0] = 0.0
    # the one soft-argmax point of a's channel lands between its two objects, on b's left by less than 0.25
    a_x = spatial_soft_argmax(two * 50)[0, 0].item()
    assert a_x == pytest.approx(0.0, abs=1e-3) and -1 + 4 * cell - a_x < 0.25
    pairs = 64 * 64 if pool == "mean" else 1
    expect = (4 * cell - 0.25) / pairs  # the one pair in the relation
    assert head(one_left).item() == pytest.approx(expect, rel=1e-4)
    assert head(two).item() == pytest.approx(expect, rel=1e-4)  # the look-alike adds no pair
    assert head(one_right).item() == 0.0
    # a cell's place moves from its centre by at most half a cell, as its features say
    with torch.no_grad():
        head.offset.bias.fill_(30.0)
    assert head(one_left).item() == pytest.approx(expect, rel=1e-4)  # a and b move alike
    with torch.no_grad():
        head.offset.weight[0, 0] = -60.0  # a's cells move left, b's right
    moved = (4 * cell + cell - 0.25) / pairs
    assert head(one_left).item() == pytest.approx(moved, rel=1e-4)


def test_to_input_rejects_channels_first() -> None:
    with pytest.raises(ValueError, match="H,W,3"):
        to_input(np.zeros((2, 3, 64, 64), np.uint8))


@pytest.mark.parametrize("layout", ["torch-safetensors", "keras-npz"])
def test_first_conv_initialised_from_a_local_vgg_file(tmp_path: Path, layout: str) -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=(64, 3, 3, 3)).astype(np.float32)
    bias = rng.normal(size=64).astype(np.float32)
    if layout == "torch-safetensors":
        path = tmp_path / "vgg16.safetensors"
        other = rng.normal(size=(64, 64, 3, 3)).astype(np.float32)
        save_file({"features.0.weight": w, "features.0.bias": bias, "features.2.weight": other}, str(path))
    else:
        path = tmp_path / "vgg16.npz"
        np.savez(path, block1_conv1_weight=w.transpose(2, 3, 1, 0), block1_conv1_bias=bias)
    net = build(NetConfig.for_domain("arrange"), seed=0, vgg_path=path)
    conv = net.first_conv
    np.testing.assert_array_equal(conv.weight.detach().numpy(), w[:32])
    assert conv.bias is not None
    np.testing.assert_array_equal(conv.bias.detach().numpy(), bias[:32])
    weight, _ = load_vgg_conv1(path, 16)
    assert weight.shape == (16, 3, 3, 3)


def test_vgg_file_without_a_conv1_tensor_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "bad.npz"
    np.savez(path, x=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="conv1"):
        load_vgg_conv1(path, 16)


def test_standardisation_removes_per_channel_brightness_and_keeps_flat_images_finite() -> None:
    rng = np.random.default_rng(0)
    x = to_input(rng.integers(40, 200, (2, 16, 16, 3), dtype=np.uint8))
    scaled = x * torch.tensor([0.6, 1.0, 1.3]).reshape(1, 3, 1, 1)
    a, b = standardize_images(x), standardize_images(scaled)
    torch.testing.assert_close(a.mean(dim=(2, 3)), torch.zeros(2, 3), atol=1e-5, rtol=0)
    # Scaling a channel changes the result only through the fixed epsilon.
    assert float((a - b).abs().max()) < 0.2 * float(a.abs().max())
    flat = standardize_images(torch.full((1, 3, 8, 8), 0.7))
    assert float(flat.abs().max()) < 1e-4
    raw = build(NetConfig("sim", 4, (8,), 16, standardize="none"), seed=0)
    std = build(NetConfig("sim", 4, (8,), 16), seed=0)
    x16 = to_input(rng.integers(0, 256, (2, 16, 16, 3), dtype=np.uint8))
    assert not torch.allclose(raw(x16), std(x16))
    with pytest.raises(ValueError, match="standardize"):
        build(NetConfig("sim", 4, (8,), 16, standardize="global"))


def test_arrangement_net_options_change_the_features_the_head_sees() -> None:
    images = to_input(np.random.default_rng(1).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8))
    plain = build(NetConfig("arrange", 4, (8,), 32), seed=0)
    assert plain.convs(images).shape[-2:] == (4, 4)
    fine = build(NetConfig("arrange", 4, (8,), 32, strides=(2, 2, 1)), seed=0)
    assert fine.convs(images).shape[-2:] == (8, 8)
    present = build(NetConfig("arrange", 4, (8,), 32, presence=True, fc_norm=True), seed=0)
    first_fc = present.head[0]
    assert isinstance(first_fc, torch.nn.Linear) and first_fc.in_features == 3 * 4  # x, y, peak per channel
    assert isinstance(present.head[1], torch.nn.LayerNorm)
    assert present(images).shape == (2, 2)
    with pytest.raises(ValueError, match="strides"):
        build(NetConfig("arrange", 4, (8,), 32, strides=(2, 3, 1)))
    with pytest.raises(ValueError, match="presence"):
        build(NetConfig("sim", 4, (8,), 32, presence=True))
    peaked = build(NetConfig("arrange", 4, (8,), 32, peaks=2), seed=0)
    first_fc = peaked.head[0]
    assert isinstance(first_fc, torch.nn.Linear) and first_fc.in_features == 2 * 3 * 4  # 2 peaks: x, y, mass
    assert peaked(images).shape == (2, 2)
    with pytest.raises(ValueError, match="peaks"):
        build(NetConfig("arrange", 4, (8,), 32, peaks=2, presence=True))
    paired = build(NetConfig("arrange", 4, (8,), 32, pairs=6), seed=0)
    first_fc = paired.head[0]
    assert isinstance(first_fc, torch.nn.Linear) and first_fc.in_features == 2 * 4 + 6  # points, then pairs
    logits = paired(images)
    assert logits.shape == (2, 2)
    logits.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in paired.convs.parameters())
    for bad in (NetConfig("sim", 4, (8,), 32, pairs=6), NetConfig("arrange", 4, (8,), 32, pairs=6, peaks=2)):
        with pytest.raises(ValueError, match="pairs"):
            build(bad)
    with pytest.raises(ValueError, match="pairs_pool"):
        build(NetConfig("arrange", 4, (8,), 32, pairs=6, pairs_pool="sum"))


def test_net_config_from_an_older_checkpoint_keeps_what_it_was_trained_with() -> None:
    old = {"arch": "arrange", "filters": 32, "fc": [50], "image_size": 64}  # before standardize, strides, ...
    cfg = NetConfig.from_json(old)
    assert cfg == NetConfig("arrange", 32, (50,), 64, standardize="none")
    new = NetConfig("arrange", 8, (16,), 32, strides=(2, 2, 1), presence=True)
    assert NetConfig.from_json(json.loads(json.dumps(dataclasses.asdict(new)))) == new


def test_a_centred_silhouette_is_the_shape_alone_whatever_its_place_and_colour() -> None:
    from common.domains.rope import perturb_shape, random_translation, straight_rope
    from services.actors.envs.rope import RopeEnv

    rng = np.random.default_rng(0)
    shape = perturb_shape(straight_rope(np.zeros(2), 0.4), rng, 0.3)
    mirrored = shape * np.array([-1.0, 1.0])
    env = RopeEnv()
    try:
        images = []
        for pearls, colour in [(shape, 0), (shape, 3), (mirrored, 2)]:  # anywhere the table keeps pearls
            env.set_colour(colour)
            env.set_pearls(random_translation(pearls, rng))
            images.append(env.render_image())
    finally:
        env.close()
    # the table is one flat colour, so the ring's median background is its mean wherever the rope stays in view
    # (checkpoints trained with a mean background score such frames as before)
    for image in images:
        ring = view_ring(image)
        assert (ring == ring[0]).all()
    views = standardize_images(centre_silhouette(to_input(np.stack(images)), 1.5))
    assert torch.equal(views[:, 0], views[:, 2])  # one channel, repeated
    # its centre of mass is the image's centre
    mass = views[:, 0] - views[:, 0].amin(dim=(-2, -1), keepdim=True)
    coords = torch.arange(64, dtype=torch.float32) + 0.5
    rows = (mass.sum(dim=-1) * coords).sum(dim=-1) / mass.sum(dim=(-2, -1))
    cols = (mass.sum(dim=-2) * coords).sum(dim=-1) / mass.sum(dim=(-2, -1))
    torch.testing.assert_close(rows, torch.full((3,), 32.0), atol=0.3, rtol=0)
    torch.testing.assert_close(cols, torch.full((3,), 32.0), atol=0.3, rtol=0)
    moved = float((views[0] - views[1]).abs().mean())
    other = float((views[0] - views[2]).abs().mean())
    assert moved < 0.5 * other
    with pytest.raises(ValueError, match="centre"):
        build(NetConfig("sim", 4, (8,), 16, centre=-1.0))


def test_the_view_mask_shows_a_rope_cut_by_the_view_touching_its_edge() -> None:
    from common.domains.rope import random_straight_rope
    from services.actors.datagen.rope import _env, cut_by_edge, render_pearls

    env, rng = _env(), np.random.default_rng(1)
    pearls = random_straight_rope(rng)
    images = [render_pearls(env, p, rng)[0] for p in (pearls, cut_by_edge(pearls, rng))]
    views = centre_silhouette(to_input(np.stack(images)), 1.5, view_mask=True)
    plain = centre_silhouette(to_input(np.stack(images)), 1.5)
    torch.testing.assert_close(views[:, :2], plain[:, :2])  # the silhouette as before, in two channels
    rope, inside = views[:, 0] > 0.2, views[:, 2]
    # next to the rope's pixels (one pixel either way), how much of the view is missing
    near = F.max_pool2d(rope[:, None].float(), 3, stride=1, padding=1)[:, 0] > 0
    beyond = [float((1 - inside[i])[near[i]].max()) for i in range(2)]
    assert beyond[0] < 0.05  # a rope in view is nowhere near the mask's edge
    assert beyond[1] > 0.5  # a cut one touches it
    with pytest.raises(ValueError, match="view_mask"):
        build(NetConfig("sim", 4, (8,), 16, view_mask=True))
