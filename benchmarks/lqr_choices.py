"""The LQR protocol (Table I) under each open choice of the paper, with the ablation.

    python benchmarks/lqr_choices.py --seeds 5      # ~ minutes on 2 cores
    python benchmarks/lqr_choices.py --seeds 20

Each configuration runs train.py's ``--explore all+nograd`` (variance, param,
action and variance-nograd in lockstep) and prints its table; a summary at the
end says which configurations give the paper's ordering
variance < param < action in mean and in median exploration cost.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from contextlib import redirect_stdout
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import train  # noqa: E402
from torch_mpcrl.training.results import summarise  # noqa: E402

CHOICES = {
    "literal": [],
    "update=batch": ["--update", "batch"],
    "stage-cost-scale=0.5": ["--task-option", "stage_cost_scale=0.5"],
    "batch + scale 0.5": ["--update", "batch", "--task-option", "stage_cost_scale=0.5"],
    "variance-states=previous_batch": ["--variance-states", "previous_batch"],
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--logdir", default="runs/lqr_choices")
    parser.add_argument("--only", nargs="*", choices=list(CHOICES), help="run only these configurations")
    opts = parser.parse_args()
    summary = []
    for name, extra in CHOICES.items():
        if opts.only and name not in opts.only:
            continue
        argv = [
            "--env",
            "lqr",
            "--explore",
            "all+nograd",
            "--seeds",
            str(opts.seeds),
            "--no-progress",
            "--logdir",
            opts.logdir,
            *extra,
        ]
        out = io.StringIO()
        t0 = time.perf_counter()
        with redirect_stdout(out):
            code = train.main(argv)
        wall = time.perf_counter() - t0
        text = out.getvalue()
        print(f"\n=== {name}: python train.py {' '.join(argv)}  ({wall:.0f} s)\n{text}", flush=True)
        if code != 0:
            continue
        run_dir = Path(text.strip().splitlines()[-1].split("run folder: ")[1])
        rows = {r["explore"]: r for r in summarise(json.loads((run_dir / "results.json").read_text())["agents"])}
        order = lambda key: rows["variance"][key] < rows["param"][key] < rows["action"][key]  # noqa: E731
        summary.append((name, rows, order("exploration_mean"), order("exploration_median"), wall))
    print(
        "\nconfiguration                      variance   param    action   nograd  (mean exploration cost)"
        "   paper order (mean / median)"
    )
    for name, rows, by_mean, by_median, wall in summary:
        vals = "  ".join(
            f"{rows[e]['exploration_mean']:8.2f}" for e in ("variance", "param", "action", "variance-nograd")
        )
        print(f"{name:<32} {vals}     {str(by_mean):>5} / {str(by_median):<5}  ({wall:.0f} s)")


if __name__ == "__main__":
    main()
