"""Benchmark of the whole training step, ``LockstepQLearning.run_batch`` (not a test).

Builds exactly what train.py runs with ``train.build(train.parse_args(...))``, the
paper's protocol agents in lockstep:

  LQR       ``--env lqr --explore all --seeds 5``       15 agents, batches of 200 steps, Table I = 25 batches
  cartpole  ``--env cartpole --explore all --seeds 3``   9 agents, episodes of 300 steps, Table II = 1000 episodes

and reports agent-steps per second over a few batches after a warm-up batch (the
first batch also builds the cvxpy layers). The cartpole batches slow down once
the variance agents' IDW data sets are full (rule (27) from M_max = 5000 points,
after ceil(5000 / (300 - 110)) = 27 episodes), so one cartpole batch is also timed
with data sets filled to M_max by random points eta = (theta, s) in the IDW box.
Wall times of the full protocols are extrapolated from these (Table I: build and
first batch + 24 measured; Table II: build and first batch + 26 growing batches at
the mean of the empty and full cost + the rest at the full cost; the final
exploitation runs of 20 / 100 steps are left out) and printed next to the targets. A cProfile of one batch per task follows (top 18 by cumulative time among
the project's, cvxpylayers' and scipy's functions and torch's kernels).

Run:  python benchmarks/training_step.py [--batches 3] [--threads N] [--no-profile]
      (about 2-4 minutes on 2 cores; train.py runs with torch's default thread count)
"""

from __future__ import annotations

import argparse
import cProfile
import io
import math
import pstats
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # train.py lives in the repository root
import train  # noqa: E402

PROTOCOLS = {  # env: (train.py flags, target wall time of the full protocol in s)
    "lqr": (["--env", "lqr", "--explore", "all", "--seeds", "5"], 20.0),
    "cartpole": (["--env", "cartpole", "--explore", "all", "--seeds", "3"], 30 * 60.0),
}


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def build(env: str):
    flags, _ = PROTOCOLS[env]
    torch.manual_seed(0)
    args = train.parse_args(flags + ["--no-progress", "--logdir", tempfile.gettempdir()])
    return train.build(args)


def fill_datasets(trainer, gen: torch.Generator) -> None:
    """Fill every IDW data set to M_max with random eta = (theta, s) in the IDW box."""
    t_lo, t_hi = trainer.task.theta_bounds()
    s_lo, s_hi = trainer.task.state_bounds()
    lo, hi = torch.cat([t_lo, s_lo]), torch.cat([t_hi, s_hi])
    for ds in trainer.datasets.values():
        k = ds.max_samples - ds.n_points
        eta = lo + (hi - lo) * torch.rand(k, lo.numel(), generator=gen, dtype=lo.dtype)
        ds.add(eta, 100.0 * torch.rand(k, generator=gen, dtype=lo.dtype))


def profile(trainer, top: int = 18) -> str:
    prof = cProfile.Profile()
    prof.enable()
    trainer.run_batch()
    prof.disable()
    out = io.StringIO()
    # the project's, cvxpylayers' and scipy's functions and torch's kernels; not nn.Module/autograd plumbing
    pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(
        "torch_mpcrl|cvxpylayers|scipy|qlearning|built-in method (torch|apply)", top)
    text = out.getvalue()
    return text[text.index("   ncalls"):].rstrip()  # drop pstats' header lines


def fmt_time(s: float) -> str:
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=3, help="measured batches after the warm-up batch")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    parser.add_argument("--env", nargs="+", default=list(PROTOCOLS), choices=list(PROTOCOLS))
    parser.add_argument("--no-profile", dest="profile", action="store_false")
    opts = parser.parse_args()
    if opts.threads:
        torch.set_num_threads(opts.threads)
    torch.set_default_dtype(torch.float64)  # as train.main does
    print(f"LockstepQLearning.run_batch, torch threads = {torch.get_num_threads()}, "
          f"{opts.batches} measured batches after one warm-up batch (median)")
    rows, profiles = [], {}
    for env in opts.env:
        t0 = time.perf_counter()
        task, trainer = build(env)
        trainer.run_batch()
        first = time.perf_counter() - t0  # build + first batch (which builds the cvxpy layers)
        A, b = len(trainer.agents), trainer.b
        steady = statistics.median(timed(trainer.run_batch) for _ in range(opts.batches))
        total = task.total_batches
        line = dict(env=env, agents=A, b=b, first=first, steady=steady, full=None)
        n_grow = math.ceil(max((ds.max_samples for ds in trainer.datasets.values()), default=math.inf)
                           / (b - trainer.p))  # batches until the IDW data sets are full
        if n_grow < total:  # they fill up during the protocol: as many batches again with full ones
            fill_datasets(trainer, torch.Generator().manual_seed(0))
            line["full"] = statistics.median(timed(trainer.run_batch) for _ in range(opts.batches))
            line["total"] = first + (n_grow - 1) * (steady + line["full"]) / 2 + (total - n_grow) * line["full"]
        else:
            line["total"] = first + (total - 1) * steady
        line["n_batches"] = total
        rows.append(line)
        if opts.profile:
            profiles[env] = profile(trainer)  # one more batch (data sets full for cartpole)

    print(f"\n{'task':<9} {'agents':>6} {'steps/batch':>11} {'build+1st':>10} {'batch':>8} {'agent-steps/s':>13} "
          f"{'batch, D full':>13} {'agent-steps/s':>13} {'protocol':>14} {'extrapolated':>12} {'target':>8}")
    for r in rows:
        sps = r["agents"] * r["b"] / r["steady"]
        full = ("-", "-") if r["full"] is None else (f"{r['full']:.2f} s", f"{r['agents'] * r['b'] / r['full']:.0f}")
        target = PROTOCOLS[r["env"]][1]
        proto = f"{r['n_batches']} x {r['b']} steps"
        ok = "ok" if r["total"] <= target else "MISSED"
        print(f"{r['env']:<9} {r['agents']:>6} {r['b']:>11} {r['first']:>8.2f} s {r['steady']:>6.2f} s {sps:>13.0f} "
              f"{full[0]:>13} {full[1]:>13} {proto:>14} {fmt_time(r['total']):>12} "
              f"{'<= ' + fmt_time(target):>8} {ok}")
    for env, text in profiles.items():
        what = "data sets full" if env == "cartpole" else "after the measured batches"
        print(f"\ncProfile of one {env} batch ({what}), top 18 by cumulative time:\n{text}")


if __name__ == "__main__":
    main()
