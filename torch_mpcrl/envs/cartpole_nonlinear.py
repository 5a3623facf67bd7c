"""The cart pendulum's MPC with the nonlinear model (37) itself: ``make("cartpole", prediction="nonlinear")``.

The prediction model is the true system's discretisation, one classical RK4 step of (37) over dt
with the input held (the torch form of :func:`~torch_mpcrl.envs._cartpole_dynamics.ode`), with the
physical parameters (cart mass M, pole mass m, pole length l) the true ones times
``Config.model_physics_scale`` (1.0: the model is exact). The cost is the paper's (40a)-(41), as for
the linear model::

    V_theta(s) = min V0 + gamma^N ||x_N - s_hat_ref||_P^2
                 + sum_{k<N} gamma^k [x_k - s_hat_ref; u_k]' M(theta) [x_k - s_hat_ref; u_k]
    s.t. x_{k+1} = RK4_(37)(x_k, u_k; M, m, l),  x_0 = s,  -7 <= u_k <= 7

solved by :class:`~torch_mpcrl.mpc.NonlinearMPC` (SQP, exact Hessian). theta = [V0, L (15), theta_c]
as for the linear model, with ``Config.learn_physics`` three more entries [M, m, l] that the
model reads (p = 20); their IDW box is [0.5, 1.5] times their initial values. V0 enters as the
storage term -lambda_theta(s) = V0 of (5a).
"""

from __future__ import annotations

from typing import Any

import torch

from torch_mpcrl.envs._cartpole_dynamics import ode
from torch_mpcrl.mpc import NonlinearMPC

__all__ = ["nonlinear_mpc", "rk4_model", "PHYSICS_NAMES"]

PHYSICS_NAMES = ["cart_mass", "pole_mass", "pole_length"]
"""Names of the physical parameters appended to theta with ``learn_physics``."""


def rk4_model(
    x: torch.Tensor, u: torch.Tensor, cart_mass: Any, pole_mass: Any, pole_length: Any, gravity: float, dt: float
) -> torch.Tensor:
    """One RK4 step of (37) over dt for rows x (R, 4), u (R, 1); the masses and length are floats or (R,) tensors
    (differentiable): the same arithmetic as the true system's torch form."""
    a = cart_mass + pole_mass
    b = 0.5 * pole_mass * pole_length
    d = pole_mass * pole_length * pole_length / 3.0
    w = u[:, 0]
    k1 = ode(x, w, a, b, d, gravity)
    k2 = ode(x + 0.5 * dt * k1, w, a, b, d, gravity)
    k3 = ode(x + 0.5 * dt * k2, w, a, b, d, gravity)
    k4 = ode(x + dt * k3, w, a, b, d, gravity)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def nonlinear_mpc(task: Any) -> NonlinearMPC:
    """The :class:`~torch_mpcrl.mpc.NonlinearMPC` of a :class:`~torch_mpcrl.envs.cartpole.CartPole` task
    (module docstring); ``task.theta0`` and ``task.theta_names`` already hold the physical entries if learnt."""
    cfg = task.config
    scale = float(cfg.model_physics_scale)
    physics = [scale * cfg.cart_mass, scale * cfg.pole_mass, scale * cfg.pole_length]
    learn = bool(cfg.learn_physics)
    P = torch.as_tensor(task.terminal_weight(), dtype=torch.float64)

    def dynamics(x: torch.Tensor, u: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        M, m, length = (theta[:, 17], theta[:, 18], theta[:, 19]) if learn else physics
        return rk4_model(x, u, M, m, length, cfg.gravity, cfg.dt)

    def reference(x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        return torch.cat([theta[:, 16:17], torch.zeros_like(x[:, 1:])], 1)

    def stage_cost(x: torch.Tensor, u: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        z = torch.cat([x - reference(x, theta), u], 1)
        W = task.stage_matrix(theta)
        return (z * (W @ z[:, :, None])[:, :, 0]).sum(1)

    def terminal_cost(x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        e = x - reference(x, theta)
        return (e * (e @ P.to(x))).sum(1)

    return NonlinearMPC(
        dynamics,
        stage_cost,
        terminal_cost,
        4,
        1,
        horizon=task.horizon,
        theta0=task.theta0,
        theta_names=task.theta_names,
        gamma=task.gamma,
        u_min=[-cfg.action_max],
        u_max=[cfg.action_max],
        storage=lambda theta, state: -theta[:, 0],
    )
