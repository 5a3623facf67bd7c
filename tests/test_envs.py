"""Tests of torch_mpcrl.envs: the LQR (32)-(36) and cart-pendulum (37)-(41) tasks."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.integrate import solve_ivp

from torch_mpcrl.envs import ENVS, LQR, CartPole, make
from torch_mpcrl.envs import cartpole as cartpole_module
from torch_mpcrl.envs import lqr as lqr_module

f64 = torch.float64


def _riccati_residual(A, B, Q, R, P):
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return np.abs(A.T @ P @ A - A.T @ P @ B @ K + Q - P).max()


# ----------------------------------------------------------------------------- LQR
def test_lqr_true_system_is_the_printed_symmetric_form():
    task = LQR()
    A, B = task.true_model()
    c, s = math.cos(math.radians(22)), math.sin(math.radians(22))
    np.testing.assert_allclose(A, 0.95 * np.array([[c, s], [s, c]]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(B, np.diag([1.1, 0.9]), atol=0)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A)), [0.5249484, 1.2367009], atol=1e-6)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5, 2, generator=g, dtype=f64)
    u = torch.randn(5, 2, generator=g, dtype=f64)
    expected = x.numpy() @ A.T + u.numpy() @ B.T
    np.testing.assert_allclose(task.step(x, u).numpy(), expected, rtol=1e-14, atol=1e-15)


def test_lqr_prediction_model():
    A0, B0 = LQR().prediction_model()
    c, s = math.cos(math.radians(20)), math.sin(math.radians(20))
    np.testing.assert_allclose(A0, 0.95 * np.array([[c, s], [s, c]]), atol=1e-15)
    np.testing.assert_array_equal(B0, np.eye(2))
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A0)), [0.5677889, 1.2176271], atol=1e-6)


def test_lqr_reference_is_an_equilibrium_of_the_true_system():
    task = LQR()
    s_ref, a_ref = task.state_ref[None], task.action_ref[None]
    np.testing.assert_allclose(a_ref[0].numpy(), [-0.02151827, -0.02630010], atol=1e-8)
    np.testing.assert_allclose(task.step(s_ref, a_ref).numpy(), s_ref.numpy(), atol=1e-15)


def test_lqr_stage_cost_by_hand():
    task = LQR()
    s_ref, a_ref = task.state_ref[None], task.action_ref[None]
    assert task.stage_cost(s_ref, a_ref).item() == pytest.approx(0.0, abs=1e-18)
    s = torch.tensor([[0.0, 0.0], [0.3, -0.1]], dtype=f64)
    a = torch.tensor([[0.0, 0.0], [1.0, 2.0]], dtype=f64)
    ar = [-0.02151827, -0.02630010]
    hand = [
        0.5 * (0.01 + 0.01) + 0.5 * (ar[0] ** 2 + ar[1] ** 2),
        0.5 * (0.2**2 + 0.2**2) + 0.5 * ((1 - ar[0]) ** 2 + (2 - ar[1]) ** 2),
    ]
    np.testing.assert_allclose(task.stage_cost(s, a).numpy(), hand, rtol=1e-7)


def test_lqr_theta0_and_names():
    task = LQR()
    assert task.theta_names == ["x_ref_0", "x_ref_1", "u_ref_0", "u_ref_1", "V0"]
    assert task.theta0.dtype == f64 and task.theta0.shape == (5,)
    u_ref = (1 - 0.95 * (math.cos(math.radians(20)) + math.sin(math.radians(20)))) * 0.1
    np.testing.assert_allclose(task.theta0.numpy(), [0.1, 0.1, u_ref, u_ref, 0.0], atol=1e-15)
    assert u_ref == pytest.approx(-0.02176271, abs=1e-8)


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_lqr_terminal_weight_solves_the_dare_and_scales(scale):
    task = make("lqr", stage_cost_scale=scale)
    A0, B0 = task.prediction_model()
    P = task.terminal_weight() / scale
    assert _riccati_residual(A0, B0, np.eye(2), np.eye(2), P) < 1e-12
    np.testing.assert_allclose(P, [[1.58010615, 0.40600593], [0.40600593, 1.58010615]], atol=1e-7)
    cost = task.cost(task.theta0[None])
    np.testing.assert_allclose(cost.stage_weight[0].numpy(), scale * np.eye(4), atol=0)
    np.testing.assert_allclose(cost.terminal_weight[0].numpy(), scale * P, rtol=1e-14)


def test_lqr_cost_maps_theta_rows():
    task = LQR()
    theta = torch.randn(3, 5, dtype=f64, generator=torch.Generator().manual_seed(1), requires_grad=True)
    cost = task.cost(theta)
    assert cost.stage_weight.shape == (3, 4, 4) and cost.terminal_weight.shape == (3, 2, 2)
    torch.testing.assert_close(cost.stage_ref, theta[:, :4])
    torch.testing.assert_close(cost.terminal_ref, theta[:, :2])
    torch.testing.assert_close(cost.constant, theta[:, 4])
    (cost.stage_ref.sum() + cost.constant.sum()).backward()
    torch.testing.assert_close(theta.grad, torch.tensor([[1.0, 1, 1, 1, 1]] * 3, dtype=f64))
    with pytest.raises(ValueError, match=r"theta must have shape \(B, 5\)"):
        task.cost(theta[0].detach())


def test_lqr_bounds():
    task = LQR()
    lo, hi = task.state_bounds()
    np.testing.assert_allclose(lo.numpy(), [-0.4, -0.4])
    np.testing.assert_allclose(hi.numpy(), [0.6, 0.6])
    lo, hi = task.theta_bounds()
    half = np.maximum(0.5, np.abs(task.theta0.numpy()))
    np.testing.assert_allclose(lo.numpy(), task.theta0.numpy() - half)
    np.testing.assert_allclose(hi.numpy(), task.theta0.numpy() + half)
    assert torch.isinf(task.action_low).all() and (task.action_low < 0).all()
    assert torch.isinf(task.action_high).all() and (task.action_high > 0).all()


def _lqr_mpc_problem(task):
    cp = pytest.importorskip("cvxpy")
    A0, B0 = task.prediction_model()
    P, N, g = task.terminal_weight(), task.horizon, task.gamma
    th = task.theta0.numpy()
    x_ref, u_ref, scale = th[:2], th[2:4], task.config.stage_cost_scale
    s = cp.Parameter(2)
    x, u = cp.Variable((2, N + 1)), cp.Variable((2, N))
    obj = (
        th[4]
        + g**N * cp.quad_form(x[:, N] - x_ref, P)
        + sum(g**k * scale * (cp.sum_squares(x[:, k] - x_ref) + cp.sum_squares(u[:, k] - u_ref)) for k in range(N))
    )
    cons = [x[:, 0] == s] + [x[:, k + 1] == A0 @ x[:, k] + B0 @ u[:, k] for k in range(N)]
    return cp.Problem(cp.Minimize(obj), cons), s, u


def test_lqr_exploitation_cost_matches_design_reference():
    """theta0 from s0 = 0, 20 steps: 0.0208 (Table I 0.020-0.021)."""
    task = LQR()
    prob, s_par, u = _lqr_mpc_problem(task)
    s = task.initial_state(1)
    total = 0.0
    for _ in range(task.exploitation_steps):
        s_par.value = s[0].numpy()
        prob.solve(solver="CLARABEL")
        a = torch.tensor(u.value[:, 0], dtype=f64)[None]
        total += task.stage_cost(s, a).item()
        s = task.step(s, a)
    assert total == pytest.approx(0.020776, abs=2e-5)


def test_lqr_attributes():
    task = LQR()
    assert (task.name, task.n_state, task.n_action, task.continuing) == ("lqr", 2, 2, True)
    assert (task.gamma, task.horizon, task.alpha, task.p_step) == (0.99, 10, 0.1, 10)
    assert (task.episode_length, task.exploitation_steps, task.total_batches) == (200, 20, 25)
    assert task.episode_length * task.total_batches == 5000


# ----------------------------------------------------------------------------- cart pendulum
def _np_ode(x, u, M=2.4, m=0.23, g=9.81, l=0.36):
    """(37) with the upright sign, solved by numpy (independent of the module)."""
    z, zd, phi, phid = x
    H = np.array([[M + m, 0.5 * m * l * math.cos(phi)], [0.5 * m * l * math.cos(phi), m * l * l / 3]])
    rhs = np.array([0.5 * m * l * phid**2 * math.sin(phi) + u, 0.5 * m * g * l * math.sin(phi)])
    zdd, phidd = np.linalg.solve(H, rhs)
    return np.array([zd, zdd, phid, phidd])


def _energy(x, M=2.4, m=0.23, g=9.81, l=0.36):
    z, zd, phi, phid = x.unbind(-1)
    return (
        0.5 * (M + m) * zd**2
        + 0.5 * m * l * torch.cos(phi) * zd * phid
        + m * l**2 * phid**2 / 6
        + 0.5 * m * g * l * torch.cos(phi)
    )


STATES = torch.tensor(
    [[0.0, 0.0, 0.1, 0.0], [-1.15, 0.5, -0.2, 1.0], [0.3, -1.0, 0.3, -2.0], [0.0, 0.0, 0.0, 0.0]], dtype=f64
)
ACTIONS = torch.tensor([[0.0], [7.0], [-7.0], [3.0]], dtype=f64)


def test_cartpole_continuous_linearisation():
    task = CartPole()
    A, B = task.continuous_linearisation()
    assert A[1, 2] == pytest.approx(-0.688596, abs=1e-6)
    assert A[3, 2] == pytest.approx(43.744151, abs=1e-6)
    np.testing.assert_allclose(B[:, 0], [0, 0.406918, 0, -1.69549], atol=1e-5)
    expected_A = np.zeros((4, 4))
    expected_A[0, 1] = expected_A[2, 3] = 1.0
    expected_A[1, 2], expected_A[3, 2] = A[1, 2], A[3, 2]
    np.testing.assert_array_equal(A, expected_A)
    ev = np.sort_complex(np.linalg.eigvals(A))
    np.testing.assert_allclose(np.sort(ev.real), [-6.6139, 0, 0, 6.6139], atol=1e-4)
    # it is the Jacobian of the true (corrected) dynamics at the upright equilibrium
    Jx, Ju = torch.autograd.functional.jacobian(task.ode, (torch.zeros(1, 4, dtype=f64), torch.zeros(1, 1, dtype=f64)))
    np.testing.assert_allclose(Jx[0, :, 0, :].numpy(), A, atol=1e-12)
    np.testing.assert_allclose(Ju[0, :, 0, :].numpy(), B, atol=1e-12)


def test_cartpole_discrete_model_is_zoh():
    task = CartPole()
    Ad, Bd = task.prediction_model()
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(Ad).real), [0.5161316, 1, 1, 1.9374906], atol=1e-5)
    assert np.abs(np.linalg.eigvals(Ad).imag).max() < 1e-6
    A, B = task.continuous_linearisation()
    np.testing.assert_allclose(Ad, scipy.linalg.expm(A * 0.1), atol=1e-13)
    # ZOH input matrix: int_0^dt expm(A t) dt B (Simpson on a fine grid)
    ts = np.linspace(0, 0.1, 2001)
    vals = np.stack([scipy.linalg.expm(A * t) @ B for t in ts])
    w = np.ones(len(ts))
    w[1:-1:2], w[2:-1:2] = 4, 2
    np.testing.assert_allclose(Bd, (ts[1] - ts[0]) / 3 * np.tensordot(w, vals, 1), atol=1e-12)


def test_cartpole_upright_is_an_unstable_equilibrium():
    task = CartPole()
    zero = torch.zeros(2, 4, dtype=f64)
    zero[1, 0] = 0.5  # any cart position
    np.testing.assert_array_equal(task.step(zero, torch.zeros(2, 1, dtype=f64)).numpy(), zero.numpy())
    tilted = torch.tensor([[0.0, 0.0, 0.01, 0.0]], dtype=f64)
    nxt = task.step(tilted, torch.zeros(1, 1, dtype=f64))
    assert nxt[0, 2] > 0.01 and nxt[0, 3] > 0  # falls away from upright
    assert nxt[0, 1] < 0  # the cart recoils
    hanging = torch.tensor([[0.0, 0.0, math.pi, 0.0]], dtype=f64)
    np.testing.assert_allclose(task.step(hanging, torch.zeros(1, 1, dtype=f64)).numpy(), hanging.numpy(), atol=1e-14)


def test_cartpole_ode_matches_independent_numpy():
    task = CartPole()
    ours = task.ode(STATES, ACTIONS).numpy()
    for row, (x, u) in enumerate(zip(STATES.numpy(), ACTIONS.numpy())):
        np.testing.assert_allclose(ours[row], _np_ode(x, u[0]), rtol=1e-13, atol=1e-13)


def test_cartpole_rk4_against_fine_integration():
    coarse, half = CartPole(), make("cartpole", dt=0.05)
    one = coarse.step(STATES, ACTIONS).numpy()
    two = half.step(half.step(STATES, ACTIONS), ACTIONS).numpy()
    for row, (x, u) in enumerate(zip(STATES.numpy(), ACTIONS.numpy())):
        sol = solve_ivp(lambda t, y: _np_ode(y, u[0]), (0.0, 0.1), x, method="DOP853", rtol=1e-11, atol=1e-12)
        exact = sol.y[:, -1]
        err1, err2 = np.abs(one[row] - exact).max(), np.abs(two[row] - exact).max()
        assert err1 < 6e-3, err1  # one RK4 step of 0.1 s, |h * lambda| = 0.66
        assert 12.0 < err1 / err2 < 20.0, (err1, err2)  # fourth order: 2^4 = 16


def test_cartpole_energy_is_conserved_without_input():
    task = CartPole()
    x = STATES.clone()
    e0 = _energy(x)
    for _ in range(10):
        x = task.step(x, torch.zeros(4, 1, dtype=f64))
    assert (_energy(x) - e0).abs().max() < 2e-3
    # the check can fail: a push does work on the cart, and the energy moves
    pushed = task.step(STATES[:1], torch.tensor([[5.0]], dtype=f64))
    assert (_energy(pushed) - e0[:1]).abs().item() > 1e-2


def test_cartpole_batched_step_equals_per_row_step():
    task = CartPole()
    g = torch.Generator().manual_seed(3)
    x = 0.3 * torch.randn(16, 4, generator=g, dtype=f64)
    u = 7.0 * torch.randn(16, 1, generator=g, dtype=f64)
    batched = task.step(x, u)
    rows = torch.cat([task.step(x[i : i + 1], u[i : i + 1]) for i in range(16)])
    torch.testing.assert_close(batched, rows, rtol=0, atol=1e-15)


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-14), (torch.float32, 2e-6)])
def test_cartpole_compiled_step_equals_the_torch_step(dtype, tol):
    """The CPU step without autograd (compiled RK4, NumPy's cos and sin) and the torch step
    (taken when the state requires grad) agree, in float64 and float32, and so do the stage
    costs; the dtype is kept."""
    task = CartPole()
    g = torch.Generator().manual_seed(5)
    x = (torch.randn(33, 4, generator=g, dtype=f64) * torch.tensor([1.0, 2.0, 3.0, 5.0], dtype=f64)).to(dtype)
    u = (20.0 * torch.randn(33, 1, generator=g, dtype=f64)).to(dtype)
    host = task.step(x, u)
    reference = task.step(x.clone().requires_grad_(True), u).detach()
    assert host.dtype == dtype and host.shape == (33, 4)
    torch.testing.assert_close(host, reference, rtol=tol, atol=tol)
    cost = task.stage_cost(x, u)  # (39), compiled likewise
    assert cost.dtype == dtype
    torch.testing.assert_close(cost, task.stage_cost(x.clone().requires_grad_(True), u).detach(), rtol=tol, atol=tol)


def test_cartpole_step_does_not_clip():
    task = CartPole()
    x = torch.zeros(1, 4, dtype=f64)
    assert not torch.equal(
        task.step(x, torch.tensor([[20.0]], dtype=f64)), task.step(x, torch.tensor([[7.0]], dtype=f64))
    )
    assert task.action_low.tolist() == [-7.0] and task.action_high.tolist() == [7.0]


def test_cartpole_stage_cost_by_hand():
    task = CartPole()
    s = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1.0, 2.0, 0.1, -1.0], [0.5, 0.0, 0.0, 0.0]], dtype=f64)
    a = torch.tensor([[2.0], [-3.0], [0.0]], dtype=f64)
    np.testing.assert_allclose(
        task.stage_cost(s, a).numpy(), [0.25 + 0.04, 0.25 + 4 + 0.01 + 1 + 0.09, 0.0], rtol=1e-14
    )


def test_cartpole_M_is_positive_definite_for_any_theta():
    task = CartPole()
    g = torch.Generator().manual_seed(4)
    theta = torch.cat([5.0 * torch.randn(200, 17, generator=g, dtype=f64), torch.zeros(1, 17, dtype=f64)])
    M = task.stage_matrix(theta)
    assert torch.equal(M, M.mT)
    assert torch.linalg.eigvalsh(M).min() >= task.config.m_eps * (1 - 1e-9)
    torch.testing.assert_close(M[-1], task.config.m_eps * torch.eye(5, dtype=f64))  # theta = 0


def test_cartpole_L_entries_are_row_major_lower_triangle():
    task = CartPole()
    assert task.theta_names[:4] == ["V0", "L_0_0", "L_1_0", "L_1_1"]
    assert task.theta_names[-2:] == ["L_4_4", "theta_c"] and len(task.theta_names) == 17
    theta = torch.zeros(1, 17, dtype=f64)
    theta[0, 1:16] = torch.arange(1, 16, dtype=f64)
    L = torch.linalg.cholesky(task.stage_matrix(theta)[0] - task.config.m_eps * torch.eye(5, dtype=f64))
    for i in range(5):
        for j in range(5):
            expected = theta[0, task.theta_names.index(f"L_{i}_{j}")].item() if j <= i else 0.0
            assert L[i, j].item() == pytest.approx(expected, abs=1e-9)


def test_cartpole_cost_at_theta0():
    task = CartPole()
    assert task.theta0.dtype == f64 and task.theta0.shape == (17,)
    cost = task.cost(task.theta0[None])
    torch.testing.assert_close(
        cost.stage_weight[0], torch.diag(torch.tensor([1, 1, 1, 1, 0.01], dtype=f64)), rtol=0, atol=1e-14
    )
    assert cost.stage_ref.tolist() == [[0.0] * 5] and cost.terminal_ref.tolist() == [[0.0] * 4]
    assert cost.constant.tolist() == [0.0]
    np.testing.assert_allclose(cost.terminal_weight[0].numpy(), task.terminal_weight(), rtol=1e-15)
    other = make("cartpole", theta_c0=0.7)
    c2 = other.cost(torch.stack([other.theta0, task.theta0]))
    assert c2.stage_ref[:, 0].tolist() == [0.7, 0.0] and c2.terminal_ref[:, 0].tolist() == [0.7, 0.0]
    assert (c2.stage_ref[:, 1:] == 0).all() and (c2.terminal_ref[:, 1:] == 0).all()


def test_cartpole_cost_is_differentiable():
    task = CartPole()
    theta = task.theta0 + 0.1 * torch.randn(17, dtype=f64, generator=torch.Generator().manual_seed(5))
    theta = theta.expand(2, 17).clone().requires_grad_(True)

    def f(th):
        c = task.cost(th)
        z = torch.tensor([0.3, -0.2, 0.1, 0.05, 1.5], dtype=f64)
        e = z - c.stage_ref
        return torch.einsum("bi,bij,bj->b", e, c.stage_weight, e) + c.constant

    assert torch.autograd.gradcheck(f, (theta,))


def test_cartpole_terminal_weight_solves_the_dare():
    task = CartPole()
    Ad, Bd = task.prediction_model()
    P = task.terminal_weight()
    res = _riccati_residual(Ad, Bd, np.eye(4), np.array([[0.01]]), P)
    assert res < 1e-8 * np.abs(P).max()
    assert np.linalg.eigvalsh(P).min() > 0


def test_cartpole_bounds():
    task = CartPole()
    lo, hi = task.state_bounds()
    assert lo.tolist() == [-2.0, -2.0, -0.3, -2.0] and hi.tolist() == [2.0, 2.0, 0.3, 2.0]
    lo, hi = task.theta_bounds()
    half = torch.clamp(task.theta0.abs(), min=0.5)
    torch.testing.assert_close(lo, task.theta0 - half)
    torch.testing.assert_close(hi, task.theta0 + half)
    assert hi[task.theta_names.index("L_0_0")].item() == pytest.approx(2 * math.sqrt(1 - 1e-4))


def _cartpole_closed_loop(task, theta_c, steps):
    cp = pytest.importorskip("cvxpy")
    A, B = task.prediction_model()
    P, N, g = task.terminal_weight(), task.horizon, task.gamma
    ref = np.array([theta_c, 0, 0, 0])
    s_par = cp.Parameter(4)
    x, u = cp.Variable((4, N + 1)), cp.Variable((1, N))
    obj = g**N * cp.quad_form(x[:, N] - ref, P) + sum(
        g**k * (cp.sum_squares(x[:, k] - ref) + 0.01 * cp.sum_squares(u[:, k])) for k in range(N)
    )
    cons = [x[:, 0] == s_par] + [x[:, k + 1] == A @ x[:, k] + B @ u[:, k] for k in range(N)]
    cons += [u <= 7, u >= -7]
    prob = cp.Problem(cp.Minimize(obj), cons)
    s, total, visited = task.initial_state(1), 0.0, []
    for _ in range(steps):
        s_par.value = s[0].numpy()
        prob.solve(solver="CLARABEL")
        a = torch.tensor([[u.value[0, 0]]], dtype=f64).clamp(-7, 7)
        total += task.stage_cost(s, a).item()
        visited.append(s)
        s = task.step(s, a)
    return total, torch.cat(visited)


def test_cartpole_ideal_closed_loop_from_s0():
    """The documented evidence for s0: the ideal MPC costs about 46 over 100 steps (paper 47.5-48.9)."""
    task = CartPole()
    total, visited = _cartpole_closed_loop(task, theta_c=0.5, steps=task.exploitation_steps)
    assert total == pytest.approx(46.1486, abs=2e-3)
    lo, hi = task.state_bounds()
    assert ((visited > lo) & (visited < hi)).all()
    assert (visited[:, 2].abs().max() / hi[2]) < 0.6 and (visited[:, 1].abs().max() / hi[1]) < 0.6
    assert visited[-1, 0].item() == pytest.approx(0.5, abs=1e-3)


def test_cartpole_attributes():
    task = CartPole()
    assert (task.name, task.n_state, task.n_action, task.continuing) == ("cartpole", 4, 1, False)
    assert (task.gamma, task.horizon, task.dt, task.alpha, task.p_step) == (0.99, 30, 0.1, 0.05, 110)
    assert task.config.q_update == "batch"  # the paper's alpha = 0.5 diverges: see the module docstring
    assert (task.episode_length, task.exploitation_steps, task.total_batches) == (300, 100, 1000)
    assert task.initial_state(2).tolist() == [[-1.15, 0.0, 0.0, 0.0]] * 2


# ----------------------------------------------------------------------------- shared
@pytest.mark.parametrize("name", sorted(ENVS))
def test_initial_state_noise_and_generator(name):
    task = make(name)
    s = task.initial_state(3)
    assert s.shape == (3, task.n_state) and s.dtype == f64
    assert torch.equal(s, task.initial_state(3, torch.Generator().manual_seed(0)))  # noise 0
    noisy = make(name, initial_state_noise=0.05)
    a = noisy.initial_state(4000, torch.Generator().manual_seed(1))
    b = noisy.initial_state(4000, torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    assert (a - s[:1]).std().item() == pytest.approx(0.05, rel=0.05)
    torch.testing.assert_close((a - s[:1]).mean(0), torch.zeros(task.n_state, dtype=f64), atol=5e-3, rtol=0)
    with pytest.raises(ValueError, match="batch_size"):
        task.initial_state(0)


@pytest.mark.parametrize("name", sorted(ENVS))
def test_shape_errors(name):
    task = make(name)
    n, m = task.n_state, task.n_action
    with pytest.raises(ValueError, match=rf"state must have shape \(B, {n}\)"):
        task.step(torch.zeros(n, dtype=f64), torch.zeros(1, m, dtype=f64))
    with pytest.raises(ValueError, match=rf"action must have shape \(B, {m}\)"):
        task.stage_cost(torch.zeros(1, n, dtype=f64), torch.zeros(1, m + 1, dtype=f64))
    with pytest.raises(ValueError, match="batch sizes differ"):
        task.step(torch.zeros(2, n, dtype=f64), torch.zeros(3, m, dtype=f64))


@pytest.mark.parametrize("name", sorted(ENVS))
def test_device_agnostic_on_meta(name):
    """No hidden .cpu()/.numpy(): everything runs on the meta device and stays there."""
    task = make(name)
    meta = torch.device("meta")
    s = torch.zeros(2, task.n_state, dtype=f64, device=meta)
    a = torch.zeros(2, task.n_action, dtype=f64, device=meta)
    assert task.step(s, a).device == meta and task.stage_cost(s, a).device == meta
    assert all(t.device == meta for t in task.cost(task.theta0.expand(2, -1).to(meta)))
    assert task.initial_state(2, device=meta).device == meta


def test_make_registry_and_overrides():
    assert set(ENVS) == {"lqr", "cartpole"}
    assert ENVS["lqr"] is LQR and ENVS["cartpole"] is CartPole
    assert isinstance(make("lqr"), LQR) and isinstance(make("cartpole"), CartPole)
    task = make("cartpole", horizon=12, theta_c0=0.25, initial_state=[0.1, 0, 0, 0])
    assert task.horizon == 12 and task.theta0[-1].item() == 0.25
    assert task.config.initial_state == (0.1, 0.0, 0.0, 0.0)
    assert make("lqr", stage_cost_scale=0.5).config.stage_cost_scale == 0.5
    with pytest.raises(ValueError, match=r"unknown env 'pendulum'; expected one of \['cartpole', 'lqr'\]"):
        make("pendulum")
    with pytest.raises(ValueError, match=r"unknown lqr Config field\(s\) \['theta_c0'\].*stage_cost_scale"):
        make("lqr", theta_c0=0.3)
    with pytest.raises(ValueError, match="gamma must lie in"):
        make("cartpole", gamma=1.5)
    with pytest.raises(ValueError, match="m_eps"):
        make("cartpole", m_eps=0.02)
    with pytest.raises(ValueError, match="initial_state must have 4 entries"):
        make("cartpole", initial_state=(0.0, 0.0))


@pytest.mark.parametrize("module", [lqr_module, cartpole_module])
def test_config_fields_are_typed_defaulted_and_documented(module):
    fields = dataclasses.fields(module.Config)
    assert all(f.type and f.default is not dataclasses.MISSING for f in fields)
    tree = ast.parse(inspect.getsource(module.Config))
    body = tree.body[0].body
    documented = set()
    for stmt, nxt in zip(body, body[1:]):
        if isinstance(stmt, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            documented.add(stmt.target.id)
    assert documented == {f.name for f in fields}


@pytest.mark.parametrize("name", sorted(ENVS))
def test_mpc_property_matches_an_independent_solve(name):
    pytest.importorskip("torch_mpcrl.mpc")
    cp = pytest.importorskip("cvxpy")
    task = make(name)
    mpc = task.mpc
    assert task.mpc is mpc  # cached
    assert list(mpc.theta_names) == task.theta_names
    s0 = task.initial_state(1) + (0.02 if name == "lqr" else 0.0)
    # independent value V_theta0(s0) with cvxpy
    A, B = task.prediction_model()
    P, N, g, n, m = task.terminal_weight(), task.horizon, task.gamma, task.n_state, task.n_action
    c = task.cost(task.theta0[None])
    W, zr, xr = c.stage_weight[0].numpy(), c.stage_ref[0].numpy(), c.terminal_ref[0].numpy()
    x, u = cp.Variable((n, N + 1)), cp.Variable((m, N))
    obj = (
        c.constant.item()
        + g**N * cp.quad_form(x[:, N] - xr, P)
        + sum(g**k * cp.quad_form(cp.hstack([x[:, k], u[:, k]]) - zr, W) for k in range(N))
    )
    cons = [x[:, 0] == s0[0].numpy()] + [x[:, k + 1] == A @ x[:, k] + B @ u[:, k] for k in range(N)]
    if name == "cartpole":
        cons += [u <= 7, u >= -7]
    ref = cp.Problem(cp.Minimize(obj), cons)
    ref.solve(solver="CLARABEL")
    sol = mpc(s0)
    assert sol.value.item() == pytest.approx(ref.value, rel=1e-5)
    np.testing.assert_allclose(sol.action[0].detach().numpy(), u.value[:, 0], atol=1e-4)
