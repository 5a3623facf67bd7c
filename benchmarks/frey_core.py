"""The bounded LQR of Frey et al. Table 1 on torch_mpcrl's stage-wise core (backend "ocp"), timed (not a test).

Frey et al., "Differentiable Nonlinear MPC" (arXiv 2505.01353), public code FreyJo/differentiable_nmpc,
``benchmark_diff_mpc``: batch 128, N = 20, nx = 8, nu = 4,

    min sum_{k<N} z_k' H z_k + x_N' H[:8, :8] x_N,  z_k = [x_k; u_k]
    s.t. x_{k+1} = A x_k + B u_k + b,  x_0 = s,  |u_k| <= umax,

theta = (A, B, b, H), 248 parameters shared by the batch (A and B column-major, b, H column-major, acados'
``p_global`` order), through the public API: ``MPC(..., cost=, model=)``. Draws: ``np.random.seed(seed)``,
then A = I + 0.2 randn(8, 8), B = randn(8, 4), b = randn(8), H = I(12), then the 128 states
s = randn(128, 8) (the order of the paper's ``test_linear_mpc.py``; its ``main_experiment`` loads states
from a file the repository does not publish). :func:`frey_problem` is the builder that ``benchmarks/frey.py``
reuses.

Run: ``PYTHONPATH=. python benchmarks/frey_core.py [--repeats 5]``. It times, interleaved round by round
on one thread, the nominal solve (``mpc.policy`` under no_grad) and the solve + backward of sum(u_0)
w.r.t. the 248 parameters for backend "ocp" (the new core) and backend "sparse" (the per-row QR path),
at umax 1e4 and 1, and prints the median ms, the load (``os.getloadavg``), whether every row solved,
and the largest difference of u_0 and of the adjoint between the two backends (H's (i, j) and (j, i)
entries averaged: only their sum is defined).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from torch_mpcrl import MPC, LinearModel, MPCSolveError, QuadraticCost

NX, NU, N, BATCH = 8, 4, 20, 128
NZ = NX + NU
DT = torch.float64


def _split(theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(A, B, b, H) of theta rows (R, 248), the matrices column-major as in acados' p_global."""
    R = theta.shape[0]
    i = 0
    A = theta[:, i : i + NX * NX].reshape(R, NX, NX).mT
    i += NX * NX
    B = theta[:, i : i + NX * NU].reshape(R, NU, NX).mT
    i += NX * NU
    b = theta[:, i : i + NX]
    i += NX
    H = theta[:, i : i + NZ * NZ].reshape(R, NZ, NZ).mT
    return A, B, b, H


def frey_problem(umax: float, seed: int = 42, backend: str | None = None) -> tuple[MPC, torch.Tensor]:
    """The Frey Table 1 MPC (theta = its 248 parameters) and its 128 initial states (128, 8)."""
    rng = np.random.RandomState(seed)
    A = np.eye(NX) + 0.2 * rng.randn(NX, NX)
    B = rng.randn(NX, NU)
    b = rng.randn(NX)
    states = torch.as_tensor(rng.randn(BATCH, NX), dtype=DT)
    H = np.eye(NZ)
    theta0 = np.concatenate([A.flatten("F"), B.flatten("F"), b, H.flatten("F")])

    def cost(theta: torch.Tensor) -> QuadraticCost:
        H = _split(theta)[3]
        R = theta.shape[0]
        return QuadraticCost(H, theta.new_zeros(R, NZ), H[:, :NX, :NX], theta.new_zeros(R, NX), theta.new_zeros(R))

    def model(theta: torch.Tensor) -> LinearModel:
        A, B, b, _ = _split(theta)
        return LinearModel(A, B, b)

    mpc = MPC(
        A,
        B,
        horizon=N,
        cost=cost,
        theta0=theta0,
        c=b,
        u_min=np.full(NU, -umax),
        u_max=np.full(NU, umax),
        model=model,
        backend=backend,  # type: ignore[arg-type]
    )
    return mpc, states


def _run(mpc: MPC, states: torch.Tensor, adjoint: bool) -> tuple[float, np.ndarray, np.ndarray | None, str]:
    th = mpc.theta.detach().clone().requires_grad_(adjoint)
    t0 = time.perf_counter()
    try:
        if adjoint:
            u0 = mpc.policy(states, th)
            (g,) = torch.autograd.grad(u0.sum(), th)
            out = (u0.detach().numpy(), g.numpy())
        else:
            with torch.no_grad():
                out = (mpc.policy(states, th).numpy(), None)
    except MPCSolveError as e:
        return time.perf_counter() - t0, np.full((BATCH, NU), np.nan), None, f"fails rows {e.rows}"
    return time.perf_counter() - t0, out[0], out[1], "all rows solved"


def _sym(g: np.ndarray) -> np.ndarray:
    """The adjoint with H's (i, j) and (j, i) entries averaged: only their sum is defined, since
    z'Hz depends on H + H' (backend "ocp" splits it evenly, "sparse" does not)."""
    g = g.copy()
    H = g[NX * NX + NX * NU + NX :].reshape(NZ, NZ)
    g[NX * NX + NX * NU + NX :] = (0.5 * (H + H.T)).reshape(-1)
    return g


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--backends", default="ocp,sparse")
    args = parser.parse_args()
    torch.set_num_threads(1)
    backends = args.backends.split(",")
    for umax in (1e4, 1.0):
        mpcs = {be: frey_problem(umax, backend=be) for be in backends}
        times: dict[tuple[str, bool], list[float]] = {(be, a): [] for be in backends for a in (False, True)}
        last: dict[tuple[str, bool], tuple[np.ndarray, np.ndarray | None, str]] = {}
        for rep in range(args.repeats + 1):  # round 0 is the untimed warm-up
            for adjoint in (False, True):
                for be in backends:
                    mpc, states = mpcs[be]
                    dt, u0, g, status = _run(mpc, states, adjoint)
                    if rep:
                        times[(be, adjoint)].append(dt)
                    last[(be, adjoint)] = (u0, g, status)
        load = os.getloadavg()
        print(f"umax {umax:g} (load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {args.repeats} repeats, median)")
        for be in backends:
            nominal = 1e3 * float(np.median(times[(be, False)]))
            adj = 1e3 * float(np.median(times[(be, True)]))
            print(f"  backend {be:7s}: nominal {nominal:8.1f} ms, solve + adjoint {adj:8.1f} ms, {last[(be, True)][2]}")
        if len(backends) == 2:
            (u1, g1, _), (u2, g2, _) = last[(backends[0], True)], last[(backends[1], True)]
            du = float(np.abs(u1 - u2).max())
            dg = float(np.abs(_sym(g1) - _sym(g2)).max()) if g1 is not None and g2 is not None else float("nan")
            print(f"  max |u0 difference| {du:.2e}, max |adjoint difference| {dg:.2e} (H's entries symmetrised)")


if __name__ == "__main__":
    main()
