"""LSTD-DPG (issue 24): its equations, its agreement with mpcrl 1.4.1, resume, a user's task and the CLI."""

from __future__ import annotations

import itertools
import json
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_helpers import TINY, one_line_error, run_cli

import torch_mpcrl
import train
from torch_mpcrl.envs import make
from torch_mpcrl.training import AgentSpec, LockstepDPG, OptionsError, TrainOptions
from torch_mpcrl.training.dpg import (
    compatible_features,
    dpg_td_errors,
    lstd_advantage_weights,
    lstd_value_weights,
    monomial_features,
    policy_gradient,
    policy_jacobian,
)

ROOT = Path(__file__).resolve().parents[1]
D = torch.float64


@pytest.fixture
def float64():
    """torch's default dtype float64 during the test (as a run has it), restored after."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(D)
    yield
    torch.set_default_dtype(previous)


def _rollout(seed=0, A=2, b=12, n=2, m=2, p=5):
    g = torch.Generator().manual_seed(seed)
    jac = torch.randn(A, b, p, m, generator=g, dtype=D)
    e = torch.randn(A, b, m, generator=g, dtype=D)
    states = torch.randn(A, b + 1, n, generator=g, dtype=D)
    costs = torch.rand(A, b, generator=g, dtype=D)
    return jac, e, states, costs


# ------------------------------------------------------------------------------------ the equations
def test_compatible_features_by_hand():
    # grad_theta pi (p = 3, m = 2): [i, j] = d pi_j / d theta_i; exploration a - pi = (2, -1)
    jac = torch.tensor([[1.0, 0.0], [0.5, 2.0], [-1.0, 3.0]], dtype=D)
    e = torch.tensor([2.0, -1.0], dtype=D)
    assert compatible_features(jac, e).tolist() == [2.0, -1.0, -5.0]
    jac2, e2, _, _ = _rollout()
    psi = compatible_features(jac2, e2)
    for a, k in itertools.product(range(2), range(12)):
        assert torch.allclose(psi[a, k], sum(jac2[a, k, :, j] * e2[a, k, j] for j in range(2)), atol=1e-14)


def test_monomial_features_in_mpcrls_order():
    s = torch.tensor([2.0, 3.0, 5.0], dtype=D)
    assert monomial_features(s).tolist() == [1, 2, 3, 5, 4, 6, 10, 9, 15, 25]
    assert monomial_features(s, 1).tolist() == [1, 2, 3, 5]
    assert monomial_features(torch.zeros(4, 7, 2, dtype=D)).shape == (4, 7, 6)
    with pytest.raises(ValueError, match="degree must be >= 0"):
        monomial_features(s, -1)
    mpcrl = pytest.importorskip("mpcrl")
    phi = mpcrl.util.math.monomials_basis_function(3, 0, 2)
    assert np.asarray(phi(s.numpy())).ravel().tolist() == monomial_features(s).tolist()


def test_lstd_solves_equal_numpy_lstsq():
    jac, e, states, costs = _rollout()
    phi, gamma = monomial_features(states), 0.9
    psi = compatible_features(jac, e)
    v = lstd_value_weights(phi, costs, gamma, ridge=0.0)
    w = lstd_advantage_weights(phi, psi, costs, v, gamma, ridge=0.0)
    for a in range(2):
        P, L = phi[a].numpy(), costs[a].numpy()
        Dm = gamma * P[1:] - P[:-1]
        v_np = np.linalg.lstsq(P[:-1].T @ Dm, -P[:-1].T @ L, rcond=None)[0]
        np.testing.assert_allclose(v[a].numpy(), v_np, rtol=0, atol=1e-8)
        S = psi[a].numpy()
        w_np = np.linalg.lstsq(S.T @ S, S.T @ (L + Dm @ v_np), rcond=None)[0]
        np.testing.assert_allclose(w[a].numpy(), w_np, rtol=0, atol=1e-8)
        delta = dpg_td_errors(phi, costs, v, gamma)[a].numpy()
        np.testing.assert_allclose(delta, L + Dm @ v_np, rtol=0, atol=1e-8)


def test_the_update_equals_mpcrls_formula_on_identical_inputs():
    lstd = pytest.importorskip("mpcrl.agents.lstd_dpg")
    jac, e, states, costs = _rollout(seed=3, A=1, b=20)
    phi, gamma, ridge = monomial_features(states), 0.9, 1e-6
    psi = compatible_features(jac, e)
    v = lstd_value_weights(phi, costs, gamma, ridge)
    w = lstd_advantage_weights(phi, psi, costs, v, gamma, ridge)
    g = policy_gradient(jac, w)
    P, L, S, J = phi[0].numpy(), costs[0].numpy(), psi[0].numpy(), jac[0].numpy()
    v_m = lstd._compute_cafa_weight_v(P, L, gamma, ridge)
    np.testing.assert_allclose(v[0].numpy(), v_m, rtol=0, atol=1e-8)
    (psi_m,) = [(J @ e[0].numpy()[:, :, None]).reshape(20, -1)]
    np.testing.assert_allclose(S, psi_m, rtol=0, atol=1e-14)
    dJ, _ = lstd._estimate_gradient_update(iter([(L, P, psi_m, J, v_m)]), gamma, ridge, False)
    # mpcrl's dJdtheta is the rollout's sum, ours its mean
    np.testing.assert_allclose(20 * g[0].numpy(), dJ, rtol=0, atol=1e-8)


def test_policy_jacobian_matches_finite_differences(float64):
    task = make("lqr")
    s = torch.tensor([[[0.3, -0.2], [0.1, 0.4]]], dtype=D)
    theta = task.mpc.theta.detach()[None] + 0.05
    u, jac = policy_jacobian(task.mpc.policy, s, theta)
    h = 1e-6
    for i in range(theta.shape[1]):
        dt = torch.zeros_like(theta)
        dt[0, i] = h
        up = task.mpc.policy(s[0], theta=(theta + dt).expand(2, -1)).detach()
        um = task.mpc.policy(s[0], theta=(theta - dt).expand(2, -1)).detach()
        assert torch.allclose(jac[0, :, i, :], (up - um) / (2 * h), atol=1e-7)
    assert torch.allclose(u[0], task.mpc.policy(s[0], theta=theta.expand(2, -1)).detach(), atol=1e-12)


# ----------------------------------------------------------------------------------- against mpcrl
def test_theta_trajectory_equals_mpcrls_lstd_dpg_agent(float64):
    pytest.importorskip("mpcrl")
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import vs_mpcrl_dpg
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    ours, theirs = vs_mpcrl_dpg.agreement(updates=2)
    assert np.abs(ours - theirs).max() < 1e-8
    assert np.abs(ours[-1] - make("lqr").theta0.numpy()).max() > 1e-3  # theta did move


# ------------------------------------------------------------------------------------- the trainer
def _user_task(backend=None):
    from test_task import _UserTask

    task = _UserTask()
    if backend is not None:
        m = task.mpc
        task.mpc = torch_mpcrl.MPC(
            [[1.0]], [[1.0]], horizon=4, cost=m.cost, theta0=[0.0, 0.0], gamma=0.9, u_min=[-1.0], u_max=[1.0],
            backend=backend,
        )  # fmt: skip
    return task


def test_every_explorer_trains_and_the_unstructured_path_agrees(float64):
    agents = [AgentSpec(e, 0, 0.1) for e in ("action", "param", "variance", "none")]
    thetas = []
    for backend in (None, "sparse"):
        task = _user_task(backend)
        assert task.mpc.structured == (backend is None)
        tr = LockstepDPG(task, agents, alpha=0.05, batch_length=10, p=3)
        for _ in range(3):
            log = tr.run_batch()
        thetas.append(tr.theta_tilde.clone())
    assert torch.isfinite(log.cost).all() and tr.last_psi.shape == (4, 10, 2)
    assert torch.allclose(thetas[0], thetas[1], atol=1e-8)
    moved = (thetas[0] - _user_task().mpc.theta.detach()).norm(dim=1)
    assert (moved[:3] > 1e-8).all() and moved[3] < 1e-30  # no exploration: psi ~ round-off, no step
    assert (log.perturbation_norm[1:3] > 0).all() and log.perturbation_norm[0] == 0
    loud = LockstepDPG(_user_task(), [AgentSpec("action", 0, 5.0), AgentSpec("none", 0, 0.0)], 0.05, 10, 3)
    loud.run_batch()
    actions = loud.history[0]["actions"]
    assert actions.abs().max() <= 1.0 and (actions[0].abs() == 1.0).any()  # action noise clipped to |u| <= 1


def test_the_natural_gradient_steps_along_w(float64):
    task = _user_task()
    tr = LockstepDPG(task, [AgentSpec("action", 0, 0.1)], alpha=0.05, batch_length=10, p=3, dpg_natural=True)
    tr.run_batch()
    assert torch.equal(tr.last_gradient, tr.last_w)
    assert torch.allclose(tr.theta_tilde - tr.theta, -0.05 * tr.last_w, atol=1e-15)
    jac, _, _, _ = _rollout(seed=5, A=1, b=30, p=3)  # F w = g for a full-rank Fisher matrix
    w = torch.randn(1, 3, dtype=D)
    fisher = torch.einsum("akim,akjm->aij", jac, jac) / 30
    assert torch.allclose(torch.linalg.solve(fisher, policy_gradient(jac, w)), w, atol=1e-10)


def test_users_features_replace_the_monomials(float64):
    task = _user_task()
    tr = LockstepDPG(task, [AgentSpec("action", 0, 0.1)], alpha=0.05, batch_length=10, p=3, features=lambda s: s**2)
    tr.run_batch()
    assert tr.last_v.shape == (1, 1)
    with pytest.raises(TypeError, match="features must be None or a callable"):
        LockstepDPG(task, [AgentSpec("action", 0, 0.1)], alpha=0.05, batch_length=10, p=3, features=3)


def test_a_short_dpg_run_on_a_users_gymnasium_task(tmp_path):
    from examples.mass_spring import make_task

    result = torch_mpcrl.train(
        make_task(episode_length=10, batches=2), learner="dpg", explore="all", logdir=tmp_path, progress=False
    )
    assert [r["steps"] for r in result.records] == [20] * 3
    assert all(np.isfinite(r["exploitation_cost"]) for r in result.records)
    saved = json.loads((result.run_dir / "results.json").read_text())
    assert saved["settings"]["learner"] == "dpg" and saved["settings"]["update"] == "dpg"
    config = json.loads((result.run_dir / "config.json").read_text())
    assert config["learner"] == "dpg"
    assert isinstance(result.trainer, LockstepDPG)


def test_dpg_run_interrupted_through_the_cli_resumes_exactly(tmp_path, monkeypatch, capsys):
    argv = ["--env", "lqr", "--learner", "dpg", "--explore", "all", "--batches", "3", "--save-every", "1"]
    argv += ["--no-progress"]
    assert train.main([*argv, "--logdir", str(tmp_path / "full")]) == 0
    real = LockstepDPG.run_batch

    def ctrl_c_after_the_first_batch(self):
        log = real(self)
        if self.batch == 1:
            signal.raise_signal(signal.SIGINT)
        return log

    monkeypatch.setattr(LockstepDPG, "run_batch", ctrl_c_after_the_first_batch)
    assert train.main([*argv, "--logdir", str(tmp_path / "cut")]) == 130
    (run_dir,) = (tmp_path / "cut").iterdir()
    assert "checkpoint written at step 200" in capsys.readouterr().err
    monkeypatch.setattr(LockstepDPG, "run_batch", real)
    assert train.main(["--resume", str(run_dir), "--no-progress"]) == 0
    (full_dir,) = (tmp_path / "full").iterdir()
    full = json.loads((full_dir / "results.json").read_text())["agents"]
    resumed = json.loads((run_dir / "results.json").read_text())["agents"]
    assert [a["name"] for a in full] == [a["name"] for a in resumed]
    for a, b in zip(full, resumed):
        assert a["theta"] == b["theta"]
        assert a["exploration_cost"] == b["exploration_cost"]
        assert a["exploitation_cost"] == b["exploitation_cost"]
    assert full[0]["theta"] != make("lqr").theta0.tolist()


# ------------------------------------------------------------------------------ options and the CLI
def test_options_of_the_learner():
    assert "learner" not in TrainOptions().saved() and "dpg_ridge" not in TrainOptions().saved()
    assert TrainOptions(learner="dpg").saved()["learner"] == "dpg"
    assert TrainOptions.from_saved(TrainOptions().saved()).learner == "qlearning"
    with pytest.raises(OptionsError, match="update is an option of Q-learning"):
        TrainOptions(learner="dpg", update="batch")
    with pytest.raises(OptionsError, match="dpg_ridge must be a finite number >= 0"):
        TrainOptions(learner="dpg", dpg_ridge=-1.0)
    with pytest.raises(OptionsError, match="dpg_degree is an option of learner dpg"):
        TrainOptions(dpg_degree=1)
    with pytest.raises(OptionsError, match="learner must be one of 'qlearning', 'dpg'"):
        TrainOptions(learner="sarsa")


def test_cli_learner_dpg_runs_and_a_wrong_learner_exits_2(tmp_path):
    proc = run_cli(*TINY, "--learner", "dpg", "--logdir", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    (run_dir,) = tmp_path.iterdir()
    assert json.loads((run_dir / "config.json").read_text())["learner"] == "dpg"
    line = one_line_error(run_cli(*TINY, "--learner", "sarsa", "--logdir", str(tmp_path)))
    assert "--learner" in line and "invalid choice" in line
    line = one_line_error(run_cli(*TINY, "--learner", "dpg", "--update", "batch", "--logdir", str(tmp_path)))
    assert "--update is an option of Q-learning" in line
    line = one_line_error(run_cli(*TINY, "--dpg-natural", "--logdir", str(tmp_path)))
    assert "--dpg-natural is an option of --learner dpg" in line
