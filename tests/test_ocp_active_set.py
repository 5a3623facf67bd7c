"""The stage-wise QP core's active-set steps (solve_ocp_active_set) and the interior point's retries.

References: cvxpy + Clarabel (tests/test_ocp.py's ``clarabel``), the interior point polished on its active
set, and, where Clarabel is inaccurate (unstable models over long horizons), the KKT conditions of (5)
checked in NumPy (a convex QP: they certify the optimum).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.test_ocp import DT, STATES, clarabel, closed_loop, make_mpc, random_qp
from torch_mpcrl import MPC, LinearModel, QuadraticCost
from torch_mpcrl.qp import OCPQP, ocp_kkt, polish, solve_ocp, solve_ocp_active_set


def _without_soft(qp):
    n, m = qp.x0.shape[1], qp.B.shape[-1]
    Bsz, N = qp.x0.shape[0], qp.A.shape[1]
    z = lambda *s: torch.zeros(*s, dtype=DT)  # noqa: E731
    return qp._replace(C=z(0, n), D=z(0, m), e=z(Bsz, N, 0), psi=z(0), C_N=z(0, n), e_N=z(Bsz, 0), psi_N=z(0))


@pytest.mark.parametrize("soft", [True, False])
def test_active_set_steps_reach_the_clarabel_optimum(soft):
    qp = random_qp(seed=2, Bsz=6)
    qp = qp if soft else _without_soft(qp)
    sol = solve_ocp_active_set(qp, max_changes=40, min_progress=0.0)
    solved = [b for b, s in enumerate(sol.status) if s == "solved"]
    assert len(solved) >= 4, sol.status
    bound = 0
    for b in solved:
        u, s, _, _ = clarabel(qp, b)
        np.testing.assert_allclose(sol.u[b].numpy(), u, atol=1e-6)
        if soft:
            np.testing.assert_allclose(sol.sigma[b].numpy(), s, atol=1e-6)
        bound += int((np.abs(u) > 0.6 - 1e-6).sum())
    assert bound > 0  # bounds bind
    # the interior point polished on its active set is the same optimum, to rounding
    ipm = polish(qp, solve_ocp(qp))
    torch.testing.assert_close(sol.u[solved], ipm.u[solved], rtol=0, atol=1e-10)
    torch.testing.assert_close(sol.pi[solved], ipm.pi[solved], rtol=0, atol=1e-8)


def test_unconstrained_rows_are_solved_in_one_step_the_others_left_for_the_interior_point():
    qp = _without_soft(random_qp(seed=3, Bsz=4, umax=0.6))
    wide = torch.full_like(qp.u_hi[:1], 1e6)
    hi, lo = qp.u_hi.clone(), qp.u_lo.clone()
    hi[0], lo[0] = wide[0], -wide[0]  # row 0: bounds that cannot bind
    qp = qp._replace(u_hi=hi, u_lo=lo)
    sol = solve_ocp_active_set(qp, max_changes=0)
    assert sol.status[0] == "solved" and "max_iter" in sol.status[1:]
    u, _, _, _ = clarabel(qp, 0)
    np.testing.assert_allclose(sol.u[0].numpy(), u, atol=1e-6)


def test_crossed_bounds_are_reported_infeasible():
    qp = random_qp(Bsz=3)
    lo = qp.u_lo.clone()
    lo[1, 2, 0] = 0.9  # above u_hi = 0.6
    for q in (qp, _without_soft(qp)):
        sol = solve_ocp_active_set(q._replace(u_lo=lo), max_changes=40, min_progress=0.0)
        assert sol.status[1] == "infeasible" and "infeasible" not in sol.status[::2]


def test_closed_loop_warm_active_set_needs_fewer_steps_and_gives_the_cold_solutions(monkeypatch):
    steps = []
    step = ocp_kkt._polish_on

    def counted(*args, **kwargs):
        steps.append(1)
        return step(*args, **kwargs)

    monkeypatch.setattr(ocp_kkt, "_polish_on", counted)
    runs = {}
    for warm in (False, True):
        steps.clear()
        values = closed_loop({"warm_start": warm})
        runs[warm] = (values, len(steps))
    torch.testing.assert_close(runs[True][0], runs[False][0], rtol=1e-12, atol=1e-12)
    assert runs[True][1] < runs[False][1], runs


def test_interior_point_alone_gives_the_same_mpc_solution():
    s = torch.as_tensor(STATES, dtype=DT)
    first = make_mpc()(s)
    ipm = make_mpc(solver_options={"active_set_iterations": 0})(s)
    torch.testing.assert_close(first.value, ipm.value, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(first.inputs, ipm.inputs, rtol=0, atol=1e-10)


def test_a_hard_unstable_draw_is_solved_by_the_cold_mehrotra_retry(monkeypatch):
    """Frey et al.'s bounded LQR with its first draw of numpy seed 42 (A = I + 0.2 randn, |eig| up to 1.54,
    |u| <= 1, N = 20): these rows need 60-214 interior-point iterations (HPIPM in acados 0.5: not solved in
    50 or 200); the centred retry alone did not solve them in 240, Mehrotra's does."""
    rng = np.random.RandomState(42)
    x0, A, B, b = rng.randn(128, 8)[[1, 2, 4, 5]], np.eye(8) + 0.2 * rng.randn(8, 8), rng.randn(8, 4), rng.randn(8)

    def model(th):
        return LinearModel(th[:, :64].reshape(-1, 8, 8), th[:, 64:96].reshape(-1, 8, 4), th[:, 96:])

    def cost(th):
        W = torch.eye(12, dtype=th.dtype).expand(th.shape[0], 12, 12)
        z = th.new_zeros
        return QuadraticCost(W, z(th.shape[0], 12), W[:, :8, :8], z(th.shape[0], 8), z(th.shape[0]))

    theta0 = np.concatenate([A.ravel(), B.ravel(), b])
    mpc = MPC(A, B, 20, cost=cost, theta0=theta0, model=model, c=b, u_min=-np.ones(4), u_max=np.ones(4))
    with torch.no_grad():
        sol = mpc(torch.tensor(x0))
    assert mpc.solver_stats["retries"] == 1 and mpc.solver_stats["failures"] == 0
    t = lambda a, *lead: torch.as_tensor(a, dtype=DT).expand(*lead, *np.shape(a))  # noqa: E731
    eye, zero = 2 * np.eye(8), np.zeros
    qp = OCPQP(t(A, 1, 20), t(B, 1, 20), t(b, 1, 20), t(eye, 1, 20), t(zero((4, 8)), 1, 20), t(np.eye(4) * 2, 1, 20),
               t(zero(8), 1, 20), t(zero(4), 1, 20), t(eye, 1), t(zero(8), 1), t(x0), -t(np.ones(4), 1, 20),
               t(np.ones(4), 1, 20), t(zero((0, 8))), t(zero((0, 4))), t(zero((1, 20, 0))), t(zero(0)), t(zero((0, 8))),
               t(zero((1, 0))), t(zero(0)))  # fmt: skip  # (5) of this MPC: cost z'z, so Q = R = 2 I
    for i in range(4):
        viol, active = _box_qp_kkt(qp, i, sol.inputs[i].numpy())
        assert viol < 1e-9 and active > 0, (i, viol, active)


def test_compacting_the_batch_gives_the_same_iterates(monkeypatch):
    """Once half of a batch of 8 or more has converged, the interior point goes on with the other rows alone:
    the same arithmetic per row, so the same solution to the bit and the same iteration count."""
    import torch_mpcrl.qp.ocp_interior as interior

    qp = random_qp(seed=4, Bsz=12)
    qp = qp._replace(x0=qp.x0 * torch.linspace(0.1, 10.0, 12, dtype=DT)[:, None])  # easy and hard rows
    runs = {}
    for compact in (False, True):
        monkeypatch.setattr(interior, "_COMPACT", compact)
        runs[compact] = solve_ocp(qp)
    assert runs[True].status == runs[False].status == ["solved"] * 12
    assert runs[True].iterations == runs[False].iterations
    for a, b in zip(runs[True][:-2], runs[False][:-2], strict=True):
        assert torch.equal(a, b)


def test_retries_solve_rows_that_need_many_iterations():
    """An unstable stage-varying model (spectral radius 2 at every stage, N = 30) with binding bounds needs
    about 217 Mehrotra iterations: 60 are not enough, the retry with 4x as many is; Clarabel agrees."""
    from torch_mpcrl.qp import solve_ocp_with_retries

    qp = _without_soft(random_qp(seed=3, Bsz=4, N=30, n=4, m=1, umax=0.3, rho=2.0))
    assert "max_iter" in solve_ocp(qp, 1e-10, 60).status
    sol, retries = solve_ocp_with_retries(qp, 1e-10, 60)
    assert sol.status == ["solved"] * 4 and retries >= 1
    sol = polish(qp, sol)
    for b in range(4):  # Clarabel is inaccurate here (states grow 2^30): the KKT conditions of (5) instead
        viol, active = _box_qp_kkt(qp, b, sol.u[b].numpy())
        assert viol < 1e-9 and active > 0, (b, viol, active)


def _box_qp_kkt(qp, b, u):
    """(max KKT violation relative to the gradient's size, active bounds) of inputs u (N, m) of row b of a
    QP without soft constraints: the states rolled out, the costates backward, the input gradient's signs."""
    f = lambda t: (t[b] if t.shape[0] > 1 else t[0]).numpy()  # noqa: E731
    A, B, c, Q, S, R, q, r = (f(t) for t in (qp.A, qp.B, qp.c, qp.Q, qp.S, qp.R, qp.q, qp.r))
    QN, qN, lo, hi = f(qp.QN), f(qp.qN), f(qp.u_lo), f(qp.u_hi)
    N = u.shape[0]
    x = [qp.x0[b].numpy()]
    for k in range(N):
        x.append(A[k] @ x[k] + B[k] @ u[k] + c[k])
    lam, grad = QN @ x[N] + qN, np.zeros_like(u)
    for k in range(N - 1, -1, -1):
        grad[k] = S[k] @ x[k] + R[k] @ u[k] + r[k] + B[k].T @ lam
        lam = Q[k] @ x[k] + S[k].T @ u[k] + q[k] + A[k].T @ lam
    scale = 1.0 + np.abs(grad).max()
    at_hi, at_lo = u >= hi - 1e-9 * (1 + np.abs(hi)), u <= lo + 1e-9 * (1 + np.abs(lo))
    assert (u <= hi + 1e-12).all() and (u >= lo - 1e-12).all()
    viol = np.where(at_hi, np.maximum(grad, 0), np.where(at_lo, np.maximum(-grad, 0), np.abs(grad)))
    return float(viol.max() / scale), int((at_hi | at_lo).sum())
