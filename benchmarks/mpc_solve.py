"""Benchmark of one cartpole MPC solve (N = 30) with dQ/dtheta (not a test).

Milliseconds per problem of "Q_theta(s, a) + dQ/dtheta" at batch sizes 1, 27, 64 for

  (a) native:  ``MPC(backend="native")`` (task.mpc), envelope gradient
               ``q = mpc.q_value(s, a, theta=rows); torch.autograd.grad(q.sum(), rows)``;
  (b) diffcp:  ``MPC(backend="diffcp")`` (cvxpylayers' default backend, Clarabel inside
               diffcp), the same envelope gradient (forward solve only);
  (c) naive:   a plain ``CvxpyLayer`` of the same Q problem (stage cost
               ``cp.sum_squares(F @ z_k)``, F = chol(W)^T, linear terms and u_0 = a as
               parameters) with default solver_args (diffcp's SCS, backward mode="lsqr"):
               the objective is evaluated in torch from the returned x, u and
               backpropagated to theta through the layer.

All three run side by side in this process, interleaved round by round, so a
disturbance from other processes hits them alike; the median of each is reported,
with the largest relative differences of values and gradients against (a).
States are from the cart pendulum's operating range (z in [-1.5, 1], |z_dot| <= 0.5,
|phi| <= 0.05, |phi_dot| <= 0.3), every 5th row "falling" (|phi| in [0.11, 0.15],
phi_dot in [0.45, 0.6] in the same direction, the bound |u| <= 7 active); actions
are the native policy's, perturbed by N(0, 0.3^2) and clipped to [-7, 7]; theta rows
are theta0 + N(0, 0.02^2) with theta_c ~ U(0, 0.5). Candidate rows from which the
pendulum cannot be caught (no solver returns a solution) are redrawn and counted.

Then, for the native backend at B = 27: how many rows need interior-point
iterations (rows with no active bound are solved in closed form) and the time of
near-upright-only and falling-only batches; (a) at 1 torch thread vs torch's
default, interleaved; and (c) with Clarabel inside diffcp, lsqr and dense backward,
to tell the lsqr error from SCS's accuracy.

Run:  python benchmarks/mpc_solve.py [--threads N]     (about 1 minute on 2 cores)
"""

from __future__ import annotations

import argparse
import statistics
import time

import cvxpy as cp
import numpy as np
import torch
from cvxpylayers.torch import CvxpyLayer

from torch_mpcrl.envs import make
from torch_mpcrl.mpc import MPC, MPCSolveError
from torch_mpcrl.mpc.layer import cvxpy_layer

BATCHES = (1, 27, 64)
ROUNDS, CALLS_A, ROUNDS_C = 9, 3, 4  # per round: CALLS_A calls of (a), one of (b), one of (c) in the first ROUNDS_C
U_MAX = 7.0
DEFAULT_THREADS = torch.get_num_threads()  # torch's default, before --threads
REJECTED = {False: [0, 0], True: [0, 0]}  # upright / falling candidate rows: [rejected, drawn]


def solvable(fn, n: int) -> torch.Tensor:
    """Indices of the rows 0..n-1 for which ``fn(rows)`` solves (failing rows dropped one call at a time)."""
    rows = torch.arange(n)
    while rows.numel():
        try:
            with torch.no_grad():
                fn(rows)
            return rows
        except MPCSolveError as err:
            bad = set(err.rows)
            rows = rows[[i for i in range(rows.numel()) if i not in bad]]
    return rows


def draw(task, mpc, n: int, falling: bool, gen: torch.Generator):
    """n (state, action, theta) rows, all of whose V and Q problems the native solver solves.

    Rejected candidates are (s, a) from which the pendulum cannot be caught with |u| <= 7:
    their predicted trajectories grow like 1.94^k and no solver returns a solution.
    """
    f64, m = dict(dtype=torch.float64), 4 * n + 8
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(m, generator=gen, **f64)  # noqa: E731
    s = torch.stack([u(-1.5, 1.0), u(-0.5, 0.5), u(-0.05, 0.05), u(-0.3, 0.3)], 1)
    if falling:
        sign = torch.where(torch.rand(m, generator=gen) < 0.5, -1.0, 1.0).double()
        s[:, 2], s[:, 3] = sign * u(0.11, 0.15), sign * u(0.45, 0.6)
    theta = task.theta0 + 0.02 * torch.randn(m, task.theta0.numel(), generator=gen, **f64)
    theta[:, -1] = u(0.0, 0.5)
    ok = solvable(lambda r: mpc.policy(s[r], theta=theta[r]), m)
    s, theta = s[ok], theta[ok]
    with torch.no_grad():
        a = mpc.policy(s, theta=theta)
    a = (a + 0.3 * torch.randn(a.shape, generator=gen, **f64)).clamp(-U_MAX, U_MAX)
    ok = solvable(lambda r: mpc.q_value(s[r], a[r], theta=theta[r]), s.shape[0])
    REJECTED[falling][0] += m - ok.numel()
    REJECTED[falling][1] += m
    if ok.numel() < n:
        raise RuntimeError(f"only {ok.numel()} of {m} candidate rows solvable; wanted {n}")
    return s[ok[:n]], a[ok[:n]], theta[ok[:n]]


def make_batch(task, mpc, B: int, gen: torch.Generator, falling_every: int | None = 5):
    """B realistic rows, every ``falling_every``-th falling (1: all falling, None: none)."""
    fall = (
        torch.zeros(B, dtype=torch.bool)
        if falling_every is None
        else (torch.arange(B) % falling_every == falling_every - 1)
    )
    out = [torch.empty(B, k, dtype=torch.float64) for k in (4, 1, task.theta0.numel())]
    for flag in (False, True):
        if k := int((fall == flag).sum()):
            for o, t in zip(out, draw(task, mpc, k, flag, gen)):
                o[fall == flag] = t
    return tuple(out)


def envelope(mpc: MPC, s, a, theta):
    """(a) and (b): Q value and its envelope gradient dQ/dtheta, per row."""
    rows = theta.clone().requires_grad_(True)
    q = mpc.q_value(s, a, theta=rows)
    (grad,) = torch.autograd.grad(q.sum(), rows)
    return q.detach(), grad


def naive_layer(task, solver_args: dict | None = None) -> CvxpyLayer:
    """(c): the Q problem as a user would write it for cvxpylayers' default backend."""
    A, Bm = task.prediction_model()
    N, g, n = task.horizon, task.gamma, A.shape[0]
    x, u = cp.Variable((N + 1, n)), cp.Variable((N, 1))
    F, w_lin, p_lin = cp.Parameter((n + 1, n + 1)), cp.Parameter(n + 1), cp.Parameter(n)
    s, a = cp.Parameter(n), cp.Parameter(1)
    P_factor = np.linalg.cholesky(task.terminal_weight()).T  # P is fixed in this task
    obj, cons = 0, [x[0] == s, u[0] == a, u <= U_MAX, u >= -U_MAX]
    for k in range(N):
        z = cp.hstack([x[k], u[k]])
        obj += g**k * (cp.sum_squares(F @ z) + w_lin @ z)
        cons.append(x[k + 1] == A @ x[k] + Bm @ u[k])
    obj += g**N * (cp.sum_squares(P_factor @ x[N]) + p_lin @ x[N])
    return CvxpyLayer(cp.Problem(cp.Minimize(obj), cons), [F, w_lin, p_lin, s, a], [x, u], solver_args=solver_args)


def naive(layer: CvxpyLayer, task, s, a, theta):
    """(c): Q from the layer's x, u in torch; dQ/dtheta through the layer's backward."""
    N = task.horizon
    rows = theta.clone().requires_grad_(True)
    W, z_ref, P, x_ref, V0 = task.cost(rows)
    w_lin = -2.0 * torch.einsum("bij,bj->bi", W, z_ref)
    p_lin = -2.0 * torch.einsum("bij,bj->bi", P, x_ref)
    x, u = layer(torch.linalg.cholesky(W).mT, w_lin, p_lin, s, a)
    disc = task.gamma ** torch.arange(N + 1, dtype=torch.float64)
    z = torch.cat([x[:, :N], u], 2) - z_ref[:, None]
    e_N = x[:, N] - x_ref
    q = V0 + torch.einsum("bki,bij,bkj->bk", z, W, z) @ disc[:N] + disc[N] * torch.einsum("bi,bij,bj->b", e_N, P, e_N)
    (grad,) = torch.autograd.grad(q.sum(), rows)
    return q.detach(), grad


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def rel(x, ref):
    """Per-row relative difference (values: |x - ref| / |ref|; gradients: 2-norm ratio)."""
    if x.dim() == 1:
        return (x - ref).abs() / ref.abs().clamp(min=1e-12)
    return (x - ref).norm(dim=1) / ref.norm(dim=1).clamp(min=1e-12)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    if threads := parser.parse_args().threads:
        torch.set_num_threads(threads)
    task = make("cartpole")
    mpc_a = task.mpc
    A, Bm = task.prediction_model()
    mpc_b = MPC(
        A,
        Bm,
        horizon=task.horizon,
        cost=task.cost,
        theta0=task.theta0,
        gamma=task.gamma,
        u_min=[-U_MAX],
        u_max=[U_MAX],
        backend="diffcp",
    )
    layer_c = naive_layer(task)
    gen = torch.Generator().manual_seed(0)
    print(
        f"cartpole MPC, N = {task.horizon}, float64, torch threads = {torch.get_num_threads()}; "
        f"'Q + dQ/dtheta', ms per problem (median; (a) {ROUNDS * CALLS_A}, (b) {ROUNDS}, (c) {ROUNDS_C} calls)"
    )
    print("(a) native + envelope   (b) diffcp/Clarabel + envelope   (c) plain CvxpyLayer, SCS, lsqr backward")
    print(
        f"{'B':>3} {'(a) ms':>8} {'(b) ms':>8} {'(c) ms':>8} {'(b)/(a)':>8} {'(c)/(a)':>8} "
        f"{'val a-b':>9} {'grad a-b':>9} {'val a-c':>9} {'grad a-c med/max':>17}"
    )
    for B in BATCHES:
        s, a, th = make_batch(task, mpc_a, B, gen)
        (qa, ga), (qb, gb), (qc, gc) = (
            envelope(mpc_a, s, a, th),
            envelope(mpc_b, s, a, th),
            naive(layer_c, task, s, a, th),
        )  # warm-up and accuracy
        t = {"a": [], "b": [], "c": []}
        for r in range(ROUNDS):
            t["a"] += [timed(lambda: envelope(mpc_a, s, a, th)) for _ in range(CALLS_A)]
            t["b"].append(timed(lambda: envelope(mpc_b, s, a, th)))
            if r < ROUNDS_C:
                t["c"].append(timed(lambda: naive(layer_c, task, s, a, th)))
        ms = {k: 1e3 * statistics.median(v) / B for k, v in t.items()}
        gerr = rel(gc, ga)
        print(
            f"{B:>3} {ms['a']:>8.3f} {ms['b']:>8.3f} {ms['c']:>8.3f} {ms['b'] / ms['a']:>8.1f} "
            f"{ms['c'] / ms['a']:>8.1f} {rel(qb, qa).max():>9.1e} {rel(gb, ga).max():>9.1e} "
            f"{rel(qc, qa).max():>9.1e} {f'{gerr.median():.1%} / {gerr.max():.1%}':>17}",
            flush=True,
        )
    print("val/grad columns: max over rows of the relative difference (gradients: |g - g_a| / |g_a|, 2-norm per row)")
    print(
        "candidate rows rejected because no native solution exists (pendulum not recoverable with |u| <= 7): "
        + ", ".join(f"{k} {REJECTED[f][0]}/{REJECTED[f][1]}" for k, f in (("upright", False), ("falling", True)))
    )

    # where the native solver spends its time: closed form vs interior point
    print("\nnative backend at B = 27: rows that need interior-point iterations (an input bound active at k >= 1)")
    solver = cvxpy_layer(mpc_a, True)[0].ctx.solver
    for label, every in (("mixed (every 5th falling)", 5), ("near-upright only", None), ("falling only", 1)):
        s, a, th = make_batch(task, mpc_a, 27, gen, every)
        with torch.no_grad():
            sol = mpc_a(s, a, theta=th)
        n_ip = int((sol.inputs[:, 1:].abs() >= U_MAX - 1e-7).any(dim=(1, 2)).sum())
        envelope(mpc_a, s, a, th)
        iters = solver.last_iterations
        ms = 1e3 * statistics.median(timed(lambda: envelope(mpc_a, s, a, th)) for _ in range(15)) / 27
        print(f"  {label:<26} {n_ip:>2}/27 rows, {iters:>2} IP iterations, {ms:.3f} ms/problem")

    # torch's intra-op threads: the kernels are tiny, and a thread that another process delays
    # stalls every op; train.py runs with torch's default
    default, threads = DEFAULT_THREADS, torch.get_num_threads()
    print(f"\nnative backend (a), ms per problem at torch threads = 1 vs {default} (interleaved, median of 15 each)")
    for B in (27, 64) if default > 1 else ():
        s, a, th = make_batch(task, mpc_a, B, gen)
        t = {1: [], default: []}
        for _ in range(15):
            for n in t:
                torch.set_num_threads(n)
                t[n].append(timed(lambda: envelope(mpc_a, s, a, th)))
        torch.set_num_threads(threads)
        ms = {n: 1e3 * statistics.median(v) / B for n, v in t.items()}
        print(
            f"  B = {B:>2}: {ms[1]:.3f} ms (1 thread), {ms[default]:.3f} ms ({default} threads), "
            f"ratio {ms[default] / ms[1]:.1f}"
        )

    # is the error of (c) the lsqr backward or SCS's accuracy? same layer with Clarabel inside diffcp
    s, a, th = make_batch(task, mpc_a, 27, gen)
    qa, ga = envelope(mpc_a, s, a, th)
    qc, gc = naive(naive_layer(task, {"solve_method": "Clarabel"}), task, s, a, th)
    qd, gd = naive(naive_layer(task, {"solve_method": "Clarabel", "mode": "dense"}), task, s, a, th)
    for label, q, g in (("Clarabel, lsqr", qc, gc), ("Clarabel, dense", qd, gd)):
        e = rel(g, ga)
        print(
            f"(c) with {label:<16} B = 27: val a-c {rel(q, qa).max():.1e}, grad a-c median {e.median():.1%}, "
            f"max {e.max():.1%}"
        )


if __name__ == "__main__":
    main()
