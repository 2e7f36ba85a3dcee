"""How far from its relation each classifier fault of ``flo eval arrange`` ended: per setting, the final
relation distances (m) of the episodes whose goal fired where the relation did not hold, and how many of
them ended within ``--near`` of it (near misses, where the goal's edge lies beyond the relation's).

    python scripts/arrange_fault_distances.py runs/eval/arr-learned-NAME/arrange-learned-seed0.json [...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="+", help="results JSON files of flo eval arrange")
    parser.add_argument("--near", type=float, default=0.03, help="a near miss ends within this many m")
    args = parser.parse_args(argv)
    for path in args.results:
        runs = json.loads(Path(path).read_text())["runs"]
        settings = sorted({key.split("/")[1] for key in runs})
        for setting in settings:
            ends = sorted(
                run["final_distances"][-1]
                for key, run in runs.items()
                if key.split("/")[1] == setting
                and run.get("fault") == "classifier"
                and run.get("false_positive")
            )
            near = sum(d < args.near for d in ends)
            shown = ", ".join(f"{d:.3f}" for d in ends)
            print(
                f"{path} {setting}: {len(ends)} false firings acted on, {near} within {args.near} m [{shown}]"
            )


if __name__ == "__main__":
    main()
