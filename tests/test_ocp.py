"""The stage-wise QP core (torch_mpcrl.qp.riccati, ocp_interior, ocp_kkt) and backend "ocp" of MPC.

References: cvxpy + Clarabel solved directly (tight tolerances); central finite differences
for dV/dtheta, dQ/dtheta, du_0/dtheta and dV/ds; a slice of benchmarks/ocp_sweep.py.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
import torch

from tests.test_sparse import _fd
from torch_mpcrl import MPC, Bounds, LinearModel, QuadraticCost, SoftConstraints
from torch_mpcrl.qp import OCPQP, active_set, solve_ocp
from torch_mpcrl.qp import ocp_kkt as riccati_module

DT = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def random_qp(seed=0, Bsz=4, N=6, n=3, m=2, umax=0.6, rho=1.4):
    """A stage-varying OCP QP with an unstable model, binding bounds and soft constraints."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=DT)  # noqa: E731
    A = r(Bsz, N, n, n)
    A = rho * A / torch.linalg.eigvals(A).abs().amax(-1)[..., None, None]
    M = r(Bsz, N, n + m, n + m)
    H = M @ M.mT + 0.1 * torch.eye(n + m, dtype=DT)
    lo, hi = torch.full((Bsz, N, m), -umax, dtype=DT), torch.full((Bsz, N, m), umax, dtype=DT)
    return OCPQP(
        A, r(Bsz, N, n, m), 0.1 * r(Bsz, N, n), H[..., :n, :n], H[..., n:, :n], H[..., n:, n:], r(Bsz, N, n),
        r(Bsz, N, m), torch.eye(n, dtype=DT).expand(Bsz, n, n), torch.zeros(Bsz, n, dtype=DT), 3 * r(Bsz, n), lo, hi,
        r(2, n), r(2, m), 0.3 * torch.ones(Bsz, N, 2, dtype=DT), torch.tensor([2.0, 5.0], dtype=DT), r(1, n),
        0.1 * torch.ones(Bsz, 1, dtype=DT), torch.tensor([3.0], dtype=DT),
    )  # fmt: skip


def clarabel(qp, b):
    """u, sigma, the objective and sigma_N of row b by cvxpy + Clarabel; C, D, C_N constant or per row and stage."""
    N, n, m = qp.B.shape[1], qp.B.shape[2], qp.B.shape[3]
    f = lambda t: t[b].numpy() if t.shape[0] > 1 else t[0].numpy()  # noqa: E731
    con = lambda M, k=None: M.numpy() if M.dim() == 2 else (f(M) if k is None else f(M)[k])  # noqa: E731
    X, U = cp.Variable((N + 1, n)), cp.Variable((N, m))
    S, SN = cp.Variable((N, qp.e.shape[-1]), nonneg=True), cp.Variable(qp.e_N.shape[-1], nonneg=True)
    obj, cons = 0, [X[0] == f(qp.x0)]
    for k in range(N):
        Hk = np.block([[f(qp.Q)[k], f(qp.S)[k].T], [f(qp.S)[k], f(qp.R)[k]]])
        obj += 0.5 * cp.quad_form(cp.hstack([X[k], U[k]]), 0.5 * (Hk + Hk.T)) + f(qp.q)[k] @ X[k] + f(qp.r)[k] @ U[k]
        obj += qp.psi.numpy() @ S[k]
        cons += [X[k + 1] == f(qp.A)[k] @ X[k] + f(qp.B)[k] @ U[k] + f(qp.c)[k], U[k] <= f(qp.u_hi)[k]]
        cons += [U[k] >= f(qp.u_lo)[k], con(qp.C, k) @ X[k] + con(qp.D, k) @ U[k] <= f(qp.e)[k] + S[k]]
    obj += 0.5 * cp.quad_form(X[N], f(qp.QN)) + f(qp.qN) @ X[N] + qp.psi_N.numpy() @ SN
    cons += [con(qp.C_N) @ X[N] <= f(qp.e_N) + SN]
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=500)
    assert prob.status == "optimal"
    return U.value, S.value, prob.value, SN.value


def test_core_equals_clarabel_with_binding_bounds_and_soft_constraints_unstable_model():
    qp = random_qp()
    sol = solve_ocp(qp)
    assert sol.status == ["solved"] * 4
    bound, soft = 0, 0
    for b in range(4):
        u, s, _, _ = clarabel(qp, b)
        np.testing.assert_allclose(sol.u[b].numpy(), u, atol=2e-6)
        np.testing.assert_allclose(sol.sigma[b].numpy(), s, atol=2e-6)
        bound += int((np.abs(u) > 0.6 - 1e-6).sum())
        soft += int((s > 1e-4).sum())
    assert bound > 0 and soft > 0  # bounds and soft constraints bind


def test_rows_with_crossed_bounds_are_reported_infeasible_the_others_solved():
    qp = random_qp(Bsz=3)
    lo = qp.u_lo.clone()
    lo[1, 2, 0] = 0.9  # above u_hi = 0.6: no input satisfies (5d) in row 1
    sol = solve_ocp(qp._replace(u_lo=lo))
    assert sol.status == ["solved", "infeasible", "solved"]
    assert torch.isfinite(sol.u[[0, 2]]).all()


def test_soft_constraints_far_outside_are_always_solved():
    qp = random_qp(seed=1, Bsz=8)
    qp = qp._replace(x0=30 * qp.x0, e=-5.0 * torch.ones_like(qp.e))  # every soft constraint violated
    sol = solve_ocp(qp)
    assert sol.status == ["solved"] * 8 and bool((sol.sigma > 1).any())


# ------------------------------------------------------------------ MPC, backend "ocp"
N_H, GAMMA = 5, 0.9
SOFT = SoftConstraints(C=np.zeros((1, 2)), D=np.ones((1, 1)), e=np.array([0.3]), psi=np.array([200.0]))


def cost(th):
    R = th.shape[0]
    W = torch.diag(torch.tensor([1.0, 0.5, 0.1], dtype=th.dtype)).expand(R, 3, 3) * (1 + th[:, :1, None])
    z_ref = torch.cat([th[:, 1:2], torch.zeros(R, 2, dtype=th.dtype)], 1)
    return QuadraticCost(W, z_ref, 2.0 * torch.eye(2, dtype=th.dtype).expand(R, 2, 2), z_ref[:, :2], th[:, 0])


def stage_model(th):
    """A stage-varying model: A_k, B_k of (B, N, ., .) from theta."""
    R = th.shape[0]
    k = torch.arange(N_H, dtype=th.dtype)
    A = torch.tensor([[1.1, 0.25], [0.0, 1.05]], dtype=th.dtype).expand(R, N_H, 2, 2).clone()
    A[:, :, 0, 0] = A[:, :, 0, 0] + th[:, 2:3] * (1 + 0.1 * k)
    Bm = torch.tensor([[0.05], [0.3]], dtype=th.dtype) * (1 + th[:, 3, None, None, None] + 0.05 * k[:, None, None])
    return LinearModel(A, Bm, th[:, 4:5, None].expand(R, N_H, 1) * torch.tensor([1.0, 0.0], dtype=th.dtype))


def bounds(th):
    return Bounds(u_max=th[:, 5:6], e=th[:, 6:7])


THETA = np.array([0.1, 0.2, 0.03, 0.1, 0.02, 0.8, 0.3])


def make_mpc(**kw):
    return MPC(np.eye(2), np.ones((2, 1)), horizon=N_H, cost=cost, theta0=THETA, gamma=GAMMA, u_min=[-1.0],
               u_max=[1.0], soft=SOFT, model=stage_model, bounds=bounds, **kw)  # fmt: skip


def reference_value(th, s, a=None):
    t = torch.as_tensor(th, dtype=DT)[None]
    A, Bm, c = (x[0].numpy() for x in stage_model(t))
    W, z_ref, P, x_ref, V0 = (x[0].numpy() for x in cost(t))
    x, u, sig = cp.Variable((N_H + 1, 2)), cp.Variable((N_H, 1)), cp.Variable(N_H, nonneg=True)
    obj = V0 + sum(GAMMA**k * cp.quad_form(cp.hstack([x[k], u[k]]) - z_ref, W) for k in range(N_H))
    obj += GAMMA**N_H * cp.quad_form(x[N_H] - x_ref, P) + 200.0 * cp.sum(sig)
    cons = [x[0] == s] + [u[k, 0] <= th[6] + sig[k] for k in range(N_H)]
    for k in range(N_H):
        cons += [x[k + 1] == A[k] @ x[k] + Bm[k] @ u[k] + c[k]]
        if not (a is not None and k == 0):
            cons += [u[k] <= th[5], u[k] >= -1.0]
    cons += [] if a is None else [u[0] == a]
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return prob.value, u.value[:, 0]


STATES = np.array([[-1.0, -0.8], [0.5, -0.4], [2.0, 1.0]])


def test_stage_varying_model_values_equal_clarabel_and_a_soft_constraint_holds_as_equality():
    mpc = make_mpc()
    assert mpc.backend == "ocp"
    th = torch.as_tensor(THETA, dtype=DT)
    s = torch.as_tensor(STATES, dtype=DT)
    sol = mpc(s, theta=th)
    for i in range(3):
        v, u = reference_value(THETA, STATES[i])
        np.testing.assert_allclose(sol.value[i].item(), v, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(sol.inputs[i, :, 0].numpy(), u, atol=1e-7)
    # u_k = e exactly with sigma = 0 (0 < lam < psi) in some row and stage: the equality case of the KKT system
    at_e = (sol.inputs[..., 0] - THETA[6]).abs() < 1e-8
    assert bool(at_e.any())


@pytest.mark.parametrize("what", ["value", "q_value", "policy"])
def test_gradients_equal_finite_differences_with_binding_bounds_and_soft_equalities(what):
    mpc = make_mpc()
    s = torch.as_tensor(STATES, dtype=DT)
    a = torch.tensor([[0.1], [-0.5], [0.25]], dtype=DT)
    th = torch.as_tensor(THETA, dtype=DT)
    fns = {
        "value": lambda t: mpc.value(s, t),
        "q_value": lambda t: mpc.q_value(s, a, t),
        "policy": lambda t: mpc.policy(s, t)[:, 0],
    }
    rows = th.expand(3, -1).clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(fns[what](rows).sum(), rows)
    with torch.no_grad():
        fd = _fd(lambda t: fns[what](t.expand(3, -1).clone()), th)
    assert grad.abs().max() > 1e-2
    np.testing.assert_allclose(grad.numpy(), fd.numpy(), atol=1e-7, rtol=1e-6)


def test_state_gradients_equal_finite_differences_and_backward_runs_on_one_thread(monkeypatch):
    mpc = make_mpc()
    th = torch.as_tensor(THETA, dtype=DT)
    s = torch.as_tensor(STATES, dtype=DT).requires_grad_(True)
    threads = []
    solve = riccati_module.kkt_solve

    def spy(*args, **kw):
        threads.append(torch.get_num_threads())
        return solve(*args, **kw)

    monkeypatch.setattr(riccati_module, "kkt_solve", spy)
    (gv,) = torch.autograd.grad(mpc.value(s, th).sum(), s)
    (gu,) = torch.autograd.grad(mpc.policy(s, th).sum(), s)
    assert threads == [1]
    h = 1e-6
    with torch.no_grad():
        for j in range(2):
            e = torch.zeros(1, 2, dtype=DT)
            e[0, j] = h
            fd_v = (mpc.value(s + e, th) - mpc.value(s - e, th)) / (2 * h)
            fd_u = (mpc.policy(s + e, th) - mpc.policy(s - e, th))[:, 0] / (2 * h)
            np.testing.assert_allclose(gv[:, j].numpy(), fd_v.numpy(), atol=1e-7, rtol=1e-6)
            np.testing.assert_allclose(gu[:, j].numpy(), fd_u.numpy(), atol=1e-7, rtol=1e-6)


def test_a_shared_theta_forms_the_model_once():
    calls = []

    def counting_model(th):
        calls.append(th.shape[0])
        return stage_model(th)

    mpc = MPC(np.eye(2), np.ones((2, 1)), horizon=N_H, cost=cost, theta0=THETA, gamma=GAMMA, u_min=[-1.0],
              u_max=[1.0], soft=SOFT, model=counting_model, bounds=bounds)  # fmt: skip
    s = torch.as_tensor(STATES, dtype=DT)
    th = torch.as_tensor(THETA, dtype=DT)
    shared = mpc.policy(s, th)  # one vector for all rows
    separate = mpc.policy(s, th.expand(3, -1).clone().requires_grad_(True))  # rows with their own gradient
    assert calls == [1, 3]
    np.testing.assert_allclose(shared.detach().numpy(), separate.detach().numpy(), rtol=0, atol=1e-12)


def test_active_set_of_the_optimum_is_the_clarabel_one():
    qp = random_qp(seed=2)
    sol = solve_ocp(qp)
    free, _, _ = active_set(sol, qp)
    for b in range(4):
        u, _, _, _ = clarabel(qp, b)
        np.testing.assert_array_equal(free[b].numpy() == 0, np.abs(u) > 0.6 - 1e-7)


def test_polish_corrects_a_wrong_active_set_of_the_interior_point():
    """An iterate whose multipliers and slacks point at the wrong active set in two entries (as when the
    interior point stops near a weakly active constraint): polish changes the set and reaches Clarabel's
    optimum."""
    qp = random_qp(seed=2, umax=2.0)
    sol = riccati_module.polish(qp, solve_ocp(qp))
    at_bound = (sol.z_hi > sol.t_hi) | (sol.z_lo > sol.t_lo)
    inside = (sol.t_hi > 0.05) & (sol.t_lo > 0.05)
    assert bool(at_bound.any()) and bool(inside.any())
    wrong = sol._replace(**{f: getattr(sol, f).clone() for f in ("z_hi", "t_hi", "z_lo", "t_lo")})
    b, k, j = (int(i) for i in torch.nonzero(inside)[0])  # an inactive input that looks at u_hi
    wrong.z_hi[b, k, j], wrong.t_hi[b, k, j] = 1.0, 1e-6
    b2, k2, j2 = (int(i) for i in torch.nonzero(at_bound & (sol.z_hi > sol.t_hi))[-1])  # an active one that does not
    wrong.z_hi[b2, k2, j2], wrong.t_hi[b2, k2, j2] = 1e-6, 0.3
    fixed = riccati_module.polish(qp, wrong)
    for row in range(4):
        u, s, _, _ = clarabel(qp, row)
        np.testing.assert_allclose(fixed.u[row].numpy(), u, atol=1e-8)
        np.testing.assert_allclose(fixed.sigma[row].numpy(), s, atol=1e-8)
    np.testing.assert_allclose(fixed.u.numpy(), sol.u.numpy(), atol=1e-12)
    for got, want in zip(active_set(fixed, qp), active_set(sol, qp)):  # the set the derivatives use
        assert torch.equal(got, want)
    kept = riccati_module.polish(qp, wrong, max_changes=0)  # without the changes: the wrong iterate stays
    assert float(kept.z_hi[b, k, j]) == 1.0 and not torch.equal(active_set(kept, qp)[0], active_set(sol, qp)[0])


def test_a_warm_start_from_a_nearby_solution_reaches_the_same_optimum_in_fewer_iterations():
    qp = random_qp(seed=3, Bsz=8, umax=0.6)
    near = riccati_module.polish(qp, solve_ocp(qp))
    moved = qp._replace(x0=qp.x0 + 1e-3 * torch.randn(qp.x0.shape, generator=torch.Generator().manual_seed(1)))
    cold = riccati_module.polish(moved, solve_ocp(moved))
    warm = riccati_module.polish(moved, solve_ocp(moved, start=near))
    assert warm.status == cold.status == ["solved"] * 8
    torch.testing.assert_close(warm.u, cold.u, rtol=0, atol=1e-12)
    torch.testing.assert_close(warm.lam, cold.lam, rtol=0, atol=1e-10)
    assert warm.iterations < cold.iterations / 2  # 4 against 16 (measured)


def closed_loop(solver_options, calls=6):
    """V of ``calls`` solves in closed loop on the MPC's own model near the origin, each from the state the
    last one predicted (so that the shifted last solution fits the next call), stacked (calls, B)."""
    mpc, s = make_mpc(solver_options=solver_options), 0.1 * torch.as_tensor(STATES, dtype=DT)
    theta = mpc.theta.detach()
    out = []
    for _ in range(calls):
        with torch.no_grad():
            sol = mpc(s, theta=theta)
        out.append(sol.value)
        s = sol.states[:, 1]
    return torch.stack(out)


def test_warm_start_in_closed_loop_gives_the_cold_solutions_in_fewer_iterations(monkeypatch):
    import torch_mpcrl.qp.ocp_interior as interior

    iterations = []
    solve = interior.solve_ocp

    def counted(*args, **kwargs):
        sol = solve(*args, **kwargs)
        iterations.append(sol.iterations)
        return sol

    monkeypatch.setattr(interior, "solve_ocp", counted)
    runs = {}
    for warm in (False, True):  # the interior point's warm start: the active-set steps off
        iterations.clear()
        values = closed_loop({"warm_start": warm, "active_set_iterations": 0})
        runs[warm] = (values, list(iterations))
    torch.testing.assert_close(runs[True][0], runs[False][0], rtol=1e-12, atol=1e-12)
    assert runs[True][1][0] == runs[False][1][0]  # the first call has nothing to start from
    assert sum(runs[True][1][1:]) < 0.75 * sum(runs[False][1][1:]), runs  # 29 against 46 (measured)
    with pytest.raises(ValueError, match="warm_start"):
        make_mpc(solver_options={"warm_start": "shift"})


def _sweep():
    spec = importlib.util.spec_from_file_location("ocp_sweep", ROOT / "benchmarks" / "ocp_sweep.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["ocp_sweep"] = module  # its dataclass looks its module up
    spec.loader.exec_module(module)
    return module


def test_a_slice_of_the_robustness_sweep_agrees_with_clarabel_and_finite_differences():
    sweep = _sweep()
    rng = np.random.default_rng(7)
    outcomes = []
    for i in range(3):
        case = sweep.make_case(rng, infeasible=(i == 2))
        outcomes.append(sweep.run_case(case, rng, 1))
    assert [o for o, _ in outcomes] == ["solved_agreeing"] * 2 + ["infeasible_reported"], outcomes
