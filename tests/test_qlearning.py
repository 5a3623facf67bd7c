"""Algorithm 1: the TD update, the p-step targets, the explorers and lockstep agents."""

from __future__ import annotations

import math

import pytest
import torch

from torch_mpcrl.envs import ENVS, make
from torch_mpcrl.explore import EXPLORERS, VarianceExploration
from torch_mpcrl.idw import IDWVariance
from torch_mpcrl.training import AgentSpec, LockstepQLearning, TrainingError
from torch_mpcrl.training.qlearning import p_step_targets, td_error

DT = torch.float64


def short_trainer(env: str, agents, **kw) -> LockstepQLearning:
    task = make(env)
    kw.setdefault("alpha", 1e-3)
    return LockstepQLearning(task, agents, batch_length=kw.pop("batch_length", 12), p=kw.pop("p", 4), **kw)


@pytest.mark.parametrize("env", sorted(ENVS))
@pytest.mark.parametrize("explore", sorted(EXPLORERS))
def test_short_run_of_each_explorer(env, explore):
    sigma = 0.05
    tr = short_trainer(env, [AgentSpec(explore, 0, sigma), AgentSpec(explore, 1, sigma)])
    logs = [tr.run_batch() for _ in range(2)]
    assert tr.global_step == 24 and tr.batch == 2
    assert torch.isfinite(tr.theta_tilde).all() and torch.isfinite(tr.exploration_cost).all()
    moved = (tr.theta_bar - tr.theta).norm(dim=1)
    if explore in ("param", "variance", "variance-nograd", "variance-randdir"):
        assert bool((moved > 0).all())
    else:
        assert bool((moved == 0).all())
    if explore.startswith("variance"):
        assert int(logs[-1].n_points[0]) == 2 * (12 - 4)
        assert torch.isfinite(logs[-1].variance_mean).all()
    cost, states, actions = tr.exploit(5)
    assert cost.shape == (2,) and states.shape[1] == 6 and actions.shape[1] == 5


def test_td_update_equals_a_hand_computation():
    """One step of (14) with dQ/dtheta from central finite differences, not autograd."""
    task = make("lqr")
    tr = LockstepQLearning(task, [AgentSpec("none", 0, 0.0)], alpha=0.1, batch_length=3, p=1)
    mpc, th0 = task.mpc, task.theta0.clone()
    s0 = task.initial_state(1)
    a0 = mpc(s0, theta=th0).action.detach()
    s1 = task.step(s0, a0)
    delta = task.stage_cost(s0, a0) + task.gamma * mpc.value(s1, theta=th0) - mpc.q_value(s0, a0, theta=th0)
    eps = 1e-6
    grad = torch.stack(
        [
            (mpc.q_value(s0, a0, theta=th0 + eps * e) - mpc.q_value(s0, a0, theta=th0 - eps * e))[0] / (2 * eps)
            for e in torch.eye(th0.numel(), dtype=DT)
        ]
    )
    expected = th0 + 0.1 * delta.detach()[0] * grad
    # run only the first step of the batch
    tr.b = 1
    tr.run_batch()
    torch.testing.assert_close(tr.theta_tilde[0], expected, rtol=1e-7, atol=1e-9)
    assert td_error(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(0.5), 0.9).item() == pytest.approx(2.3)


def test_p_step_targets_match_a_loop():
    g, p = 0.9, 3
    costs = torch.rand(2, 8, dtype=DT)
    values = torch.rand(2, 8, dtype=DT)
    out = p_step_targets(costs, values, g, p)
    assert out.shape == (2, 5)
    for a in range(2):
        for i in range(5):
            ref = sum(g**l * costs[a, i + l] for l in range(p)) + g**p * values[a, i + p]
            assert out[a, i].item() == pytest.approx(ref.item(), rel=1e-12)
    with pytest.raises(ValueError, match="p must satisfy"):
        p_step_targets(costs, values, g, 8)


def test_variance_explorer_follows_the_saturated_idw_gradient():
    task = make("lqr")
    mpc = task.mpc
    low, high = task.theta_bounds()
    s_low, s_high = task.state_bounds()
    ds = IDWVariance(torch.cat([low, s_low]), torch.cat([high, s_high]))
    gen = torch.Generator().manual_seed(3)
    pts = torch.cat(
        [
            task.theta0 + 0.1 * torch.randn(20, 5, generator=gen, dtype=DT),
            0.2 * torch.randn(20, 2, generator=gen, dtype=DT),
        ],
        1,
    )
    ds.add(pts, 5.0 * torch.rand(20, generator=gen, dtype=DT))
    sigma = 1.0  # the bound 2 sigma saturates some components, not all
    ex = VarianceExploration(sigma, lambda s, th: mpc.value(s, theta=th), [ds])
    theta = task.theta0[None].clone()
    state = torch.tensor([[0.05, -0.1]], dtype=DT)
    # separate autograd evaluation of grad_theta r^2 at eta = (theta, s)
    th = theta[0].clone().requires_grad_(True)
    r2 = ds(torch.cat([th, state[0]]), mpc.value(state[0], theta=th))
    (grad,) = torch.autograd.grad(r2, th)
    g1 = torch.Generator().manual_seed(11)
    g2 = torch.Generator().manual_seed(11)
    theta_bar = ex.perturb(theta, state, [g1], step=0)
    zeta = sigma * torch.randn(5, generator=g2, dtype=DT)
    expected = theta[0] + grad.clamp(-2 * sigma, 2 * sigma) + 0.5 * zeta
    torch.testing.assert_close(theta_bar[0], expected, rtol=1e-6, atol=1e-10)
    assert bool((grad.abs() > 2 * sigma).any()) and bool((grad.abs() < 2 * sigma).any())
    nograd = VarianceExploration(sigma, None, [ds], use_gradient=False)
    g3 = torch.Generator().manual_seed(11)
    torch.testing.assert_close(nograd.perturb(theta, state, [g3], 0)[0], theta[0] + 0.5 * zeta)


def test_an_agent_is_the_same_alone_and_in_lockstep():
    alone = short_trainer("lqr", [AgentSpec("variance", 1, 0.1)], alpha=0.1)
    crowd = short_trainer(
        "lqr",
        [
            AgentSpec("param", 0, 0.1),
            AgentSpec("variance", 0, 0.1),
            AgentSpec("variance", 1, 0.1),
            AgentSpec("action", 1, 0.1),
        ],
        alpha=0.1,
    )
    for _ in range(3):
        alone.run_batch()
        crowd.run_batch()
    torch.testing.assert_close(alone.theta_tilde[0], crowd.theta_tilde[2], rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(alone.exploration_cost[0], crowd.exploration_cost[2], rtol=1e-9, atol=1e-12)


def test_same_seed_twice_is_identical_and_seeds_differ():
    runs = []
    for _ in range(2):
        tr = short_trainer("lqr", [AgentSpec("param", 0, 0.1), AgentSpec("param", 1, 0.1)], alpha=0.1)
        tr.run_batch()
        tr.run_batch()
        runs.append(tr.theta_tilde)
    assert torch.equal(runs[0], runs[1])
    assert not torch.allclose(runs[0][0], runs[0][1])


def test_batch_update_keeps_theta_tilde_fixed_within_a_batch():
    tr = short_trainer("lqr", [AgentSpec("none", 0, 0.0)], alpha=0.1, update="batch")
    th0 = tr.theta_tilde.clone()
    tr.b = 1  # a one-step batch: the boundary applies the (mean) increment once
    tr.run_batch()
    step = short_trainer("lqr", [AgentSpec("none", 0, 0.0)], alpha=0.1)
    step.b = 1
    step.run_batch()
    torch.testing.assert_close(tr.theta_tilde, step.theta_tilde)
    assert not torch.equal(tr.theta_tilde, th0)


def test_trainer_rejects_bad_settings():
    with pytest.raises(ValueError, match="p must satisfy"):
        short_trainer("lqr", [AgentSpec("none", 0, 0.0)], p=12)
    with pytest.raises(ValueError, match="variance_states"):
        short_trainer("lqr", [AgentSpec("none", 0, 0.0)], variance_states="everywhere")
    with pytest.raises(ValueError, match="unknown explorer"):
        short_trainer("lqr", [AgentSpec("boltzmann", 0, 0.1)])


def test_a_sigma_sweep_gives_each_sigma_its_own_explorer():
    agents = [AgentSpec("param", 0, 0.01, sweep=True), AgentSpec("param", 0, 1.0, sweep=True)]
    tr = short_trainer("lqr", agents)
    log = tr.run_batch()
    assert set(tr.groups) == {("param", 0.01), ("param", 1.0)}
    assert log.perturbation_norm[1] > 20 * log.perturbation_norm[0]
    assert [a.name for a in agents] == ["param_sigma0.01_seed0", "param_sigma1_seed0"]


def test_variance_gradient_over_the_previous_batch_states():
    tr = short_trainer("cartpole", [AgentSpec("variance", 0, 0.1)], variance_states="previous_batch")
    tr.run_batch()
    assert tr.previous_states.shape == (1, 12, 4)
    tr.run_batch()
    ((ex, _),) = tr.groups.values()
    assert ex.last_gradient is not None and bool((ex.last_gradient != 0).any())


def _hand_td_run(task, alpha, b, batches, update):
    """(14) written out for one greedy agent (no exploration): theta_tilde += alpha delta grad Q."""
    mpc, theta = task.mpc, task.theta0[None].clone()
    s = task.initial_state(1)
    for _ in range(batches):
        if not task.continuing:
            s = task.initial_state(1)
        tilde, total = theta.clone(), torch.zeros_like(theta)
        for _ in range(b):
            a = mpc(s, theta=theta).action.detach()
            s1 = task.step(s, a)
            th = tilde.clone().requires_grad_(True)
            q = mpc.q_value(s, a, theta=th)
            (g,) = torch.autograd.grad(q.sum(), th)
            delta = task.stage_cost(s, a) + task.gamma * mpc.value(s1, theta=tilde).detach() - q.detach()
            if update == "step":
                tilde = tilde + alpha * delta[:, None] * g
            else:
                total = total + alpha * delta[:, None] * g
            s = s1
        theta = tilde if update == "step" else theta + total / b
    return theta


@pytest.mark.parametrize("update", ["step", "batch"])
def test_sgd_optimiser_is_equation_14(update):
    tr = LockstepQLearning(
        make("lqr"), [AgentSpec("none", 0, 0.0)], alpha=0.05, batch_length=6, p=2, update=update, optimizer="sgd"
    )
    for _ in range(3):
        tr.run_batch()
    expected = _hand_td_run(make("lqr"), 0.05, 6, 3, update)
    assert not torch.allclose(expected, make("lqr").theta0[None])
    torch.testing.assert_close(tr.theta_tilde, expected, rtol=0, atol=1e-14)


def test_gauss_newton_step_is_a_regularised_least_squares_solve():
    import numpy as np

    from torch_mpcrl.training.qlearning import gauss_newton_step

    gen = torch.Generator().manual_seed(0)
    grads, deltas = torch.randn(2, 9, 4, generator=gen, dtype=DT), torch.randn(2, 9, generator=gen, dtype=DT)
    d = gauss_newton_step(grads, deltas, 1e-3)
    for a in range(2):
        g = grads[a].numpy()
        lam = 1e-3 * np.trace(g.T @ g) / 4
        ref = np.linalg.lstsq(
            np.vstack([g, math.sqrt(lam) * np.eye(4)]), np.r_[deltas[a].numpy(), np.zeros(4)], rcond=None
        )[0]
        np.testing.assert_allclose(d[a].numpy(), ref, rtol=1e-10, atol=1e-12)
    # rank-deficient without regularisation: the minimum-norm solution
    low_rank = grads[:, :2]
    d0 = gauss_newton_step(low_rank, deltas[:, :2], 0.0)
    np.testing.assert_allclose(
        d0[0].numpy(), np.linalg.lstsq(low_rank[0].numpy(), deltas[0, :2].numpy(), rcond=None)[0], rtol=1e-8, atol=1e-10
    )


def test_trainer_gauss_newton_boundary_matches_lstsq():
    import numpy as np

    tr = short_trainer(
        "lqr",
        [AgentSpec("param", 0, 0.1), AgentSpec("action", 1, 0.1)],
        alpha=0.5,
        update="gauss-newton",
        gn_regularisation=1e-4,
    )
    th0 = tr.theta_tilde.clone()
    tr.run_batch()
    for a in range(2):
        g, delta = tr.last_grad_q[a].numpy(), tr.last_td[a].numpy()
        lam = 1e-4 * np.trace(g.T @ g) / g.shape[1]
        d = np.linalg.lstsq(
            np.vstack([g, math.sqrt(lam) * np.eye(g.shape[1])]), np.r_[delta, np.zeros(g.shape[1])], rcond=None
        )[0]
        np.testing.assert_allclose(tr.theta_tilde[a].numpy(), th0[a].numpy() + 0.5 * d, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("optimizer", ["adam", "momentum"])
def test_agents_stay_independent_under_per_element_optimisers(optimizer):
    kw = {"alpha": 0.01, "optimizer": optimizer}
    alone = short_trainer("lqr", [AgentSpec("param", 1, 0.1)], **kw)
    crowd = short_trainer(
        "lqr", [AgentSpec("action", 0, 0.1), AgentSpec("param", 1, 0.1), AgentSpec("variance", 2, 0.1)], **kw
    )
    sgd = short_trainer("lqr", [AgentSpec("param", 1, 0.1)], alpha=0.01)
    for _ in range(3):
        alone.run_batch(), crowd.run_batch(), sgd.run_batch()
    torch.testing.assert_close(alone.theta_tilde[0], crowd.theta_tilde[1], rtol=1e-9, atol=1e-12)
    assert not torch.allclose(alone.theta_tilde, sgd.theta_tilde)


def test_optimiser_and_scheduler_state_resume_exactly():
    def make_trainer():
        return short_trainer(
            "lqr",
            [AgentSpec("param", 0, 0.1), AgentSpec("variance", 1, 0.1)],
            alpha=0.01,
            optimizer="adam",
            lr_scheduler=lambda opt: torch.optim.lr_scheduler.StepLR(opt, 1, gamma=0.5),
        )

    tr = make_trainer()
    tr.run_batch(), tr.run_batch()
    sd = tr.state_dict()
    assert tr.optimizer.param_groups[0]["lr"] == pytest.approx(0.01 / 4)  # stepped once per batch
    tr.run_batch(), tr.run_batch()
    resumed = make_trainer()
    resumed.load_state_dict(sd)
    resumed.run_batch(), resumed.run_batch()
    assert torch.equal(resumed.theta_tilde, tr.theta_tilde)
    assert resumed.optimizer.param_groups[0]["lr"] == tr.optimizer.param_groups[0]["lr"]
    fresh = make_trainer()  # without the optimiser state the continuation differs
    sd_no_optim = {k: v for k, v in sd.items() if k != "optim"}
    fresh.load_state_dict(sd_no_optim)
    fresh.run_batch(), fresh.run_batch()
    assert not torch.equal(fresh.theta_tilde, tr.theta_tilde)


def test_project_bounds_keeps_theta_tilde_in_the_task_bounds():
    task = make("lqr")
    low, high = task.theta_bounds()
    free = short_trainer("lqr", [AgentSpec("param", 0, 0.1)], alpha=50.0, update="batch")
    clipped = short_trainer("lqr", [AgentSpec("param", 0, 0.1)], alpha=50.0, update="batch", project_bounds=True)
    free.run_batch(), clipped.run_batch()
    assert bool(((free.theta_tilde < low) | (free.theta_tilde > high)).any())
    assert bool(((clipped.theta_tilde >= low) & (clipped.theta_tilde <= high)).all())
    torch.testing.assert_close(clipped.theta_tilde, torch.maximum(torch.minimum(free.theta_tilde, high), low))


@pytest.mark.parametrize("project_bounds", [False, True])
@pytest.mark.parametrize("bad", [math.inf, math.nan])
def test_a_non_finite_step_update_stops_the_batch_and_restores_it(monkeypatch, project_bounds, bad):
    """update="step": a non-finite TD gradient ends in TrainingError at its step, also where the
    projection onto the bounds would clip an infinite step to a finite theta; the trainer is
    back at the batch start. (A non-finite stage cost is the task's fault, named as such:
    tests/test_sharp_edges.py.)"""
    from torch_mpcrl.training.steps import StepSolves

    tr = short_trainer(
        "lqr", [AgentSpec("param", 0, 0.1), AgentSpec("param", 1, 0.1)], update="step", project_bounds=project_bounds
    )
    tr.run_batch()
    before = tr.theta_tilde.clone()
    real, calls = StepSolves.values, {"n": 0}

    def poisoned(self, *args):  # grad_theta Q of agent 1 non-finite at the batch's 5th step
        calls["n"] += 1
        *out, grad_q = real(self, *args)
        return (*out, torch.stack([grad_q[0], grad_q[1] * bad]) if calls["n"] == 5 else grad_q)

    monkeypatch.setattr(StepSolves, "values", poisoned)
    with pytest.raises(TrainingError, match=r"step 16 \(batch 1\): non-finite theta update for \['param_seed1'\]"):
        tr.run_batch()
    assert torch.equal(tr.theta_tilde, before) and tr.batch == 1


@pytest.mark.parametrize("update", ["step", "batch"])
def test_an_affine_cost_reuses_the_batch_solver_with_the_same_results(monkeypatch, update):
    """cost_affine (LQR: theta = x_ref, u_ref, V0): a batch moves the last whole batch's
    FixedThetaMPC to its rows instead of forming a new one; the training is the same to the
    bit as forming it anew every batch, and a failed batch does not hand its solver on."""
    agents = [AgentSpec("param", 0, 0.1), AgentSpec("variance", 1, 0.1)]
    reused, fresh = short_trainer("lqr", agents, update=update), short_trainer("lqr", agents, update=update)
    assert reused.mpc.cost_affine and reused.mpc is not fresh.mpc
    solvers = []
    for _ in range(3):
        fresh.solves.forget()  # forces MPC.at every batch
        reused.run_batch(), fresh.run_batch()
        solvers.append(reused.solves.fixed)
        assert torch.equal(reused.theta_tilde, fresh.theta_tilde)
        assert torch.equal(reused.last_td, fresh.last_td) and torch.equal(reused.last_grad_q, fresh.last_grad_q)
    assert solvers[0] is solvers[1] is solvers[2] and fresh.solves.fixed is not solvers[0]
    from torch_mpcrl.envs.lqr import LQR

    real = LQR.stage_cost
    monkeypatch.setattr(LQR, "stage_cost", lambda self, s, a: real(self, s, a) * float("nan"))
    with pytest.raises(TrainingError, match=r"stage_cost\(s, a\) returned a non-finite value"):  # a failed batch
        reused.run_batch()
    monkeypatch.undo()
    reused.run_batch()  # the failed batch handed nothing on: this one formed its own solver
    assert reused.solves.fixed is not solvers[-1]


def test_optimiser_settings_are_validated():
    one = [AgentSpec("none", 0, 0.0)]
    with pytest.raises(ValueError, match="optimizer"):
        short_trainer("lqr", one, optimizer="lbfgs")
    with pytest.raises(ValueError, match="update"):
        short_trainer("lqr", one, update="newton")
    with pytest.raises(ValueError, match="saturation"):
        short_trainer("lqr", one, saturation="sign")
    with pytest.raises(ValueError, match="gn_regularisation"):
        short_trainer("lqr", one, gn_regularisation=-1.0)
    with pytest.raises(TypeError, match="lr_scheduler"):
        short_trainer("lqr", one, lr_scheduler=3)
    with pytest.raises(ValueError, match="exactly the list"):
        short_trainer("lqr", one, optimizer=lambda ps: torch.optim.SGD([torch.zeros(2, requires_grad=True)], lr=1))
    custom = short_trainer("lqr", one, optimizer=lambda ps: torch.optim.SGD(ps, lr=1e-3))
    custom.run_batch()
    assert torch.isfinite(custom.theta_tilde).all()
