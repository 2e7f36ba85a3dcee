"""The planner's object layer on real arrangement frames (MuJoCo): objects are found where the simulator has
them, a push response learned from a tiny real dataset moves pushed objects toward where they went, what
no push can reach stays exactly in place, and a composed frame moves an object's own pixels whole."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.actors.envs.arrange import ArrangeEnv
from services.planner.objects import (
    ArmMemory,
    PushResponse,
    arm_mask,
    complete_objects,
    compose,
    find_objects,
    project,
    response_error,
    response_examples,
    separate,
    train_response,
    unproject,
)
from services.planner.video_data import Clips, CollectConfig, collect_in_process


@pytest.fixture(scope="module")
def clips() -> Clips:
    """A tiny real dataset: 80 clips of 4 pushes, half of them aimed at objects."""
    return collect_in_process(CollectConfig(clips=80, clip_steps=4, held_out=0.25, seed=5))


def test_objects_are_found_where_the_simulator_has_them() -> None:
    env = ArrangeEnv()
    try:
        errors = []
        for seed in range(6):
            image, info = env.reset(seed=seed)
            state = info["state"]
            blobs = find_objects(image)
            present = 2 + int(state[-1])
            assert len(blobs) >= present - 1  # one may hide behind the arm or another object
            for slot in range(present):
                xy = state[2 * slot : 2 * slot + 2]
                errors.append(min(float(np.linalg.norm(b.xy - xy)) for b in blobs))
    finally:
        env.close()
    # the visible centroid of an object seen at 45 degrees is not its centre: about 1 cm
    assert np.median(errors) < 0.015, errors


def test_projection_round_trips() -> None:
    px = np.array([[3.0, 60.0], [32.0, 32.0], [50.5, 10.25]])
    assert np.allclose(project(torch.as_tensor(unproject(px))).numpy(), px, atol=1e-9)


def test_a_response_learned_on_a_tiny_real_set_moves_pushed_objects_toward_where_they_went(
    clips: Clips,
) -> None:
    train, held = clips.split(held_out=False), clips.split(held_out=True)
    examples = response_examples(train.images, train.states, train.actions)
    held_examples = response_examples(held.images, held.states, held.actions)
    assert len(examples) > 50 and len(held_examples) > 10
    torch.manual_seed(0)
    response = PushResponse(32)
    train_response(response, examples, iterations=400)
    error, in_place = response_error(response, held_examples)
    assert error < 0.8 * in_place, (error, in_place)


def test_an_object_the_push_cannot_reach_stays_exactly_where_it_is() -> None:
    torch.manual_seed(0)
    response = PushResponse(16)
    torch.nn.init.normal_(response.net[4].weight, std=1.0)  # a net that moves whatever it is asked about
    xy = torch.tensor([[[0.0, 0.0], [0.2, 0.2]]])  # on the push's way, and 20 cm to its side
    push = torch.tensor([[-0.2, 0.0, 1.0, 0.0]])  # from (-4.8 cm, 0) along +x by 10 cm
    moved = response(xy, torch.full((1, 2), 0.03), push)
    assert torch.equal(moved[0, 1], xy[0, 1])
    assert not torch.equal(moved[0, 0], xy[0, 0])


def test_a_composed_frame_moves_an_objects_own_pixels_whole() -> None:
    last = np.full((64, 64, 3), 150, np.uint8)
    last[30:36, 20:26] = (220, 30, 25)  # a red object
    (blob,) = find_objects(last)
    target = unproject(blob.centroid + np.array([12.0, -4.0]))  # 12 px right, 4 px up the image
    places = np.asarray(target, np.float64).reshape(1, 1, 1, 2)
    out = compose(last, [blob], places, last[None, None].copy())[0, 0]
    assert (out[26:32, 32:38] == (220, 30, 25)).all()  # the object, where it went
    assert np.abs(out[30:36, 20:26].astype(int) - 150).max() <= 2  # the table, where it was
    assert out.shape == last.shape


def test_the_arm_memory_draws_the_arm_where_a_push_ends(clips: Clips) -> None:
    train = clips.split(held_out=False)
    memory = ArmMemory(576)
    frames = train.images[:, 1:].reshape(-1, 64, 64, 3)
    filled = memory.fill(frames, train.states[:, 1:].reshape(-1, train.states.shape[-1]))
    assert 20 < filled <= 576
    floor = memory.floor.numpy() > 0.5
    assert floor[0].mean() > 0.5 and not floor[40].any()  # the top rows show floor, the middle ones table
    env = ArrangeEnv()
    try:
        overlaps = []
        for seed, push in enumerate([[0.0, 0.0, 1.0, 0.0], [-0.5, 0.3, 0.0, -1.0], [0.4, -0.4, -0.7, 0.7]]):
            env.reset(seed=100 + seed)
            image, _, _, _, info = env.step(np.array(push))
            finger = info["state"][10:12][None].astype(np.float64)
            index, rgb, _row = memory.draw(finger, 64)
            drawn = np.zeros(64 * 64, bool)
            drawn[index[0][index[0] >= 0]] = True
            truth = arm_mask(image, floor).reshape(-1)
            overlaps.append((drawn & truth).sum() / max(1, (drawn | truth).sum()))
            assert rgb.dtype == np.uint8 and (rgb[0][index[0] >= 0].max(-1) < 120).all()  # a dark grey arm
    finally:
        env.close()
    assert np.median(overlaps) > 0.4, overlaps


def test_an_object_the_arm_half_hides_is_completed_from_an_earlier_frame() -> None:
    earlier = np.full((64, 64, 3), 150, np.uint8)
    earlier[30:36, 20:26] = (220, 30, 25)  # a red object, whole
    last = np.full((64, 64, 3), 150, np.uint8)
    last[31:37, 23:29] = (220, 30, 25)  # moved by (3, 1) px
    last[31:37, 26:29] = (55, 55, 60)  # and its right half under the arm
    (blob,) = find_objects(last)
    assert blob.area == 18
    (whole,) = complete_objects([blob], last, [earlier])
    assert whole.area == 36 and set(zip(whole.rows, whole.cols, strict=True)) == {
        (r, c) for r in range(31, 37) for c in range(23, 29)
    }
    assert abs(whole.centroid[0] - 26.0) < 1e-6  # its centre, not the visible half's
    # nothing is added where the newest frame shows table: that part is gone, not hidden
    table = last.copy()
    table[31:37, 26:29] = 150
    (part,) = find_objects(table)
    assert complete_objects([part], table, [earlier])[0].area == 18


def test_a_pushed_object_shoves_the_one_it_would_overlap_and_no_other() -> None:
    xy = torch.tensor([[[0.0, 0.0], [0.04, 0.0], [0.0, 0.2]]])  # the first pushed onto the second
    size = torch.full((1, 3), 0.03)
    out = separate(xy, size, torch.tensor([[True, False, False]]))
    assert torch.allclose(out[0, 1], torch.tensor([0.9 * 0.06, 0.0]))  # out along the line, to touching
    assert torch.equal(out[0, 0], xy[0, 0]) and torch.equal(out[0, 2], xy[0, 2])
    assert torch.equal(separate(xy, size, torch.zeros(1, 3, dtype=torch.bool)), xy)  # nothing pushed
