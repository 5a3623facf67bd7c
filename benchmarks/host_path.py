"""FixedThetaMPC.solve on the host path (NumPy + Numba) against the torch path (not a test).

The cart pendulum's MPC (N = 30) at theta0, mixed V and Q rows (a third Q), with
dQ/dtheta, the trainer's call: ``at.solve(s, a, fixed, theta_gradient=True,
validate=False)``. Both paths of the same rows, interleaved round by round, one torch
thread; microseconds per call (the minimum of 5 rounds of 200 calls), and the largest
difference of the values and gradients between the paths.

Run:  python benchmarks/host_path.py      (about 1 minute on 2 cores)
"""

from __future__ import annotations

import os
import timeit

import torch

from torch_mpcrl.envs import make
from torch_mpcrl.mpc import fixed as fixed_module


def main() -> None:
    torch.set_num_threads(1)
    task = make("cartpole")
    mpc = task.mpc
    print(f"load average {os.getloadavg()[0]:.2f}; FixedThetaMPC.solve with dQ/dtheta, us per call")
    print(f"{'rows':>5} {'host':>9} {'torch':>9} {'torch/host':>10} {'max |dV|':>9} {'max |dgrad|':>11}")
    limit = fixed_module.HOST_ROWS
    try:
        for R in (3, 27, 60, 120, 240, 480):
            theta = task.theta0.expand(R, -1).clone()
            g = torch.Generator().manual_seed(0)
            s = task.initial_state(R) + 0.01 * torch.randn(R, mpc.n_state, generator=g, dtype=torch.float64)
            a = mpc(s, theta=theta).action
            fixed = torch.arange(R) >= 2 * R // 3
            at, out = {}, {}
            for host in (True, False):
                fixed_module.HOST_ROWS = 10**9 if host else 0
                at[host] = mpc.at(theta)
                out[host] = at[host].solve(s, a, fixed, theta_gradient=True, validate=False)
            us = {True: [], False: []}
            for _ in range(5):
                for host in (True, False):
                    call = lambda: at[host].solve(s, a, fixed, theta_gradient=True, validate=False)  # noqa: E731
                    us[host].append(timeit.timeit(call, number=200) / 200 * 1e6)
            h, t = min(us[True]), min(us[False])
            dv = float((out[True][0] - out[False][0]).abs().max())
            dg = float((out[True][2] - out[False][2]).abs().max())
            print(f"{R:>5} {h:>9.0f} {t:>9.0f} {t / h:>9.1f}x {dv:>9.1e} {dg:>11.1e}")
    finally:
        fixed_module.HOST_ROWS = limit


if __name__ == "__main__":
    main()
