"""Look-alike negatives for the navigation classifier: views of each training room's distractors framed as a
positive frames the target.

``python scripts/nav_reward_map.py --sheet ...`` shows what a navigation goal fires on in a test room: on the
tasks DQN is fooled most (test tasks 4 and 7, a blue and a green ball), a distractor of the target's colour and
another shape, seen from where a positive sees the target. A training task's negatives are views 100-200 units
from its target, shared room views and other targets' positives (other rooms'), so nothing asks a goal adapted
from five images of one object to reject the same view of its neighbour in the same room.

For each training task of ``--data``: ``--per-distractor`` views of each distractor, 70-90 units away
(``--range``: close-ups too, which no positive shows and which a policy walking up to an object meets),
facing it within +-30 deg with nothing in the line of sight (as the datagen frames positives), and
``--per-lookalike`` instead for a distractor that shares the target's colour or shape; a view that shows the
target in the lower third (a success) is drawn again. They become the task's own negatives in a new dataset
version (``common.dataset.extend_negatives``; val and test tasks are never touched). Continue meta-training on
it with ``flo meta-train nav --data OUT --init-from CHECKPOINT --meta-lr 3e-4 ...``.

    python scripts/nav_lookalike_negatives.py --data data/nav --out data/nav-la
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset, extend_negatives
from common.domains.nav import similar_concepts
from services.actors.datagen.nav import POSITIVE_RANGE, facing_pose
from services.actors.envs.navigate import KINDS, Layout, NavigateEnv

TRIES = 50  # draws per view before a distractor is given up (one the target keeps in view)


def _view_of(
    env: NavigateEnv,
    framed: Layout,
    rng: np.random.Generator,
    counts: dict[str, int],
    span: tuple[float, float] = POSITIVE_RANGE,
) -> tuple[np.ndarray, np.ndarray] | None:
    """A frame (and state) of ``framed``'s first object from ``span`` units, as a positive frames a target,
    that is no success of the real target; None after ``TRIES`` draws that all were (counted in ``counts``)."""
    for _ in range(TRIES):
        frame = env.set_pose(*facing_pose(rng, framed, span, positive=True)).copy()
        if not env.success():
            return frame, env.state()
        counts["redrawn"] += 1
    counts["given_up"] += 1
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/nav")
    parser.add_argument("--out", type=Path, required=True, help="the new dataset version's directory")
    parser.add_argument("--per-distractor", type=int, default=1, help="views of each other distractor")
    parser.add_argument(
        "--per-lookalike", type=int, default=4, help="views of a same-colour or same-shape one"
    )
    parser.add_argument(
        "--range",
        type=float,
        nargs=2,
        default=POSITIVE_RANGE,
        metavar=("MIN", "MAX"),
        help="distance of the views from the distractor (default: the positives' 70-90 units)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tag", default="la", help="appended to the dataset id")
    args = parser.parse_args()
    ds = Dataset.open(args.data)
    env = NavigateEnv()
    rng = np.random.default_rng(args.seed)
    added: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    tasks = ds.tasks("train")
    counts = {"lookalike": 0, "other": 0, "redrawn": 0, "given_up": 0}
    for index, task in enumerate(tasks):
        env.reset(options={"init": task.init, "goal": task.goal})
        layout = env.layout
        frames, states = [], []
        for d in range(1, len(layout.kinds)):
            similar = similar_concepts(KINDS[layout.kinds[0]], KINDS[layout.kinds[d]])
            # the distractor in the target's place, so that facing_pose frames it as a positive
            order = [d, *(i for i in range(len(layout.kinds)) if i != d)]
            framed = Layout([layout.kinds[i] for i in order], layout.xy[order])
            for _ in range(args.per_lookalike if similar else args.per_distractor):
                view = _view_of(env, framed, rng, counts, tuple(args.range))
                if view is not None:
                    frames.append(view[0])
                    states.append(view[1])
                    counts["lookalike" if similar else "other"] += 1
        if frames:
            added[task.task_id] = (np.stack(frames), np.stack(states))
        if (index + 1) % 20 == 0:
            print(f"[{index + 1}/{len(tasks)}] {counts}", flush=True)
    env.close()
    record = {
        "per_distractor": args.per_distractor,
        "per_lookalike": args.per_lookalike,
        "range": list(args.range),
        "seed": args.seed,
    }
    out = extend_negatives(ds, args.out, added, tag=args.tag, record=record | counts)
    print(
        f"{len(tasks)} training tasks: {counts['lookalike']} views of same-colour or same-shape distractors and "
        f"{counts['other']} of others added as negatives ({counts['redrawn']} redrawn because the target was "
        f"in the lower third, {counts['given_up']} given up) in {out.path} ({out.version})"
    )


if __name__ == "__main__":
    main()
