"""What an arrangement goal fired on: each false firing of an evaluation replayed, then taken apart.

    python scripts/arrange_false_firing_ablation.py RESULTS.json [--checkpoint PATH] [--fires 0.3]

For every episode of ``RESULTS.json`` (``flo eval arrange``) that acted on a false firing, this replays its
pushes on the simulator from its start scene to its end, where (with one goal) its false firing is. MuJoCo is
deterministic, but the pushes are recorded rounded and contacts amplify that: the replayed final state is
checked against the one recorded, and an episode that drifts more than 1 cm is skipped and counted. It adapts
the goal as the evaluation did (the task's 5 goal images of the run's seed, the threshold ``--flo-threshold calibrated
--calibration-fires F`` gives), scores that frame, and scores it again with one change at a time:

- each distractor taken off the table (moved under it, where unused slots wait; its centre's distance to the
  nearer of a and b is shown);
- every distractor taken off;
- the arm lifted away to a corner of the table (the objects as they are).

A change that drops p below the threshold is what the goal fired on. The summary counts, over the false
firings, which change stops each one: a distractor of a's or b's colour, one of neither, all of them, the arm.
Only single-subgoal settings (single, distractors); the checkpoint must be the one the run used.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset
from common.domains.arrange import colour_of
from services.actors.envs.arrange import PUSH_REACH, Z_HIGH, ArrangeEnv
from services.classifier.service import load_flo
from services.planner.evaluate import _goal_images, calibrated_threshold, scene

REPLAY_TOLERANCE = 0.01  # m, on any object's position


def replay(env: ArrangeEnv, episode: dict[str, Any], goal: dict[str, Any], actions: np.ndarray) -> np.ndarray:
    """The state after ``actions`` from the episode's start scene (the env is left there)."""
    env.reset(options={"init": episode["init"], "goal": goal})
    state = env.state()
    for action in actions:
        _image, _r, _term, _trunc, info = env.step(np.asarray(action, np.float32))
        state = info["state"]
    return state


def without(env: ArrangeEnv, object_ids: list[str]) -> np.ndarray:
    """The frame with ``object_ids`` taken off the table; the scene stays as it was."""
    return env.counterfactual_frame(hidden=object_ids)


def arm_away(env: ArrangeEnv) -> np.ndarray:
    """The frame with the finger raised over the table's front right corner; the scene stays as it was."""
    return env.counterfactual_frame(pusher=[PUSH_REACH, -PUSH_REACH, Z_HIGH])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, help="a flo eval arrange results JSON (with actions)")
    parser.add_argument("--data", default="data/arrange-big")
    parser.add_argument("--checkpoint", help="FLO checkpoint the run used (default: the service's)")
    parser.add_argument("--fires", type=float, help="--calibration-fires of the run (default: the run's)")
    args = parser.parse_args(argv)
    results = json.loads(args.results.read_text())
    settings = results  # a results file keeps the run's settings at its top level
    if settings.get("flo_threshold") != "calibrated":
        raise SystemExit(f"{args.results}: not a run with --flo-threshold calibrated")
    fires = args.fires if args.fires is not None else float(settings.get("calibration_fires", 0.3))
    seed = int(settings.get("seed", 0))
    ds = Dataset.open(args.data)
    tests = ds.tasks("test")
    by_id = {t.task_id: t for t in tests}
    _path, clf = load_flo("arrange", args.checkpoint)
    env = ArrangeEnv(distractor_prob=0.0)
    stops: Counter[str] = Counter()
    episodes = 0
    try:
        for name, record in results["runs"].items():
            task_id, setting, method = name.split("/")
            if method != "flo" or setting not in ("single", "distractors") or not record.get("false_firings"):
                continue
            if "actions" not in record:
                raise SystemExit(f"{args.results}: {name} has no actions; rerun the evaluation with this flo")
            task = by_id[task_id]
            assert task.goal is not None
            episode = scene(ds, tests, task, setting, seed)
            actions = np.asarray(record["actions"], np.float64)
            # With one goal, the only false firing an episode acts on is at its end (``Episode.outcome``).
            if list(record["false_firings"]) != [len(actions)]:
                raise SystemExit(
                    f"{name}: a false firing before the end, which a one-goal episode cannot act on"
                )
            final = replay(env, episode, task.goal, actions)
            # Contacts amplify the rounding of the recorded pushes: a few mm after a dozen of them.
            drift = float(np.abs(final[:10] - np.asarray(record["final_state"])[:10]).max())
            if drift > REPLAY_TOLERANCE:
                print(
                    f"{name}: skipped, the replay ends {drift:.3f} m from where the episode did", flush=True
                )
                stops["skipped: the replay drifted"] += 1
                continue
            shots, others = _goal_images(ds, task, seed)
            adapted = clf.adapt(shots)
            threshold = calibrated_threshold(clf.score(adapted, others), fires)
            ids = [o["id"] for o in episode["init"]["objects"]]
            distractors = ids[2:]
            frames = [env.render()] + [without(env, [d]) for d in distractors]
            frames += [without(env, distractors), arm_away(env)] if distractors else [arm_away(env)]
            p = clf.score(adapted, np.stack(frames))
            episodes += 1
            alike = {colour_of(task.goal["a"]), colour_of(task.goal["b"])}
            parts = [
                f"{name} ({task.goal['a']} {task.goal['relation']} {task.goal['b']}): threshold {threshold:.2f}"
            ]
            parts.append(f"replay off by {drift * 1000:.0f} mm, p {p[0]:.2f}")
            pair = [env.object_xy(task.goal["a"]), env.object_xy(task.goal["b"])]
            for d, q in zip(distractors, p[1 : 1 + len(distractors)], strict=True):
                gap = min(float(np.linalg.norm(env.object_xy(d) - xy)) for xy in pair)
                parts.append(f"without {d} ({gap * 100:.0f} cm from the pair) {q:.2f}")
            if distractors:
                parts.append(f"without all {p[-2]:.2f}")
            parts.append(f"arm away {p[-1]:.2f}")
            print(", ".join(parts), flush=True)
            if p[0] < threshold:
                stops["not firing on the replayed frame"] += 1
                continue
            single = [d for d, q in zip(distractors, p[1:], strict=False) if q < threshold]
            if any(colour_of(d) in alike for d in single):
                stops["a distractor of a's or b's colour taken off"] += 1
            elif single:
                stops["a distractor of neither colour taken off"] += 1
            elif distractors and p[-2] < threshold:
                stops["only all distractors taken off"] += 1
            if p[-1] < threshold:
                stops["the arm moved away"] += 1
            if not single and not (distractors and p[-2] < threshold) and p[-1] >= threshold:
                stops["nothing of these"] += 1
    finally:
        env.close()
    print(f"{episodes} false firings replayed; what stops them firing:")
    for what, n in stops.most_common():
        print(f"  {what}: {n}")


if __name__ == "__main__":
    main()
