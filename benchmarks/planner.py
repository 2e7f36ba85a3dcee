"""One visual-MPC replanning step over the bus: ``flo/planner/plan`` with the default budget (3 CEM
iterations of 200 push sequences of 3 pushes: 1,800 predicted frames, each scored by the classifier).

The planner and the classifier run as processes of one torch thread each. Each population is predicted and
scored in ``PIPELINE_PARTS`` parts, a part scored in the classifier's process while the planner predicts the
next, so on two cores a step costs about the larger of the two. It prints the median step, the classifier's
part of it (``score_seconds``: the sum of the parts' score requests), the same step with the population in
one part (predicted, then scored) as the baseline of that, once with CEM's candidates predicted and scored in float32 and once in bfloat16
(the planner's ``candidate_precision``; ``auto``, its default, picks bfloat16 on CPUs with bf16 units), and
the same CEM with the model alone in this process (no scoring), in both precisions, as the baseline of the
same run, and what a frame costs with the video model's ``carry`` against without, and with its object
layer against without (on a real frame); the step again from a start with two distractors, and the
step's frames scored in-process with the arrangement goal's views against whole frames, and a one-colour
pair's with its two objects told apart by outline (``shapes``). Goal: a step <= 1 s.

The goal is a FLO goal when an arrangement checkpoint is found where the classifier service looks
(``runs/classifier``, or ``FLO_BENCH_ARRANGE`` naming a checkpoint directory, else the shipped one), else a
pixel goal, adapted from 5 frames of one test pair in its relation (``_frames``); the video model is the trained one when ``runs/planner/video/arrange/video.safetensors`` exists,
else the shipped one, else a freshly initialised one of the same size (the same arithmetic, so the same time).
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from common.bus import free_tcp_endpoint
from common.client import AliveWatcher, request
from common.messages import SCORE_PRECISIONS
from flo.launcher import Mesh, ServiceSpec
from services.classifier.flo import SCORE_BATCH
from services.classifier.service import ClassifierConfig, checkpoint_path
from services.planner.episode import PIPELINE_PARTS, Scored, plan_pushes
from services.planner.mpc import MpcSettings
from services.planner.service import PRETRAINED, PlannerConfig, VideoPredictor, resolve_precision

STEPS = 8
TRAINED = [Path("runs/planner/video/arrange/video.safetensors"), PRETRAINED / "arrange" / "video.safetensors"]


def _video_model(scratch: Path) -> tuple[Path, str]:
    target = scratch / "video" / "arrange" / "video.safetensors"
    target.parent.mkdir(parents=True)
    for trained in TRAINED:
        if trained.is_file():
            shutil.copy(trained, target)
            return scratch / "video", f"trained ({trained})"
    from services.planner.video_model import VideoModel, VideoModelConfig, save_video_model

    torch.manual_seed(0)
    save_video_model(target, VideoModel(VideoModelConfig()), {"note": "untrained, for timing"})
    return scratch / "video", "untrained (same size)"


def _frames() -> tuple[np.ndarray, np.ndarray]:
    """A test task's frames as the evaluation's single setting has them: the start (a red disc right of a
    green bar) then 5 goal images (the disc left of the bar), placed as the datagen places them; and the same
    start with two more held-out objects, as the distractor setting has it. A goal's content matters to its
    cost: its views paint out what is not its own."""
    from services.actors.datagen.arrange import _offset_in, _scene
    from services.actors.envs.arrange import ArrangeEnv

    rng = np.random.default_rng(0)
    env = ArrangeEnv(objects="test")
    try:
        frames = []
        for relation in ["right"] + ["left"] * 5:
            env.set_scene(_scene(rng, "red_disc", "green_bar", _offset_in(rng, relation), [], 0.0))
            frames.append(env.render())
        start = _scene(rng, "red_disc", "green_bar", _offset_in(rng, "right"), [], 0.0)
        start["objects"] += [
            {"id": "blue_prism", "pos": [0.0, 0.15], "yaw": 0.5},
            {"id": "yellow_cube", "pos": [-0.12, -0.15], "yaw": 0.0},
        ]
        env.set_scene(start)
        return np.stack(frames), env.render()[None]
    finally:
        env.close()


def _steps(
    checkpoints: str,
    method: str,
    frames: np.ndarray,
    model_dir: Path,
    scratch: Path,
    precision: str,
    parts: int = PIPELINE_PARTS,
    start: np.ndarray | None = None,
) -> tuple[list[float], list[float]]:
    """Seconds of ``STEPS`` replanning steps over the bus (after a warm-up) and the classifier's part of
    each, with the planner's candidates scored at ``precision``, each population in ``parts``, from
    ``frames[0]`` (or ``start``) toward the goal of ``frames[1:]``."""
    run = f"{precision}-{parts}"
    classifier = ClassifierConfig(
        checkpoint_dir=checkpoints, goals_dir=str(scratch / f"goals-{run}"), num_threads=1
    )
    planner = PlannerConfig(
        model_dir=str(model_dir),
        runs_dir=str(scratch / f"runs-{run}"),
        num_threads=1,
        candidate_precision=precision,
        pipeline_parts=parts,
    )
    specs = [ServiceSpec("classifier", classifier), ServiceSpec("planner", planner)]
    with (
        Mesh(specs, listen=(free_tcp_endpoint(),), procs=True) as mesh,
        zenoh.open(mesh.client_bus.to_zenoh()) as s,
    ):
        watcher = AliveWatcher(s, mesh.client_bus.keys)
        assert watcher.wait_for(["classifier", "planner"], timeout=120)
        watcher.close()
        keys = mesh.client_bus.keys
        goal = request(
            s,
            keys.endpoint("classifier", "adapt"),
            {"domain": "arrange", "method": method, "images": frames[1:]},
            timeout=60,
        )
        seconds, scoring = [], []
        for i in range(STEPS + 1):  # the first is a warm-up
            reply = request(
                s,
                keys.endpoint("planner", "plan"),
                {"images": frames[:1] if start is None else start, "goal_id": goal["goal_id"], "seed": i},
                timeout=120,
            )
            if i:
                seconds.append(reply["seconds"])
                scoring.append(reply["score_seconds"])
    return seconds, scoring


def _model_only_steps(predictor: VideoPredictor, frames: np.ndarray, settings: MpcSettings) -> list[float]:
    """Seconds of 3 replanning steps (after a warm-up) with ``predictor`` and a constant score: the model's
    share of a step, in this process."""

    def rollout(actions: np.ndarray) -> tuple[np.ndarray, None]:
        return predictor.predict(frames[:1], np.zeros((0, 4), np.float32), actions), None

    def score(images: np.ndarray, _distances: object) -> Scored:
        return Scored(np.full(len(images), 0.5), is_probability=True)

    seconds = []
    for i in range(4):
        started = time.perf_counter()
        plan_pushes(settings, np.random.default_rng(i), rollout, score, parts=1, observation=frames[0])
        if i:
            seconds.append(time.perf_counter() - started)
    return seconds


def run() -> None:
    checkpoints = os.environ.get("FLO_BENCH_ARRANGE", "runs/classifier")
    method = "flo" if checkpoint_path(checkpoints, "arrange", "flo") is not None else "pixel"
    frames, crowded = _frames()
    service_precision = resolve_precision("auto")
    with tempfile.TemporaryDirectory(prefix="flo-bench-planner-") as scratch_dir:
        scratch = Path(scratch_dir)
        model_dir, model_kind = _video_model(scratch)
        steps = {
            precision: _steps(checkpoints, method, frames, model_dir, scratch, precision)
            for precision in SCORE_PRECISIONS
        }
        sequential = _steps(checkpoints, method, frames, model_dir, scratch, service_precision, parts=1)
        with_distractors = _steps(
            checkpoints, method, frames, model_dir, scratch, service_precision, start=crowded
        )
        torch.set_num_threads(1)
        settings = MpcSettings()
        model_only = {
            precision: _model_only_steps(
                VideoPredictor(model_dir / "arrange" / "video.safetensors", precision), frames, settings
            )
            for precision in SCORE_PRECISIONS
        }
    in_process = _scoring(frames, settings.iterations * settings.population * settings.horizon)
    views = _views_cost(settings.iterations * settings.population * settings.horizon)
    shapes = _shapes_cost(settings.iterations * settings.population * settings.horizon)
    carry_cost = _carry_cost()
    objects_cost = _objects_cost(frames[0])
    frames_scored = settings.iterations * settings.population * settings.horizon
    print(f"planner: video model {model_kind}, {method} goal, {frames_scored} predicted frames a step")
    for precision, (seconds, scoring) in steps.items():
        step, share = float(np.median(seconds)), float(np.median(scoring))
        used = " (what the service uses on this CPU)" if precision == service_precision else ""
        print(
            f"planner: candidates scored in {precision}{used}: replanning step over the bus p50 {step:.3f} s "
            f"(p90 {np.percentile(seconds, 90):.3f}), classifier {share:.3f} s ({100 * share / step:.0f} %); "
            f"step / 1 s goal: {step:.2f}x"
        )
    crowded_step = float(np.median(with_distractors[0]))
    print(
        f"planner: {service_precision}, from a start with two distractors: step p50 {crowded_step:.3f} s, "
        f"classifier {np.median(with_distractors[1]):.3f} s; / the start without them: "
        f"{crowded_step / float(np.median(steps[service_precision][0])):.2f}x"
    )
    one_part = float(np.median(sequential[0]))
    parted = float(np.median(steps[service_precision][0]))
    print(
        f"planner: {service_precision}, the population predicted then scored in one part: step p50 "
        f"{one_part:.3f} s, classifier {np.median(sequential[1]):.3f} s; in {PIPELINE_PARTS} overlapping parts "
        f"/ one part: {parted / one_part:.2f}x"
    )
    exact, fast = (float(np.median(steps[p][0])) for p in ("float32", "bfloat16"))
    model_exact, model_fast = (float(np.median(model_only[p])) for p in ("float32", "bfloat16"))
    print(
        f"planner: bfloat16 candidates / float32 step: {fast / exact:.2f}x; model-only CEM in-process "
        f"float32 {model_exact:.3f} s, bfloat16 {model_fast:.3f} s ({model_fast / model_exact:.2f}x)"
    )
    print(
        "planner: a frame at batch 200 on one thread, fresh models, bfloat16: without carry "
        f"{carry_cost[0]:.3f} ms, with carry 5 {carry_cost[1]:.3f} ms ({carry_cost[1] / carry_cost[0]:.2f}x)"
    )
    print(
        "planner: the same from a real arrangement frame: without the object layer "
        f"{objects_cost[0]:.3f} ms, with it {objects_cost[1]:.3f} ms ({objects_cost[1] / objects_cost[0]:.2f}x)"
    )
    if in_process is not None:
        small, large = in_process.by_batch[SCORE_BATCH], in_process.by_batch[LARGE_BATCH]
        print(
            f"planner: the step's frames scored in-process on one thread (shipped arrangement FLO, its views "
            "included): "
            f"{SCORE_BATCH} a pass {small:.3f} s, {LARGE_BATCH} a pass {large:.3f} s ({small / large:.2f}x)"
        )
        print(
            f"planner: the same under bfloat16 autocast: {in_process.bf16_s:.3f} s "
            f"({small / in_process.bf16_s:.2f}x faster), probabilities within {in_process.bf16_gap:.4f} of float32's"
        )
    if views is not None:
        for label, (whole, colours, pairs, strict, per_frame) in views.items():
            print(
                f"planner: the step's frames {label}, scored in-process on one thread: whole frames {whole:.3f} s; "
                f"views colours {colours:.3f} s ({colours / whole:.2f}x), pairs ({per_frame:.2f} views a frame) "
                f"{pairs:.3f} s ({pairs / whole:.2f}x), strict (shipped) {strict:.3f} s ({strict / whole:.2f}x)"
            )
    if shapes is not None:
        whole, strict, told, per_frame = shapes
        print(
            "planner: the step's frames of a one-colour pair, scored in-process on one thread: whole frames "
            f"{whole:.3f} s; strict {strict:.3f} s ({strict / whole:.2f}x), strict with its two objects told "
            f"apart by outline ({per_frame:.2f} frames scored a frame) {told:.3f} s ({told / whole:.2f}x)"
        )


LARGE_BATCH = 256  # what scoring used before SCORE_BATCH


def _carry_cost() -> tuple[float, float]:
    """Milliseconds a predicted frame costs (``video_model.benchmark``) without ``carry`` and with 5 steps,
    fresh models of the default size in bfloat16 (the carry's window follows its way's extent, here the
    initial one)."""
    from services.planner.video_model import VideoModel, VideoModelConfig, benchmark

    torch.manual_seed(0)
    return tuple(  # type: ignore[return-value]
        benchmark(VideoModel(VideoModelConfig(carry=k)).eval().requires_grad_(False).to(torch.bfloat16))
        for k in (0, 5)
    )


def _objects_cost(frame: np.ndarray) -> tuple[float, float]:
    """Milliseconds a predicted frame costs from the real ``frame`` without the object layer and with it
    (fresh models of the default size in bfloat16, the layer's response in float32 as the planner runs it)."""
    from services.planner.video_model import VideoModel, VideoModelConfig, benchmark

    costs = []
    for objects in (0, 64):
        torch.manual_seed(0)
        model = VideoModel(VideoModelConfig(objects=objects)).eval().requires_grad_(False)
        costs.append(benchmark(model.with_pixel_dtype(torch.bfloat16), frame=frame))
    return costs[0], costs[1]


def _scoring_seconds(clf: Any, goal: Any, images: np.ndarray) -> float:
    """The fastest of 3 runs of ``clf.score(goal, images)``, after a warm-up on one batch."""
    clf.score(goal, images[:SCORE_BATCH])
    best = math.inf
    for _ in range(3):
        started = time.perf_counter()
        clf.score(goal, images)
        best = min(best, time.perf_counter() - started)
    return best


def _views_cost(n: int) -> dict[str, tuple[float, float, float, float, float]] | None:
    """Seconds (best of 3) to score ``n`` frames of a red disc and a green bar with the shipped arrangement FLO
    net on whole frames, with views ``colours``, ``pairs`` and ``strict`` (shipped), and the views a frame makes with
    pairs: the pair alone
    (a goal without distractors, where views only look), and the pair with 1-3 other held-out objects. None
    without that checkpoint."""
    import services.classifier.flo as flo
    from services.actors.datagen.arrange import _offset_in, _scene
    from services.actors.envs.arrange import TEST_OBJECTS, ArrangeEnv
    from services.classifier.service import FLO_FILE
    from services.classifier.service import PRETRAINED as CLASSIFIERS
    from services.classifier.views import colours_of, goal_views

    path = CLASSIFIERS / "arrange" / FLO_FILE
    if not path.is_file():
        return None
    a, b = "red_disc", "green_bar"
    pool = [o for o in TEST_OBJECTS if o not in (a, b)]
    rng = np.random.default_rng(0)
    env = ArrangeEnv(objects="test")
    drawn: dict[str, list[np.ndarray]] = {"of the pair alone": [], "with 1-3 distractors": []}
    try:
        for label, share in zip(drawn, (0.0, 1.0), strict=True):
            for _ in range(8):
                env.set_scene(_scene(rng, a, b, _offset_in(rng, "left"), pool, share))
                drawn[label].append(env.render())
    finally:
        env.close()
    clf = flo.FloClassifier.from_checkpoint(path)
    examples = np.stack(drawn["of the pair alone"][:5])
    out = {}
    for label, shown in drawn.items():
        images = np.ascontiguousarray(np.resize(np.stack(shown), (n, *examples.shape[1:])))
        times = {}
        for views in (None, "colours", "pairs", "strict"):
            clf.views = views
            goal = clf.adapt(examples)
            times[views] = _scoring_seconds(clf, goal, images)
        per_frame = len(goal_views(np.stack(shown), colours_of(goal) or frozenset(), "pairs")[0]) / len(shown)
        out[label] = (times[None], times["colours"], times["pairs"], times["strict"], per_frame)
    return out


def _shapes_cost(n: int) -> tuple[float, float, float, float] | None:
    """Seconds (best of 3) to score ``n`` frames of a one-colour pair (a blue prism left of a blue cylinder)
    with the shipped arrangement FLO net on whole frames, with views ``strict``, and with ``strict`` and the
    pair told apart by outline (``shapes``), and the frames scored per frame with shapes (both ways where the
    outlines are unclear). None without that checkpoint."""
    import services.classifier.flo as flo
    from services.actors.datagen.arrange import _offset_in, _scene
    from services.actors.envs.arrange import ArrangeEnv
    from services.classifier.service import FLO_FILE
    from services.classifier.service import PRETRAINED as CLASSIFIERS
    from services.classifier.views import _second_painted, shapes_of

    path = CLASSIFIERS / "arrange" / FLO_FILE
    if not path.is_file():
        return None
    rng = np.random.default_rng(0)
    env = ArrangeEnv(objects="test")
    try:
        shown = []
        for _ in range(13):
            env.set_scene(_scene(rng, "blue_prism", "blue_cylinder", _offset_in(rng, "left"), [], 0.0))
            shown.append(env.render())
    finally:
        env.close()
    clf = flo.FloClassifier.from_checkpoint(path)
    examples = np.stack(shown[:5])
    images = np.ascontiguousarray(np.resize(np.stack(shown[5:]), (n, *examples.shape[1:])))
    times = []
    for views, shapes in ((None, False), ("strict", False), ("strict", True)):
        clf.views, clf.shapes = views, shapes
        goal = clf.adapt(examples)
        times.append(_scoring_seconds(clf, goal, images))
    told = shapes_of(goal)
    per_frame = len(_second_painted(np.stack(shown[5:]), told)[0]) / len(shown[5:]) if told else 1.0
    return times[0], times[1], times[2], per_frame


@dataclass
class ScoringTimes:
    by_batch: dict[int, float]
    """Seconds by images per forward pass."""
    bf16_s: float
    """Seconds at ``SCORE_BATCH`` under bfloat16 autocast (what candidates get on CPUs with bf16 units)."""
    bf16_gap: float
    """Its largest probability difference from float32's."""


def _scoring(frames: np.ndarray, n: int) -> ScoringTimes | None:
    """Seconds to score ``n`` frames with the shipped arrangement FLO goal (best of 3; the frames' content does
    not change the arithmetic); None without that checkpoint."""
    import services.classifier.flo as flo
    from services.classifier.service import FLO_FILE
    from services.classifier.service import PRETRAINED as CLASSIFIERS

    path = CLASSIFIERS / "arrange" / FLO_FILE
    if not path.is_file():
        return None
    clf = flo.FloClassifier.from_checkpoint(path)
    adapted = clf.adapt(frames[1:])
    images = np.ascontiguousarray(np.resize(frames, (n, *frames.shape[1:])))

    def best_of_3() -> tuple[float, np.ndarray]:
        clf.score(adapted, images[: flo.SCORE_BATCH])
        times = []
        for _ in range(3):
            started = time.perf_counter()
            probs = clf.score(adapted, images)
            times.append(time.perf_counter() - started)
        return min(times), probs

    by_batch = {}
    try:
        for batch in (LARGE_BATCH, SCORE_BATCH):  # the service's batch last: its probabilities are `exact`
            flo.SCORE_BATCH = batch
            by_batch[batch], exact = best_of_3()
    finally:
        flo.SCORE_BATCH = SCORE_BATCH
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf16_s, probs = best_of_3()
    return ScoringTimes(by_batch, bf16_s, float(np.abs(probs - exact).max()))
