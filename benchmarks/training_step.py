"""Benchmark of the whole training step, ``LockstepQLearning.run_batch`` (not a test).

The protocols of the speed issue, each built from the task's defaults as train.py builds
them (alpha, batch length, p, update rule, sigmas):

  main      cartpole, ``--explore variance``, 1 agent                       1000 x 300 steps   target <= 3 min
  table2    cartpole, ``--explore all --seeds 3``, 9 agents                 1000 x 300 steps   target <= 5 min
  seeds20   cartpole, ``--explore all+nograd --seeds 20``, 80 agents        1000 x 300 steps   target <= 20 min
  table1    LQR, ``--explore all --seeds 5``, 15 agents                     25 x 200 steps
  lqr1      LQR, ``--explore param``, 1 agent                               25 x 200 steps

For each, the MPC backend "native" (the structured path: the QP reduced once,
warm-started active sets, one joint solve per step through ``MPC.at``) and
"native-layer" (the previous default: the CvxpyLayer with the NativeQP interior point,
two layer calls per step) run the same agents side by side in this process, batch by
batch interleaved, and the ratio is printed. A cartpole batch slows down once the
variance agents' IDW data sets are full (M_max = 5000 after 27 episodes), so batches are
also timed (the median of ``--batches``) once the data sets are full: by default they are filled by running
the protocol (every batch up to then is timed too: the agents' own points sit close to each other, which
costs the IDW more than random points, ``--fill random``, an earlier and optimistic shortcut), and the
protocol's time is the measured batches plus the rest at the full-set median (the final exploitation run is
left out). Times are the
process's CPU time (what one idle core takes: on a shared machine the wall time is
longer by the share other processes take, printed as wall/CPU); the load average is
printed at the start and the end.

Run:  python benchmarks/training_step.py [--protocols main table2 ...] [--batches 2] [--threads N]
      (a few minutes on 2 cores; without --threads torch's default count is used, as a
      user embedding the layer would have it)
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
import timeit

import torch

from torch_mpcrl.envs import make
from torch_mpcrl.mpc import MPC
from torch_mpcrl.training import AgentSpec, LockstepQLearning

PAPER = ("variance", "param", "action")
PROTOCOLS = {  # name: (env, explorers, seeds, target seconds or None)
    "main": ("cartpole", ("variance",), 1, 3 * 60.0),
    "table2": ("cartpole", PAPER, 3, 5 * 60.0),
    "seeds20": ("cartpole", PAPER + ("variance-nograd",), 20, 20 * 60.0),
    "table1": ("lqr", PAPER, 5, None),
    "lqr1": ("lqr", ("param",), 1, None),
}


def build(name: str, backend: str) -> LockstepQLearning:
    env, explorers, seeds, _ = PROTOCOLS[name]
    task = make(env)
    if backend != "native":
        A, B = task.prediction_model()
        bounds = {} if env == "lqr" else dict(u_min=[-task.config.action_max], u_max=[task.config.action_max])
        task.__dict__["mpc"] = MPC(
            A,
            B,
            horizon=task.horizon,
            cost=task.cost,
            theta0=task.theta0,
            theta_names=task.theta_names,
            gamma=task.gamma,
            backend=backend,
            **bounds,
        )
    cfg = task.config
    agents = [
        AgentSpec(e, s, cfg.action_noise_std if e == "action" else cfg.parameter_noise_std)
        for e in explorers
        for s in range(seeds)
    ]
    return LockstepQLearning(
        task,
        agents,
        alpha=task.alpha,
        batch_length=task.batch_length,
        p=task.p_step,
        max_samples=task.idw_max_points,
        update=cfg.q_update,
    )


def fill_datasets(trainer, gen: torch.Generator) -> None:
    """Fill every IDW data set to M_max with random eta = (theta, s) in the IDW box."""
    t_lo, t_hi = trainer.task.theta_bounds()
    s_lo, s_hi = trainer.task.state_bounds()
    lo, hi = torch.cat([t_lo, s_lo]), torch.cat([t_hi, s_hi])
    for ds in trainer.datasets.values():
        k = ds.max_samples - ds.n_points
        eta = lo + (hi - lo) * torch.rand(k, lo.numel(), generator=gen, dtype=lo.dtype)
        ds.add(eta, 100.0 * torch.rand(k, generator=gen, dtype=lo.dtype))


def timed(fn) -> float:
    """CPU seconds of this process for fn() (its wall seconds are kept in WALL)."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    WALL.append(time.perf_counter() - t0)
    return time.process_time() - c0


WALL: list[float] = []


def fmt(s: float) -> str:
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--protocols", nargs="+", default=list(PROTOCOLS), choices=list(PROTOCOLS))
    parser.add_argument("--batches", type=int, default=2, help="measured batches per backend (after one warm-up)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    parser.add_argument(
        "--fill",
        choices=["run", "random"],
        default="run",
        help="how the IDW data sets reach M_max before the full-set batches are timed: by running "
        "(the agents' own points, as in a run; every batch up to then is timed) or random points",
    )
    parser.add_argument(
        "--no-layer",
        dest="layer",
        action="store_false",
        help="skip the native-layer baseline (slow on the 80-agent protocol)",
    )
    opts = parser.parse_args()
    if opts.threads:
        torch.set_num_threads(opts.threads)
    print(
        f"run_batch per backend, torch threads = {torch.get_num_threads()}, load average at start "
        f"{os.getloadavg()[0]:.2f} (2 cores: above 2 means other work shares them); {speed()}"
    )
    backends = ["native", "native-layer"] if opts.layer else ["native"]
    print(
        f"\n{'protocol':<8} {'agents':>6} {'backend':<12} {'batch CPU':>9} {'agent-steps/s':>13} {'batch, D full':>13} "
        f"{'extrapolated':>12} {'target':>15} {'layer/native':>12} {'wall/CPU':>8}"
    )
    for name in opts.protocols:
        env, _, _, target = PROTOCOLS[name]
        trainers = {b: build(name, b) for b in backends}
        for tr in trainers.values():
            tr.run_batch()  # warm-up: builds the programs / layers
        times = {b: [] for b in backends}
        walls = {b: [] for b in backends}
        for _ in range(opts.batches):  # interleaved batch by batch
            for b, tr in trainers.items():
                times[b].append(timed(tr.run_batch))
                walls[b].append(WALL[-1])
        full = {}
        any_tr = next(iter(trainers.values()))
        total = any_tr.task.total_batches
        n_grow = (
            math.ceil(max(ds.max_samples for ds in any_tr.datasets.values()) / (any_tr.b - any_tr.p))
            if any_tr.datasets
            else total
        )
        grown = {b: [] for b in backends}  # batches run until the data sets are full ("run")
        if n_grow < total:
            if opts.fill == "random":
                for b, tr in trainers.items():
                    fill_datasets(tr, torch.Generator().manual_seed(0))
            else:
                while any(ds.n_points < ds.max_samples for ds in any_tr.datasets.values()):
                    for b, tr in trainers.items():
                        grown[b].append(timed(tr.run_batch))
            walls_full = {b: [] for b in backends}
            for _ in range(opts.batches):  # interleaved; the median, as for the batches above
                for b, tr in trainers.items():
                    walls_full[b].append(timed(tr.run_batch))
            full = {b: statistics.median(t) for b, t in walls_full.items()}
        steady = {b: statistics.median(t) for b, t in times.items()}
        for b in backends:
            A, steps = len(trainers[b].agents), trainers[b].b
            if b in full and opts.fill == "run":  # measured up to full data sets (the warm-up as a median batch)
                done = 1 + len(times[b]) + len(grown[b])
                wall = steady[b] + sum(times[b]) + sum(grown[b]) + (total - done) * full[b]
            elif b in full:
                wall = n_grow * (steady[b] + full[b]) / 2 + (total - n_grow) * full[b]
            else:
                wall = total * steady[b]
            ratio = f"{steady['native-layer'] / steady['native']:.1f}x" if b == "native-layer" else ""
            tgt = "" if target is None else ("<= " + fmt(target) + (" ok" if wall <= target else " MISSED"))
            load = statistics.median(walls[b]) / steady[b]
            print(
                f"{name:<8} {A:>6} {b:<12} {steady[b]:>7.2f} s {A * steps / steady[b]:>13.0f} "
                f"{(f'{full[b]:.2f} s' if b in full else '-'):>13} {fmt(wall):>12} {tgt:>15} {ratio:>12} {load:>8.1f}"
            )
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}; {speed()}")


def speed() -> str:
    """The host's speed now: this shared VM's speed varies by up to 2.5x at the same load."""
    x = torch.rand(3, 4)
    us = min(timeit.repeat(lambda: x + 1, number=20000, repeat=5)) / 20000 * 1e6
    return f"a tiny torch op (x + 1, 3 x 4) takes {us:.1f} us (4.6 us in this machine's quiet hours)"


if __name__ == "__main__":
    main()
