"""The structured native path of the MPC: V and Q rows in one solve, MPC.at, warm starts.

References: cvxpy + Clarabel on the same MPC written with numbers (``reference`` of
test_mpc.py), the CvxpyLayer path with NativeQP (backend "native-layer"), central
finite differences.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from tests.test_mpc import FALLING, cartpole_states, perturbed_theta, reference, with_backend
from torch_mpcrl.envs import make
from torch_mpcrl.mpc import MPC, MPCSolveError, QuadraticCost, SoftConstraints
from torch_mpcrl.mpc import fixed as fixed_module
from torch_mpcrl.mpc.structured import program, set_warm_start
from torch_mpcrl.training import AgentSpec, LockstepQLearning

DT = torch.float64


@pytest.fixture(params=["host", "torch"], autouse=True)
def solve_path(request, monkeypatch):
    """Every test here on both paths of FixedThetaMPC.solve for few CPU rows: NumPy and torch."""
    monkeypatch.setattr(fixed_module, "HOST_ROWS", 64 if request.param == "host" else 0)
    return request.param


@pytest.fixture(scope="module")
def cartpole():
    return make("cartpole")


@pytest.fixture(scope="module")
def lqr():
    return make("lqr")


def _rows(task, n, seed):
    rng = np.random.default_rng(seed)
    if task.name == "cartpole":
        states = torch.cat([FALLING, cartpole_states(n - 3, rng, 0.03)])
    else:
        states = torch.tensor(rng.normal(scale=0.5, size=(n, 2)), dtype=DT)
    thetas = torch.stack([perturbed_theta(task, rng, 0.02) for _ in range(n)])
    with torch.no_grad():
        u = task.mpc(states, theta=thetas).action
    lo, hi = task.action_low, task.action_high
    actions = u + torch.tensor(rng.normal(scale=0.3, size=u.shape), dtype=DT)
    if lo is not None:
        actions = torch.maximum(torch.minimum(actions, hi.to(DT)), lo.to(DT))
    return states, actions, thetas


@pytest.mark.parametrize("name", ["lqr", "cartpole"])
def test_mixed_v_and_q_rows_match_cvxpy(name, lqr, cartpole):
    task = {"lqr": lqr, "cartpole": cartpole}[name]
    states, actions, thetas = _rows(task, 6, 3)
    fixed = torch.tensor([True, False, True, False, True, False])
    sol = task.mpc(states, actions, theta=thetas, fixed=fixed)
    bounds = {} if name == "lqr" else dict(u_min=[-7.0], u_max=[7.0])
    for i in range(6):
        v, u0 = reference(task, states[i].numpy(), thetas[i], action=actions[i].numpy() if fixed[i] else None, **bounds)
        assert sol.value[i].item() == pytest.approx(v, rel=1e-7, abs=1e-8)
        np.testing.assert_allclose(sol.action[i].numpy(), u0, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ["lqr", "cartpole"])
def test_fixed_theta_equals_forward_values_actions_and_gradients(name, lqr, cartpole):
    task = {"lqr": lqr, "cartpole": cartpole}[name]
    states, actions, thetas = _rows(task, 8, 4)
    fixed = torch.arange(8) % 3 == 0
    at = task.mpc.at(thetas)
    value, u0, grad = at.solve(states, actions, fixed, theta_gradient=True)
    theta = thetas.clone().requires_grad_(True)
    sol = task.mpc(states, actions, theta=theta, fixed=fixed)
    (g_ref,) = torch.autograd.grad(sol.value.sum(), theta)
    torch.testing.assert_close(value, sol.value.detach(), rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(u0, sol.action.detach(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(grad, g_ref, rtol=1e-10, atol=1e-10)


def test_host_and_torch_paths_agree_along_changing_active_sets(cartpole, solve_path, monkeypatch):
    """The NumPy and the torch solve of one FixedThetaMPC, call after call, while states move
    across the input bound (new active sets: factorisations, repaired rows)."""
    if solve_path == "torch":
        pytest.skip("compares the two paths once")
    states, actions, thetas = _rows(cartpole, 6, 8)
    fixed = torch.tensor([False, True, False, True, False, True])
    paths, active = {}, set()
    for rows in (64, 0):
        monkeypatch.setattr(fixed_module, "HOST_ROWS", rows)
        at, out = cartpole.mpc.at(thetas), []
        assert at.on_host == (rows > 0)
        for factor in (1.0, 1.2, 0.5, 1.1, 1.2):  # pole angle and rate scaled: the input saturates or not
            s = states.clone()
            s[:, 2:] *= factor
            out.append(at.solve(s, actions, fixed, theta_gradient=True))
            active.add(tuple(at.active_set.sum(1).tolist()))
        paths[rows] = out
    assert len(active) >= 3  # the calls met several active sets
    for (v1, u1, g1), (v2, u2, g2) in zip(paths[64], paths[0]):
        torch.testing.assert_close(v1, v2, rtol=1e-12, atol=1e-10)
        torch.testing.assert_close(u1, u2, rtol=1e-11, atol=1e-11)
        torch.testing.assert_close(g1, g2, rtol=1e-11, atol=1e-10)
        assert v1.dtype == u1.dtype == g1.dtype == DT


def test_an_overflowing_value_is_an_error_without_warnings(lqr, solve_path):
    at = lqr.mpc.at(lqr.theta0.expand(2, -1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. NumPy's "overflow encountered in matmul"
        with pytest.raises(MPCSolveError, match=r"not finite in batch rows \[0\]"):
            at.solve(torch.tensor([[1e300, 0.0], [0.1, 0.0]], dtype=DT))


def test_fixed_theta_gradient_matches_finite_differences(cartpole):
    states, actions, thetas = _rows(cartpole, 4, 5)
    fixed = torch.tensor([True, False, True, False])
    _, _, grad = cartpole.mpc.at(thetas).solve(states, actions, fixed, theta_gradient=True)
    eps = 1e-6
    for j in (0, 3, 16):  # V0, an entry of L, theta_c
        e = torch.zeros_like(thetas)
        e[:, j] = eps
        vp, _, _ = cartpole.mpc.at(thetas + e).solve(states, actions, fixed)
        vm, _, _ = cartpole.mpc.at(thetas - e).solve(states, actions, fixed)
        torch.testing.assert_close(grad[:, j], (vp - vm) / (2 * eps), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ["lqr", "cartpole"])
def test_update_equals_a_fresh_fixed_theta(name, lqr, cartpole):
    """update() keeps the factorisations when the weights stay (LQR) and rebuilds when they move."""
    task = {"lqr": lqr, "cartpole": cartpole}[name]
    states, actions, thetas = _rows(task, 5, 6)
    at = task.mpc.at(thetas)
    at.solve(states, actions)
    new = thetas + 0.01 * torch.randn(thetas.shape, generator=torch.Generator().manual_seed(0), dtype=DT)
    at.update(new)
    v1, u1, g1 = at.solve(states, actions, theta_gradient=True)
    v2, u2, g2 = task.mpc.at(new).solve(states, actions, theta_gradient=True)
    torch.testing.assert_close(v1, v2, rtol=1e-12, atol=1e-11)
    torch.testing.assert_close(g1, g2, rtol=1e-10, atol=1e-10)


def test_an_affine_cost_keeps_its_jacobian_through_updates_and_a_wrong_claim_is_refused(lqr):
    """cost_affine: the Jacobian of the cost data is formed once (LQR: theta = x_ref, u_ref, V0)
    and update() gives what a fresh FixedThetaMPC and finite differences give; a cost that is
    not affine but claims to be is refused when the FixedThetaMPC is made."""
    assert lqr.mpc.cost_affine
    states, actions, thetas = _rows(lqr, 4, 9)
    at = lqr.mpc.at(thetas)
    at.solve(states, actions, theta_gradient=True)
    J = at.cost_jacobian
    assert J is not None
    new = thetas + 0.2 * torch.randn(thetas.shape, generator=torch.Generator().manual_seed(1), dtype=DT)
    at.update(new)
    assert at.cost_jacobian is J and not at.theta.requires_grad  # no autograd through cost after the update
    # the weights do not depend on theta: update() maps theta to [z_ref, x_ref, V0] without the cost
    assert at.maps_references and at.qc is None
    qc = lqr.cost(new)
    assert torch.equal(at.z_ref, qc.stage_ref) and torch.equal(at.x_ref, qc.terminal_ref)
    assert torch.equal(at.V0, qc.constant)  # J selects entries of theta: equal to the bit
    v1, _, g1 = at.solve(states, actions, theta_gradient=True)
    v2, _, g2 = lqr.mpc.at(new).solve(states, actions, theta_gradient=True)
    torch.testing.assert_close(v1, v2, rtol=1e-12, atol=1e-11)
    torch.testing.assert_close(g1, g2, rtol=1e-11, atol=1e-11)
    eps = 1e-6
    for j in range(new.shape[1]):
        e = torch.zeros_like(new)
        e[:, j] = eps
        vp, _, _ = lqr.mpc.at(new + e).solve(states, actions)
        vm, _, _ = lqr.mpc.at(new - e).solve(states, actions)
        torch.testing.assert_close(g1[:, j], (vp - vm) / (2 * eps), rtol=1e-6, atol=1e-6)

    def weight_in_theta(theta):  # affine, but the stage weight moves with theta: the cost is evaluated
        qc = lqr.cost(theta)
        return qc._replace(stage_weight=qc.stage_weight * (2.0 + 0.1 * theta[:, 4])[:, None, None])

    A, B = lqr.prediction_model()
    scaled = MPC(A, B, horizon=lqr.horizon, cost=weight_in_theta, theta0=lqr.theta0, gamma=lqr.gamma, cost_affine=True)
    at = scaled.at(thetas)
    at.update(new)
    assert not at.maps_references
    v1, _, g1 = at.solve(states, actions, theta_gradient=True)
    v2, _, g2 = scaled.at(new).solve(states, actions, theta_gradient=True)
    torch.testing.assert_close(v1, v2, rtol=1e-12, atol=1e-11)
    torch.testing.assert_close(g1, g2, rtol=1e-11, atol=1e-11)

    def quadratic_in_theta(theta):  # V0 = x_ref_0^2: not affine
        qc = lqr.cost(theta)
        return qc._replace(constant=theta[:, 0] ** 2)

    wrong = MPC(
        A, B, horizon=lqr.horizon, cost=quadratic_in_theta, theta0=lqr.theta0, gamma=lqr.gamma, cost_affine=True
    )
    with pytest.raises(ValueError, match="cost_affine=True, but"):
        wrong.at(thetas)


@pytest.mark.parametrize("fallback", ["daqp", "ipm"])
def test_wrong_warm_start_and_the_cold_fallbacks_give_the_optimum(cartpole, fallback):
    """A warm start that is wrong everywhere, and no active-set updates at all (straight to the
    cold solver: DAQP or the interior point), end at the Clarabel optimum."""
    states, actions, thetas = _rows(cartpole, 6, 7)
    mpc = MPC(
        *cartpole.prediction_model(),
        horizon=cartpole.horizon,
        cost=cartpole.cost,
        theta0=cartpole.theta0,
        gamma=cartpole.gamma,
        u_min=[-7.0],
        u_max=[7.0],
        solver_options={"active_set_iterations": 0, "fallback": fallback},
    )
    refs = [reference(cartpole, states[i].numpy(), thetas[i], u_min=[-7.0], u_max=[7.0])[0] for i in range(6)]
    k = program(mpc, DT, torch.device("cpu")).k
    for warm in (torch.ones(6, k, dtype=torch.bool), torch.zeros(6, k, dtype=torch.bool)):
        set_warm_start(mpc, warm)
        value, _, _ = mpc.at(thetas).solve(states)
        np.testing.assert_allclose(value.numpy(), refs, rtol=1e-7)
    assert mpc.solver_stats["failures"] == 0


def test_the_callers_thread_count_is_restored(lqr):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        lqr.mpc(torch.zeros(3, 2, dtype=DT))
        lqr.mpc.at(lqr.theta0[None]).solve(torch.zeros(1, 2, dtype=DT))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_bad_inputs_of_fixed_theta_are_refused(lqr, cartpole):
    at = cartpole.mpc.at(cartpole.theta0.expand(2, -1))
    with pytest.raises(ValueError, match="must have 2 rows"):
        at.solve(torch.zeros(3, 4, dtype=DT))
    with pytest.raises(ValueError, match="outside the input bounds"):
        at.solve(torch.zeros(2, 4, dtype=DT), torch.full((2, 1), 8.0, dtype=DT))
    with pytest.raises(ValueError, match="fixed must be a bool tensor"):
        at.solve(torch.zeros(2, 4, dtype=DT), torch.zeros(2, 1, dtype=DT), torch.zeros(2))
    soft = MPC(
        [[1.0]],
        [[1.0]],
        horizon=2,
        cost=_unit_cost,
        theta0=[0.0],
        soft=SoftConstraints(C=[[1.0]], D=[[0.0]], e=[1.0], psi=[1.0]),
    )
    assert soft.backend == "native-layer"  # the slacks have no curvature: the layer path solves it
    with pytest.raises(ValueError, match="structured native backend"):
        soft.at(torch.zeros(1, 1, dtype=DT))


def _unit_cost(theta):
    from torch_mpcrl.mpc import QuadraticCost

    b = theta.shape[0]
    eye = torch.eye(2, dtype=theta.dtype).expand(b, 2, 2)
    return QuadraticCost(eye, torch.zeros(b, 2, dtype=theta.dtype), eye[:, :1, :1], theta[:, :1], theta[:, 0])


@pytest.mark.parametrize("name,update", [("lqr", "step"), ("cartpole", "batch")])
def test_training_is_the_same_on_the_structured_and_the_layer_backend(name, update):
    """Fixed seeds: theta after training equals across backends to solver tolerance."""
    thetas = {}
    for backend in ("native", "native-layer"):
        task = with_backend(make(name) if name == "lqr" else make(name, episode_length=40), backend)
        agents = [AgentSpec("variance", 0, 0.1), AgentSpec("param", 1, 0.1), AgentSpec("action", 2, 0.1)]
        tr = LockstepQLearning(
            task,
            agents,
            alpha=task.alpha,
            batch_length=task.batch_length,
            p=min(task.p_step, task.batch_length - 1),
            update=update,
        )
        for _ in range(2):
            tr.run_batch()
        thetas[backend] = tr.theta_tilde
    torch.testing.assert_close(thetas["native"], thetas["native-layer"], rtol=1e-8, atol=1e-9)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_structured_path_on_cuda(cartpole):
    states, actions, thetas = _rows(cartpole, 6, 8)
    mpc = cartpole.mpc
    cpu = mpc(states, actions, theta=thetas).value
    mpc.cuda()
    try:
        gpu = mpc(states.cuda(), actions.cuda(), theta=thetas.cuda()).value
        v, _, _ = mpc.at(thetas.cuda()).solve(states.cuda(), actions.cuda())
    finally:
        mpc.cpu()
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-10, atol=1e-9)
    torch.testing.assert_close(v.cpu(), cpu, rtol=1e-10, atol=1e-9)


def _generic_cost(n, m):
    def cost(theta):  # theta = [V0 / weight scale, x_ref (n)]
        b = theta.shape[0]
        W = torch.eye(n + m, dtype=theta.dtype).expand(b, -1, -1) * (1 + theta[:, :1, None] ** 2)
        z_ref = torch.cat([theta[:, 1 : 1 + n], torch.zeros(b, m, dtype=theta.dtype)], 1)
        P = 2 * torch.eye(n, dtype=theta.dtype).expand(b, -1, -1)
        return QuadraticCost(W, z_ref, P, z_ref[:, :n], theta[:, 0])

    return cost


def _clarabel(A, B, N, gamma, qc, s, a, u_min, u_max):
    import cvxpy as cp

    W, z_ref, P, x_ref, V0 = (t[0].numpy() for t in qc)
    n, m = B.shape
    x, u = cp.Variable((N + 1, n)), cp.Variable((N, m))
    obj, cons = float(V0), [x[0] == s]
    for k in range(N):
        obj += gamma**k * cp.quad_form(cp.hstack([x[k], u[k]]) - z_ref, W)
        cons.append(x[k + 1] == A @ x[k] + B @ u[k])
    obj += gamma**N * cp.quad_form(x[N] - x_ref, P)
    cons += [u[:, j] >= u_min[j] for j in range(m) if np.isfinite(u_min[j])]
    cons += [u[:, j] <= u_max[j] for j in range(m) if np.isfinite(u_max[j])]
    if a is not None:
        cons.append(u[0] == a)
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    return prob.value


@pytest.mark.parametrize(
    "n,m,N,u_min,u_max",
    [
        (3, 2, 1, [-0.1, -np.inf], [0.1, np.inf]),  # horizon 1, one input bounded
        (2, 2, 4, [-0.05, -0.05], [0.05, 0.05]),  # tight bounds: many active
        (2, 1, 5, [-np.inf], [np.inf]),  # no inequality at all
    ],
)
def test_other_shapes_and_an_action_on_its_bound_match_cvxpy(n, m, N, u_min, u_max):
    rng = np.random.default_rng(n + 10 * m + 100 * N)
    A = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    mpc = MPC(A, B, horizon=N, cost=_generic_cost(n, m), theta0=np.zeros(1 + n), gamma=0.9, u_min=u_min, u_max=u_max)
    states = torch.tensor(rng.normal(size=(5, n)), dtype=DT)
    thetas = torch.tensor(0.3 * rng.normal(size=(5, 1 + n)), dtype=DT)
    actions = torch.tensor(np.clip(rng.normal(size=(5, m)), u_min, u_max), dtype=DT)
    actions[0] = torch.tensor(np.where(np.isfinite(u_max), u_max, 0.3), dtype=DT)  # u_0 = a on the bound
    fixed = torch.tensor([True, True, False, True, False])
    value = mpc(states, actions, theta=thetas, fixed=fixed).value
    at_value, _, _ = mpc.at(thetas).solve(states, actions, fixed)
    for i in range(5):
        ref = _clarabel(
            A,
            B,
            N,
            0.9,
            mpc.cost(thetas[i : i + 1]),
            states[i].numpy(),
            actions[i].numpy() if fixed[i] else None,
            u_min,
            u_max,
        )
        assert value[i].item() == pytest.approx(ref, rel=1e-8, abs=1e-9)
    torch.testing.assert_close(at_value, value.detach(), rtol=1e-12, atol=1e-12)


def test_a_float32_mpc_solves_in_float32_on_both_paths(lqr, solve_path):
    A, B = lqr.prediction_model()

    def cost(theta):
        return type(lqr.cost(theta))(*(t.float() for t in lqr.cost(theta.double())))

    mpc32 = MPC(A, B, horizon=lqr.horizon, cost=cost, theta0=lqr.theta0, gamma=lqr.gamma, dtype=torch.float32)
    fixed = torch.tensor([False, True])
    value, u0, grad = mpc32.at(lqr.theta0.float().expand(2, -1)).solve(
        torch.full((2, 2), 0.3), torch.zeros(2, 2), fixed, theta_gradient=True
    )
    assert value.dtype == u0.dtype == grad.dtype == torch.float32
    v64, _, g64 = lqr.mpc.at(lqr.theta0.expand(2, -1)).solve(
        torch.full((2, 2), 0.3, dtype=DT), torch.zeros(2, 2, dtype=DT), fixed, theta_gradient=True
    )
    torch.testing.assert_close(value.double(), v64, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grad.double(), g64, rtol=1e-4, atol=1e-4)


def _policy_fd(mpc, states, thetas, eps=1e-6):
    """d u_0 / d theta (R, m, p) by central differences of FixedThetaMPC's policy."""
    cols = []
    for j in range(thetas.shape[1]):
        e = torch.zeros_like(thetas)
        e[:, j] = eps
        up = mpc.at(thetas + e).solve(states)[1]
        um = mpc.at(thetas - e).solve(states)[1]
        cols.append((up - um) / (2 * eps))
    return torch.stack(cols, -1)


def test_policy_jacobian_matches_finite_differences_with_bounds_active(cartpole):
    states, _, thetas = _rows(cartpole, 5, 11)
    at = cartpole.mpc.at(thetas)
    u0, jac = at.policy_jacobian(states)
    active = fixed_module.warm_start(cartpole.mpc, 5, states.device)
    assert bool(active.any(1).any()) and not bool(active.any(1).all())  # rows with and without a bound active
    torch.testing.assert_close(u0, at.solve(states)[1])
    torch.testing.assert_close(jac, _policy_fd(cartpole.mpc, states, thetas), rtol=1e-5, atol=1e-6)


def test_policy_jacobian_with_theta_in_the_weights_equals_the_layers_backward():
    """W depends on theta (the d H / d theta part of the implicit function theorem), tight bounds: many
    active; the reference is the differentiable policy of MPC.forward (its backward on the active set)."""
    n, m, N = 2, 2, 4
    rng = np.random.default_rng(3)
    A, B = np.eye(n) + 0.1 * rng.normal(size=(n, n)), rng.normal(size=(n, m))
    cost, lim = _generic_cost(n, m), [0.05, 0.05]
    mpc = MPC(A, B, horizon=N, cost=cost, theta0=np.zeros(1 + n), gamma=0.9, u_min=[-x for x in lim], u_max=lim)
    states = torch.tensor(rng.normal(size=(6, n)), dtype=DT)
    thetas = torch.tensor(0.3 * rng.normal(size=(6, 1 + n)), dtype=DT).requires_grad_(True)
    u = mpc.policy(states, theta=thetas)
    ref = torch.stack([torch.autograd.grad(u[:, j].sum(), thetas, retain_graph=True)[0] for j in range(m)], 1)
    u0, jac = mpc.at(thetas.detach()).policy_jacobian(states)
    torch.testing.assert_close(u0, u.detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(jac, ref, rtol=1e-10, atol=1e-10)
    fd = _policy_fd(mpc, states, thetas.detach())
    torch.testing.assert_close(jac, fd, rtol=1e-5, atol=1e-6)
