"""The nonlinear cart-pendulum MPC: torch_mpcrl's NonlinearMPC (SQP) against mpcrl 1.4.1 / CasADi + IPOPT (not a test).

The same NLP on both sides: ``make("cartpole", prediction="nonlinear")`` (N = 30, RK4 of (37) with
dt = 0.1, the paper's cost (40a)-(41) with M(theta) = L L' + eps I, theta = [V0, L (15), theta_c],
|u| <= 7). The peer: a ``csnlp.wrappers.Mpc`` with the same RK4 model and cost, in an mpcrl
``LstdQLearningAgent`` whose ``Q`` solves Q(s, a) (u_0 = a) by IPOPT (csnlp's default NLP solver,
``expand=True``, tol 1e-10 and bound_relax_factor 0 for agreement) and whose sensitivity gives
dQ/dtheta, row by row. torch_mpcrl: ``mpc.q_value(s, a, theta=rows)`` and ``autograd.grad`` of its sum
(dQ/dtheta of every row, envelope theorem), batched.

Timed, interleaved round by round in one process, one thread: Q + dQ/dtheta for B rows (B = 1 and
27), states s0 + N(0, 0.05^2) near the upright equilibrium, actions U(-2, 2), theta = theta0;
per row = the call's time / B. torch_mpcrl twice: warm (each call starts from the shifted last
solution of the same batch size; here the states are the same each round, so the shifted solution is
a good but not an exact start: closed loop, where the state moves along the prediction, fits the shift
better) and cold (``warm_start=False``: x_k = s, u_k = 0 clipped). IPOPT starts from csnlp's guess.

Run:  python benchmarks/nmpc_cartpole.py      (a few minutes on 2 cores; needs the `bench` extra)
"""

from __future__ import annotations

import os
import statistics
import time

import casadi as cs
import numpy as np
import torch
from csnlp import Nlp
from csnlp.wrappers import Mpc
from mpcrl import LearnableParameter, LearnableParametersDict, LstdQLearningAgent
from mpcrl.optim import GradientDescent

from torch_mpcrl.envs import make

try:  # casadi's legacy numpy behaviour (what mpcrl 1.4.1 is written for)
    cs.GlobalOptions.setNumpyMode(-1)
except AttributeError:
    pass
ROUNDS = 3
BATCHES = (1, 27)


def casadi_rk4(task):
    """The RK4 step of (37) over dt as a CasADi Function (x (4), u (1)) -> x+."""
    cfg = task.config
    a = cfg.cart_mass + cfg.pole_mass
    b = 0.5 * cfg.pole_mass * cfg.pole_length
    d = cfg.pole_mass * cfg.pole_length**2 / 3.0
    g, h = cfg.gravity, cfg.dt
    x, u = cs.SX.sym("x", 4), cs.SX.sym("u", 1)

    def ode(y):
        c, s = cs.cos(y[2]), cs.sin(y[2])
        bc = b * c
        det = a * d - bc * bc
        r1 = b * y[3] * y[3] * s + u
        r2 = b * g * s
        return cs.vertcat(y[1], (d * r1 - bc * r2) / det, y[3], (a * r2 - bc * r1) / det)

    k1 = ode(x)
    k2 = ode(x + 0.5 * h * k1)
    k3 = ode(x + 0.5 * h * k2)
    k4 = ode(x + h * k3)
    return cs.Function("F", [x, u], [x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)])


def mpcrl_agent(task):
    """LstdQLearningAgent around the csnlp Mpc of the same NLP."""
    N, gamma, eps = task.horizon, task.gamma, task.config.m_eps
    P = task.terminal_weight()
    nlp = Nlp[cs.SX]()
    mpc = Mpc[cs.SX](nlp, prediction_horizon=N)
    x, _ = mpc.state("x", 4)
    u, _ = mpc.action("u", 1, lb=-task.config.action_max, ub=task.config.action_max)
    mpc.set_nonlinear_dynamics(casadi_rk4(task))
    V0, Lv, tc = mpc.parameter("V0", (1, 1)), mpc.parameter("L", (15, 1)), mpc.parameter("theta_c", (1, 1))
    rows, cols = np.tril_indices(5)
    L = cs.SX.zeros(5, 5)
    for i, (r, c) in enumerate(zip(rows, cols)):
        L[r, c] = Lv[i]
    M = L @ L.T + eps * cs.SX.eye(5)
    ref = cs.vertcat(tc, 0, 0, 0)
    J = V0
    for k in range(N):
        z = cs.vertcat(x[:, k] - ref, u[:, k])
        J += gamma**k * cs.bilin(M, z, z)
    e = x[:, N] - ref
    J += gamma**N * cs.bilin(P, e, e)
    mpc.minimize(J)
    opts = {"expand": True, "print_time": False, "bound_consistency": True, "calc_lam_x": True,
            "calc_lam_p": False, "ipopt": {"max_iter": 500, "sb": "yes", "print_level": 0, "tol": 1e-10,
                                           "bound_relax_factor": 0.0}}  # fmt: skip
    mpc.init_solver(opts, solver="ipopt")
    th0 = task.theta0.numpy()
    pars = LearnableParametersDict[cs.SX](
        (LearnableParameter("V0", 1, th0[:1]), LearnableParameter("L", 15, th0[1:16]),
         LearnableParameter("theta_c", 1, th0[16:]))
    )  # fmt: skip
    return LstdQLearningAgent(mpc=mpc, update_strategy=1, discount_factor=gamma,
                              optimizer=GradientDescent(learning_rate=0.0), learnable_parameters=pars)  # fmt: skip


def mpcrl_rows(agent, th, S, A):
    """Q and dQ/dtheta of each row by mpcrl (IPOPT, row by row)."""
    pars = {"V0": th[:1], "L": th[1:16], "theta_c": th[16:]}
    qs, gs = [], []
    for s, a in zip(S, A):
        sol = agent.Q({**pars, "x_0": s, agent.init_action_parameter: a}, None)
        if not sol.success:
            raise RuntimeError(f"IPOPT failed: {sol.status}")
        qs.append(float(sol.f))
        gs.append(np.asarray(agent._sensitivity(sol)).ravel())
    return np.array(qs), np.stack(gs)


def torch_rows(mpc, th, S, A):
    theta = torch.as_tensor(th).expand(S.shape[0], -1).clone().requires_grad_(True)
    q = mpc.q_value(torch.as_tensor(S), torch.as_tensor(A), theta=theta)
    (g,) = torch.autograd.grad(q.sum(), theta)
    return q.detach().numpy(), g.numpy()


def main() -> None:
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    task = make("cartpole", prediction="nonlinear")
    warm = task.mpc
    cold = make("cartpole", prediction="nonlinear").mpc
    cold.warm_start = False
    agent = mpcrl_agent(task)
    gen = np.random.default_rng(0)
    th = task.theta0.numpy()
    data = {B: (task.initial_state(1).numpy() + 0.05 * gen.standard_normal((B, 4)), gen.uniform(-2, 2, (B, 1)))
            for B in BATCHES}  # fmt: skip
    S, A = data[27]
    q_ref, g_ref = mpcrl_rows(agent, th, S, A)
    q, g = torch_rows(warm, th, S, A)
    print(f"same NLP, 27 rows: max |Q diff| {np.abs(q - q_ref).max():.2e} (|Q| <= {np.abs(q_ref).max():.1f}), "
          f"max |dQ/dtheta diff| {np.abs(g - g_ref).max():.2e} (|dQ/dtheta| <= {np.abs(g_ref).max():.1f})")  # fmt: skip
    times: dict[tuple[str, int], list[float]] = {}
    for _ in range(ROUNDS):
        for B in BATCHES:
            S, A = data[B]
            calls = {"mpcrl": lambda: mpcrl_rows(agent, th, S, A), "warm": lambda: torch_rows(warm, th, S, A),
                     "cold": lambda: torch_rows(cold, th, S, A)}  # fmt: skip
            for name, fn in calls.items():
                t0 = time.perf_counter()
                fn()
                times.setdefault((name, B), []).append((time.perf_counter() - t0) / B * 1e3)
    load1 = os.getloadavg()
    print(f"load average before {load0[0]:.2f}, after {load1[0]:.2f} (2 cores); torch threads 1; {ROUNDS} rounds")
    print("| B | mpcrl + IPOPT ms/row | torch_mpcrl warm ms/row | ratio | torch_mpcrl cold ms/row | ratio |")
    print("|---:|---:|---:|---:|---:|---:|")
    for B in BATCHES:
        m, w, c = (statistics.median(times[(k, B)]) for k in ("mpcrl", "warm", "cold"))
        print(f"| {B} | {m:.1f} | {w:.1f} | {m / w:.2f}x | {c:.1f} | {m / c:.2f}x |")
    print(f"SQP iterations (warm MPC, all calls): {warm.solver_stats}; cold: {cold.solver_stats}")


if __name__ == "__main__":
    main()
