"""torch_mpcrl against mpcrl 1.4.1 on the paper's LQR task, per agent-step of Q-learning (not a test).

The peer: mpcrl (CasADi; ``LstdQLearningAgent`` with first-order ``GradientDescent``,
update every step, no experience replay; the MPC solved by ipopt, csnlp's default, and by
OSQP through CasADi's conic interface), with a ``csnlp.wrappers.Mpc`` built from the
same data as ``torch_mpcrl.envs.make("lqr").mpc``: prediction model (A0, B0), horizon N,
gamma, the stage weight and terminal weight P of ``task.cost``, theta = [x_ref, u_ref, V0]
starting at theta0, no input bounds.

1. Same problem: V, Q, u0 = pi(s), dV/dtheta and dQ/dtheta at 20 random (s, a, theta) draws,
   max abs differences (mpcrl: ``agent.V`` / ``agent.Q`` solved with the draw's parameters,
   dQ/dtheta with the agent's own sensitivity function, dV/dtheta with
   ``csnlp.wrappers.NlpSensitivity(...).jacobian("L-p")`` on ``agent.V``; torch_mpcrl:
   ``mpc(s, theta=...)``, ``mpc.q_value`` and the envelope gradients through autograd).
2. Time per agent-step, interleaved round by round in this process:

   * mpcrl, 1 agent: ``agent.train(env, episodes=1)`` on a gymnasium env of the true LQR
     system with an episode of STEPS steps, s0 = 0, additive Gaussian action noise
     (``GreedyExploration(0.1, mode="additive")``). Per step it solves Q(s, a), V(s+)
     (which also gives the next action), evaluates dQ/dtheta and updates theta; timed: the
     whole ``train`` call / STEPS (includes the env step and mpcrl's callbacks).
   * torch_mpcrl, 1 and 15 agents: ``LockstepQLearning(task, [AgentSpec("param", seed, 0.1)
     ...], alpha=task.alpha, batch_length=task.batch_length, p=task.p_step, update="step")``;
     timed: ``run_batch()`` / (agents x batch_length). Per step it solves pi and V under
     theta_bar and V under theta_tilde at s+ and Q under theta_tilde with dQ/dtheta as one
     joint batched solve (3 rows per agent, ``MPC.at``), then the update (14) for every agent;
     plus one V call at the batch start.
     torch.set_num_threads(1), and also with torch's default thread count.

Run:  python benchmarks/vs_mpcrl.py      (about 30 s on 2 cores; needs the `bench` extra)
"""

from __future__ import annotations

import os
import statistics
import time
from importlib.metadata import version

import casadi as cs
import gymnasium as gym
import numpy as np
import torch
from csnlp import Nlp
from csnlp.wrappers import Mpc, NlpSensitivity
from mpcrl import LearnableParameter, LearnableParametersDict, LstdQLearningAgent
from mpcrl import exploration as E
from mpcrl.optim import GradientDescent

from torch_mpcrl.envs import make
from torch_mpcrl.training import AgentSpec, LockstepQLearning

DEFAULT_THREADS = torch.get_num_threads()
try:  # keep casadi's legacy numpy behaviour (what mpcrl 1.4.1 is written for) without its notice
    cs.GlobalOptions.setNumpyMode(-1)
except AttributeError:
    pass
STEPS = 200  # mpcrl steps per round (one episode)
ROUNDS = 5  # the medians of 3 moved by ~10 % from run to run on the shared machine
N_DRAWS = 20
# CasADi solvers for mpcrl's MPC: ipopt (csnlp's default NLP solver, the usual mpcrl setup) and
# OSQP through CasADi's conic interface (the fastest of qrqp, qpOASES, DAQP, OSQP and ipopt in a
# 100-step trial on this machine; the LQR MPC is a QP). fatrop is not used: as an NLP solver its
# structure detection rejects the variable order of csnlp's Mpc (all states, then all inputs:
# "gap-closing constraints must be like this: x_{k+1}-F(xk,uk)"), and through the conic
# interface it returned V and Q off by O(1) in the check below.
SOLVERS = {
    "ipopt": (
        "nlp",
        {
            "expand": True,
            "print_time": False,
            "bound_consistency": True,
            "calc_lam_x": True,
            "calc_lam_p": False,
            "ipopt": {"max_iter": 500, "sb": "yes", "print_level": 0},
        },
    ),
    "osqp": (
        "conic",
        {"print_time": False, "osqp": {"verbose": False, "eps_abs": 1e-12, "eps_rel": 1e-12, "polish": True}},
    ),
}


# ------------------------------------------------------------------------------ the mpcrl side
class LqrEnv(gym.Env):
    """The true LQR system (32)-(34) as a gymnasium env with costs (mpcrl minimises)."""

    def __init__(self, task, steps: int) -> None:
        A, B = task.true_model()
        self.A, self.B, self.steps = A, B, steps
        self.s_ref, self.a_ref = task.state_ref.numpy(), task.action_ref.numpy()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s, self.k = np.zeros(2), 0
        return self.s.copy(), {}

    def step(self, action):
        a = np.asarray(action, dtype=float).reshape(2)
        cost = 0.5 * np.sum((self.s - self.s_ref) ** 2) + 0.5 * np.sum((a - self.a_ref) ** 2)
        self.s = self.A @ self.s + self.B @ a
        self.k += 1
        return self.s.copy(), float(cost), False, self.k >= self.steps, {}


def mpcrl_agent(task, solver: str):
    """LstdQLearningAgent with the csnlp Mpc of the task's (36)."""
    A0, B0 = task.prediction_model()
    N, gamma = task.horizon, task.gamma
    cost = task.cost(task.theta0[None])
    W, P = cost.stage_weight[0].numpy(), cost.terminal_weight[0].numpy()
    nlp = Nlp[cs.SX]()
    mpc = Mpc[cs.SX](nlp, prediction_horizon=N)
    x, _ = mpc.state("x", 2)
    u, _ = mpc.action("u", 2)
    mpc.set_affine_dynamics(A0, B0)
    x_ref, u_ref, V0 = mpc.parameter("x_ref", (2, 1)), mpc.parameter("u_ref", (2, 1)), mpc.parameter("V0", (1, 1))
    J = V0
    for k in range(N):
        z = cs.vertcat(x[:, k] - x_ref, u[:, k] - u_ref)
        J += gamma**k * cs.bilin(W, z, z)
    e = x[:, N] - x_ref
    J += gamma**N * cs.bilin(P, e, e)
    mpc.minimize(J)
    kind, opts = SOLVERS[solver]
    mpc.init_solver(dict(opts), solver=solver, type=kind)
    th0 = task.theta0.numpy()
    pars = LearnableParametersDict[cs.SX](
        (
            LearnableParameter("x_ref", 2, th0[:2]),
            LearnableParameter("u_ref", 2, th0[2:4]),
            LearnableParameter("V0", 1, th0[4:]),
        )
    )
    agent = LstdQLearningAgent(
        mpc=mpc,
        update_strategy=1,
        discount_factor=gamma,
        optimizer=GradientDescent(learning_rate=task.alpha),
        learnable_parameters=pars,
        exploration=E.GreedyExploration(0.1, mode="additive", seed=0),
        record_td_errors=True,
    )
    return agent


def check_same_problem(task, agent) -> dict:
    """Max abs differences of V, Q, u0, dV/dtheta, dQ/dtheta at N_DRAWS random draws."""
    mpc = task.mpc
    gen = np.random.default_rng(0)
    theta_sym = cs.vvcat([agent.V.nlp.parameters[n] for n in ("x_ref", "u_ref", "V0")])
    dV_expr = NlpSensitivity(agent.V.nlp, theta_sym).jacobian("L-p")
    diff = {k: 0.0 for k in ("V", "Q", "u0", "dV/dtheta", "dQ/dtheta")}
    for _ in range(N_DRAWS):
        s, a = gen.uniform(-0.5, 0.7, 2), gen.uniform(-0.3, 0.3, 2)
        th = task.theta0.numpy() + gen.normal(0.0, 0.1, 5)
        pars = {"x_ref": th[:2], "u_ref": th[2:4], "V0": th[4:], "x_0": s}
        solV = agent.V(pars, None)
        solQ = agent.Q({**pars, agent.init_action_parameter: a}, None)
        if not (solV.success and solQ.success):
            raise RuntimeError(f"mpcrl solve failed: {solV.status}, {solQ.status}")
        dV = np.asarray(solV.value(dV_expr)).ravel()
        dQ = np.asarray(agent._sensitivity(solQ)).ravel()
        theta = torch.tensor(th, dtype=torch.float64, requires_grad=True)
        st, at = torch.tensor(s, dtype=torch.float64), torch.tensor(a, dtype=torch.float64)
        sol = mpc(st, theta=theta)
        (gV,) = torch.autograd.grad(sol.value, theta)
        q = mpc.q_value(st, at, theta=theta)
        (gQ,) = torch.autograd.grad(q, theta)
        for k, (x, y) in {
            "V": (float(solV.f), sol.value.item()),
            "Q": (float(solQ.f), q.item()),
            "u0": (np.asarray(solV.vals["u"][:, 0]).ravel(), sol.action.detach().numpy()),
            "dV/dtheta": (dV, gV.numpy()),
            "dQ/dtheta": (dQ, gQ.numpy()),
        }.items():
            diff[k] = max(diff[k], float(np.max(np.abs(np.asarray(x) - np.asarray(y)))))
    return diff


# ------------------------------------------------------------------------------------ timing
def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    load0 = os.getloadavg()
    torch.set_num_threads(1)
    task = make("lqr")
    agents, diffs = {}, {}
    for solver in SOLVERS:
        agents[solver] = mpcrl_agent(task, solver)
        diffs[solver] = check_same_problem(task, agents[solver])
    print(
        f"LQR task (N = {task.horizon}, gamma = {task.gamma}), mpcrl {version('mpcrl')} "
        f"(csnlp {version('csnlp')}, casadi {cs.__version__}) vs torch_mpcrl "
        f"(torch {torch.__version__}); load average at start {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} "
        f"({os.cpu_count()} cpus)"
    )
    for solver, diff in diffs.items():
        print(
            f"same problem (mpcrl with {solver}), max abs difference over {N_DRAWS} random (s, a, theta): "
            + ", ".join(f"{k} {v:.1e}" for k, v in diff.items())
        )

    env = gym.wrappers.TimeLimit(LqrEnv(task, STEPS), STEPS)
    trainers = {
        n: LockstepQLearning(
            task,
            [AgentSpec("param", seed, 0.1) for seed in range(n)],
            alpha=task.alpha,
            batch_length=task.batch_length,
            p=task.p_step,
            update="step",
        )
        for n in (1, 15)
    }
    b = task.batch_length
    # warm-up: the layers' first build and one episode each
    for agent in agents.values():
        agent.train(env, episodes=1, seed=0, raises=True)
    for tr in trainers.values():
        tr.run_batch()
    rows = [(f"mpcrl + {s}, 1 agent", s, 1, None) for s in SOLVERS] + [
        ("torch_mpcrl, 1 agent", None, 1, 1),
        ("torch_mpcrl, 15 agents", None, 15, 1),
        ("torch_mpcrl, 1 agent", None, 1, DEFAULT_THREADS),
        ("torch_mpcrl, 15 agents", None, 15, DEFAULT_THREADS),
    ]
    times: dict[int, list[float]] = {i: [] for i in range(len(rows))}
    for r in range(ROUNDS):
        for i, (_, solver, n, threads) in enumerate(rows):
            if solver is not None:
                times[i].append(timed(lambda: agents[solver].train(env, episodes=1, seed=r + 1, raises=True)) / STEPS)
            else:
                torch.set_num_threads(threads)
                times[i].append(timed(trainers[n].run_batch) / (n * b))
                torch.set_num_threads(1)
    ms = {i: 1e3 * statistics.median(v) for i, v in times.items()}
    peers = list(SOLVERS)
    print(
        f"\nms per agent-step (median of {ROUNDS} rounds, interleaved; mpcrl: {STEPS}-step episodes, "
        f"torch_mpcrl: batches of {b} steps); ratio = mpcrl's ms / the row's ms"
    )
    print(
        f"{'':<24} {'threads':>7} {'ms/agent-step':>13} {'agent-steps/s':>13} "
        + " ".join(f"{'vs ' + s:>10}" for s in peers)
    )
    for i, (label, _, _, threads) in enumerate(rows):
        print(
            f"{label:<24} {'-' if threads is None else threads:>7} {ms[i]:>13.3f} {1e3 / ms[i]:>13.0f} "
            + " ".join(f"{ms[j] / ms[i]:>9.2f}x" for j in range(len(peers)))
        )
    load1 = os.getloadavg()
    print(
        f"load average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; torch default threads = {DEFAULT_THREADS}"
    )


if __name__ == "__main__":
    main()
