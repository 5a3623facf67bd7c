"""NativeQP, the batched QP backend, on generic QPs against Clarabel and finite differences."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch
from cvxpylayers.torch import CvxpyLayer

from torch_mpcrl.qp import NativeQP, QPSolveError

DT = torch.float64


def random_qp(seed: int, n: int = 6, m_eq: int = 2, m_in: int = 5):
    """min 1/2 x'Qx + c'x  s.t. E x = f, G x <= h with Q, c, f, h parameters."""
    rng = np.random.default_rng(seed)
    x = cp.Variable(n)
    Q = cp.Parameter((n, n), PSD=True)
    c, f, h = cp.Parameter(n), cp.Parameter(m_eq), cp.Parameter(m_in)
    E, G = rng.normal(size=(m_eq, n)), rng.normal(size=(m_in, n))
    eq, ineq = E @ x == f, G @ x <= h
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, Q) + c @ x), [eq, ineq])
    return prob, [Q, c, f, h], x, eq, ineq, rng


def sample(rng, n=6, m_eq=2, m_in=5):
    F = rng.normal(size=(n, n))
    return (F @ F.T + 0.5 * np.eye(n), rng.normal(size=n), rng.normal(size=m_eq), rng.uniform(0.0, 1.0, size=m_in))


def test_primal_and_duals_match_clarabel():
    prob, params, x, eq, ineq, rng = random_qp(0)
    layer = CvxpyLayer(prob, params, [x, eq.dual_variables[0], ineq.dual_variables[0]], solver=NativeQP())
    values = [sample(rng) for _ in range(6)]
    batch = [torch.tensor(np.stack(v), dtype=DT) for v in zip(*values)]
    xs, ys, zs = layer(*batch)
    n_active = 0
    for i, v in enumerate(values):
        for p, val in zip(params, v):
            p.value = val
        prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        np.testing.assert_allclose(xs[i].numpy(), x.value, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(ys[i].numpy(), eq.dual_value, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(zs[i].numpy(), ineq.dual_value, rtol=1e-6, atol=1e-7)
        n_active += int((ineq.dual_value > 1e-6).sum())
    assert n_active > 0, "some inequality should be active"


def test_gradients_match_finite_differences():
    prob, params, x, eq, ineq, rng = random_qp(1)
    layer = CvxpyLayer(prob, params, [x, ineq.dual_variables[0]], solver=NativeQP())
    Q, c, f, h = (torch.tensor(v, dtype=DT, requires_grad=True) for v in sample(rng))

    def fn(Q, c, f, h):
        x_opt, z_opt = layer((Q + Q.T) / 2, c, f, h)
        return x_opt, z_opt

    assert torch.autograd.gradcheck(fn, (Q, c, f, h), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_unconstrained_rows_skip_the_interior_point():
    x, c = cp.Variable(2), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x) + c @ x), [x <= 1.0])
    solver = NativeQP()
    layer = CvxpyLayer(prob, [c], [x], solver=solver)
    (sol,) = layer(torch.tensor([[1.0, -1.0], [0.5, 0.5]], dtype=DT))  # both interior
    assert solver.last_iterations == 0
    torch.testing.assert_close(sol, torch.tensor([[-0.5, 0.5], [-0.25, -0.25]], dtype=DT))
    (sol,) = layer(torch.tensor([[-4.0, 0.0]], dtype=DT))  # x_0 = 2 violates x <= 1
    assert solver.last_iterations > 0
    torch.testing.assert_close(sol, torch.tensor([[1.0, 0.0]], dtype=DT), rtol=0, atol=1e-8)


def test_infeasible_row_is_reported():
    x, h = cp.Variable(1), cp.Parameter(1)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x)), [x >= 1.0, x <= h])
    layer = CvxpyLayer(prob, [h], [x], solver=NativeQP(max_iter=40))
    with pytest.raises(QPSolveError, match="batch rows 1") as err:
        layer(torch.tensor([[2.0], [0.0]], dtype=DT))
    assert err.value.rows == [1] and err.value.status == ["infeasible"]


def test_rejects_problems_it_cannot_solve():
    x, a = cp.Variable(2), cp.Parameter(2)
    soc = cp.Problem(cp.Minimize(cp.norm(x - a, 2)), [])
    with pytest.raises(ValueError, match="QPs only"):
        CvxpyLayer(soc, [a], [x], solver=NativeQP())
    G = cp.Parameter((1, 2))
    param_matrix = cp.Problem(cp.Minimize(cp.sum_squares(x)), [G @ x <= 1.0])
    with pytest.raises(ValueError, match="constraint matrix"):
        CvxpyLayer(param_matrix, [G], [x], solver=NativeQP())
    with pytest.raises(ValueError, match="tol"):
        NativeQP(tol=0.0)
