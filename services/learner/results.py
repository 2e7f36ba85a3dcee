"""An evaluation's results file: started fresh, or resumed only under the settings it was started with."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from common.messages import FEEDBACK_WHOLE_NET
from services.learner.dqn import DqnSettings

DEFAULT_CHECKPOINTS = "runs/classifier"
DEFAULT_VIDEO_MODEL = "runs/planner/video"
"""The planner service's default ``model_dir`` (a trained ``arrange/video.safetensors``; without one, the
shipped model)."""
QUERY_DEFAULTS = (32, 10_000)
"""``flo eval nav --methods flo-queried``: labels per query, env steps between queries (docs/design-notes.md,
"Fewer, larger rounds of queries")."""
ROPE_QUERIES = 5
"""``flo eval rope --methods flo-queried``: candidates labelled after each CEM run."""
CONFIRM_DEFAULT = 5
"""``flo eval arrange --methods flo-queried``: firings per episode that wait for a verdict."""
LEGACY = {
    "checkpoints": DEFAULT_CHECKPOINTS,
    "video_model": DEFAULT_VIDEO_MODEL,
    "flo_threshold": "checkpoint",
    "calibration_fires": 0.5,
    "queries": [16, 10_000],
    "feedback_margin": 0.0,
    "feedback_whole_net": FEEDBACK_WHOLE_NET,
    "dqn": asdict(DqnSettings(gamma=0.99, snapshots=1)),
}
"""What a results file written before a setting was recorded ran with."""


def open_results(path: Path, settings: dict[str, Any], say: Callable[[str], None]) -> dict[str, Any]:
    """The state of the evaluation at ``path``: ``settings`` and no runs, or what the file holds.

    A resumed evaluation must be the same experiment: a setting that differs from the file's is refused
    (mixing trials of two budgets or two classifiers in one table would make it mean neither)."""
    if not path.is_file():
        return {**settings, "runs": {}}
    state: dict[str, Any] = json.loads(path.read_text())
    for key, value in settings.items():
        recorded = state.get(key, LEGACY.get(key))
        if recorded != value:
            raise ValueError(f"{path} was run with {key} {recorded!r}, not {value!r}: use another --out")
    state.update(settings)  # records the ones an older file lacks
    say(f"resuming: {len(state['runs'])} runs already in {path}")
    return state
