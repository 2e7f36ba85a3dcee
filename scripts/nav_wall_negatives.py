"""Close-up wall negatives for the navigation classifier: views of each training room's walls from nearer
than any image in the data.

``python scripts/nav_reward_map.py --sheet ...`` shows, among what the shipped goal rewards in test rooms and
is no success, close-ups of a bare wall (test tasks 0, 1 and 5). The agent can stand 15 units from a wall;
no positive or negative of the data shows one from nearer than 20. For each training task of ``--data``:
``--per-task`` views from ``--range`` units off a random wall, facing it within ``--turn`` degrees, drawn again
when the target is in the lower third (a success). They become the task's own negatives in a new dataset
version (``common.dataset.extend_negatives``; val and test tasks are never touched). Continue meta-training on
it with ``flo meta-train nav --data OUT --init-from CHECKPOINT --meta-lr 3e-4 ...``.

    python scripts/nav_wall_negatives.py --data data/nav-big-near --out data/nav-big-wall
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset, extend_negatives
from services.actors.envs.navigate import AGENT_RADIUS, HALF_ROOM, NavigateEnv, pose_free

TRIES = 50  # draws per view before it is given up
WALL_YAW = (
    0.0,
    math.pi,
    math.pi / 2,
    -math.pi / 2,
)  # facing the wall at x = +300, x = -300, y = +300, y = -300


def wall_pose(
    rng: np.random.Generator, span: tuple[float, float], turn_deg: float
) -> tuple[float, float, float]:
    """A pose ``span`` units from a random wall, facing it within ``turn_deg`` degrees."""
    wall = int(rng.integers(4))
    inner = HALF_ROOM - rng.uniform(*span)
    along = rng.uniform(-HALF_ROOM + 2 * AGENT_RADIUS, HALF_ROOM - 2 * AGENT_RADIUS)
    x, y = [(inner, along), (-inner, along), (along, inner), (along, -inner)][wall]
    return x, y, WALL_YAW[wall] + math.radians(rng.uniform(-turn_deg, turn_deg))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/nav-big-near")
    parser.add_argument("--out", type=Path, required=True, help="the new dataset version's directory")
    parser.add_argument("--per-task", type=int, default=8, help="wall views added to each training task")
    parser.add_argument(
        "--range",
        type=float,
        nargs=2,
        default=(AGENT_RADIUS, 40.0),
        metavar=("MIN", "MAX"),
        help="distance of the camera from the wall (default: 15-40 units)",
    )
    parser.add_argument("--turn", type=float, default=45.0, help="degrees off facing the wall, at most")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tag", default="wall", help="appended to the dataset id")
    args = parser.parse_args()
    if not AGENT_RADIUS <= args.range[0] <= args.range[1] < HALF_ROOM:
        parser.error(f"--range is within [{AGENT_RADIUS}, {HALF_ROOM}) units")
    ds = Dataset.open(args.data)
    env = NavigateEnv()
    rng = np.random.default_rng(args.seed)
    added: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    tasks = ds.tasks("train")
    counts = {"views": 0, "redrawn": 0, "given_up": 0}
    for index, task in enumerate(tasks):
        env.reset(options={"init": task.init, "goal": task.goal})
        frames, states = [], []
        for _ in range(args.per_task):
            for _try in range(TRIES):
                x, y, yaw = wall_pose(rng, tuple(args.range), args.turn)
                if not pose_free(env.layout, x, y):
                    counts["redrawn"] += 1
                    continue
                frame = env.set_pose(x, y, yaw).copy()
                if env.success():
                    counts["redrawn"] += 1
                    continue
                frames.append(frame)
                states.append(env.state())
                counts["views"] += 1
                break
            else:
                counts["given_up"] += 1
        if frames:
            added[task.task_id] = (np.stack(frames), np.stack(states))
        if (index + 1) % 50 == 0:
            print(f"[{index + 1}/{len(tasks)}] {counts}", flush=True)
    env.close()
    record = {"per_task": args.per_task, "range": list(args.range), "turn": args.turn, "seed": args.seed}
    out = extend_negatives(ds, args.out, added, tag=args.tag, record=record | counts)
    print(
        f"{len(tasks)} training tasks: {counts['views']} close-up wall views added as negatives "
        f"({counts['redrawn']} redrawn, {counts['given_up']} given up) in {out.path} ({out.version})"
    )


if __name__ == "__main__":
    main()
