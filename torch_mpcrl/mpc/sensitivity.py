"""Sensitivities of the MPC's value by the envelope theorem (the paper's "sensitivity analysis", [3]).

At a primal-dual optimum of (5), dV/dtheta is the partial derivative of the Lagrangian
with the solution held fixed. At a fixed solution (5a) is linear in the cost data
(W, z_ref, P, x_ref, V0), so

    V = statistics(solution) . [W, 0, P, 0, V0],   dV/dtheta = statistics . d cost(theta) / d theta,

exact without differentiating the solver (:func:`_envelope_statistics`,
:func:`_cost_vector`, :func:`_cost_jacobian`); dV/ds is minus the multiplier of x_0 = s and
dQ/da minus that of u_0 = a. :class:`_EnvelopeValue` attaches these derivatives to the
value for autograd. Used by the structured path and by :class:`FixedThetaMPC` (whose host
path computes the same statistics in :func:`torch_mpcrl.mpc._host.statistics`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from torch_mpcrl.mpc.problem import QuadraticCost, one_thread

if TYPE_CHECKING:  # annotations only
    from torch_mpcrl.mpc.structured import _Program

__all__: list[str] = []


def _envelope_statistics(
    prog: _Program, xi: torch.Tensor, W: torch.Tensor, z_ref: torch.Tensor, P: torch.Tensor, x_ref: torch.Tensor
) -> torch.Tensor:
    """d (5a) / d (W, z_ref, P, x_ref, V0) at the solution xi, flattened per row (R, O).

    The objective is linear in these cost data at a fixed solution, so the value is
    ``statistics . cost data`` and, by the envelope theorem, d value / d theta is
    ``statistics . d (cost data) / d theta``. (FixedThetaMPC's host path computes the
    same in :func:`torch_mpcrl.mpc._host.statistics`.)
    """
    R, N, n = xi.shape[0], prog.N, prog.n
    x = xi[:, : prog.nx].reshape(R, N + 1, n)  # xi = [x_0..x_N, u_0..u_{N-1}]
    zz = torch.cat([x[:, :N], xi[:, prog.nx :].reshape(R, N, prog.m)], 2) - z_ref[:, None]  # (R, N, n+m)
    zd = zz * prog.sqrt_disc  # sqrt(gamma^k) z_k
    s1 = prog.disc_N @ zz  # sum_k gamma^k z_k, (R, n+m)
    eN = (x[:, N] - x_ref)[:, :, None]  # (R, n, 1)
    gN = prog.disc_last * eN
    return torch.cat(
        [
            (zd.mT @ zd).reshape(R, -1),
            -2.0 * (W @ s1[:, :, None])[:, :, 0],
            (gN @ eN.mT).reshape(R, -1),
            -2.0 * (P @ gN)[:, :, 0],
            prog.ones[:1].expand(R, 1),
        ],
        1,
    )


def _statistics_tangent(
    prog: _Program,
    xi: torch.Tensor,
    dxi: torch.Tensor,
    W: torch.Tensor,
    z_ref: torch.Tensor,
    P: torch.Tensor,
    x_ref: torch.Tensor,
) -> torch.Tensor:
    """The derivative of :func:`_envelope_statistics` at xi (R, n_xi) along trajectory directions
    dxi (R, q, n_xi), the cost data fixed: (R, q, O).

    Row j is d/d (cost data) of grad_xi (5a) . dxi_j, since the statistics are d (5a) / d (cost
    data): the mixed second derivative that the implicit function theorem needs for du_0/dtheta.
    """
    R, N, n, m, q = xi.shape[0], prog.N, prog.n, prog.m, dxi.shape[1]
    x = xi[:, : prog.nx].reshape(R, 1, N + 1, n)
    u = xi[:, prog.nx :].reshape(R, 1, N, m)
    zd = (torch.cat([x[:, :, :N], u], 3) - z_ref[:, None, None]) * prog.sqrt_disc  # (R, 1, N, n+m)
    dx = dxi[..., : prog.nx].reshape(R, q, N + 1, n)
    dz = torch.cat([dx[:, :, :N], dxi[..., prog.nx :].reshape(R, q, N, m)], 3)  # (R, q, N, n+m)
    ds1 = torch.einsum("k,bqki->bqi", prog.disc_N, dz)  # sum_k gamma^k dz_k
    eN, dgN = x[:, :, N] - x_ref[:, None], prog.disc_last * dx[:, :, N]  # (R, 1, n), (R, q, n)
    outer = (dz * prog.sqrt_disc).mT @ zd  # (R, q, n+m, n+m): sum_k gamma^k dz_k (z_k - z_ref)'
    outer_N = dgN[..., :, None] * eN[..., None, :]
    return torch.cat(
        [
            (outer + outer.mT).reshape(R, q, -1),
            -2.0 * ds1 @ W.mT,
            (outer_N + outer_N.mT).reshape(R, q, -1),
            -2.0 * dgN @ P.mT,
            xi.new_zeros(R, q, 1),
        ],
        2,
    )


def _cost_jacobian(qc: QuadraticCost, theta: torch.Tensor) -> torch.Tensor:
    """d (W, z_ref, P, x_ref, V0) / d theta per row, (R, O, p), of ``qc = cost(theta)`` (with its
    graph; zeros where qc does not depend on theta): one batched backward."""
    R, p = theta.shape
    flat = torch.cat([t.reshape(R, -1) for t in qc], 1)
    n_o = flat.shape[1]  # O, the length of the flattened cost data
    if not flat.requires_grad:
        return flat.new_zeros(R, n_o, p)
    go = torch.eye(n_o, dtype=flat.dtype, device=flat.device)[:, None, :].expand(n_o, R, n_o)
    (J,) = torch.autograd.grad(flat, theta, go, is_grads_batched=True, allow_unused=True)
    return flat.new_zeros(R, n_o, p) if J is None else J.permute(1, 0, 2).contiguous()


def _cost_vector(
    W: torch.Tensor, z_ref: torch.Tensor, P: torch.Tensor, x_ref: torch.Tensor, V0: torch.Tensor
) -> torch.Tensor:
    """[W, 0, P, 0, V0] flattened per row: (5a) = statistics . this vector."""
    R = W.shape[0]
    return torch.cat(
        [W.reshape(R, -1), torch.zeros_like(z_ref), P.reshape(R, -1), torch.zeros_like(x_ref), V0[:, None]], 1
    )


class _EnvelopeValue(torch.autograd.Function):
    """V or Q with its exact first derivatives (envelope theorem), differentiated in one thread.

    d/dtheta = statistics . d cost(theta) / dtheta (a vector-Jacobian product through the
    user's cost function, recomputed in the backward pass), d/ds = -(multiplier of
    x_0 = s), d/da = -(multiplier of u_0 = a). Running the backward inside the solver's
    one-thread section keeps the layer's speed independent of the caller's thread count.
    """

    @staticmethod
    def forward(ctx, value, stats, dV_ds, dV_da, theta, state, action, cost):  # noqa: D102
        ctx.save_for_backward(
            stats,
            theta,
            dV_ds if dV_ds is not None else stats.new_zeros(0),
            dV_da if dV_da is not None else stats.new_zeros(0),
        )
        ctx.cost = cost
        return value.clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):  # noqa: D102
        stats, theta, dV_ds, dV_da = ctx.saved_tensors
        g_theta = g_state = g_action = None
        with one_thread():
            if ctx.needs_input_grad[4]:
                with torch.enable_grad():
                    th = theta.detach().requires_grad_(True)
                    qc = QuadraticCost(*ctx.cost(th))
                    flat = torch.cat([t.reshape(th.shape[0], -1) for t in qc], 1)
                    if flat.requires_grad:
                        (g_theta,) = torch.autograd.grad(flat, th, grad[:, None] * stats, allow_unused=True)
            if ctx.needs_input_grad[5] and dV_ds.numel():
                g_state = grad[:, None] * dV_ds
            if ctx.needs_input_grad[6] and dV_da.numel():
                g_action = grad[:, None] * dV_da
        return None, None, None, None, g_theta, g_state, g_action, None
