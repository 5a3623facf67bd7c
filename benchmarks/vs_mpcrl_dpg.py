"""torch_mpcrl's LSTD-DPG against mpcrl 1.4.1's ``LstdDpgAgent`` on the paper's LQR task (not a test).

The peer: mpcrl's ``LstdDpgAgent`` with the csnlp MPC of ``benchmarks/vs_mpcrl.py`` (the same
data as ``torch_mpcrl.envs.make("lqr").mpc``: model (A0, B0), horizon N, gamma, stage and
terminal weights, theta = [x_ref, u_ref, V0] from theta0, no input bounds; ipopt),
its default value features (monomials of degree <= 2), ridge 1e-6, one rollout per
update (``rollout_length = -1`` over episodes of b steps, no replay) and first-order
``GradientDescent(learning_rate=alpha / b)`` (mpcrl's ``dJdtheta`` is the rollout's sum,
torch_mpcrl's the mean). The env is the true LQR system, continuing across episodes
(``reset`` keeps the state after the first), s0 = 0.

1. Agreement: the same additive Gaussian action noise (one agent's normals, drawn from
   the torch_mpcrl agent's generator) fed into mpcrl through :class:`FedNoise`; theta
   after each of UPDATES updates, max abs difference.
2. Time per agent-step, interleaved round by round: mpcrl ``agent.train(env, episodes=1)``
   / b (one MPC solve a step, the sensitivities and LSTD solves at the rollout's end);
   torch_mpcrl ``LockstepDPG.run_batch()`` / (agents x b), 1 agent and 15 in lockstep
   (the action explorer), torch.set_num_threads(1).

Run:  python benchmarks/vs_mpcrl_dpg.py      (about a minute on 2 cores; needs the `bench` extra)
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from importlib.metadata import version
from pathlib import Path

import casadi as cs
import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from csnlp import Nlp
from csnlp.wrappers import Mpc
from mpcrl import LearnableParameter, LearnableParametersDict, LstdDpgAgent
from mpcrl import exploration as E
from mpcrl.optim import GradientDescent

from torch_mpcrl.envs import make
from torch_mpcrl.explore import gaussian_steps
from torch_mpcrl.training import AgentSpec, LockstepDPG
from torch_mpcrl.training.agents import agent_seed

try:  # casadi's legacy numpy behaviour, what mpcrl 1.4.1 is written for
    cs.GlobalOptions.setNumpyMode(-1)
except AttributeError:
    pass
ROUNDS = 7
UPDATES = 5
IPOPT = {
    "expand": True,
    "print_time": False,
    "bound_consistency": True,
    "calc_lam_x": True,
    "calc_lam_p": False,
    "ipopt": {"max_iter": 500, "sb": "yes", "print_level": 0, "tol": 1e-12},
}


class ContinuingLqrEnv(gym.Env):
    """The true LQR system with costs; an episode is one rollout of ``steps`` steps, and the state carries
    over from one episode to the next (the task is continuing), starting at s0 = 0."""

    def __init__(self, task, steps: int) -> None:
        A, B = task.true_model()
        self.A, self.B, self.steps = np.asarray(A), np.asarray(B), steps
        self.s_ref, self.a_ref = task.state_ref.numpy(), task.action_ref.numpy()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.s = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return self.s.copy(), {}

    def step(self, action):
        a = np.asarray(action, dtype=float).reshape(2)
        cost = 0.5 * np.sum((self.s - self.s_ref) ** 2) + 0.5 * np.sum((a - self.a_ref) ** 2)
        self.s = self.A @ self.s + self.B @ a
        self.k += 1
        return self.s.copy(), float(cost), False, self.k >= self.steps, {}


class FedNoise(E.GreedyExploration):
    """Additive exploration that returns given perturbations in order (``noise`` (K, m))."""

    def __init__(self, noise: np.ndarray) -> None:
        super().__init__(0.0, mode="additive")
        self.noise, self.k = np.asarray(noise, dtype=float), 0

    def reset(self, seed=None) -> None:  # the fed sequence does not restart with an episode
        self.np_random = np.random.default_rng(0)

    def perturbation(self, method, *args, **kwargs):
        out = self.noise[self.k].reshape(-1, 1)
        self.k += 1
        return out


def mpcrl_dpg_agent(task, exploration, alpha: float) -> LstdDpgAgent:
    """LstdDpgAgent with the csnlp Mpc of the task's (36), one rollout of b steps per update."""
    A0, B0 = task.prediction_model()
    N, gamma = task.horizon, task.gamma
    cost = task.cost(task.theta0[None])
    W, P = cost.stage_weight[0].numpy(), cost.terminal_weight[0].numpy()
    mpc = Mpc[cs.SX](Nlp[cs.SX](), prediction_horizon=N)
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
    mpc.init_solver(dict(IPOPT), solver="ipopt")
    th0 = task.theta0.numpy()
    pars = LearnableParametersDict[cs.SX](
        (
            LearnableParameter("x_ref", 2, th0[:2]),
            LearnableParameter("u_ref", 2, th0[2:4]),
            LearnableParameter("V0", 1, th0[4:]),
        )
    )
    return LstdDpgAgent(
        mpc=mpc,
        update_strategy=1,
        discount_factor=gamma,
        optimizer=GradientDescent(learning_rate=alpha / task.batch_length),
        learnable_parameters=pars,
        exploration=exploration,
        rollout_length=-1,
    )


def mpcrl_theta(agent) -> np.ndarray:
    """The agent's theta = [x_ref, u_ref, V0]."""
    return np.concatenate([np.asarray(agent.learnable_parameters[n].value).ravel() for n in ("x_ref", "u_ref", "V0")])


def action_noise(task, spec: AgentSpec, batches: int) -> np.ndarray:
    """The normals times sigma that a torch_mpcrl action agent ``spec`` adds in its first ``batches`` batches."""
    g = torch.Generator().manual_seed(agent_seed(spec))
    like = task.mpc.theta.detach()
    draws = [gaussian_steps(task.batch_length, (2,), [g], like)[0] for _ in range(batches)]
    return spec.sigma * torch.cat(draws).numpy()


def agreement(updates: int = UPDATES) -> tuple[np.ndarray, np.ndarray]:
    """theta after each of ``updates`` updates, (updates, p), from torch_mpcrl and from mpcrl on the same noise."""
    task = make("lqr")
    spec = AgentSpec("action", 0, task.defaults.action_noise_std)
    trainer = LockstepDPG(task, [spec], alpha=task.alpha, batch_length=task.batch_length, p=task.p_step)
    ours = []
    for _ in range(updates):
        trainer.run_batch()
        ours.append(trainer.theta_tilde[0].detach().numpy().copy())
    agent = mpcrl_dpg_agent(task, FedNoise(action_noise(task, spec, updates)), task.alpha)
    env = ContinuingLqrEnv(task, task.batch_length)
    theirs = []
    for _ in range(updates):
        agent.train(env, episodes=1, seed=0, raises=True)
        theirs.append(mpcrl_theta(agent))
    return np.array(ours), np.array(theirs)


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    print(f"uptime at start: {os.popen('uptime').read().strip()}")
    ours, theirs = agreement()
    print(
        f"LQR task, mpcrl {version('mpcrl')} (csnlp {version('csnlp')}, casadi {cs.__version__}, ipopt) vs "
        f"torch_mpcrl (torch {torch.__version__}); {os.cpu_count()} cpus"
    )
    for k, (a, b) in enumerate(zip(ours, theirs)):
        print(f"theta after update {k + 1}: max abs difference {np.max(np.abs(a - b)):.1e}  (torch_mpcrl {a.round(6)})")
    task = make("lqr")
    b = task.batch_length
    noise = np.random.default_rng(0).normal(0.0, 0.1, (b * (ROUNDS + 1), 2))
    agent = mpcrl_dpg_agent(task, FedNoise(noise), task.alpha)
    env = ContinuingLqrEnv(task, b)
    trainers = {
        n: LockstepDPG(
            task, [AgentSpec("action", s, 0.1) for s in range(n)], alpha=task.alpha, batch_length=b, p=task.p_step
        )
        for n in (1, 15)
    }
    agent.train(env, episodes=1, seed=0, raises=True)  # warm-up
    for tr in trainers.values():
        tr.run_batch()
    times: dict[str, list[float]] = {"mpcrl, 1 agent": [], "torch_mpcrl, 1 agent": [], "torch_mpcrl, 15 agents": []}
    for r in range(ROUNDS):
        times["mpcrl, 1 agent"].append(timed(lambda: agent.train(env, episodes=1, seed=r + 1, raises=True)) / b)
        times["torch_mpcrl, 1 agent"].append(timed(trainers[1].run_batch) / b)
        times["torch_mpcrl, 15 agents"].append(timed(trainers[15].run_batch) / (15 * b))
    ms = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    print(f"\nms per agent-step (median of {ROUNDS} rounds, interleaved, batches of {b} steps, 1 torch thread)")
    for k, v in ms.items():
        print(f"{k:<24} {v:>9.3f} ms  {ms['mpcrl, 1 agent'] / v:>7.1f}x mpcrl")
    print(f"uptime at end: {os.popen('uptime').read().strip()}")


if __name__ == "__main__":
    main()
