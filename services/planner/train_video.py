"""``flo train-video-model arrange``: train the planner's video model on collected rollouts (resumable).

Each iteration draws ``batch`` windows from the training clips, each ``context`` frames followed by
``horizon`` pushes, predicts the frames autoregressively (:meth:`VideoModel.rollout_all`) and takes one Adam
step on the mean squared error (with ``loss='l1'``, the mean absolute error) of every predicted frame, the
context's one-step predictions included.
Errors are summed over the steps through the whole rollout, so the model learns from its own predictions as
inputs, as the planner uses it. The rate falls from ``lr`` to ``final_lr`` on a cosine over the run,
recomputed from the iteration, so a resumed run follows the same schedule.

The state (parameters, Adam, the sampling generator, the iteration) is saved atomically every
``checkpoint_every`` iterations and when stopped; the same command resumes it. At the end the model is
evaluated on the held-out clips (:func:`evaluate`: per-step error against copying the last frame) and
saved with that table in its metadata.

Files in ``out_dir``: ``state.pt`` (resume), ``video.safetensors`` (the model), ``eval.json`` and
``eval.md`` (the table), ``strip.png`` (true against predicted frames), ``tb/`` (TensorBoard).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from common.files import atomic_path, atomic_write_bytes
from services.classifier.checkpoint import CheckpointError, load_state, save_state
from services.planner.video_data import Clips
from services.planner.video_model import (
    CHECKPOINT_FILE,
    VideoModel,
    VideoModelConfig,
    load_video_model,
    predict_images,
    save_video_model,
)

log = logging.getLogger(__name__)

STATE_FILE = "state.pt"
EVAL_FILE = "eval.json"
TABLE_FILE = "eval.md"
STRIP_FILE = "strip.png"
LOSSES = {"mse": F.mse_loss, "l1": F.l1_loss}
GRAD_CLIP = 1.0  # a long rollout's gradient can spike; clipping its norm keeps Adam's steps sane
# Fields that may change between a run and its resumption (they do not change what is being learned).
RESUMABLE_CHANGES = {
    "iterations",
    "log_every",
    "eval_every",
    "checkpoint_every",
    "num_threads",
    "eval_horizon",
}


RESPONSE_ITERATIONS = 5000


@dataclass(frozen=True)
class VideoTrainConfig:
    """Training settings of the video model."""

    iterations: int = 10_000
    """Adam steps: about an hour on one thread of our two-core machines (0.3 s an iteration)."""
    batch: int = 32
    """Windows per step."""
    context: int = 1
    """Context frames per window (1 or 2: the planner has the latest observation, and the one before)."""
    horizon: int = 5
    """Pushes predicted autoregressively per window (the planner plans 3-5)."""
    lr: float = 1e-3
    """Adam rate at the start."""
    final_lr: float = 1e-4
    """Adam rate at the end of the cosine schedule."""
    seed: int = 0
    """Initialisation and window sampling."""
    num_threads: int = 1
    """torch threads."""
    log_every: int = 50
    """Iterations between TensorBoard points of the training loss."""
    eval_every: int = 1000
    """Iterations between held-out evaluations (0: only at the end)."""
    checkpoint_every: int = 500
    """Iterations between saves of the resumable state."""
    eval_horizon: int | None = None
    """Steps of the held-out evaluation; None: as many as the clips allow after the context."""
    loss: str = "mse"
    """Per-pixel training loss: 'mse', or 'l1', whose optimum under doubt is a pixel's median instead of its
    mean, so a model unsure whether an object moved draws it at one place, not faded at both."""
    init_from: str | None = None
    """A trained ``video.safetensors`` that a fresh run starts from: of the same architecture, or of the same
    without ``carry`` (the carrying layers then start fresh) or without ``objects`` (the object layer is then
    learned, and the pixel model's weights kept)."""
    response_iterations: int = RESPONSE_ITERATIONS
    """Adam steps of the object layer's push response (``model.objects``), learned before the pixel model's
    iterations: seconds."""
    model: VideoModelConfig = field(default_factory=VideoModelConfig)

    def __post_init__(self) -> None:
        if self.context not in (1, 2) or self.horizon < 1 or self.batch < 1:
            raise ValueError("context must be 1 or 2, horizon and batch at least 1")
        if self.loss not in LOSSES:
            raise ValueError(f"unknown loss {self.loss!r}; choose from {', '.join(LOSSES)}")

    def lr_at(self, iteration: int) -> float:
        """The Adam rate for the step that follows ``iteration`` completed steps."""
        progress = min(1.0, iteration / max(1, self.iterations))
        return self.final_lr + 0.5 * (self.lr - self.final_lr) * (1 + math.cos(math.pi * progress))

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> VideoTrainConfig:
        unknown = set(doc) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown video training config fields {sorted(unknown)}")
        return cls(**{**doc, "model": VideoModelConfig.from_json(doc["model"])})


@dataclass(frozen=True)
class Evaluation:
    """Per-step mean squared error on held-out clips (pixels in [0, 1]), of the model and of copying the
    last context frame; ``*_moved``: only the steps whose push moved an object (None where none did)."""

    windows: int
    model_mse: list[float]
    copy_mse: list[float]
    model_mse_moved: list[float | None]
    copy_mse_moved: list[float | None]
    moved_share: list[float]

    def beats_copy(self) -> bool:
        """Whether the model's error is below copying the last frame at every step."""
        return all(m < c for m, c in zip(self.model_mse, self.copy_mse, strict=True))

    def table(self) -> str:
        """The evaluation as a Markdown table (errors x 1000)."""

        def f(x: float | None) -> str:
            return "-" if x is None else f"{1000 * x:.3f}"

        rows = [
            f"| {t + 1} | {f(m)} | {f(c)} | {m / c:.2f} | {f(mm)} | {f(cm)} | {share:.2f} |"
            for t, (m, c, mm, cm, share) in enumerate(
                zip(
                    self.model_mse,
                    self.copy_mse,
                    self.model_mse_moved,
                    self.copy_mse_moved,
                    self.moved_share,
                    strict=True,
                )
            )
        ]
        head = [
            f"Held-out clips: {self.windows}. Mean squared error x 1000 (pixels in [0, 1]).",
            "",
            "| step | model | copy last | model / copy | model, push moved an object"
            " | copy, push moved an object | share moved |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        return "\n".join(head + rows) + "\n"

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrainResult:
    iteration: int
    completed: bool
    checkpoint: Path | None = None
    evaluation: Evaluation | None = None


def fit_object_response(
    model: VideoModel, train: Clips, held: Clips, config: VideoTrainConfig
) -> dict[str, Any]:
    """Learn the object layer's push response (:mod:`services.planner.objects`) on the training clips;
    returns its median error on the held-out clips' reachable objects beside leaving them in place (m)."""
    from services.planner.objects import response_error, response_examples, train_response

    t0 = time.perf_counter()
    examples = response_examples(train.images, train.states, train.actions)
    held_examples = response_examples(held.images, held.states, held.actions)
    torch.manual_seed(config.seed)
    train_response(model.object_response, examples, config.response_iterations, seed=config.seed)
    error, still = response_error(model.object_response, held_examples)
    arm_cells = 0
    if model.config.arm:  # every frame after a push, with where its pusher ended
        arm_cells = model.arm_memory.fill(
            train.images[:, 1:].reshape(-1, *train.images.shape[2:]),
            train.states[:, 1:].reshape(-1, train.states.shape[-1]),
        )
    log.info(
        "object response: %d training objects, held-out median error %.4f m (in place: %.4f m), %.0f s",
        len(examples),
        error,
        still,
        time.perf_counter() - t0,
    )
    return {
        "train_objects": len(examples),
        "held_out_objects": len(held_examples),
        "held_out_median_error_m": error,
        "held_out_median_in_place_m": still,
        "arm_cells": arm_cells,
    }


def predict_frames(model: VideoModel, images: np.ndarray, actions: np.ndarray, context: int) -> torch.Tensor:
    """The model's frames after each push past the context, float [B, T, 3, H, W], from clips' uint8
    ``images`` [B, >= context, H, W, 3] and ``actions`` [B, T', 4]; through the object layer where the
    model has one (it works on uint8 frames, as the planner does)."""
    if not model.config.objects:
        with torch.inference_mode():
            return model.rollout(to_frames(images[:, :context]), torch.from_numpy(actions.astype(np.float32)))
    return to_frames(predict_images(model, images[:, :context], actions))


def to_frames(images: np.ndarray) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> float32 [..., 3, H, W] in [0, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(images)).float().div_(255.0)
    return x.movedim(-1, -3).contiguous()


def sample_windows(
    clips: Clips, batch: int, context: int, horizon: int, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """``batch`` random windows: frames [B, context + horizon, 3, H, W] and the pushes between them."""
    span = context - 1 + horizon  # pushes per window
    if span > clips.steps:
        raise ValueError(f"windows of {span} pushes do not fit clips of {clips.steps}")
    i = rng.integers(len(clips), size=batch)
    s = rng.integers(clips.steps - span + 1, size=batch)
    frame_index = s[:, None] + np.arange(span + 1)
    images = clips.images[i[:, None], frame_index]
    actions = clips.actions[i[:, None], frame_index[:, :-1]]
    return to_frames(images), torch.from_numpy(actions.astype(np.float32))


def evaluate(model: VideoModel, clips: Clips, context: int = 1, horizon: int | None = None) -> Evaluation:
    """Predict ``horizon`` steps from the first ``context`` frames of every clip of ``clips`` (the
    held-out ones, say) and compare each step with the truth; the baseline repeats the last context frame."""
    horizon = clips.steps - (context - 1) if horizon is None else horizon
    if context - 1 + horizon > clips.steps:
        raise ValueError(f"{context} context frames and {horizon} steps do not fit clips of {clips.steps}")
    span = context - 1 + horizon
    model_err, copy_err = [], []
    with torch.inference_mode():
        for i in range(0, len(clips), 64):
            frames = to_frames(clips.images[i : i + 64, : span + 1])
            truth = frames[:, context:]
            predicted = predict_frames(
                model, clips.images[i : i + 64], clips.actions[i : i + 64, :span], context
            )
            model_err.append((predicted - truth).square().mean(dim=(2, 3, 4)))
            copy_err.append((frames[:, context - 1 : context] - truth).square().mean(dim=(2, 3, 4)))
    m, c = torch.cat(model_err).numpy(), torch.cat(copy_err).numpy()
    moved = clips.moved()[:, context - 1 : span]

    def on(err: np.ndarray, t: int) -> float | None:
        return float(err[moved[:, t], t].mean()) if moved[:, t].any() else None

    return Evaluation(
        windows=len(clips),
        model_mse=[float(x) for x in m.mean(0)],
        copy_mse=[float(x) for x in c.mean(0)],
        model_mse_moved=[on(m, t) for t in range(horizon)],
        copy_mse_moved=[on(c, t) for t in range(horizon)],
        moved_share=[float(x) for x in moved.mean(0)],
    )


def write_strip(
    model: VideoModel, clips: Clips, path: str | Path, context: int = 1, horizon: int = 5, count: int = 4
) -> Path:
    """A PNG of ``count`` clips of different episodes (those where a push moves an object first): per clip
    a row of true frames and a row of predicted ones, the context frames first."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    horizon = min(horizon, clips.steps - (context - 1))
    span = context - 1 + horizon
    hits = clips.moved()[:, context - 1 : span].any(1)
    candidates = np.concatenate([np.flatnonzero(hits), np.flatnonzero(~hits)])
    _, first = np.unique(clips.episode[candidates], return_index=True)
    order = candidates[np.sort(first)][:count]
    frames = to_frames(clips.images[order, : span + 1])
    predicted = predict_frames(model, clips.images[order], clips.actions[order, :span], context)
    columns = context + horizon
    fig, axes = plt.subplots(
        2 * len(order), columns, figsize=(1.2 * columns, 2.5 * len(order)), squeeze=False
    )
    for row, _ in enumerate(order):
        for col in range(columns):
            true = frames[row, col]
            pred = true if col < context else predicted[row, col - context]
            for k, image in enumerate((true, pred)):
                ax = axes[2 * row + k, col]
                ax.imshow(image.permute(1, 2, 0).clamp(0, 1).numpy())
                ax.set_xticks([])
                ax.set_yticks([])
                if col == 0:
                    ax.set_ylabel("true" if k == 0 else "predicted", fontsize=7)
                if row == 0 and k == 0:
                    ax.set_title("context" if col < context else f"t+{col - context + 1}", fontsize=7)
    fig.tight_layout(pad=0.3)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return Path(path)


def write_report(out: Path, evaluation: Evaluation, extra: dict[str, Any]) -> None:
    atomic_write_bytes(out / EVAL_FILE, json.dumps({**extra, **evaluation.to_json()}, indent=1).encode())
    atomic_write_bytes(out / TABLE_FILE, evaluation.table().encode())


def evaluate_checkpoint(
    checkpoint: str | Path, clips: Clips, out_dir: str | Path, eval_horizon: int | None = None
) -> Evaluation:
    """Evaluate a saved model on the held-out clips of ``clips``; writes the table and the strip to
    ``out_dir``."""
    model, meta = load_video_model(checkpoint)
    context = int(meta.get("train", {}).get("context", 1))
    held = clips.split(held_out=True)
    evaluation = evaluate(model, held, context, eval_horizon)
    out = Path(out_dir)
    write_report(out, evaluation, {"checkpoint": str(checkpoint), "dataset_version": clips.version})
    write_strip(model, held, out / STRIP_FILE, context, len(evaluation.model_mse))
    return evaluation


def _check_resume(saved: dict[str, Any], config: VideoTrainConfig, clips: Clips) -> None:
    if saved["dataset_version"] != clips.version:
        raise CheckpointError(
            f"state was trained on dataset {saved['dataset_version']}, this is {clips.version}"
        )
    old = VideoTrainConfig.from_json(json.loads(saved["config"]))
    changed = [f.name for f in fields(config) if getattr(old, f.name) != getattr(config, f.name)]
    bad = [name for name in changed if name not in RESUMABLE_CHANGES]
    if bad:
        raise CheckpointError(
            f"cannot resume with changed {', '.join(bad)} (only {', '.join(sorted(RESUMABLE_CHANGES))} may "
            "change); use another out_dir"
        )


def train_video_model(
    clips: Clips,
    out_dir: str | Path,
    config: VideoTrainConfig = VideoTrainConfig(),
    stop_event: threading.Event | None = None,
    progress: bool = True,
    command: str | None = None,
) -> TrainResult:
    """Train (or resume) into ``out_dir``; see the module docstring. ``command`` (the command line that
    runs this) goes into the checkpoint, the recipe a shipped model's card quotes."""
    torch.set_num_threads(config.num_threads)
    train, held = clips.split(held_out=False), clips.split(held_out=True)
    if not len(train) or not len(held):
        raise ValueError("the dataset needs training and held-out clips")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    model = VideoModel(config.model)
    if config.init_from is not None and not (out / STATE_FILE).exists():
        trained, _meta = load_video_model(config.init_from)
        # carrying may be added to a model trained without: its layers start fresh. The object layer may be
        # added or changed: it is learned again from the clips below (seconds).
        adds_carry = trained.config.carry != config.model.carry
        layer: dict[str, Any] = {
            "objects": config.model.objects,
            "arm": config.model.arm,
            "shove": config.model.shove,
        }
        changes_layer = any(getattr(trained.config, k) != v for k, v in layer.items())
        if replace(trained.config, carry=config.model.carry, **layer) != config.model or (
            adds_carry and trained.config.carry != 0
        ):
            raise ValueError(
                f"{config.init_from} is a model of {asdict(trained.config)}, this run's is {asdict(config.model)}"
            )
        weights = trained.state_dict()
        if changes_layer:
            weights = {
                k: v for k, v in weights.items() if not k.startswith(("object_response.", "arm_memory."))
            }
        model.load_state_dict(weights, strict=not (adds_carry or changes_layer))
        if config.model.objects and not changes_layer:
            # the layer is learned again from where a fresh model's starts: the same seed and clips give the
            # same layer whether or not the model given had one
            torch.manual_seed(config.seed)
            model.object_response.load_state_dict(VideoModel(config.model).object_response.state_dict())
        model.requires_grad_(True)
    response: dict[str, Any] = {}
    if config.model.objects and not (out / STATE_FILE).exists():
        response = fit_object_response(model, train, held, config)
    if config.model.objects:  # the pixel loss does not reach it: Adam leaves it alone
        model.object_response.requires_grad_(False)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    rng = np.random.default_rng(config.seed)
    start = 0
    state_path = out / STATE_FILE
    if state_path.exists():
        saved = load_state(state_path)
        _check_resume(saved, config, clips)
        model.load_state_dict(saved["params"])
        opt.load_state_dict(saved["optimizer"])
        rng.bit_generator.state = json.loads(saved["numpy_rng"])
        start = int(saved["iteration"])
        response = json.loads(saved.get("object_response", "{}"))
        log.info("resuming %s at iteration %d", out, start)

    def save(iteration: int) -> None:
        save_state(
            state_path,
            {
                "iteration": iteration,
                "params": model.state_dict(),
                "optimizer": opt.state_dict(),
                "numpy_rng": json.dumps(rng.bit_generator.state),
                "config": json.dumps(config.to_json()),
                "dataset_version": clips.version,
                "object_response": json.dumps(response),
            },
        )

    writer = SummaryWriter(str(out / "tb"), purge_step=start)
    bar = tqdm(total=config.iterations, initial=start, desc="train video model", disable=not progress)
    it = start
    try:
        while it < config.iterations:
            if stop_event is not None and stop_event.is_set():
                break
            t0 = time.perf_counter()
            frames, actions = sample_windows(train, config.batch, config.context, config.horizon, rng)
            predicted = model.rollout_all(frames[:, : config.context], actions)
            loss = LOSSES[config.loss](predicted, frames[:, 1:])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP)
            for group in opt.param_groups:
                group["lr"] = config.lr_at(it)
            opt.step()
            it += 1
            bar.update(1)
            if it % config.log_every == 0 or it == start + 1:
                writer.add_scalar(f"train/{config.loss}", loss.item(), it)
                writer.add_scalar("train/grad_norm", float(grad_norm), it)
                writer.add_scalar("train/lr", config.lr_at(it - 1), it)
                writer.add_scalar("train/seconds_per_iteration", time.perf_counter() - t0, it)
                bar.set_postfix({config.loss: f"{loss.item():.5f}"})
            if config.eval_every and it % config.eval_every == 0 and it < config.iterations:
                _log_eval(writer, evaluate(model.eval(), held, config.context, config.eval_horizon), it)
                model.train()
            if config.checkpoint_every and it % config.checkpoint_every == 0:
                save(it)
        save(it)
        if it < config.iterations:
            return TrainResult(iteration=it, completed=False)
        model.eval()
        evaluation = evaluate(model, held, config.context, config.eval_horizon)
        _log_eval(writer, evaluation, it)
        meta = {
            "domain": clips.meta.get("domain", "arrange"),
            "dataset_version": clips.version,
            "iteration": it,
            "train": config.to_json(),
            "evaluation": evaluation.to_json(),
            **({"object_response": response} if response else {}),
            **({"command": command} if command else {}),
        }
        checkpoint = save_video_model(out / CHECKPOINT_FILE, model, meta)
        write_report(out, evaluation, {"checkpoint": str(checkpoint), "dataset_version": clips.version})
        write_strip(model, held, out / STRIP_FILE, config.context, len(evaluation.model_mse))
        return TrainResult(iteration=it, completed=True, checkpoint=checkpoint, evaluation=evaluation)
    finally:
        bar.close()
        writer.close()


def _log_eval(writer: SummaryWriter, evaluation: Evaluation, it: int) -> None:
    for t, (m, c) in enumerate(zip(evaluation.model_mse, evaluation.copy_mse, strict=True)):
        writer.add_scalar(f"held_out/mse_step{t + 1}", m, it)
        writer.add_scalar(f"held_out/mse_ratio_to_copy_step{t + 1}", m / c, it)
    log.info("held-out MSE at %d: %s (copy last: %s)", it, evaluation.model_mse, evaluation.copy_mse)


def ship_video_model(
    run_dir: str | Path,
    dest_dir: str | Path,
    ms_per_frame: float,
    command: str | None = None,
    data: dict[str, Any] | None = None,
) -> Path:
    """Copy a trained model into ``dest_dir`` (``services/planner/pretrained/<domain>/``, where the planner
    service looks after ``runs/``) with ``card.json``: the command that made it (``command``, else the one
    its checkpoint recorded), the dataset (``data``: its metadata, how it was collected), the commit, the
    date, the file's size and sha256, its held-out table and its measured cost per predicted frame."""
    import datetime
    import hashlib
    import subprocess

    source = Path(run_dir) / CHECKPOINT_FILE
    _, meta = load_video_model(source)  # refuses anything but a video model
    blob = source.read_bytes()
    dest = Path(dest_dir)
    # a model grown from the one shipped here (an object layer added to it, say) keeps that one's card: its
    # own recipe starts from that file, which it replaces
    base = None
    init_from = (meta.get("train") or {}).get("init_from")
    shipped = dest / CHECKPOINT_FILE
    if init_from and shipped.is_file() and (dest / "card.json").is_file():
        if Path(init_from).resolve() == shipped.resolve():
            base = json.loads((dest / "card.json").read_text())
    atomic_write_bytes(dest / CHECKPOINT_FILE, blob)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    card = {
        "domain": meta.get("domain"),
        "files": {
            CHECKPOINT_FILE: {
                "command": command or meta.get("command"),
                "bytes": len(blob),
                "sha256": hashlib.sha256(blob).hexdigest(),
            }
        },
        "dataset": meta.get("dataset_version"),
        "data": data,
        "iteration": meta.get("iteration"),
        "train": meta.get("train"),
        "held_out": meta.get("evaluation"),
        **({"object_response": meta["object_response"]} if "object_response" in meta else {}),
        "ms_per_frame_batch200_1thread": round(ms_per_frame, 3),
        "commit": commit,
        "date": datetime.date.today().isoformat(),
        **({"init_from_card": base} if base is not None else {}),
    }
    atomic_write_bytes(dest / "card.json", json.dumps(card, indent=1).encode())
    return dest
