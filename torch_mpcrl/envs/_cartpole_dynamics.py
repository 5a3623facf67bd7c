"""The cart pendulum's true system (37) in numbers: the ODE, its RK4 step, the stage cost (39), compiled on the CPU.

The class :class:`~torch_mpcrl.envs.cartpole.CartPole` holds the parameters and checks the inputs;
these functions do the arithmetic. On the CPU without autograd the RK4 step and the stage cost run
as Numba kernels that perform the torch form's operations one by one (NumPy's cos and sin), equal to
the bit to it (tests/test_envs.py); elsewhere (autograd, another device) the torch form runs.
"""

from __future__ import annotations

import functools

import numba
import numpy as np
import torch

__all__ = ["continuous_linearisation", "ode", "rk4_step", "stage_cost"]


def continuous_linearisation(a: float, b: float, d: float, g: float) -> tuple[np.ndarray, np.ndarray]:
    """(A_c, B_c) of (37) linearised at phi = 0, from the mass-matrix entries a = M + m, b = m l / 2,
    d = m l^2 / 3 and gravity g: H [z_dd, phi_dd] = [u, b g phi]."""
    Hinv = np.linalg.inv(np.array([[a, b], [b, d]]))
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    A[1, 2] = Hinv[0, 1] * b * g
    A[3, 2] = Hinv[1, 1] * b * g
    B = np.zeros((4, 1))
    B[1, 0] = Hinv[0, 0]
    B[3, 0] = Hinv[1, 0]
    return A, B


def ode(x: torch.Tensor, u: torch.Tensor, a: float, b: float, d: float, g: float) -> torch.Tensor:
    """(37) for torch tensors, solved for (z_dd, phi_dd) in closed form (its CPU form without autograd:
    :func:`_rk4_stage`); x (B, 4), u (B,)."""
    z_d, phi, phi_d = x[:, 1], x[:, 2], x[:, 3]
    c, s = torch.cos(phi), torch.sin(phi)
    bc = b * c
    det = a * d - bc * bc
    r1 = b * phi_d * phi_d * s + u
    r2 = b * g * s
    z_dd = (d * r1 - bc * r2) / det
    phi_dd = (a * r2 - bc * r1) / det
    return torch.stack([z_d, z_dd, phi_d, phi_dd], -1)


@functools.lru_cache(maxsize=16)
def _rk4_scalars(h: float, a: float, b: float, d: float, g: float, dtype: np.dtype) -> tuple:
    """The Python scalars of RK4 and of :func:`ode` in ``dtype``, as NumPy takes them for arrays of it:
    the stage coefficients (h/2, h/2, h, 0), (b, d, a, a d, b g) and h / 6 (made once per dtype)."""
    f = dtype.type
    return (tuple(f(c) for c in (0.5 * h, 0.5 * h, h, 0.0)), tuple(f(c) for c in (b, d, a, a * d, b * g)), f(h / 6.0))


def rk4_step(state: torch.Tensor, u: torch.Tensor, h: float, a: float, b: float, d: float, g: float) -> torch.Tensor:
    """One RK4 step of (37) over h with the input u (B,) held constant; state (B, 4)."""
    if state.device.type == "cpu" and not (state.requires_grad or u.requires_grad):
        # the same RK4 compiled (the arithmetic of ode, operation by operation), with NumPy's
        # cos and sin: 13 calls instead of ~90 NumPy operations on small batches
        x, un = state.numpy(), u.numpy()
        k, y = np.empty((4,) + x.shape, dtype=x.dtype), np.empty((4,) + x.shape, dtype=x.dtype)
        y[0] = x
        coefs, consts, h6 = _rk4_scalars(h, a, b, d, g, x.dtype)
        for i in range(4):
            phi = y[i][:, 2]
            _rk4_stage(
                x,
                y[i],
                np.cos(phi),
                np.sin(phi),
                un,
                coefs[i],
                *consts,
                k[i],  # type: ignore[call-arg]  # numba: the Dispatcher stub takes no arguments
                y[(i + 1) % 4],
            )
        return torch.from_numpy(_rk4_combine(x, k, h6))
    k1 = ode(state, u, a, b, d, g)
    k2 = ode(state + 0.5 * h * k1, u, a, b, d, g)
    k3 = ode(state + 0.5 * h * k2, u, a, b, d, g)
    k4 = ode(state + h * k3, u, a, b, d, g)
    return state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def stage_cost(
    state: torch.Tensor, action: torch.Tensor, s_ref: torch.Tensor, q: torch.Tensor, action_weight: float
) -> torch.Tensor:
    """(39): L = (s - s_ref)' diag(q) (s - s_ref) + action_weight a^2; (B,)."""
    if state.device.type == "cpu" and not (state.requires_grad or action.requires_grad):
        # compiled (NumPy for mixed dtypes): the same arithmetic, equal to the bit, without
        # torch's per-operation overhead
        x, u, r, w = state.numpy(), action.numpy(), s_ref.numpy(), q.numpy()
        if x.dtype == u.dtype:
            return torch.from_numpy(_stage_cost(x, u, r, w, x.dtype.type(action_weight)))
        return torch.from_numpy(((x - r) ** 2 * w).sum(-1) + action_weight * (u[:, 0] ** 2))
    return ((state - s_ref) ** 2 * q).sum(-1) + action_weight * (action[:, 0] ** 2)


@numba.njit(cache=True, nogil=True)
def _rk4_stage(x, y, c, s, u, coef, b, d, a, ad, bg, k, y_next):  # pragma: no cover
    """One RK4 stage: k = (37) at the states y (rows; c, s the cos and sin of their angle, u the
    input), in the operations of :meth:`CartPole._ode` (ad = a d, bg = b g), and ``y_next = x +
    coef k``."""
    for r in range(x.shape[0]):
        bc = b * c[r]
        det = ad - bc * bc
        r1 = b * y[r, 3] * y[r, 3] * s[r] + u[r]
        r2 = bg * s[r]
        k[r, 0] = y[r, 1]
        k[r, 1] = (d * r1 - bc * r2) / det
        k[r, 2] = y[r, 3]
        k[r, 3] = (a * r2 - bc * r1) / det
        for i in range(4):
            y_next[r, i] = x[r, i] + coef * k[r, i]


@numba.njit(cache=True, nogil=True)
def _rk4_combine(x, k, h6):  # pragma: no cover
    """``x + h6 (k1 + 2 k2 + 2 k3 + k4)``, summed in that order (2 k as k + k: exact, in x's dtype)."""
    out = np.empty_like(x)
    for r in range(x.shape[0]):
        for i in range(x.shape[1]):
            two_k2, two_k3 = k[1, r, i] + k[1, r, i], k[2, r, i] + k[2, r, i]
            out[r, i] = x[r, i] + h6 * (k[0, r, i] + two_k2 + two_k3 + k[3, r, i])
    return out


@numba.njit(cache=True, nogil=True)
def _stage_cost(x, u, r, w, rho):  # pragma: no cover
    """(39) per row, ``sum_i (x_i - r_i)^2 w_i + rho u_0^2`` in x's dtype, the sum from the first
    entry on as NumPy's ``sum(-1)`` takes it over four entries."""
    out = np.empty(x.shape[0], dtype=x.dtype)
    for b in range(x.shape[0]):
        e = x[b, 0] - r[0]
        acc = e * e * w[0]
        for i in range(1, x.shape[1]):
            e = x[b, i] - r[i]
            acc += e * e * w[i]
        out[b] = acc + rho * (u[b, 0] * u[b, 0])
    return out
