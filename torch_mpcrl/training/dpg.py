"""LSTD deterministic policy gradient with the MPC as actor: the equations, as batched functions.

Gros and Zanon (2019, "Towards safe reinforcement learning using NMPC and policy
gradients"), in the form mpcrl 1.4.1 implements (``LstdDpgAgent``). For a rollout of
b steps (s_k, a_k, L_k, s_k+1) under the MPC policy pi_theta (the actor):

* compatible features (DPG-psi)
  psi_k = grad_theta pi_theta(s_k) (a_k - pi_theta(s_k)), p-vectors;
* value features Phi(s) (default all monomials of the state of degree <= 2) and a
  linear critic V_v(s) = Phi(s)' v fitted by LSTD (DPG-v):
  (Phi' D) v = -Phi' L, D = gamma Phi+ - Phi (rows Phi(s_k), Phi(s_k+1)),
  solved as the ridge least-squares problem ((Phi' D)'(Phi' D) + r I) v = -(Phi' D)' Phi' L;
* the compatible advantage A_w(s, a) = psi' w fitted to the TD errors of V_v (DPG-w):
  (Psi' Psi) w = Psi' (L + D v), solved as ((Psi' Psi)'(Psi' Psi) + r I) w = (Psi' Psi)' Psi' (L + D v);
* the policy gradient of the cost J (DPG-g), the rollout's mean
  grad_theta J = (1/b) sum_k grad_theta pi(s_k) grad_theta pi(s_k)' w,
  and the step theta <- theta - alpha grad_theta J (costs are minimised). mpcrl's
  ``dJdtheta`` is the sum over the rollout's steps, b times this: mpcrl's
  ``GradientDescent(learning_rate=alpha / b)`` takes the same step.

Every function takes a leading agent dimension A: each agent's rollout is one
least-squares problem, solved for all agents at once.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import torch

__all__ = [
    "monomial_features",
    "compatible_features",
    "lstd_value_weights",
    "lstd_advantage_weights",
    "policy_gradient",
    "policy_jacobian",
    "dpg_td_errors",
]


def monomial_features(state: torch.Tensor, degree: int = 2) -> torch.Tensor:
    """Phi(s): every monomial of the state's entries of degree 0 to ``degree``, in mpcrl's order.

    Degree by degree, and within a degree in the order of
    ``itertools.combinations_with_replacement`` over the entries (for n = 2, degree 2:
    1, s0, s1, s0^2, s0 s1, s1^2), as ``mpcrl.util.math.monomials_basis_function(n, 0, degree)``.

    Parameters
    ----------
    state : torch.Tensor
        (..., n).
    degree : int
        Largest degree, >= 0.

    Returns
    -------
    torch.Tensor
        (..., F), F = binomial(n + degree, degree).

    Examples
    --------
    >>> monomial_features(torch.tensor([2.0, 3.0])).tolist()
    [1.0, 2.0, 3.0, 4.0, 6.0, 9.0]
    """
    if degree < 0:
        raise ValueError(f"degree must be >= 0; got {degree}")
    n = state.shape[-1]
    cols = [torch.ones_like(state[..., 0])]
    for k in range(1, degree + 1):
        for idx in itertools.combinations_with_replacement(range(n), k):
            col = state[..., idx[0]]
            for i in idx[1:]:
                col = col * state[..., i]
            cols.append(col)
    return torch.stack(cols, -1)


def compatible_features(jacobian: torch.Tensor, exploration: torch.Tensor) -> torch.Tensor:
    """psi = grad_theta pi_theta(s) (a - pi_theta(s)) (DPG-psi), batched.

    Parameters
    ----------
    jacobian : torch.Tensor
        (..., p, m) grad_theta pi_theta(s): entry [i, j] is d pi_j / d theta_i (mpcrl's layout).
    exploration : torch.Tensor
        (..., m) a - pi_theta(s).

    Returns
    -------
    torch.Tensor
        (..., p).
    """
    return (jacobian @ exploration[..., None])[..., 0]


def _ridge(a: torch.Tensor, rhs: torch.Tensor, ridge: float) -> torch.Tensor:
    """The regularised least-squares solution of a x = rhs, (a'a + ridge I) x = a' rhs, batched (mpcrl's form)."""
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    at = a.transpose(-1, -2)
    return torch.linalg.solve(at @ a + ridge * eye, (at @ rhs[..., None])[..., 0])


def lstd_value_weights(phi: torch.Tensor, costs: torch.Tensor, gamma: float, ridge: float = 1e-6) -> torch.Tensor:
    """v of the LSTD critic V_v(s) = Phi(s)' v over a rollout (DPG-v).

    Solves (Phi' D) v = -Phi' L, D = gamma Phi(s_k+1) - Phi(s_k), as the ridge
    least-squares problem ((Phi' D)'(Phi' D) + ridge I) v = -(Phi' D)' Phi' L
    (mpcrl's ``_compute_cafa_weight_v``).

    Parameters
    ----------
    phi : torch.Tensor
        (A, b + 1, F) Phi(s_0), ..., Phi(s_b): the rollout's states and the last next state.
    costs : torch.Tensor
        (A, b) stage costs L_k.
    gamma : float
        Discount factor.
    ridge : float
        Ridge regulariser r (mpcrl's ``ridge_regression_regularization``, 1e-6).

    Returns
    -------
    torch.Tensor
        (A, F).
    """
    now, diff = phi[:, :-1], gamma * phi[:, 1:] - phi[:, :-1]
    nt = now.transpose(1, 2)
    return _ridge(nt @ diff, -(nt @ costs[..., None])[..., 0], ridge)


def dpg_td_errors(phi: torch.Tensor, costs: torch.Tensor, v: torch.Tensor, gamma: float) -> torch.Tensor:
    """TD errors of the critic, delta_k = L_k + gamma V_v(s_k+1) - V_v(s_k), (A, b)."""
    return costs + ((gamma * phi[:, 1:] - phi[:, :-1]) @ v[..., None])[..., 0]


def lstd_advantage_weights(
    phi: torch.Tensor, psi: torch.Tensor, costs: torch.Tensor, v: torch.Tensor, gamma: float, ridge: float = 1e-6
) -> torch.Tensor:
    """w of the compatible advantage A_w(s, a) = psi' w, fitted to the critic's TD errors (DPG-w).

    Solves (Psi' Psi) w = Psi' delta, delta = L + D v (:func:`dpg_td_errors`), as the ridge
    least-squares problem ((Psi' Psi)'(Psi' Psi) + ridge I) w = (Psi' Psi)' Psi' delta
    (mpcrl's ``_compute_cafa_weight_w``).

    Parameters
    ----------
    phi : torch.Tensor
        (A, b + 1, F) value features.
    psi : torch.Tensor
        (A, b, p) compatible features (:func:`compatible_features`).
    costs : torch.Tensor
        (A, b).
    v : torch.Tensor
        (A, F) critic weights (:func:`lstd_value_weights`).
    gamma, ridge : float
        As in :func:`lstd_value_weights`.

    Returns
    -------
    torch.Tensor
        (A, p).
    """
    delta = dpg_td_errors(phi, costs, v, gamma)
    pt = psi.transpose(1, 2)
    return _ridge(pt @ psi, (pt @ delta[..., None])[..., 0], ridge)


def policy_gradient(jacobian: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """grad_theta J = (1/b) sum_k grad_theta pi(s_k) grad_theta pi(s_k)' w over a rollout (DPG-g).

    The mean over the rollout's b steps, so that alpha does not scale with b (mpcrl's
    ``dJdtheta`` is the sum: b times this).

    Parameters
    ----------
    jacobian : torch.Tensor
        (A, b, p, m) grad_theta pi_theta(s_k).
    w : torch.Tensor
        (A, p) advantage weights.

    Returns
    -------
    torch.Tensor
        (A, p): the gradient of the cost; the update is theta - alpha times it.
    """
    fisher = torch.einsum("akim,akjm->aij", jacobian, jacobian) / jacobian.shape[1]  # mean_k J_k J_k'
    return (fisher @ w[..., None])[..., 0]


def policy_jacobian(
    policy: Callable[..., torch.Tensor], states: torch.Tensor, theta: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """pi_theta(s_k) and grad_theta pi_theta(s_k) for each agent's states, in one batched call.

    Parameters
    ----------
    policy : callable
        ``policy(states (R, n), theta=rows (R, p)) -> (R, m)``, differentiable in theta
        (:meth:`torch_mpcrl.MPC.policy`: exact on the optimum's active set).
    states : torch.Tensor
        (A, K, n).
    theta : torch.Tensor
        (A, p): agent a's row is used for all its K states.

    Returns
    -------
    action : torch.Tensor
        (A, K, m) pi_theta(s_k), detached.
    jacobian : torch.Tensor
        (A, K, p, m): one backward pass per action entry (rows are independent).
    """
    A, K, n = states.shape
    rows = theta.detach().repeat_interleave(K, 0).requires_grad_(True)
    with torch.enable_grad():
        u = policy(states.reshape(A * K, n), theta=rows)
        m = u.shape[-1]
        cols = [
            torch.autograd.grad(u[:, j].sum(), rows, retain_graph=j < m - 1, allow_unused=True)[0] for j in range(m)
        ]
    cols = [torch.zeros_like(rows) if c is None else c for c in cols]
    jac = torch.stack(cols, -1).reshape(A, K, theta.shape[1], m)
    return u.detach().reshape(A, K, m), jac


def check_dpg_options(ridge: float, degree: int, features: Any) -> None:
    """What the DPG trainer refuses of its own options.

    Raises
    ------
    ValueError, TypeError
        For a negative or non-finite ridge, a negative degree, or features that are not callable.
    """
    if not (math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"dpg_ridge must be finite and >= 0; got {ridge}")
    if degree < 0:
        raise ValueError(f"dpg_degree must be >= 0; got {degree}")
    if features is not None and not callable(features):
        raise TypeError(f"features must be None or a callable states (..., n) -> (..., F); got {features!r}")
