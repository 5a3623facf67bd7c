"""NonlinearMPC (issue 23 item 3): SQP against CasADi + IPOPT on the same NLP, finite differences, the
linear case against MPC, errors, RTI, Gauss-Newton; the nonlinear cart pendulum (item 4) and train()."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_mpcrl.mpc.nonlinear as nonlinear_module
import torch_mpcrl.mpc.sqp as sqp_module
from torch_mpcrl import train
from torch_mpcrl.envs import make
from torch_mpcrl.mpc import MPC, MPCSolveError, NonlinearMPC, QuadraticCost, SoftConstraints

N, DT, GAMMA = 6, 0.2, 0.95
THETA0 = [1.0, 0.8, 0.3, 0.5]
SOFT = SoftConstraints(C=[[0.0, 1.0], [0.0, -1.0]], D=[[0.0], [0.0]], e=[0.4, 0.4], psi=[5.0, 5.0])


def f(x, u, th):
    """A damped pendulum, explicit Euler: theta = [g/l, input gain, position reference, quartic weight]."""
    return torch.stack([x[:, 0] + DT * x[:, 1], x[:, 1] + DT * (-th[:, 0] * torch.sin(x[:, 0]) - 0.1 * x[:, 1]
                        + th[:, 1] * u[:, 0])], 1)  # fmt: skip


def l(x, u, th):  # noqa: E743
    return (x[:, 0] - th[:, 2]) ** 2 + 0.5 * x[:, 1] ** 2 + 0.1 * u[:, 0] ** 2 + 0.1 * th[:, 3] * x[:, 0] ** 4


def T(x, th):
    return 2.0 * ((x[:, 0] - th[:, 2]) ** 2 + x[:, 1] ** 2)


def make_mpc(**kw):
    args = dict(theta0=THETA0, gamma=GAMMA, u_min=[-1.0], u_max=[1.0], soft=SOFT)
    args.update(kw)
    return NonlinearMPC(f, l, T, 2, 1, horizon=N, **args)


def ipopt(s, theta, a=None, soft=True):
    """(value, u0, u, x) of the same NLP by CasADi + IPOPT (tol 1e-12, bounds not relaxed)."""
    ca = pytest.importorskip("casadi")  # the reference (dev extra); the other tests need no casadi
    X, U, S = ca.SX.sym("X", 2, N + 1), ca.SX.sym("U", 1, N), ca.SX.sym("S", 2, N)
    th = theta
    obj, g, lbg, ubg = 0, [X[:, 0] - s], [0, 0], [0, 0]
    for k in range(N):
        x, u = X[:, k], U[0, k]
        obj += GAMMA**k * ((x[0] - th[2]) ** 2 + 0.5 * x[1] ** 2 + 0.1 * u**2 + 0.1 * th[3] * x[0] ** 4)
        nxt = ca.vertcat(x[0] + DT * x[1], x[1] + DT * (-th[0] * ca.sin(x[0]) - 0.1 * x[1] + th[1] * u))
        g.append(X[:, k + 1] - nxt)
        lbg += [0, 0]
        ubg += [0, 0]
        if soft:
            obj += 5.0 * (S[0, k] + S[1, k])
            g.append(ca.vertcat(x[1] - 0.4 - S[0, k], -x[1] - 0.4 - S[1, k]))
            lbg += [-ca.inf, -ca.inf]
            ubg += [0, 0]
    xN = X[:, N]
    obj += GAMMA**N * 2.0 * ((xN[0] - th[2]) ** 2 + xN[1] ** 2)
    w = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(S))
    lbx = [-ca.inf] * (2 * (N + 1)) + [-1.0] * N + ([0.0] if soft else [-ca.inf]) * (2 * N)
    ubx = [ca.inf] * (2 * (N + 1)) + [1.0] * N + [ca.inf] * (2 * N)
    if a is not None:
        lbx[2 * (N + 1)] = ubx[2 * (N + 1)] = a
    solver = ca.nlpsol(
        "s",
        "ipopt",
        {"x": w, "f": obj, "g": ca.vertcat(*g)},
        {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.tol": 1e-12,
            "ipopt.sb": "yes",
            "ipopt.bound_relax_factor": 0.0,
        },
    )  # fmt: skip  (IPOPT relaxes bounds by 1e-8 by default)
    r = solver(x0=0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    assert solver.stats()["success"]
    wopt = np.asarray(r["x"]).ravel()
    return float(r["f"]), wopt[2 * (N + 1)], wopt[2 * (N + 1) : 2 * (N + 1) + N], wopt[: 2 * (N + 1)]


STATES = [[0.5, 0.0], [2.0, 0.0], [-0.2, 0.9]]  # free; the input bound binds; the soft constraint binds


@pytest.mark.parametrize("soft", [True, False])  # without soft constraints the SQP's QPs go by active sets
@pytest.mark.parametrize("s", STATES)
def test_value_and_action_equal_ipopt(s, soft):
    mpc = make_mpc(soft=SOFT if soft else None)
    sol = mpc(torch.tensor(s, dtype=torch.float64))
    v, u0, u, x = ipopt(s, THETA0, soft=soft)
    assert abs(float(sol.value.detach()) - v) <= 1e-7 * (1 + abs(v))
    assert abs(float(sol.action[0].detach()) - u0) <= 1e-7
    np.testing.assert_allclose(sol.inputs[:, 0].detach().numpy(), u, atol=1e-7)
    q = mpc.q_value(torch.tensor(s, dtype=torch.float64), torch.tensor([0.3], dtype=torch.float64))
    assert abs(float(q.detach()) - ipopt(s, THETA0, a=0.3, soft=soft)[0]) <= 1e-7 * (1 + abs(v))


def test_cases_bind():
    """The states of the IPOPT test do bind the input bound, and the soft constraint with sigma > 0."""
    mpc = make_mpc()
    sol = mpc(torch.tensor(STATES, dtype=torch.float64))
    assert abs(float(sol.inputs[1].detach().abs().max()) - 1.0) < 1e-9
    assert float(sol.states[2, :, 1].detach().max()) > 0.4 + 1e-3  # sigma > 0 (the penalty is exact above)


def _fd(fn, x, h=1e-6):
    out = []
    for i in range(x.numel()):
        e = torch.zeros_like(x)
        e.view(-1)[i] = h
        out.append((fn(x + e) - fn(x - e)) / (2 * h))
    return torch.stack(out, -1)


@pytest.mark.parametrize("s", STATES)
def test_gradients_equal_finite_differences(s):
    mpc = make_mpc(solver_options={"tol": 1e-10})
    state = torch.tensor([s], dtype=torch.float64)
    a = torch.tensor([[0.3]], dtype=torch.float64)
    th = torch.tensor([THETA0], dtype=torch.float64, requires_grad=True)
    st = state.clone().requires_grad_(True)
    with torch.no_grad():
        fd_v = _fd(lambda t: mpc.value(state, theta=t), th.detach())[0]
        fd_q = _fd(lambda t: mpc.q_value(state, a, theta=t), th.detach())[0]
        fd_u = _fd(lambda t: mpc(state, theta=t).action[:, 0], th.detach())[0]
        fd_vs = _fd(lambda x: mpc.value(x), state)[0]
        fd_us = _fd(lambda x: mpc(x).action[:, 0], state)[0]
    (gv,) = torch.autograd.grad(mpc.value(state, theta=th).sum(), th)
    (gq,) = torch.autograd.grad(mpc.q_value(state, a, theta=th).sum(), th)
    (gu,) = torch.autograd.grad(mpc(state, theta=th).action.sum(), th)
    (gvs,) = torch.autograd.grad(mpc.value(st).sum(), st)
    (gus,) = torch.autograd.grad(mpc(st).action.sum(), st)
    for g, ref in ((gv, fd_v), (gq, fd_q), (gu, fd_u), (gvs, fd_vs), (gus, fd_us)):
        np.testing.assert_allclose(g[0].numpy(), ref.numpy(), atol=2e-6, rtol=1e-5)


def test_linear_model_equals_mpc():
    """A linear f and a quadratic l: the same V, Q and u_0 as torch_mpcrl.MPC."""
    A = np.array([[1.0, 0.1], [0.3, 1.1]])
    Bm = np.array([[0.0], [0.1]])
    W = np.diag([1.0, 0.5, 0.1])
    P = np.eye(2) * 2.0

    def cost(theta):
        b = theta.shape[0]
        ref = torch.cat([theta[:, :1], torch.zeros(b, 2, dtype=theta.dtype)], 1)
        return QuadraticCost(torch.tensor(W).expand(b, 3, 3), ref, torch.tensor(P).expand(b, 2, 2), ref[:, :2],
                             theta[:, 1])  # fmt: skip

    lin = MPC(A, Bm, horizon=N, cost=cost, theta0=[0.5, 0.2], gamma=GAMMA, u_min=[-1.0], u_max=[1.0])
    At, Bt, Wt, Pt = (torch.tensor(M) for M in (A, Bm, W, P))

    def lc(x, u, th):
        z = torch.cat([x - torch.cat([th[:, :1], torch.zeros_like(th[:, :1])], 1), u], 1)
        return (z * (z @ Wt)).sum(1)

    def tc(x, th):
        e = x - torch.cat([th[:, :1], torch.zeros_like(th[:, :1])], 1)
        return (e * (e @ Pt)).sum(1)

    nl = NonlinearMPC(lambda x, u, th: x @ At.T + u @ Bt.T, lc, tc, 2, 1, horizon=N, theta0=[0.5, 0.2],
                      gamma=GAMMA, u_min=[-1.0], u_max=[1.0], storage=lambda th, s: -th[:, 1])  # fmt: skip
    s = torch.tensor([[3.0, -1.0], [0.1, 0.2]], dtype=torch.float64)
    a = torch.tensor([[0.5], [-0.2]], dtype=torch.float64)
    ref, got = lin(s), nl(s)
    torch.testing.assert_close(got.value, ref.value, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(got.action, ref.action, atol=1e-8, rtol=0)
    torch.testing.assert_close(nl.q_value(s, a), lin.q_value(s, a), atol=1e-9, rtol=1e-9)


def test_active_set_steps_and_the_interior_point_fallback_agree(monkeypatch):
    """Without soft constraints the step QPs go by active-set steps; with one step allowed, the rows where
    it does not reach the optimum go to the interior point: the same optimum."""
    s = torch.tensor(STATES, dtype=torch.float64)
    ref = make_mpc(soft=None)(s)
    monkeypatch.setattr(sqp_module, "PDAS_STEPS", 1)
    got = make_mpc(soft=None)(s)
    torch.testing.assert_close(got.value, ref.value, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(got.inputs, ref.inputs, atol=1e-8, rtol=0)


def test_not_converged_raises_with_rows():
    """max_iter 1: the cold start's SQP stops after one iteration and the retry from the model's rollout (4x
    max_iter) solves every row, to the default solution; with qp_max_iter 1 too no QP is solved: the error
    names every row and its status."""
    s = torch.tensor(STATES, dtype=torch.float64)
    ref = make_mpc(warm_start=False)(s)
    mpc = make_mpc(solver_options={"max_iter": 1}, warm_start=False)
    got = mpc(s)
    assert mpc.solver_stats["retries"] == 1 and mpc.solver_stats["failures"] == 0
    torch.testing.assert_close(got.value, ref.value, atol=1e-9, rtol=1e-9)
    mpc = make_mpc(solver_options={"max_iter": 1, "qp_max_iter": 1}, warm_start=False)
    with pytest.raises(MPCSolveError, match=r"batch rows \[0, 1, 2\].*qp_max_iter") as err:
        mpc(s)
    assert err.value.rows == [0, 1, 2] and err.value.status == ["qp_max_iter"] * 3
    assert mpc.solver_stats["failures"] == 1


def _fail_row_once(monkeypatch, row):
    """Make the next step QP's solution NaN in ``row`` with status non_finite (as an ill-conditioned QP's)."""
    real, calls = sqp_module.solve_step_qp, []

    def step_qp(qp, it, tol, max_iter):
        sol, n = real(qp, it, tol, max_iter)
        if not calls:
            calls.append(row)
            nan = lambda t: t.clone().index_fill_(0, torch.tensor([row]), float("nan"))  # noqa: E731
            status = ["non_finite" if i == row else st for i, st in enumerate(sol.status)]
            sol = sol._replace(**{k: nan(v) for k, v in sol._asdict().items() if isinstance(v, torch.Tensor)})
            sol = sol._replace(status=status)
        return sol, n

    monkeypatch.setattr(sqp_module, "solve_step_qp", step_qp)


def test_a_failed_step_qp_ends_its_row_only(monkeypatch):
    """A step QP that fails in one row ends that row's SQP (status qp_non_finite) with its iterate kept, and
    the other rows go on to their optimum (the failed row's NaN step, times alpha = 0, made the next
    iteration's Hessian NaN: torch's LinAlgError instead of MPCSolveError); that row alone is retried, from
    the model's rollout after a cold start, from the cold start after a warm one, and solved."""
    s = torch.tensor(STATES, dtype=torch.float64)
    ref = make_mpc(warm_start=False)(s)
    cold = make_mpc(warm_start=False)
    _fail_row_once(monkeypatch, 1)
    runs, real = [], nonlinear_module.sqp

    def recorded(st, *args, **kw):
        out = real(st, *args, **kw)
        runs.append(list(out[2]))
        return out

    monkeypatch.setattr(nonlinear_module, "sqp", recorded)
    got = cold(s)
    assert runs == [["solved", "qp_non_finite", "solved"], ["solved"]]
    assert cold.solver_stats["retries"] == 1 and cold.solver_stats["failures"] == 0
    torch.testing.assert_close(got.value, ref.value, atol=1e-9, rtol=1e-9)
    warm = make_mpc()
    monkeypatch.undo()
    warm(s)  # the warm start of the next call
    _fail_row_once(monkeypatch, 1)
    got = warm(s)
    assert warm.solver_stats["retries"] == 1 and warm.solver_stats["failures"] == 0
    torch.testing.assert_close(got.value, ref.value, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(got.inputs, ref.inputs, atol=1e-8, rtol=0)


@pytest.mark.parametrize("s0", [[2.0, 0.0], [0.6, 0.3]])
def test_rti_one_step_per_call_tracks_the_optimum_in_closed_loop(s0):
    """Closed loop on the model from a state where the input bound binds: one SQP step per call from the
    shifted last solution; the actions approach the converged MPC's at the same states (from the first
    state, the bound binds)."""
    rti, ref = make_mpc(rti=True), make_mpc()
    s = torch.tensor([s0], dtype=torch.float64)
    errors = []
    with torch.no_grad():
        for _ in range(12):
            u = rti(s).action
            errors.append(float((u - ref(s).action).abs().max()))
            s = f(s, u, rti.theta[None])
    assert rti.solver_stats["iterations"] == 12
    assert errors[-1] < 1e-4 and errors[-1] < errors[0]


def test_gauss_newton_and_exact_hessian_same_optimum():
    s = torch.tensor(STATES, dtype=torch.float64)
    exact, gn = make_mpc(), make_mpc(hessian="gauss-newton", solver_options={"tol": 1e-10})
    a, b = exact(s), gn(s)
    torch.testing.assert_close(a.value, b.value, atol=1e-8, rtol=1e-8)
    torch.testing.assert_close(a.action, b.action, atol=1e-7, rtol=0)
    th = exact.theta.detach().expand(3, -1).clone().requires_grad_(True)
    (g1,) = torch.autograd.grad(exact(s, theta=th).action.sum(), th)
    (g2,) = torch.autograd.grad(gn(s, theta=th).action.sum(), th)
    torch.testing.assert_close(g1, g2, atol=1e-6, rtol=1e-6)  # both from the exact Hessian at the optimum


def test_bad_options_raise():
    with pytest.raises(ValueError, match="must be >= 'qp_tol'"):
        make_mpc(solver_options={"tol": 1e-12})
    with pytest.raises(ValueError, match="hessian must be"):
        make_mpc(hessian="newton")
    with pytest.raises(ValueError, match="unknown solver_options"):
        make_mpc(solver_options={"iters": 3})
    with pytest.raises(ValueError, match="dynamics must return"):
        NonlinearMPC(lambda x, u, th: x[:, :1], l, T, 2, 1, horizon=3, theta0=THETA0)


def test_cartpole_nonlinear_model_and_physics_gradient():
    lin, task = make("cartpole", horizon=10), make("cartpole", prediction="nonlinear", horizon=10)
    assert isinstance(task.mpc, NonlinearMPC) and isinstance(lin.mpc, MPC)
    s = lin.initial_state(1)
    # near the upright equilibrium the nonlinear model's MPC is close to the linearised one's
    v_nl, v_lin = float(task.mpc.value(s).detach()), float(lin.mpc.value(s).detach())
    assert abs(v_nl - v_lin) < 0.05 * v_lin
    # the model is the true system's RK4 step
    x, u = s + 0.1, torch.tensor([[2.0]], dtype=torch.float64)
    torch.testing.assert_close(task.mpc.dynamics(x, u, task.theta0[None]), task.step(x, u), atol=1e-14, rtol=0)
    phys = make("cartpole", prediction="nonlinear", horizon=10, learn_physics=True, model_physics_scale=1.1)
    assert phys.mpc.theta.numel() == 20 and phys.theta_names[-3:] == ["cart_mass", "pole_mass", "pole_length"]
    low, high = phys.theta_bounds()
    assert bool((low[17:] > 0).all()) and low.shape == (20,)
    th = phys.theta0[None].clone().requires_grad_(True)
    (g,) = torch.autograd.grad(phys.mpc.value(s, theta=th).sum(), th)
    with torch.no_grad():
        fd = _fd(lambda t: phys.mpc.value(s, theta=t), phys.theta0[None], h=1e-6)[0]
    np.testing.assert_allclose(g[0, 17:].numpy(), fd[17:].numpy(), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="learn_physics needs"):
        make("cartpole", learn_physics=True)


def test_train_takes_the_nonlinear_cartpole(tmp_path):
    task = make("cartpole", prediction="nonlinear", episode_length=3, exploitation_steps=2, horizon=5, p_step=1)
    result = train(task, batches=2, explore="variance", alpha=1e-3, logdir=str(tmp_path), progress=False)
    assert result.records[0]["steps"] == 6 and np.isfinite(result.records[0]["exploitation_cost"])
