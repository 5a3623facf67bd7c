"""Bring your own system: a mass-spring-damper, an MPC on a wrong model, and torch_mpcrl.train.

The plant (a ``gymnasium.Env`` written here) is a mass on a spring with a
damper, pushed by a bounded force::

    m x'' = u - k x - c x',   |u| <= 2,   x(0) = x'(0) = 0,

sampled every 0.1 s (exact zero-order hold). The task is to hold the mass at
x = 1: reward = -((x - 1)^2 + 0.1 x'^2 + 0.01 u^2) per step, episodes of 50
steps, and an episode ends early (terminated) if |x| > 4.

The MPC predicts with a wrong model (stiffness 0.7 instead of 1.0, damping
0.1 instead of 0.3) and starts with a wrong reference: its cost is quadratic in
[x - x_ref, x', u - u_ref] with the reward's weights, theta = [x_ref, u_ref,
V0] starts at theta0 = [0.5, 0.35, 0] (x_ref = 0.5 and the model's input that
holds it there), and Q-learning has to find that the target is x = 1 (as the
cart pendulum of the paper learns its cart reference)::

    python examples/mass_spring.py                     # 3 explorers x 2 seeds, 20 episodes
    python train.py --env examples.mass_spring:make_task --explore all --seeds 2
    python train.py --env examples.mass_spring:make_task --task-option stiffness=1.5
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np
import scipy.linalg
import torch

import torch_mpcrl
from torch_mpcrl.envs import from_gymnasium

DT = 0.1
TARGET = 1.0
X_REF0 = 0.5  # the MPC starts with the wrong reference: it has to learn where the target is
U_MAX = 2.0
WEIGHTS = (1.0, 0.1, 0.01)  # position error, velocity, force


def discretise(mass: float, stiffness: float, damping: float, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold of x'' = (u - k x - c x') / m: (A, B) of s+ = A s + B u, s = [x, x']."""
    aug = np.zeros((3, 3))
    aug[:2, :2] = [[0.0, 1.0], [-stiffness / mass, -damping / mass]]
    aug[:2, 2] = [0.0, 1.0 / mass]
    F = scipy.linalg.expm(aug * dt)
    return F[:2, :2], F[:2, 2:]


class MassSpringDamper(gymnasium.Env):
    """The plant: observation [x, x'] (float64), action [u] in [-2, 2], reward as in the module docstring."""

    metadata = {"render_modes": []}

    def __init__(
        self, mass: float = 1.0, stiffness: float = 1.0, damping: float = 0.3, episode_length: int = 50
    ) -> None:
        self.A, self.B = discretise(mass, stiffness, damping)
        self.episode_length = episode_length
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.action_space = gymnasium.spaces.Box(-U_MAX, U_MAX, shape=(1,), dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = np.zeros(2)  # at rest at x = 0 (deterministic: every agent's episodes start alike)
        self.t = 0
        return self.s.copy(), {}

    def step(self, action):
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(1), -U_MAX, U_MAX)
        x, v = self.s
        reward = -(WEIGHTS[0] * (x - TARGET) ** 2 + WEIGHTS[1] * v**2 + WEIGHTS[2] * u[0] ** 2)
        self.s = self.A @ self.s + self.B @ u
        self.t += 1
        terminated = bool(abs(self.s[0]) > 4.0)
        truncated = self.t >= self.episode_length
        return self.s.copy(), float(reward), terminated, truncated, {}


def make_mpc(
    mass: float = 1.0, model_stiffness: float = 0.7, model_damping: float = 0.1, horizon: int = 10, gamma: float = 0.95
) -> torch_mpcrl.MPC:
    """The MPC on the wrong model; theta = [x_ref, u_ref, V0], started at the model's equilibrium."""
    A, B = discretise(mass, model_stiffness, model_damping)
    P = scipy.linalg.solve_discrete_are(A, B, np.diag(WEIGHTS[:2]), np.diag(WEIGHTS[2:]))
    W0 = torch.diag(torch.tensor(WEIGHTS, dtype=torch.float64))
    P0 = torch.as_tensor(P, dtype=torch.float64)

    def cost(theta: torch.Tensor) -> torch_mpcrl.QuadraticCost:
        n = theta.shape[0]
        zeros = torch.zeros_like(theta[:, 0])
        z_ref = torch.stack([theta[:, 0], zeros, theta[:, 1]], 1)  # references of [x, x', u]
        return torch_mpcrl.QuadraticCost(
            stage_weight=W0.to(theta).expand(n, 3, 3),
            stage_ref=z_ref,
            terminal_weight=P0.to(theta).expand(n, 2, 2),
            terminal_ref=z_ref[:, :2],
            constant=theta[:, 2],
        )

    return torch_mpcrl.MPC(
        A,
        B,
        horizon=horizon,
        cost=cost,
        theta0=[X_REF0, model_stiffness * X_REF0, 0.0],
        theta_names=["x_ref", "u_ref", "V0"],
        gamma=gamma,
        u_min=[-U_MAX],
        u_max=[U_MAX],
    )


def make_task(
    mass: float = 1.0,
    stiffness: float = 1.0,
    damping: float = 0.3,
    model_stiffness: float = 0.7,
    model_damping: float = 0.1,
    horizon: int = 10,
    episode_length: int = 50,
    batches: int = 20,
    seed: int = 0,
):
    """The task for ``torch_mpcrl.train`` and ``train.py --env examples.mass_spring:make_task``."""
    mpc = make_mpc(mass, model_stiffness, model_damping, horizon)
    return from_gymnasium(
        lambda: MassSpringDamper(mass, stiffness, damping, episode_length),
        mpc,
        batch_length=episode_length,
        name="mass_spring",
        seed=seed,
        theta_bounds=([0.0, -1.0, -5.0], [2.0, 2.0, 5.0]),
        state_bounds=([-2.0, -2.0], [3.0, 2.0]),
        defaults=torch_mpcrl.TaskDefaults(
            total_batches=batches,
            exploitation_steps=episode_length,
            alpha=0.2,
            p_step=min(10, episode_length - 1),
            idw_max_points=2000,
            action_noise_std=0.1,
            parameter_noise_std=0.05,
            q_update="batch",
        ),
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=20, help="episodes per agent")
    parser.add_argument("--episode-length", type=int, default=50)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--logdir", default="runs")
    args = parser.parse_args(argv)
    task = make_task(episode_length=args.episode_length)
    result = torch_mpcrl.train(
        task, explore="all", seeds=args.seeds, batches=args.batches, logdir=args.logdir, progress=False
    )
    print(result.table())
    for r in result.records:
        print(f"{r['name']:>18}: theta = {np.round(r['theta'], 3).tolist()}")
    print(f"run folder: {result.run_dir}")


if __name__ == "__main__":
    main()
