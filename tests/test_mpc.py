"""The MPC layer (5)-(7) against independent references.

References: cvxpy solving the same MPC written with numbers (no parameters) by
Clarabel at tight tolerances; the condensed closed-form solution of the
unconstrained LQR MPC; central finite differences for every gradient.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch

from torch_mpcrl.envs import make
from torch_mpcrl.mpc import MPC, MPCSolveError, QuadraticCost, SoftConstraints

DT = torch.float64
CLARABEL = dict(solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)


BACKENDS = ["native", "native-layer"]  # the whole suite runs against both native backends


def with_backend(task, backend):
    """The task with its MPC rebuilt on ``backend`` (same model, cost, bounds)."""
    if backend != "native":
        A, B = task.prediction_model()
        lo, hi = task.action_low, task.action_high  # the bounds the task's own MPC has (None: unbounded)
        bounds = {} if lo is None else dict(u_min=lo.numpy(), u_max=hi.numpy())
        task.__dict__["mpc"] = MPC(
            A,
            B,
            horizon=task.horizon,
            cost=task.cost,
            theta0=task.theta0,
            theta_names=task.theta_names,
            gamma=task.gamma,
            backend=backend,
            **bounds,
        )
    return task


@pytest.fixture(scope="module", params=BACKENDS)
def lqr(request):
    return with_backend(make("lqr"), request.param)


@pytest.fixture(scope="module", params=BACKENDS)
def cartpole(request):
    return with_backend(make("cartpole"), request.param)


def reference(task, state, theta, action=None, u_min=None, u_max=None):
    """V or Q of the task's MPC, written directly in cvxpy; returns (value, u0)."""
    A, B = task.prediction_model()
    N, gamma = task.horizon, task.gamma
    n, m = B.shape
    W, z_ref, P, x_ref, V0 = (t[0].detach().numpy() for t in task.cost(theta[None]))
    x, u = cp.Variable((N + 1, n)), cp.Variable((N, m))
    obj = float(V0)
    cons = [x[0] == state]
    for k in range(N):
        obj += gamma**k * cp.quad_form(cp.hstack([x[k], u[k]]) - z_ref, W)
        cons.append(x[k + 1] == A @ x[k] + B @ u[k])
    obj += gamma**N * cp.quad_form(x[N] - x_ref, P)
    if u_min is not None:
        cons += [u >= u_min, u <= u_max]
    if action is not None:
        cons.append(u[0] == action)
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(**CLARABEL)
    assert prob.status == "optimal"
    return prob.value, u.value[0]


def cartpole_states(n, rng, angle=0.05):
    s = np.zeros((n, 4))
    s[:, 0] = rng.uniform(-1.5, 1.0, n)
    s[:, 1] = rng.uniform(-0.5, 0.5, n)
    s[:, 2] = rng.uniform(-angle, angle, n)
    s[:, 3] = rng.uniform(-0.2, 0.2, n)
    return torch.tensor(s, dtype=DT)


def perturbed_theta(task, rng, scale):
    return task.theta0 + scale * torch.tensor(rng.normal(size=task.theta0.shape), dtype=DT)


# ---------------------------------------------------------------- values
def test_lqr_value_action_q_match_cvxpy(lqr):
    rng = np.random.default_rng(0)
    mpc = lqr.mpc
    states = torch.tensor(rng.normal(scale=0.5, size=(4, 2)), dtype=DT)
    thetas = torch.stack([perturbed_theta(lqr, rng, 0.3) for _ in range(4)])
    actions = torch.tensor(rng.normal(scale=0.3, size=(4, 2)), dtype=DT)
    sol = mpc(states, theta=thetas)
    q = mpc.q_value(states, actions, theta=thetas)
    for i in range(4):
        v_ref, u_ref = reference(lqr, states[i].numpy(), thetas[i])
        q_ref, _ = reference(lqr, states[i].numpy(), thetas[i], action=actions[i].numpy())
        assert sol.value[i].item() == pytest.approx(v_ref, rel=1e-7, abs=1e-9)
        np.testing.assert_allclose(sol.action[i].detach().numpy(), u_ref, rtol=1e-6, atol=1e-8)
        assert q[i].item() == pytest.approx(q_ref, rel=1e-7, abs=1e-9)


FALLING = torch.tensor(
    [[-1.0, 0.2, 0.12, 0.5], [0.5, -0.3, -0.12, -0.5], [-0.5, 0.0, 0.1, 0.5]], dtype=DT
)  # states from which the MPC saturates |u| <= 7


@pytest.mark.parametrize("active", [False, True])
def test_cartpole_value_action_q_match_cvxpy(cartpole, active):
    """Near upright the bounds |u| <= 7 are inactive; falling states saturate the first inputs."""
    rng = np.random.default_rng(1)
    mpc = cartpole.mpc
    states = FALLING if active else cartpole_states(3, rng, 0.02)
    thetas = torch.stack([perturbed_theta(cartpole, rng, 0.05) for _ in range(3)])
    sol = mpc(states, theta=thetas)
    actions = (sol.action.detach() + 0.3).clamp(-7, 7)
    q = mpc.q_value(states, actions, theta=thetas)
    active_case, active = active, 0
    for i in range(3):
        v_ref, u_ref = reference(cartpole, states[i].numpy(), thetas[i], u_min=-7.0, u_max=7.0)
        q_ref, _ = reference(cartpole, states[i].numpy(), thetas[i], action=actions[i].numpy(), u_min=-7.0, u_max=7.0)
        assert sol.value[i].item() == pytest.approx(v_ref, rel=1e-6)
        np.testing.assert_allclose(sol.action[i].detach().numpy(), u_ref, rtol=1e-5, atol=1e-6)
        assert q[i].item() == pytest.approx(q_ref, rel=1e-6)
        active += int((sol.inputs[i].detach().abs() > 7 - 1e-6).any())
    assert active == (3 if active_case else 0), "the test should cover active and inactive bounds"


def test_q_at_policy_equals_value(cartpole):
    rng = np.random.default_rng(2)
    states = cartpole_states(5, rng, 0.05)
    sol = cartpole.mpc(states)
    q = cartpole.mpc.q_value(states, sol.action.detach())
    torch.testing.assert_close(q, sol.value, rtol=1e-8, atol=1e-8)
    worse = cartpole.mpc.q_value(states, (sol.action.detach() + 0.5).clamp(-7, 7))
    assert bool((worse > sol.value + 1e-9).all())


def test_unconstrained_lqr_against_condensed_closed_form(lqr):
    """V(s) of the unconstrained MPC is a quadratic in U solved in closed form."""
    rng = np.random.default_rng(3)
    A, B = lqr.prediction_model()
    N, g, n, m = lqr.horizon, lqr.gamma, 2, 2
    theta = perturbed_theta(lqr, rng, 0.2)
    W, z_ref, P, x_ref, V0 = (t[0].detach().numpy() for t in lqr.cost(theta[None]))
    # x_k = Phi_k s + Gam_k U: stack the weighted residuals as a least-squares problem
    Phi = [np.linalg.matrix_power(A, k) for k in range(N + 1)]
    Gam = [
        np.hstack([np.linalg.matrix_power(A, k - 1 - j) @ B if j < k else np.zeros((n, m)) for j in range(N)])
        for k in range(N + 1)
    ]
    Wh, Ph = np.linalg.cholesky(W).T, np.linalg.cholesky(P).T
    s = rng.normal(size=2)
    rows, rhs = [], []
    for k in range(N):
        Sel = np.zeros((m, N * m))
        Sel[:, k * m : (k + 1) * m] = np.eye(m)
        Mk = np.vstack([Gam[k], Sel])
        rows.append(np.sqrt(g**k) * Wh @ Mk)
        rhs.append(np.sqrt(g**k) * Wh @ (z_ref - np.concatenate([Phi[k] @ s, np.zeros(m)])))
    rows.append(np.sqrt(g**N) * Ph @ Gam[N])
    rhs.append(np.sqrt(g**N) * Ph @ (x_ref - Phi[N] @ s))
    Mat, r = np.vstack(rows), np.concatenate(rhs)
    U = np.linalg.lstsq(Mat, r, rcond=None)[0]
    v_closed = float(V0) + float(np.sum((Mat @ U - r) ** 2))
    sol = lqr.mpc(torch.tensor(s, dtype=DT), theta=theta)
    assert sol.value.item() == pytest.approx(v_closed, rel=1e-9)
    np.testing.assert_allclose(sol.inputs.detach().numpy().ravel(), U, rtol=1e-7, atol=1e-9)


def test_batch_of_theta_rows_equals_single_solves(cartpole):
    rng = np.random.default_rng(4)
    states = cartpole_states(4, rng, 0.04)
    thetas = torch.stack([perturbed_theta(cartpole, rng, 0.05) for _ in range(4)])
    batched = cartpole.mpc(states, theta=thetas)
    for i in range(4):
        single = cartpole.mpc(states[i], theta=thetas[i])
        assert single.value.shape == ()
        assert single.value.item() == pytest.approx(batched.value[i].item(), rel=1e-9)
        torch.testing.assert_close(single.action, batched.action[i], rtol=1e-7, atol=1e-9)


def test_diffcp_backend_agrees_with_native(cartpole):
    rng = np.random.default_rng(5)
    states = cartpole_states(2, rng, 0.04)
    ref = MPC(
        *cartpole.prediction_model(),
        horizon=cartpole.horizon,
        cost=cartpole.cost,
        theta0=cartpole.theta0,
        gamma=cartpole.gamma,
        u_min=[-7.0],
        u_max=[7.0],
        backend="diffcp",
    )
    a = ref(states)
    b = cartpole.mpc(states)
    torch.testing.assert_close(a.value, b.value, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(a.action, b.action, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------- gradients
def central_difference(f, x, eps):
    g = torch.zeros_like(x)
    for i in range(x.numel()):
        e = torch.zeros_like(x).view(-1)
        e[i] = eps
        e = e.view_as(x)
        g.view(-1)[i] = (f(x + e) - f(x - e)) / (2 * eps)
    return g


def assert_rel(a, b, rel=1e-4):
    err = (a - b).abs().max() / max(1e-8, b.abs().max().item())
    assert err <= rel, f"relative error {err:.2e} > {rel:g}\n{a}\n{b}"


@pytest.mark.parametrize("task_name", ["lqr", "cartpole"])
def test_value_and_q_gradients_match_finite_differences(task_name, lqr, cartpole):
    task = lqr if task_name == "lqr" else cartpole
    mpc = task.mpc
    rng = np.random.default_rng(6)
    if task_name == "lqr":
        s = torch.tensor(rng.normal(scale=0.5, size=2), dtype=DT)
    else:
        s = FALLING[0]  # bounds active
    theta = perturbed_theta(task, rng, 0.05).requires_grad_(True)
    a = mpc(s, theta=theta).action.detach() + 0.2
    if task_name == "cartpole":
        a = a.clamp(-6.9, 6.9)
    s_ = s.clone().requires_grad_(True)
    a_ = a.clone().requires_grad_(True)
    v = mpc.value(s_, theta=theta)
    dv_dtheta, dv_ds = torch.autograd.grad(v, (theta, s_))
    q = mpc.q_value(s_, a_, theta=theta)
    dq_dtheta, dq_ds, dq_da = torch.autograd.grad(q, (theta, s_, a_))
    th = theta.detach()
    eps = 1e-5
    assert_rel(dv_dtheta, central_difference(lambda t: mpc.value(s, theta=t), th, eps))
    assert_rel(dv_ds, central_difference(lambda x: mpc.value(x, theta=th), s, eps))
    assert_rel(dq_dtheta, central_difference(lambda t: mpc.q_value(s, a, theta=t), th, eps))
    assert_rel(dq_ds, central_difference(lambda x: mpc.q_value(x, a, theta=th), s, eps))
    assert_rel(dq_da, central_difference(lambda x: mpc.q_value(s, x, theta=th), a, eps))


@pytest.mark.parametrize("task_name", ["lqr", "cartpole"])
def test_policy_gradient_matches_finite_differences(task_name, lqr, cartpole):
    task = lqr if task_name == "lqr" else cartpole
    mpc = task.mpc
    rng = np.random.default_rng(7)
    s = (
        torch.tensor(rng.normal(scale=0.5, size=2), dtype=DT)
        if task_name == "lqr"
        else cartpole_states(1, rng, 0.02)[0]
    )
    theta = perturbed_theta(task, rng, 0.05).requires_grad_(True)
    u0 = mpc.policy(s, theta=theta)
    jac = torch.stack([torch.autograd.grad(u0[j], theta, retain_graph=True)[0] for j in range(u0.numel())])
    th = theta.detach()
    fd = torch.stack([central_difference(lambda t: mpc.policy(s, theta=t)[j], th, 1e-5) for j in range(u0.numel())])
    assert_rel(jac, fd)


def test_value_gradcheck_float64(lqr):
    mpc = lqr.mpc
    s = torch.tensor([[0.3, -0.2], [0.1, 0.4]], dtype=DT, requires_grad=True)
    theta = lqr.theta0.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t, x: mpc.value(x, theta=t), (theta, s), eps=1e-6, atol=1e-6, rtol=1e-5)


# ---------------------------------------------------- soft constraints, errors
def test_soft_state_constraint_and_storage_term():
    """(5c)-(5d): a softened bound x <= 0.2 costs psi per unit of violation; lambda shifts V."""
    A, B = np.array([[1.0]]), np.array([[1.0]])

    def cost(theta):
        b = theta.shape[0]
        eye = torch.eye(2, dtype=DT).expand(b, 2, 2)
        z_ref = torch.cat([theta[:, :1], torch.zeros_like(theta[:, :1])], 1)
        return QuadraticCost(eye, z_ref, eye[:, :1, :1], theta[:, :1], torch.zeros(b, dtype=DT))

    soft = SoftConstraints(C=[[1.0]], D=[[0.0]], e=[0.2], psi=[3.0])
    mpc = MPC(A, B, horizon=3, cost=cost, theta0=[1.0], gamma=0.9, soft=soft, storage=lambda th, s: 0.5 * s[:, 0])
    s = torch.tensor([[0.0]], dtype=DT)
    x, u, sig = cp.Variable(4), cp.Variable(3), cp.Variable(3, nonneg=True)
    obj = sum(0.9**k * (cp.square(x[k] - 1.0) + cp.square(u[k])) + 3.0 * sig[k] for k in range(3))
    obj += 0.9**3 * cp.square(x[3] - 1.0)
    cons = [x[0] == 0.0] + [x[k + 1] == x[k] + u[k] for k in range(3)]
    cons += [x[k] <= 0.2 + sig[k] for k in range(3)]
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(**CLARABEL)
    assert mpc.value(s).item() == pytest.approx(prob.value - 0.0, rel=1e-7)
    s2 = torch.tensor([[0.1]], dtype=DT)
    cons[0] = x[0] == 0.1
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(**CLARABEL)
    assert mpc.value(s2).item() == pytest.approx(prob.value - 0.05, rel=1e-7)


def test_bad_inputs_raise_value_errors(lqr, cartpole):
    mpc = lqr.mpc
    with pytest.raises(ValueError, match=r"state must have shape \(B, 2\) or \(2,\); got \(3, 3\)"):
        mpc(torch.zeros(3, 3, dtype=DT))
    with pytest.raises(ValueError, match="dtype"):
        mpc(torch.zeros(1, 2, dtype=torch.float32))
    with pytest.raises(ValueError, match="finite"):
        mpc(torch.tensor([[float("nan"), 0.0]], dtype=DT))
    with pytest.raises(ValueError, match="theta must have shape"):
        mpc(torch.zeros(1, 2, dtype=DT), theta=torch.zeros(3, dtype=DT))
    with pytest.raises(ValueError, match="batch sizes"):
        mpc(torch.zeros(2, 2, dtype=DT), theta=lqr.theta0.expand(3, -1))
    with pytest.raises(ValueError, match="input bounds"):
        cartpole.mpc.q_value(torch.zeros(1, 4, dtype=DT), torch.tensor([[8.0]], dtype=DT))
    with pytest.raises(ValueError, match="horizon"):
        MPC(np.eye(2), np.eye(2), horizon=0, cost=lqr.cost, theta0=lqr.theta0)
    with pytest.raises(ValueError, match="gamma"):
        MPC(np.eye(2), np.eye(2), horizon=3, cost=lqr.cost, theta0=lqr.theta0, gamma=1.5)
    with pytest.raises(ValueError, match="A must have shape"):
        MPC(np.eye(3), np.eye(2), horizon=3, cost=lqr.cost, theta0=lqr.theta0)


def test_array_likes_are_taken_and_other_types_refused(lqr):
    mpc = lqr.mpc
    ref = mpc.value(torch.tensor([[0.1, -0.2]], dtype=DT))
    torch.testing.assert_close(mpc.value(np.array([[0.1, -0.2]])), ref)  # numpy
    torch.testing.assert_close(mpc.value([[0.1, -0.2]]), ref)  # nested lists
    torch.testing.assert_close(
        mpc.q_value([0.1, -0.2], np.array([0.3, 0.0])),
        mpc.q_value(torch.tensor([0.1, -0.2], dtype=DT), torch.tensor([0.3, 0.0], dtype=DT)),
    )
    for bad in ("0.1", None, np.array(["a", "b"]), {"s": 1}):
        with pytest.raises(TypeError, match="state must be a torch.Tensor or an array of numbers"):
            mpc(bad)


def test_a_value_that_overflows_is_an_error_not_inf(lqr):
    with pytest.raises(MPCSolveError, match="not finite"):
        lqr.mpc(torch.tensor([[1e300, 0.0]], dtype=DT))
    if lqr.mpc.backend == "native":
        with pytest.raises(MPCSolveError, match="not finite"):
            lqr.mpc.at(lqr.theta0[None]).solve(torch.tensor([[1e300, 0.0]], dtype=DT))


def test_not_positive_definite_stage_weight_raises():
    def cost(theta):
        b = theta.shape[0]
        W = torch.diag(torch.tensor([1.0, -1.0], dtype=DT)).expand(b, 2, 2)
        return QuadraticCost(
            W,
            torch.zeros(b, 2, dtype=DT),
            torch.eye(1, dtype=DT).expand(b, 1, 1),
            torch.zeros(b, 1, dtype=DT),
            torch.zeros(b, dtype=DT),
        )

    mpc = MPC([[1.0]], [[1.0]], horizon=2, cost=cost, theta0=[0.0])
    with pytest.raises(ValueError, match=r"not positive definite in batch rows \[0\]"):
        mpc(torch.zeros(1, 1, dtype=DT))


def _interior_point_only(task, max_iter: int) -> MPC:
    """The cart pendulum's MPC (|u| <= 7) solved by the interior point alone, with ``max_iter`` iterations."""
    return MPC(
        *task.prediction_model(),
        horizon=task.horizon,
        cost=task.cost,
        theta0=task.theta0,
        gamma=task.gamma,
        u_min=[-7.0],
        u_max=[7.0],
        solver_options={"max_iter": max_iter, "active_set_iterations": 0, "fallback": "ipm"},
    )


def test_failed_solve_raises_mpc_solve_error_naming_rows(cartpole):
    mpc = _interior_point_only(cartpole, max_iter=1)
    near_upright = cartpole_states(2, np.random.default_rng(8), 0.01)
    states = torch.cat([near_upright, FALLING[:1]])  # only the falling row needs iterations
    with pytest.raises(MPCSolveError, match=r"batch rows 2 \(max_iter\)") as err:
        mpc(states)
    assert err.value.rows == [2] and err.value.status == ["max_iter"]
    assert mpc.solver_stats == {"retries": 1, "failures": 1}  # retried once with 4 x max_iter
    mpc(near_upright)  # the same layer solves the easy rows
    assert mpc.solver_stats == {"retries": 1, "failures": 1}


def test_retry_with_a_larger_iteration_limit_recovers(cartpole):
    mpc = _interior_point_only(cartpole, max_iter=6)
    sol = mpc(FALLING)  # the interior point needs more than 6 but at most 24 iterations
    ref = cartpole.mpc(FALLING)
    assert mpc.solver_stats == {"retries": 1, "failures": 0}
    torch.testing.assert_close(sol.value, ref.value, rtol=1e-9, atol=1e-9)


# ------------------------------------------------- the layer inside a model
def test_mpc_inside_a_model_trains_end_to_end_with_adam(lqr):
    """A linear observation encoder feeding the MPC policy learns to imitate a known MPC."""
    torch.manual_seed(0)
    teacher_theta = lqr.theta0 + torch.tensor([0.3, -0.2, 0.1, 0.05, 0.0], dtype=DT)

    class Controller(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder = torch.nn.Linear(2, 2).double()
            with torch.no_grad():
                self.encoder.weight.copy_(torch.eye(2) + 0.1 * torch.randn(2, 2))
                self.encoder.bias.zero_()
            self.mpc = make("lqr").mpc

        def forward(self, obs):
            return self.mpc.policy(self.encoder(obs))

    model = Controller()
    obs = torch.randn(32, 2, dtype=DT) * 0.5
    with torch.no_grad():
        target = lqr.mpc.policy(obs, theta=teacher_theta)
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    losses = []
    for _ in range(40):
        opt.zero_grad()
        loss = ((model(obs) - target) ** 2).mean()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert model.mpc.theta.grad is not None and model.encoder.weight.grad is not None
    assert losses[-1] < 0.05 * losses[0], losses


def test_lean_native_call_equals_the_cvxpylayer_forward(cartpole):
    """MPC's native fast path gives what CvxpyLayer.forward gives, values and gradients."""
    from torch_mpcrl.mpc.layer import cvxpy_layer
    from torch_mpcrl.qp import native_layer_call

    mpc = cartpole.mpc
    states = torch.cat([FALLING, cartpole_states(2, np.random.default_rng(9), 0.02)])
    mpc(states)
    layer, _ = cvxpy_layer(mpc, False)
    theta = cartpole.theta0.expand(5, -1).clone().requires_grad_(True)
    W, z_ref, P, x_ref, _ = cartpole.cost(theta)
    params = [W, P, -2 * torch.einsum("bij,bj->bi", W, z_ref), -2 * torch.einsum("bij,bj->bi", P, x_ref), states]
    lean, ref = native_layer_call(layer, params, {}), layer(*params)
    for a, b in zip(lean, ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    g_lean = torch.autograd.grad(lean[1].sum(), theta, retain_graph=True)[0]
    g_ref = torch.autograd.grad(ref[1].sum(), theta)[0]
    torch.testing.assert_close(g_lean, g_ref, rtol=1e-9, atol=1e-11)


def test_the_action_gradient_runs_on_one_thread_outside_the_solver_too(monkeypatch):
    """Issue 23 item 7: a user's backward through u0, outside any one_thread(), still runs the
    structured path's KKT derivative on one thread, and gives the same gradient as inside."""
    from torch_mpcrl.mpc import structured

    seen: list[int] = []

    class _Record(torch.autograd.Function):
        @staticmethod
        def forward(ctx, w):
            return w.clone()

        @staticmethod
        def backward(ctx, g):
            seen.append(torch.get_num_threads())
            return g

    original = structured.solve_on_active_set

    def recording(*args):
        w, *rest = original(*args)
        return (_Record.apply(w), *rest)

    task = make("cartpole")
    mpc = task.mpc
    states = cartpole_states(4, np.random.default_rng(3))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        grads = []
        for patched in (False, True):
            if patched:
                monkeypatch.setattr(structured, "solve_on_active_set", recording)
            mpc.theta.grad = None
            mpc.policy(states).sum().backward()
            grads.append(mpc.theta.grad.clone())
            assert torch.get_num_threads() == 2  # the caller's count, restored
    finally:
        torch.set_num_threads(threads)
    assert seen == [1]
    assert torch.equal(grads[0], grads[1])
    assert bool(grads[0].abs().max() > 0)
