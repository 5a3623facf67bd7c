"""theta in the model (5b) and the bounds (5c)-(5d): the stage-wise core of MPC (backend "ocp", the default there).

References: the same QP solved by cvxpy + Clarabel at the numeric model and bounds
of each row; central finite differences for dV/dtheta, dQ/dtheta, du_0/dtheta,
dV/ds and dQ/da; the structured native path where the model is constant.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch

from torch_mpcrl import MPC, Bounds, LinearModel, QuadraticCost, SoftConstraints
from torch_mpcrl.envs import make

DT = torch.float64
N, GAMMA = 4, 0.95
A0 = np.array([[1.0, 0.25], [0.0, 1.0]])
B0 = np.array([[0.03], [0.25]])
SOFT = SoftConstraints(
    C=np.array([[1.0, 0.0]]),
    D=np.zeros((1, 1)),
    e=np.array([0.5]),
    psi=np.array([10.0]),
    C_N=np.array([[0.0, 1.0]]),
    e_N=np.array([0.4]),
    psi_N=np.array([5.0]),
)
# theta = [dA_11, B scale, c_1, u_max, e, e_N, x_ref_2]
THETA = np.array([0.05, 0.2, 0.02, 0.35, 0.3, 0.02, 0.1])


def cost(th):
    Bn = th.shape[0]
    W = torch.diag(torch.tensor([1.0, 0.5, 0.2], dtype=th.dtype)).expand(Bn, 3, 3)
    z_ref = torch.cat([torch.zeros(Bn, 1, dtype=th.dtype), th[:, 6:7], torch.zeros(Bn, 1, dtype=th.dtype)], 1)
    P = 2.0 * torch.eye(2, dtype=th.dtype).expand(Bn, 2, 2)
    return QuadraticCost(W, z_ref, P, z_ref[:, :2], 0.1 * th[:, 0])


def model(th):
    Bn = th.shape[0]
    A = torch.as_tensor(A0, dtype=th.dtype).expand(Bn, 2, 2).clone()
    A[:, 0, 0] = A[:, 0, 0] + th[:, 0]
    Bm = torch.as_tensor(B0, dtype=th.dtype) * (1.0 + th[:, 1])[:, None, None]
    c = torch.stack([th[:, 2], torch.zeros_like(th[:, 2])], 1)
    return LinearModel(A, Bm, c)


def bounds(th):
    return Bounds(u_max=th[:, 3:4], e=th[:, 4:5], e_N=th[:, 5:6])


def make_mpc(**kw):
    return MPC(
        A0,
        B0,
        horizon=N,
        cost=cost,
        theta0=THETA,
        gamma=GAMMA,
        u_min=[-1.0],
        u_max=[1.0],
        soft=SOFT,
        **{"model": model, "bounds": bounds, **kw},
    )


def cvxpy_reference(th, s, a=None):
    """V (or Q), u_0 and the slacks of the same MPC, built and solved by cvxpy + Clarabel."""
    t = torch.as_tensor(th, dtype=DT)[None]
    A, Bm, c = (x[0].numpy() for x in model(t))
    W, z_ref, P, x_ref, V0 = (x[0].numpy() for x in cost(t))
    x, u = cp.Variable((N + 1, 2)), cp.Variable((N, 1))
    sig, sig_N = cp.Variable((N, 1), nonneg=True), cp.Variable(1, nonneg=True)
    obj = V0 + sum(GAMMA**k * cp.quad_form(cp.hstack([x[k], u[k]]) - z_ref, W) for k in range(N))
    obj += GAMMA**N * cp.quad_form(x[N] - x_ref, P) + 10.0 * cp.sum(sig) + 5.0 * cp.sum(sig_N)
    cons = [x[0] == s]
    soft = [x[k, 0] <= th[4] + sig[k, 0] for k in range(N)] + [x[N, 1] <= th[5] + sig_N[0]]
    cons += soft
    for k in range(N):
        cons += [x[k + 1] == A @ x[k] + Bm @ u[k] + c]
        if not (a is not None and k == 0):
            cons += [u[k] <= th[3], u[k] >= -1.0]
    if a is not None:
        cons += [u[0] == a]
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    assert prob.status == "optimal"
    return prob.value, u.value[0], np.array([float(con.dual_value) for con in soft])


STATES = np.array([[0.4, 0.6], [-0.3, 0.1], [-0.8, -0.41]])
ACTIONS = np.array([[0.2], [-0.6], [0.3]])


def test_values_and_actions_equal_cvxpy_clarabel_with_active_bounds():
    mpc = make_mpc()
    th = torch.as_tensor(THETA, dtype=DT)
    sol = mpc(torch.as_tensor(STATES, dtype=DT), theta=th)
    q = mpc.q_value(torch.as_tensor(STATES, dtype=DT), torch.as_tensor(ACTIONS, dtype=DT), theta=th)
    active = set()
    for i, s in enumerate(STATES):
        v_ref, u_ref, duals = cvxpy_reference(THETA, s)
        np.testing.assert_allclose(sol.value[i].item(), v_ref, rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(sol.action[i].numpy(), u_ref, atol=1e-6)
        active |= {"u_max"} if abs(u_ref[0] - THETA[3]) < 1e-7 else set()
        active |= {"e"} if duals[:N].max() > 1e-6 else set()
        active |= {"e_N"} if duals[N] > 1e-6 else set()
        q_ref = cvxpy_reference(THETA, s, ACTIONS[i])[0]
        np.testing.assert_allclose(q[i].item(), q_ref, rtol=1e-7, atol=1e-8)
    assert active == {"u_max", "e", "e_N"}  # every learnable bound binds in some row


def _fd(f, th, h=1e-6):
    cols = []
    for j in range(th.numel()):
        e = torch.zeros_like(th)
        e[j] = h
        cols.append((f(th + e) - f(th - e)) / (2 * h))
    return torch.stack(cols, -1)


@pytest.mark.parametrize("what", ["value", "q_value", "policy"])
def test_theta_gradients_equal_finite_differences(what):
    mpc = make_mpc()
    s = torch.as_tensor(STATES, dtype=DT)
    a = torch.as_tensor(ACTIONS, dtype=DT)
    th = torch.as_tensor(THETA, dtype=DT)

    def f(t):
        rows = t.expand(len(s), -1)
        if what == "value":
            return mpc.value(s, rows)
        if what == "q_value":
            return mpc.q_value(s, a, rows)
        return mpc.policy(s, rows)[:, 0]

    rows = th.expand(len(s), -1).clone().requires_grad_(True)
    out = (
        mpc.value(s, rows)
        if what == "value"
        else mpc.q_value(s, a, rows)
        if what == "q_value"
        else mpc.policy(s, rows)[:, 0]
    )
    (grad,) = torch.autograd.grad(out.sum(), rows)  # rows are independent: per-row gradients
    with torch.no_grad():
        fd = _fd(f, th)
    assert grad.abs().max() > 1e-2
    np.testing.assert_allclose(grad.numpy(), fd.numpy(), atol=2e-6, rtol=1e-5)


def test_state_and_action_gradients_equal_finite_differences():
    mpc = make_mpc()
    th = torch.as_tensor(THETA, dtype=DT)
    s = torch.as_tensor(STATES, dtype=DT).requires_grad_(True)
    a = torch.as_tensor(ACTIONS, dtype=DT).requires_grad_(True)
    (gs,) = torch.autograd.grad(mpc.value(s, th).sum(), s)
    (ga,) = torch.autograd.grad(mpc.q_value(s.detach(), a, th).sum(), a)
    h = 1e-6
    with torch.no_grad():
        for j in range(2):
            e = torch.zeros(1, 2, dtype=DT)
            e[0, j] = h
            fd = (mpc.value(s + e, th) - mpc.value(s - e, th)) / (2 * h)
            np.testing.assert_allclose(gs[:, j].numpy(), fd.numpy(), atol=2e-6, rtol=1e-5)
        fd = (mpc.q_value(s, a + h, th) - mpc.q_value(s, a - h, th)) / (2 * h)
        np.testing.assert_allclose(ga[:, 0].numpy(), fd.numpy(), atol=2e-6, rtol=1e-5)


def test_mixed_value_and_q_rows_equal_separate_calls():
    mpc = make_mpc()
    th = torch.as_tensor(THETA, dtype=DT)
    s, a = torch.as_tensor(STATES, dtype=DT), torch.as_tensor(ACTIONS, dtype=DT)
    fixed = torch.tensor([True, False, True])
    v = mpc(s, a, th, fixed=fixed).value
    np.testing.assert_allclose(v[fixed].numpy(), mpc.q_value(s, a, th)[fixed].numpy(), rtol=1e-12)
    np.testing.assert_allclose(v[~fixed].numpy(), mpc.value(s, th)[~fixed].numpy(), rtol=1e-12)


def test_constant_model_function_equals_the_structured_path_on_cartpole():
    task = make("cartpole")
    ref = task.mpc
    A, Bm = (torch.as_tensor(x, dtype=DT) for x in task.prediction_model())  # the model of task.mpc (c = 0)
    u_max = task.action_high.to(DT)

    def const_model(th):
        Bn = th.shape[0]
        return LinearModel(A.expand(Bn, *A.shape), Bm.expand(Bn, *Bm.shape), torch.zeros(Bn, A.shape[0], dtype=DT))

    mpc = MPC(
        A.numpy(),
        Bm.numpy(),
        horizon=ref.horizon,
        cost=ref.cost,
        theta0=ref.theta.detach(),
        gamma=ref.gamma,
        u_min=task.action_low.numpy(),
        u_max=u_max.numpy(),
        model=const_model,
    )
    assert mpc.backend == "ocp" and ref.backend == "native"
    gen = torch.Generator().manual_seed(3)
    s = task.initial_state(6).to(DT) + 0.1 * torch.randn(6, 4, generator=gen, dtype=DT)
    th = ref.theta.detach().expand(6, -1).clone()
    # actions near the policy, as the trainer's are (far from it, e.g. u_0 = 0.09 where pi = -7,
    # the QP is so badly scaled that every backend, Clarabel included, fails)
    a = (ref.policy(s, th) + 0.5 * torch.randn(6, 1, generator=gen, dtype=DT)).clamp(-7.0, 7.0)
    for fn in (lambda m, t: m.value(s, t), lambda m, t: m.q_value(s, a, t), lambda m, t: m.policy(s, t)[:, 0]):
        t1, t2 = th.clone().requires_grad_(True), th.clone().requires_grad_(True)
        y1, y2 = fn(ref, t1), fn(mpc, t2)
        np.testing.assert_allclose(y2.detach().numpy(), y1.detach().numpy(), rtol=1e-9, atol=1e-9)
        (g1,), (g2,) = torch.autograd.grad(y1.sum(), t1), torch.autograd.grad(y2.sum(), t2)
        np.testing.assert_allclose(g2.numpy(), g1.numpy(), rtol=1e-7, atol=1e-8)
    assert bool((ref.policy(s, th).abs() > u_max - 1e-9).any())  # the input bound binds


def test_bad_model_and_bounds_give_clear_errors():
    th = torch.as_tensor(THETA, dtype=DT)
    s = torch.as_tensor(STATES, dtype=DT)
    wrong_shape = make_mpc(model=lambda t: LinearModel(torch.zeros(t.shape[0], 3, 3, dtype=DT), *model(t)[1:]))
    with pytest.raises(ValueError, match=r"model\(theta\).A must be"):
        wrong_shape.value(s, th)
    lost_bound = make_mpc(bounds=lambda t: Bounds(u_min=torch.full((t.shape[0], 1), -np.inf, dtype=DT)))
    with pytest.raises(ValueError, match="finite exactly where"):
        lost_bound.value(s, th)
    crossed = make_mpc(
        bounds=lambda t: Bounds(
            u_min=torch.full((t.shape[0], 1), 0.5, dtype=DT), u_max=torch.full((t.shape[0], 1), 0.2, dtype=DT)
        )
    )
    with pytest.raises(ValueError, match="u_min > u_max"):
        crossed.value(s, th)
    with pytest.raises(ValueError, match="outside the input bounds"):
        make_mpc().q_value(s, torch.full((3, 1), 0.9, dtype=DT), th)  # above u_max(theta) = 0.35
    with pytest.raises(TypeError, match="model must be a callable"):
        MPC(A0, B0, horizon=N, cost=cost, theta0=THETA, model="A")


def test_training_with_a_learnable_model_moves_the_model_entries(tmp_path):
    import torch_mpcrl

    task = make("lqr", learn_model=True, batch_length=20)
    assert task.mpc.backend == "ocp" and task.theta0.numel() == 15
    res = torch_mpcrl.train(
        task, explore="all", seeds=1, batches=2, p=5, update="gauss-newton", logdir=tmp_path, progress=False
    )
    theta0 = task.theta0.numpy()
    for r in res.records:
        theta = np.array(r["theta"])
        assert np.isfinite(theta).all() and np.isfinite(r["exploitation_cost"])
        assert np.abs(theta[5:] - theta0[5:]).max() > 1e-4  # A, B, c learn


def test_a_requested_backend_is_used_or_refused_never_swapped():
    """backend=None chooses (and says what); an explicit backend runs as asked or raises why."""
    s = torch.as_tensor(STATES, dtype=DT)
    th = torch.as_tensor(THETA, dtype=DT)
    assert make_mpc().backend == "ocp" and not make_mpc().structured  # None: theta in model and bounds
    for backend in ("native", "native-layer", "diffcp"):
        with pytest.raises(
            ValueError,
            match=r"needs constraints that do not depend on theta.*model and the bounds"
            r".*backend='ocp'",
        ):
            make_mpc(backend=backend)
        with pytest.raises(ValueError, match=r"theta enters the bounds \(bounds=\)"):
            make_mpc(backend=backend, model=None)
    plain = dict(horizon=N, cost=cost, theta0=THETA, gamma=GAMMA, u_min=[-1.0], u_max=[1.0])
    soft = MPC(A0, B0, soft=SOFT, **plain)
    assert soft.backend == "native-layer" and not soft.structured
    with pytest.raises(ValueError, match=r"backend 'native'.*cannot solve soft constraints.*'native-layer'"):
        MPC(A0, B0, soft=SOFT, backend="native", **plain)
    with pytest.raises(ValueError, match=r"MPC.at needs the structured native backend.*'native-layer'"):
        soft.at(th[None])
    with pytest.raises(ValueError, match="backend must be"):
        MPC(A0, B0, backend="osqp", **plain)
    hard = MPC(A0, B0, **plain)
    assert hard.backend == "native" and hard.structured
    for backend in ("native", "native-layer", "diffcp", "sparse", "ocp"):  # each runs what was asked
        mpc = MPC(A0, B0, backend=backend, **plain)
        assert mpc.backend == backend and mpc.structured == (backend == "native")
        np.testing.assert_allclose(
            mpc.value(s, th).detach().numpy(), hard.value(s, th).detach().numpy(), rtol=1e-7, atol=1e-8
        )
    for backend in ("sparse", "ocp"):
        other_soft = MPC(A0, B0, soft=SOFT, backend=backend, **plain)
        np.testing.assert_allclose(
            other_soft.value(s, th).detach().numpy(), soft.value(s, th).detach().numpy(), rtol=1e-7, atol=1e-8
        )
