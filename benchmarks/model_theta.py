"""Cost of theta in the model: the stage-wise core (backend "ocp") against the structured path (not a test).

The LQR task's MPC with the cost-only theta (p = 5, the structured native path) and
with theta holding the model too (``make("lqr", learn_model=True)``, p = 15, backend
"ocp", its default), at the same states and the same nominal parameters: Q_theta(s, a)
with dQ/dtheta, per row, at batch sizes 1 and 45, interleaved call by call. Both
give the same values (the model entries of theta are the nominal ones), checked.
The process's CPU time is reported with the load average.

Run:  python benchmarks/model_theta.py
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from torch_mpcrl.envs import make  # noqa: E402


def q_and_grad(mpc, s, a, theta):
    th = theta.clone().requires_grad_(True)
    q = mpc.q_value(s, a, th)
    (g,) = torch.autograd.grad(q.sum(), th)
    return q.detach(), g


def main() -> None:
    torch.set_num_threads(1)
    cost_only, with_model = make("lqr").mpc, make("lqr", learn_model=True).mpc
    gen = torch.Generator().manual_seed(0)
    print(f"load average at start {os.getloadavg()[0]:.2f} (2 cores)")
    print(f"{'rows':>5} {'cost-only theta (structured)':>30} {'theta with the model (ocp)':>31} {'ratio':>7}")
    for B in (1, 45):
        s = 0.3 * torch.randn(B, 2, generator=gen, dtype=torch.float64)
        a = 0.1 * torch.randn(B, 2, generator=gen, dtype=torch.float64)
        th5 = cost_only.theta.detach().expand(B, -1).clone()
        th15 = with_model.theta.detach().expand(B, -1).clone()
        q5, _ = q_and_grad(cost_only, s, a, th5)
        q15, _ = q_and_grad(with_model, s, a, th15)
        assert torch.allclose(q5, q15, rtol=1e-9, atol=1e-12), (q5, q15)
        times = {"cost": [], "model": []}
        for _ in range(30):  # interleaved
            for key, mpc, th in (("cost", cost_only, th5), ("model", with_model, th15)):
                t0 = time.process_time()
                q_and_grad(mpc, s, a, th)
                times[key].append(1e3 * (time.process_time() - t0) / B)
        c, m = statistics.median(times["cost"]), statistics.median(times["model"])
        print(f"{B:>5} {c:>25.3f} ms/row {m:>26.3f} ms/row {m / c:>6.1f}x")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
