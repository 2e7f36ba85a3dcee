"""Two ``flo eval arrange`` results side by side, episode by episode: success, fault, pushes executed and
the final relation distance (m) of each, the episodes whose outcome differs listed, and the totals.

Two runs of one seed plan alike until their settings part (the simulator is deterministic, and so are the
CEM draws), so an episode that takes one more push in the second run and ends elsewhere is the setting's
doing. This is how ``settle`` was measured against stopping on the first firing (docs/design-notes.md,
"Settling into the goal").

    python scripts/arrange_compare_runs.py runs/eval/A/arrange-sim-seed0.json runs/eval/B/arrange-sim-seed0.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def _runs(path: Path) -> dict[str, dict[str, Any]]:
    runs = json.loads(path.read_text())["runs"]
    return {key: r for key, r in runs.items() if r.get("state") == "done"}


def _cell(r: dict[str, Any] | None) -> str:
    if r is None:
        return "-"
    outcome = "success" if r["success"] else f"{r['fault']} fault"
    distance = max(r["final_distances"]) if r["final_distances"] else float("nan")
    return f"{outcome}, {r['steps']} pushes, {100 * distance:.1f} cm"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("first", type=Path, help="results JSON of the first run")
    p.add_argument("second", type=Path, help="results JSON of the second run")
    p.add_argument("--all", action="store_true", help="list every episode, not only those that differ")
    args = p.parse_args()
    a, b = _runs(args.first), _runs(args.second)
    keys = sorted(set(a) | set(b))
    print(f"first: {args.first}\nsecond: {args.second}\n")
    print("| episode | first | second |\n| --- | --- | --- |")
    for key in keys:
        ra, rb = a.get(key), b.get(key)
        differs = ra is None or rb is None or ra["success"] != rb["success"] or ra["fault"] != rb["fault"]
        if differs or args.all:
            print(f"| {key} | {_cell(ra)} | {_cell(rb)} |")
    both = [k for k in keys if k in a and k in b]
    won = sum(1 for k in both if b[k]["success"] and not a[k]["success"])
    lost = sum(1 for k in both if a[k]["success"] and not b[k]["success"])
    extra = [b[k]["steps"] - a[k]["steps"] for k in both]
    print(
        f"\nsuccess: first {sum(r['success'] for r in a.values())} / {len(a)}, "
        f"second {sum(r['success'] for r in b.values())} / {len(b)}; "
        f"of {len(both)} episodes in both, {won} succeed only in the second, {lost} only in the first"
    )
    if extra:
        print(
            "pushes, second less first, by episode: "
            + ", ".join(f"{n:+d}" for n in sorted(extra))
            + f" (total first {sum(a[k]['steps'] for k in both)}, second {sum(b[k]['steps'] for k in both)})"
        )


if __name__ == "__main__":
    main()
