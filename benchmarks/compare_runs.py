"""Compare the results.json of two run folders (or two trees of them) agent by agent: theta and costs.

    python benchmarks/compare_runs.py OLD NEW            # every results.json under OLD matched with NEW's
    python benchmarks/compare_runs.py OLD NEW --rtol 1e-12

Folders are matched in sorted order (one run per protocol on each side), agents in order and by name.
Prints, per run, the number of agents, how many are equal to the bit, and the largest relative
difference of theta and of the exploration / exploitation costs; exits 1 if a difference exceeds
``--rtol`` (0: equal to the bit).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _rel(a: float, b: float) -> float:
    return 0.0 if a == b else abs(a - b) / max(abs(a), abs(b), 1e-300)


def compare(old: Path, new: Path) -> tuple[int, int, float]:
    """(agents, agents equal to the bit, largest relative difference) of two results.json files."""
    a, b = json.loads(old.read_text()), json.loads(new.read_text())
    if [r["name"] for r in a["agents"]] != [r["name"] for r in b["agents"]]:
        raise SystemExit(f"{old} and {new} hold other agents")
    equal, worst = 0, 0.0
    for r, s in zip(a["agents"], b["agents"]):  # in order (a readings run names an agent once per reading)
        diffs = [_rel(x, y) for x, y in zip(r["theta"], s["theta"])]
        diffs += [_rel(r[k], s[k]) for k in ("exploration_cost", "exploitation_cost") if r[k] is not None]
        equal += max(diffs) == 0.0
        worst = max(worst, *diffs)
    return len(a["agents"]), equal, worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--rtol", type=float, default=0.0)
    args = ap.parse_args()
    olds, news = sorted(args.old.rglob("results.json")), sorted(args.new.rglob("results.json"))
    if len(olds) != len(news) or not olds:
        raise SystemExit(f"{len(olds)} results.json under {args.old}, {len(news)} under {args.new}")
    bad = False
    for o, n in zip(olds, news):
        agents, equal, worst = compare(o, n)
        bad |= worst > args.rtol
        print(
            f"{o.parent.relative_to(args.old)} vs {n.parent.relative_to(args.new)}: {agents} agents, "
            f"{equal} equal to the bit, largest relative difference {worst:.3g}"
        )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
