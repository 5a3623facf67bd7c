"""Stage-varying soft constraints (5c): the QP core with C_k, D_k per row and stage against cvxpy + Clarabel,
and NonlinearMPC with a nonlinear h_theta(x, u) <= sigma against CasADi + IPOPT and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.test_ocp import clarabel
from torch_mpcrl.mpc import NonlinearMPC, SoftConstraints
from torch_mpcrl.qp import OCPQP, kkt_solve, polish, solve_ocp

DT = torch.float64


def varying_qp(seed=0, Bsz=3, N=5, n=3, m=2, n_c=2):
    """A stage-varying OCP QP whose soft constraints C_k x + D_k u <= e_k + sigma_k differ per row and stage."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=DT)  # noqa: E731
    A = r(Bsz, N, n, n)
    A = 1.2 * A / torch.linalg.eigvals(A).abs().amax(-1)[..., None, None]
    M = r(Bsz, N, n + m, n + m)
    H = M @ M.mT + 0.1 * torch.eye(n + m, dtype=DT)
    lo, hi = torch.full((Bsz, N, m), -0.8, dtype=DT), torch.full((Bsz, N, m), 0.8, dtype=DT)
    return OCPQP(
        A, r(Bsz, N, n, m), 0.1 * r(Bsz, N, n), H[..., :n, :n], H[..., n:, :n], H[..., n:, n:], r(Bsz, N, n),
        r(Bsz, N, m), torch.eye(n, dtype=DT).expand(Bsz, n, n), torch.zeros(Bsz, n, dtype=DT), 3 * r(Bsz, n), lo, hi,
        r(Bsz, N, n_c, n), r(Bsz, N, n_c, m), 0.2 * torch.ones(Bsz, N, n_c, dtype=DT),
        torch.tensor([2.0, 4.0], dtype=DT), r(Bsz, 1, n), 0.1 * torch.ones(Bsz, 1, dtype=DT),
        torch.tensor([3.0], dtype=DT),
    )  # fmt: skip


def test_core_with_stage_varying_constraint_matrices_equals_clarabel():
    qp = varying_qp()
    sol = solve_ocp(qp)
    assert sol.status == ["solved"] * 3
    pol = polish(qp, sol)
    binding = 0
    for b in range(3):
        u, s, _, sN = clarabel(qp, b)  # the constraint matrices per stage
        for got in (sol, pol):
            np.testing.assert_allclose(got.u[b].numpy(), u, atol=2e-6)
            np.testing.assert_allclose(got.sigma[b].numpy(), s, atol=2e-6)
            np.testing.assert_allclose(got.sigma_N[b].numpy(), sN, atol=2e-6)
        binding += int((s > 1e-4).sum())
    assert binding > 0  # soft constraints bind with sigma > 0


def test_constant_constraint_matrices_expanded_per_stage_give_the_same_solution_and_adjoint():
    qp = varying_qp(seed=3)
    const = qp._replace(C=qp.C[0, 0], D=qp.D[0, 0], C_N=qp.C_N[0])  # one C, D for all rows and stages
    Bsz, N = qp.x0.shape[0], qp.B.shape[1]
    shared = const._replace(C=const.C.expand(1, N, *const.C.shape), D=const.D.expand(1, N, *const.D.shape),
                            C_N=const.C_N.expand(1, *const.C_N.shape))  # fmt: skip
    a, b = polish(const, solve_ocp(const)), polish(shared, solve_ocp(shared))
    assert a.status == b.status == ["solved"] * Bsz
    for t, s in zip(a[:-2], b[:-2], strict=True):
        torch.testing.assert_close(t, s, atol=1e-10, rtol=0)
    g = torch.Generator().manual_seed(1)
    gx, gu = torch.randn(*a.x[:, 1:].shape, generator=g, dtype=DT), torch.randn(*a.u.shape, generator=g, dtype=DT)
    for t, s in zip(kkt_solve(const, a, gx, gu), kkt_solve(shared, b, gx, gu), strict=True):
        torch.testing.assert_close(t, s, atol=1e-9, rtol=0)


# ---------------------------------------------------------------- NonlinearMPC with h_theta(x, u) <= sigma

N_H, STEP, GAMMA = 6, 0.2, 0.95
THETA0 = [1.0, 0.8, 0.3, 0.5, 0.6]  # g/l, input gain, position reference, quartic weight, h's limit
PSI, PSI_N = 20.0, 10.0
SOFT = SoftConstraints(C=[[1.0, 0.0]], D=[[0.0]], e=[2.5], psi=[5.0])  # linear rows first, then h's


def f(x, u, th):
    """A damped pendulum, explicit Euler (as tests/test_nonlinear.py)."""
    return torch.stack([x[:, 0] + STEP * x[:, 1], x[:, 1] + STEP * (-th[:, 0] * torch.sin(x[:, 0]) - 0.1 * x[:, 1]
                        + th[:, 1] * u[:, 0])], 1)  # fmt: skip


def l(x, u, th):  # noqa: E743
    return (x[:, 0] - th[:, 2]) ** 2 + 0.5 * x[:, 1] ** 2 + 0.1 * u[:, 0] ** 2 + 0.1 * th[:, 3] * x[:, 0] ** 4


def T(x, th):
    return 2.0 * ((x[:, 0] - th[:, 2]) ** 2 + x[:, 1] ** 2)


def h(x, u, th):
    """A joint limit on speed and input, theta inside: x_1^2 + u^2 / 2 <= theta_4 (+ sigma)."""
    return (x[:, 1] ** 2 + 0.5 * u[:, 0] ** 2 - th[:, 4])[:, None]


def h_N(x, th):
    """The terminal speed: x_1^2 <= theta_4 / 4 (+ sigma_N)."""
    return (x[:, 1] ** 2 - 0.25 * th[:, 4])[:, None]


def make_mpc(**kw):
    args = dict(theta0=THETA0, gamma=GAMMA, u_min=[-1.0], u_max=[1.0], soft=SOFT, constraint=h,
                constraint_penalty=[PSI], terminal_constraint=h_N, terminal_constraint_penalty=[PSI_N],
                solver_options={"tol": 1e-10})  # fmt: skip
    args.update(kw)
    return NonlinearMPC(f, l, T, 2, 1, horizon=N_H, **args)


def ipopt(s, th, a=None):
    """(value, u) of the same NLP, slacks explicit, by CasADi + IPOPT (tol 1e-12, bounds not relaxed)."""
    ca = pytest.importorskip("casadi")  # the reference (dev extra); the other tests need no casadi
    N = N_H
    X, U, S, SN = ca.SX.sym("X", 2, N + 1), ca.SX.sym("U", 1, N), ca.SX.sym("S", 2, N), ca.SX.sym("SN", 1)
    obj, g = 0, [X[:, 0] - s]
    lbg, ubg = [0, 0], [0, 0]
    for k in range(N):
        x, u = X[:, k], U[0, k]
        obj += GAMMA**k * ((x[0] - th[2]) ** 2 + 0.5 * x[1] ** 2 + 0.1 * u**2 + 0.1 * th[3] * x[0] ** 4)
        obj += 5.0 * S[0, k] + PSI * S[1, k]
        nxt = ca.vertcat(x[0] + STEP * x[1], x[1] + STEP * (-th[0] * ca.sin(x[0]) - 0.1 * x[1] + th[1] * u))
        g += [X[:, k + 1] - nxt, x[0] - 2.5 - S[0, k], x[1] ** 2 + 0.5 * u**2 - th[4] - S[1, k]]
        lbg += [0, 0, -ca.inf, -ca.inf]
        ubg += [0, 0, 0, 0]
    xN = X[:, N]
    obj += GAMMA**N * 2.0 * ((xN[0] - th[2]) ** 2 + xN[1] ** 2) + PSI_N * SN[0]
    g.append(xN[1] ** 2 - 0.25 * th[4] - SN[0])
    lbg, ubg = lbg + [-ca.inf], ubg + [0]
    w = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(S), SN)
    nx = 2 * (N + 1)
    lbx = [-ca.inf] * nx + [-1.0] * N + [0.0] * (2 * N + 1)
    ubx = [ca.inf] * nx + [1.0] * N + [ca.inf] * (2 * N + 1)
    if a is not None:
        lbx[nx] = ubx[nx] = a
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12, "ipopt.sb": "yes",
            "ipopt.bound_relax_factor": 0.0}  # fmt: skip
    solver = ca.nlpsol("s", "ipopt", {"x": w, "f": obj, "g": ca.vertcat(*g)}, opts)
    r = solver(x0=0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    assert solver.stats()["success"]
    wopt = np.asarray(r["x"]).ravel()
    return float(r["f"]), wopt[nx : nx + N]


# free; h binds with sigma = 0; h(s, u) > 0 for every u at k = 0 (infeasible without its slack)
STATES = [[0.3, 0.1], [2.0, 0.0], [0.0, 1.2]]


def test_value_inputs_and_q_equal_ipopt_with_h_binding_and_violated():
    mpc = make_mpc()
    s = torch.tensor(STATES, dtype=DT)
    a = torch.tensor([[0.3]] * 3, dtype=DT)
    with torch.no_grad():
        sol, q = mpc(s), mpc.q_value(s, a)
    for i, si in enumerate(STATES):
        v, u = ipopt(si, THETA0)
        assert abs(float(sol.value[i]) - v) <= 1e-7 * (1 + abs(v))
        np.testing.assert_allclose(sol.inputs[i, :, 0].numpy(), u, atol=1e-6)
        vq, _ = ipopt(si, THETA0, a=0.3)
        assert abs(float(q[i]) - vq) <= 1e-7 * (1 + abs(vq))
    th = torch.tensor([THETA0], dtype=DT).expand(N_H * 3, -1)
    hv = h(sol.states[:, :-1].reshape(-1, 2), sol.inputs.reshape(-1, 1), th).reshape(3, N_H)
    assert float(hv[0].max()) < -1e-3  # free
    assert float(hv[1].abs().min()) < 1e-9 and float(hv[1].max()) < 1e-9  # binds, held with sigma = 0
    sigma0 = float(hv[2, 0])  # the slack takes the violation: 1.2^2 + u_0^2 / 2 - 0.6 > 0
    assert sigma0 >= 1.2**2 - 0.6 and float(sol.value[2]) > PSI * sigma0


def test_gradients_equal_finite_differences_theta_inside_h():
    """dV/dtheta, dQ/dtheta (envelope theorem, lam' h_theta in the Lagrangian) and du0/dtheta (implicit function
    theorem, h's curvature in the Hessian) against central differences, all perturbations in one batch."""
    mpc = make_mpc()
    p, h_fd = len(THETA0), 1e-6
    s = torch.tensor(STATES, dtype=DT)
    a = torch.tensor([[0.3], [-0.2], [0.1]], dtype=DT)
    th0 = torch.tensor(THETA0, dtype=DT)
    steps = torch.cat([torch.eye(p, dtype=DT), -torch.eye(p, dtype=DT)]) * h_fd  # (2p, p)
    s_fd, a_fd = s.repeat_interleave(2 * p, 0), a.repeat_interleave(2 * p, 0)
    th_fd = (th0 + steps).repeat(3, 1)
    rows = th0.expand(3, -1).clone().requires_grad_(True)
    sol, q = mpc(s, theta=rows), mpc.q_value(s, a, theta=rows)
    grads = {name: torch.autograd.grad(out.sum(), rows, retain_graph=True)[0]
             for name, out in (("V", sol.value), ("Q", q), ("u0", sol.action[:, 0]))}  # fmt: skip
    with torch.no_grad():
        sol_fd, q_fd = mpc(s_fd, theta=th_fd), mpc.q_value(s_fd, a_fd, theta=th_fd)
    for name, out in (("V", sol_fd.value), ("Q", q_fd), ("u0", sol_fd.action[:, 0])):
        out = out.reshape(3, 2, p)
        fd = (out[:, 0] - out[:, 1]) / (2 * h_fd)
        assert float(grads[name][1:, 4].abs().min()) > 1e-2, name  # theta_4, inside h, matters where h binds
        np.testing.assert_allclose(grads[name].numpy(), fd.numpy(), atol=2e-6, rtol=1e-5, err_msg=name)
    # Gauss-Newton (no curvature of f or h in the SQP's QPs): the same optimum where h holds; where its slack
    # takes a violation, psi h's curvature is missing from the QPs and Gauss-Newton converges too slowly
    sol = mpc(s[:2])
    gn = make_mpc(hessian="gauss-newton")(s[:2])
    torch.testing.assert_close(gn.action, sol.action, atol=1e-7, rtol=0)


def test_state_gradients_equal_finite_differences():
    mpc = make_mpc()
    s = torch.tensor(STATES, dtype=DT).requires_grad_(True)
    sol = mpc(s)
    (gv,) = torch.autograd.grad(sol.value.sum(), s, retain_graph=True)
    (gu,) = torch.autograd.grad(sol.action.sum(), s)
    steps = torch.cat([torch.eye(2, dtype=DT), -torch.eye(2, dtype=DT)]) * 1e-6  # (4, 2)
    s_fd = (s.detach()[:, None] + steps).reshape(-1, 2)
    with torch.no_grad():
        sol_fd = mpc(s_fd)
    v, u = sol_fd.value.reshape(3, 2, 2), sol_fd.action[:, 0].reshape(3, 2, 2)
    np.testing.assert_allclose(gv.numpy(), ((v[:, 0] - v[:, 1]) / 2e-6).numpy(), atol=2e-6, rtol=1e-5)
    np.testing.assert_allclose(gu.numpy(), ((u[:, 0] - u[:, 1]) / 2e-6).numpy(), atol=2e-6, rtol=1e-5)


def test_bad_constraints_raise():
    with pytest.raises(ValueError, match=r"constraint must return a torch.float64 tensor of shape \(2, 2\)"):
        make_mpc(constraint_penalty=[1.0, 1.0])  # h gives one row, the penalty says two
    with pytest.raises(ValueError, match="terminal_constraint must return"):
        make_mpc(terminal_constraint=lambda x, th: x[:, 1])  # (B,), not (B, 1)
    with pytest.raises(ValueError, match="constraint needs constraint_penalty"):
        make_mpc(constraint_penalty=None)
    with pytest.raises(ValueError, match="constraint_penalty must be"):
        make_mpc(constraint_penalty=[-1.0])
    with pytest.raises(ValueError, match="terminal_constraint_penalty is given without"):
        make_mpc(terminal_constraint=None)


def test_merit_read_off_the_derivatives_is_the_merit_to_the_bit():
    """The line search's l1 merit at the iterate, from the derivatives evaluated there, equals merit()
    evaluated anew, bit for bit, with h and h_N violated in some stages (their slack terms count)."""
    import torch_mpcrl.mpc.sqp as sqp_module

    mpc = make_mpc()
    g = torch.Generator().manual_seed(0)
    Bsz = len(STATES)
    st = mpc._stages(torch.tensor(THETA0, dtype=DT).expand(Bsz, -1), None, None)
    x = 2.0 * torch.randn(Bsz, N_H + 1, 2, generator=g, dtype=DT)
    u = torch.rand(Bsz, N_H, 1, generator=g, dtype=DT) * 2.0 - 1.0
    it = sqp_module.cold_start(st, x[:, 0], st.psi.shape[0], st.psi_N.shape[0])._replace(x=x, u=u)
    d = sqp_module.derivatives(st, it.x, it.u, it.pi, True, it.lam, it.lam_N)
    assert bool((d.con > 0).any()) and bool((d.con_N > 0).any()) and bool((d.con < 0).any())
    mu = torch.tensor([0.0, 1.0, 3.5], dtype=DT)
    for fresh, read in zip(sqp_module.merit(st, it.x, it.u, mu), sqp_module._merit_of(st, it, d, mu), strict=True):
        assert torch.equal(fresh, read)
