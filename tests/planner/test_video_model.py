"""The planner's video model on real arrangement rollouts (MuJoCo): it beats copying the last frame after a
short training on a tiny set, its checkpoint round-trips, training resumes exactly, and rollouts come over a
real bus from a live actor, through ``flo train-video-model`` too."""

from __future__ import annotations

import inspect
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh

from common.client import AliveWatcher
from common.records import ChunkBuilder, RolloutChunk
from flo.cli import main
from flo.launcher import Mesh, ServiceSpec
from services.actors.envs import arrange
from services.actors.service import ActorConfig
from services.classifier.checkpoint import CheckpointError, save_tensors
from services.planner.service import VideoPredictor
from services.planner.train_video import (
    STATE_FILE,
    VideoTrainConfig,
    evaluate,
    ship_video_model,
    train_video_model,
)
from services.planner.video_data import (
    PUSH_LENGTH,
    PUSH_REACH,
    ClipCutter,
    Clips,
    CollectConfig,
    collect_in_process,
    collect_over_bus,
)
from services.planner.video_model import (
    CAMERA_FOVY,
    CAMERA_POS,
    CAMERA_UP,
    VideoModel,
    VideoModelConfig,
    from_tokens,
    load_video_model,
    predict_images,
    push_on_image,
    save_video_model,
    to_tokens,
)

SMALL = VideoModelConfig(width=48, hidden=32, action_width=32, decoder=64)


@pytest.fixture(scope="module")
def clips() -> Clips:
    """A tiny real dataset: 48 clips of 4 pushes, half of them aimed at objects."""
    return collect_in_process(CollectConfig(clips=48, clip_steps=4, held_out=0.2, seed=3))


def test_push_scale_and_camera_are_the_envs() -> None:
    push_length = inspect.signature(arrange.ArrangeEnv).parameters["push_length"].default
    assert (PUSH_REACH, PUSH_LENGTH) == (arrange.PUSH_REACH, push_length)
    env = arrange.ArrangeEnv()
    try:
        camera = env.model.camera("front")
        assert np.allclose(camera.pos, CAMERA_POS) and float(camera.fovy[0]) == pytest.approx(CAMERA_FOVY)
        up = np.asarray(CAMERA_UP) / np.linalg.norm(CAMERA_UP)
        camera_y = camera.mat0.reshape(3, 3)[:, 1]  # the camera's y axis, in the world
        assert np.allclose(camera_y, up, atol=1e-6)
    finally:
        env.close()


def test_tokens_round_trip_and_the_uint8_path_matches_the_float_one() -> None:
    torch.manual_seed(0)
    frames = torch.rand(3, 2, 3, 64, 64)
    assert torch.equal(from_tokens(to_tokens(frames[:, 0], 8), 8, 64), frames[:, 0])
    model = VideoModel(SMALL).eval()
    actions = torch.rand(3, 4, 4) * 2 - 1  # 1 between the two context frames, 3 to predict
    images = (frames * 255).round().to(torch.uint8)
    predicted = predict_images(model, images.permute(0, 1, 3, 4, 2).numpy(), actions.numpy())
    with torch.no_grad():
        expected = model.rollout(images.float() / 255, actions)
    assert predicted.shape == (3, 3, 64, 64, 3) and predicted.dtype == np.uint8
    assert np.abs(predicted.astype(int) - (expected.permute(0, 1, 3, 4, 2) * 255).numpy()).max() <= 0.51


def test_trained_on_a_tiny_set_beats_copying_the_last_frame(clips: Clips, tmp_path: Path) -> None:
    config = VideoTrainConfig(
        iterations=150, batch=16, horizon=3, lr=3e-3, eval_every=0, checkpoint_every=0, model=SMALL
    )
    result = train_video_model(clips, tmp_path, config, progress=False)
    assert result.completed and result.evaluation is not None
    ev = result.evaluation
    assert len(ev.model_mse) == clips.steps and ev.windows == int(clips.held_out.sum())
    assert all(m < 0.9 * c for m, c in zip(ev.model_mse, ev.copy_mse, strict=True)), ev.table()
    assert ev.beats_copy()
    for name in ("video.safetensors", "eval.md", "eval.json", "strip.png"):
        assert (tmp_path / name).stat().st_size > 0
    model, meta = load_video_model(tmp_path / "video.safetensors")
    assert meta["evaluation"]["model_mse"] == ev.model_mse  # the table travels with the model
    assert evaluate(model, clips.split(held_out=True)).model_mse == pytest.approx(ev.model_mse)


def _carry(model: VideoModel, frame: torch.Tensor, push: torch.Tensor) -> np.ndarray:
    """The model's carry of ``frame`` [1, 3, 64, 64] by ``push`` [1, 4]; a grey image."""
    with torch.no_grad():
        moved = model._carry(to_tokens(frame, 8).view(64, 1, 3, 64), push, torch.zeros(64, 1, SMALL.decoder))
    return from_tokens(moved.reshape(64, 1, -1), 8, 64)[0, 0].numpy()


def test_carried_pixels_move_along_the_push_on_the_image() -> None:
    push = torch.tensor([[0.0, 0.0, 1.0, 0.0]])  # from the table's centre, a full push along +x
    start, end, length = push_on_image(push, 64)
    assert start[0, 0] == pytest.approx(32.0, abs=0.01)  # the table's centre is on the image's centre column
    assert length[0] == pytest.approx(1.0)
    shift = end - start
    assert shift[0, 0] == pytest.approx(10.65, abs=0.05) and shift[0, 1] == 0  # the camera's x is the table's
    model = VideoModel(replace(SMALL, carry=5)).eval()
    with torch.no_grad():
        bias = model.carry_geometry[2].bias
        bias[0], bias[5] = 50.0, 50.0  # every pixel in the push's way carried, by the whole push
        model.carry_way[2] = 3.0  # a wide way, so that the square is wholly in it
    behind = torch.tensor([[-0.5, 0.0, 1.0, 0.0]])  # starts 12 cm left of the centre, just behind the square
    frame = torch.zeros(1, 3, 64, 64)
    frame[0, :, 30:34, 20:24] = 1.0  # a white square on black
    rows, cols = np.nonzero(_carry(model, frame, behind) > 0.5)
    # a copy 11 px on; the square itself stays, what shows where it was is for the masks to draw
    assert set(rows) == {30, 31, 32, 33} and set(cols) == {20, 21, 22, 23, 31, 32, 33, 34}
    # a square out of the push's way stays where it is, untouched
    frame = torch.zeros(1, 3, 64, 64)
    frame[0, :, 5:9, 20:24] = 1.0
    assert np.array_equal(_carry(model, frame, behind), frame[0, 0].numpy())


def test_planning_carries_in_a_window_what_training_carries_in_the_whole_frame() -> None:
    torch.manual_seed(0)
    model = VideoModel(replace(SMALL, carry=5)).eval()
    for layer in (model.carry_decode, model.carry_geometry[2]):  # a carry that moves something
        torch.nn.init.normal_(layer.weight, std=0.3)
    frames = torch.rand(6, 1, 3, 64, 64)
    actions = torch.rand(6, 3, 4) * 2 - 1
    actions[0, 0] = torch.tensor(
        [1.0, 1.0, 1.0, 1.0]
    )  # a push into the table's corner: its way leaves the frame
    whole = model.rollout(frames, actions)  # gradients on: the whole frame
    with torch.no_grad():
        windowed = model.rollout(frames, actions)
    assert torch.allclose(whole, windowed, atol=1e-5)


@pytest.mark.parametrize("carry", [0, 3])
def test_checkpoint_round_trip(tmp_path: Path, carry: int) -> None:
    torch.manual_seed(1)
    config = replace(SMALL, carry=carry)
    model = VideoModel(config).eval()
    if carry:  # a carry that moves something, so that the round trip has it to keep
        torch.nn.init.normal_(model.carry_decode.weight, std=0.5)
    path = save_video_model(tmp_path / "video.safetensors", model, {"domain": "arrange"})
    loaded, meta = load_video_model(path)
    assert loaded.config == config and meta["domain"] == "arrange"
    frames, actions = torch.rand(2, 1, 3, 64, 64), torch.rand(2, 3, 4) * 2 - 1
    with torch.no_grad():
        assert torch.equal(loaded.rollout(frames, actions), model.rollout(frames, actions))
    save_tensors(tmp_path / "other.safetensors", {"w": torch.zeros(1)}, {})  # a classifier's kind
    with pytest.raises(CheckpointError):
        load_video_model(tmp_path / "other.safetensors")
    older = {**meta, "model": {**meta["model"], "shifts": 5}}  # a setting this code no longer has
    save_tensors(tmp_path / "older.safetensors", dict(model.state_dict()), older, kind="flo-video-model")
    with pytest.raises(CheckpointError, match="shifts"):
        load_video_model(tmp_path / "older.safetensors")


def test_training_resumes_where_it_stopped(clips: Clips, tmp_path: Path) -> None:
    # A constant rate, so the schedule does not depend on the iteration count that changes on resume.
    config = VideoTrainConfig(
        iterations=6, batch=4, horizon=2, final_lr=1e-3, eval_every=0, checkpoint_every=0, model=SMALL
    )
    train_video_model(clips, tmp_path / "whole", config, progress=False)
    train_video_model(clips, tmp_path / "parts", replace(config, iterations=3), progress=False)
    train_video_model(clips, tmp_path / "parts", config, progress=False)
    whole = torch.load(tmp_path / "whole" / STATE_FILE, weights_only=True)
    parts = torch.load(tmp_path / "parts" / STATE_FILE, weights_only=True)
    assert parts["iteration"] == whole["iteration"] == 6
    for name, value in whole["params"].items():
        assert torch.equal(parts["params"][name], value), name
    with pytest.raises(CheckpointError, match="horizon"):
        train_video_model(clips, tmp_path / "parts", replace(config, horizon=3), progress=False)


def test_a_run_from_a_trained_model_starts_at_its_weights_and_trains_on_the_loss_it_names(
    clips: Clips, tmp_path: Path
) -> None:
    config = VideoTrainConfig(
        iterations=20, batch=8, horizon=2, eval_every=0, checkpoint_every=0, model=SMALL
    )
    first = train_video_model(clips, tmp_path / "first", config, progress=False)
    assert first.checkpoint is not None
    # a rate of ~0 keeps the weights where they started: the run's model is the one it was given
    frozen = replace(
        config, iterations=1, lr=1e-12, final_lr=1e-12, loss="l1", init_from=str(first.checkpoint)
    )
    again = train_video_model(clips, tmp_path / "again", frozen, progress=False)
    assert again.evaluation is not None and first.evaluation is not None
    assert again.evaluation.model_mse == pytest.approx(first.evaluation.model_mse, rel=1e-5)
    with pytest.raises(ValueError, match="this run's is"):
        train_video_model(
            clips, tmp_path / "other", replace(frozen, model=replace(SMALL, hidden=16)), progress=False
        )
    # carrying may be added to a model trained without it; its other weights carry over
    carrying = train_video_model(
        clips, tmp_path / "carrying", replace(frozen, model=replace(SMALL, carry=2)), progress=False
    )
    assert carrying.checkpoint is not None
    with_carry, _ = load_video_model(carrying.checkpoint)
    without, _ = load_video_model(first.checkpoint)
    assert torch.allclose(with_carry.encode.weight, without.encode.weight, atol=1e-6)
    # the same steps from the same weights on the two losses end apart: the loss named is the one taken
    step = replace(frozen, iterations=2, lr=1e-3, final_lr=1e-3)
    ends = [
        train_video_model(clips, tmp_path / loss, replace(step, loss=loss), progress=False).checkpoint
        for loss in ("mse", "l1")
    ]
    weights = [load_video_model(path)[0].encode.weight for path in ends if path is not None]
    assert len(weights) == 2 and not torch.allclose(weights[0], weights[1], atol=1e-6)
    with pytest.raises(ValueError, match="unknown loss"):
        replace(config, loss="huber")


def test_objects_added_to_a_trained_model_learn_their_response_and_move_what_it_predicts(
    clips: Clips, tmp_path: Path
) -> None:
    config = VideoTrainConfig(
        iterations=10, batch=8, horizon=2, eval_every=0, checkpoint_every=0, model=SMALL
    )
    first = train_video_model(clips, tmp_path / "pixels", config, progress=False)
    assert first.checkpoint is not None
    with_objects = replace(
        config,
        iterations=0,
        response_iterations=200,
        init_from=str(first.checkpoint),
        model=replace(SMALL, objects=16, arm=576),
    )
    result = train_video_model(clips, tmp_path / "objects", with_objects, progress=False)
    assert result.checkpoint is not None
    model, meta = load_video_model(result.checkpoint)
    pixels, _ = load_video_model(first.checkpoint)
    assert meta["object_response"]["train_objects"] > 0 and model.config.objects == 16
    assert meta["object_response"]["arm_cells"] > 0
    assert torch.equal(model.encode.weight, pixels.encode.weight)  # the pixel model is the one given
    # on a clip whose first push moved an object, the response moves it: the same model with a response
    # that moves nothing predicts other frames
    i = int(np.flatnonzero(clips.moved()[:, 0])[0])
    frames, actions = clips.images[i : i + 1, :1], clips.actions[i : i + 1, :2]
    moved = predict_images(model, frames, actions)
    still, _ = load_video_model(result.checkpoint)
    torch.nn.init.zeros_(still.object_response.net[4].weight)
    torch.nn.init.zeros_(still.object_response.net[4].bias)
    assert moved.shape == (1, 2, 64, 64, 3) and not np.array_equal(
        moved, predict_images(still, frames, actions)
    )
    shared = np.broadcast_to(frames, (3, *frames.shape[1:]))  # CEM's candidates share one context
    assert np.array_equal(predict_images(model, shared, np.repeat(actions, 3, 0))[1], moved[0])
    # the response is learned afresh from a model that had one: the same seed and clips give the same layer
    again = train_video_model(
        clips, tmp_path / "again", replace(with_objects, init_from=str(result.checkpoint)), progress=False
    )
    assert again.checkpoint is not None
    relearned, _ = load_video_model(again.checkpoint)
    assert torch.equal(relearned.object_response.net[0].weight, model.object_response.net[0].weight)
    assert torch.equal(relearned.arm_memory.rows, model.arm_memory.rows)  # refilled, not written over
    # shipped over the model it grew from, it keeps that one's card
    shelf = tmp_path / "shelf"
    ship_video_model(tmp_path / "pixels", shelf, 0.1)
    grown = replace(with_objects, init_from=str(shelf / "video.safetensors"))
    ship_video_model(
        train_video_model(clips, tmp_path / "grown", grown, progress=False).checkpoint.parent, shelf, 0.1
    )
    card = json.loads((shelf / "card.json").read_text())
    assert (
        card["train"]["model"]["objects"] == 16 and card["init_from_card"]["train"]["model"]["objects"] == 0
    )
    # the planner's bfloat16 candidates keep the layer as it was saved, in float32
    fast = VideoPredictor(result.checkpoint, "bfloat16")
    assert torch.equal(fast.model.object_response.net[0].weight, model.object_response.net[0].weight)
    assert torch.equal(fast.model.arm_memory.ends, model.arm_memory.ends)
    assert "held_out_median_error_m" in card["object_response"]
    assert fast.predict(frames[0], np.zeros((0, 4), np.float32), actions).shape == (1, 2, 64, 64, 3)


def test_clip_cutter_cuts_episodes_across_chunks_and_restarts_after_a_gap() -> None:
    def chunk(steps: list[int], episode: int = 0) -> RolloutChunk:
        builder = ChunkBuilder("a1", "arrange", 16)
        for s in steps:
            builder.add(
                {},
                episode=episode,
                step=s,
                image=np.full((64, 64, 3), s, np.uint8),
                obs=np.zeros(0, np.float32),
                action=np.full(4, s / 10, np.float32),
                state=np.zeros(14, np.float32),
                terminated=False,
                truncated=False,
                policy_version=0,
            )
        return RolloutChunk.decode(builder.encode(seq=0))

    cutter = ClipCutter(steps=2)
    assert cutter.add(chunk([0, 1])) == []
    ((key, images, actions, _),) = cutter.add(chunk([2, 3]))
    assert key == ("a1", 0) and list(images[:, 0, 0, 0]) == [0, 1, 2]
    assert np.allclose(actions[:, 0], [0.1, 0.2])  # the pushes that led to frames 1 and 2
    done = cutter.add(chunk([4, 7, 8, 9]))  # 5 and 6 lost: a clip restarts at 7
    assert [list(c[1][:, 0, 0, 0]) for c in done] == [[2, 3, 4], [7, 8, 9]]


def test_collects_over_the_bus_from_a_live_actor(router, tmp_path: Path) -> None:
    spec = ServiceSpec("actors", ActorConfig(domain="arrange", seed=5), instance="v1")
    config = CollectConfig(clips=4, clip_steps=3, aimed_share=0.5, held_out=0.3, seed=1)
    with Mesh([spec], connect=router.listen) as mesh, zenoh.open(mesh.client_bus.to_zenoh()) as session:
        watcher = AliveWatcher(session, mesh.client_bus.keys)
        assert watcher.wait_for(["actors"], timeout=30)
        watcher.close()
        collected = collect_over_bus(session, mesh.client_bus.keys, config)
    assert collected.images.shape == (4, 4, 64, 64, 3) and collected.actions.shape == (4, 3, 4)
    assert collected.meta["actors"] == ["v1"] and collected.meta["source"] == "bus"
    assert collected.aimed.sum(1).tolist()[:2] == [0, 0]  # the streamed random clips come first
    assert collected.held_out.any() and not collected.held_out.all()
    # the arm moves with every push, so consecutive frames differ
    assert (np.abs(np.diff(collected.images.astype(int), axis=1)).max(axis=(2, 3, 4)) > 0).all()
    path = collected.save(tmp_path / "rollouts.npz")
    loaded = Clips.load(path)
    assert loaded.version == collected.version and np.array_equal(loaded.images, collected.images)


def test_train_video_model_command_collects_over_the_bus_then_trains(tmp_path: Path) -> None:
    data, runs = tmp_path / "data", tmp_path / "runs"
    argv = ["train-video-model", "arrange", "--data", str(data), "--runs", str(runs), "--actors", "1"]
    tiny = ["--clips", "4", "--clip-steps", "3", "--held-out", "0.3", "--iterations", "3", "--batch", "2"]
    assert main([*argv, *tiny, "--horizon", "2", "--width", "16", "--hidden", "16", "--eval-every", "0"]) == 0
    assert Clips.load(data / "rollouts.npz").meta["source"] == "bus"
    out = runs / "arrange"
    assert (out / "video.safetensors").exists() and (out / "strip.png").exists()
    (out / "eval.md").unlink()
    assert main([*argv, "--eval-only"]) == 0
    assert (out / "eval.md").exists()
